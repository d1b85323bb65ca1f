"""Kernels of the imperfect links (spec §2.2): measurement noise, message delays and burst drops.

The random draws are made by the env's ``numpy.random.Generator`` (same draws, same order, as before) and
passed in; these kernels only apply them. The measurement history is a ring buffer ``hist`` (D + 1, M, 4)
whose row ``head`` is the newest measurement: row ``(head - d) % (D + 1)`` is the one d steps old.
"""

from __future__ import annotations

import numpy as np

from ._jit import kernel
from .kinematics import wrap


@kernel
def add_noise(q: np.ndarray, z: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Measured poses q + z * std, theta wrapped: q (M, 4), z (M, 4) standard normal draws, std (4,) float64
    (sigma_p, sigma_p, sigma_theta, sigma_v) -> (M, 4) float64."""
    m = q.shape[0]
    out = np.empty((m, 4))
    for i in range(m):
        for c in range(4):
            out[i, c] = q[i, c] + z[i, c] * std[c]
        out[i, 2] = wrap(out[i, 2])
    return out


@kernel
def receive(hist: np.ndarray, hist_pr: np.ndarray, head: int, edge_src: np.ndarray, delay_e: np.ndarray,
            delay_r: np.ndarray, step: int, drops: bool, link_u: np.ndarray, drop_prob: float, drop_burst: int,
            down: np.ndarray, recv_q: np.ndarray, recv_pr: np.ndarray, age_e: np.ndarray, age_r: np.ndarray
            ) -> None:
    """What every receiver holds after this step's messages; updates ``down``, ``recv_*`` and ``age_*`` in place.

    A message delayed by d steps carries the measurement d steps old (never older than the episode: the age is
    ``min(d, step)``). With ``drops``, a link that is up starts a burst of ``drop_burst`` lost steps when its
    draw ``link_u`` is below ``drop_prob``; a lost message leaves the last one received, one step older.

    Args:
        hist: (D + 1, M, 4) float64 measured poses, ring buffer. hist_pr: (D + 1, 2) float64 leader positions.
        head: row of ``hist`` holding the newest entries. edge_src: (E,) int64 senders.
        delay_e: (E,) int64 delay of each edge's message [steps]. delay_r: (M,) int64 of each leader link.
        step: k, the current step. drops: whether drops are on. link_u: (E + M,) float64 uniform draws (edges,
            then leader links; unused without drops). drop_prob: per-step burst start probability.
        drop_burst: burst length [steps]. down: (E + M,) int64 steps each link stays down (in/out).
        recv_q: (E, 4), recv_pr: (M, 2) float64 held messages (in/out). age_e: (E,), age_r: (M,) float64 their
            ages [steps] (in/out).
    """
    n = hist.shape[0]
    ne = edge_src.shape[0]
    for link in range(ne + recv_pr.shape[0]):
        if drops:
            if down[link] == 0 and link_u[link] < drop_prob:
                down[link] = drop_burst
            if down[link] > 0:
                down[link] -= 1
                if link < ne:
                    age_e[link] = age_e[link] + 1.0
                else:
                    age_r[link - ne] = age_r[link - ne] + 1.0
                continue
        if link < ne:
            d = delay_e[link]
            row = (head - d) % n
            j = edge_src[link]
            for c in range(4):
                recv_q[link, c] = hist[row, j, c]
            age_e[link] = float(min(d, step))
        else:
            i = link - ne
            d = delay_r[i]
            row = (head - d) % n
            recv_pr[i, 0] = hist_pr[row, 0]
            recv_pr[i, 1] = hist_pr[row, 1]
            age_r[i] = float(min(d, step))
