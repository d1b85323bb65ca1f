"""What a robot senses at the start of a step, compiled: its collision set and the obstacles it can reach.

The collision set of robot i is the (at most C) nearest other robots strictly within the sensing radius,
nearest first (ties by index); the obstacles that matter this step are those any robot could reach within the
horizon (:meth:`sldmpc_agents.learner.TeamLearner._near_constraints` says how far that is).
"""

from __future__ import annotations

import numpy as np

from . import jit

__all__ = ["nearest_partners", "near_obstacles"]


@jit
def nearest_partners(positions: np.ndarray, radius: float, kmax: int, out: np.ndarray) -> int:
    """``out`` (M, C) ← each robot's nearest robots within ``radius`` [m] of ``positions`` (M, 2), at most
    ``kmax`` of them, nearest first, −1 in the remaining slots; returns the number of links. O(M² kmax)."""
    m = positions.shape[0]
    r2 = radius * radius
    best_d = np.empty(max(kmax, 1))
    best_j = np.empty(max(kmax, 1), dtype=np.int64)
    links = 0
    for i in range(m):
        n = 0
        for j in range(m):
            if j == i:
                continue
            dx = positions[i, 0] - positions[j, 0]
            dy = positions[i, 1] - positions[j, 1]
            d2 = dx * dx + dy * dy
            if not d2 < r2:
                continue
            if n == kmax and not d2 < best_d[n - 1]:
                continue
            # insert (d2, j) into the sorted list; equal distances keep the lower index first
            pos = n if n < kmax else kmax - 1
            while pos > 0 and best_d[pos - 1] > d2:
                if pos < kmax:
                    best_d[pos] = best_d[pos - 1]
                    best_j[pos] = best_j[pos - 1]
                pos -= 1
            best_d[pos] = d2
            best_j[pos] = j
            if n < kmax:
                n += 1
        for c in range(out.shape[1]):
            out[i, c] = best_j[c] if c < n else -1
        links += n
    return links


@jit
def near_obstacles(positions: np.ndarray, centers: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """(K,) bool: obstacle k is within ``reach[k]`` [m] of at least one of ``positions`` (M, 2)."""
    k = centers.shape[0]
    out = np.zeros(k, dtype=np.bool_)
    for t in range(k):
        r2 = reach[t] * reach[t]
        for i in range(positions.shape[0]):
            dx = positions[i, 0] - centers[t, 0]
            dy = positions[i, 1] - centers[t, 1]
            if dx * dx + dy * dy < r2:
                out[t] = True
                break
    return out
