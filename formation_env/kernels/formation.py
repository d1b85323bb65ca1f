"""Kernels of the formation error (corrected eq. 23), the stage cost (eq. 5) and the world-frame slot errors.

M robots, E graph edges stored receiver-major: the in-edges of robot i are ``in_ptr[i]:in_ptr[i + 1]`` (int64)
with senders ``edge_src`` (E,) int64 ascending (``formation_env.graph.Graph``'s CSR arrays). Per-robot inputs
that may be shared by all robots (the leader's position or heading) are passed with 1 or M rows.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import kernel
from .kinematics import wrap


@kernel
def formation_error(q: np.ndarray, p_r: np.ndarray, theta_t: np.ndarray, v_t: np.ndarray, dr: np.ndarray,
                    in_ptr: np.ndarray, edge_src: np.ndarray, eta: np.ndarray, pinning: np.ndarray,
                    neighbor_q: np.ndarray, received: bool, cos_th: np.ndarray, sin_th: np.ndarray) -> np.ndarray:
    """e_i = [R(theta_i)^T eps_i ; wrap(theta*_i - theta_i) ; v*_i - v_i] for every robot.

    ``eps_i = sum_j c_ij ((p_j - dr_j) - (p_i - dr_i)) + s_i (p_r - (p_i - dr_i))`` with ``dr = R(theta_r) d``.

    Args:
        q: (M, 4) float64 poses as robot i knows its own (px, py [m], theta [rad], v [m/s]).
        p_r: (1, 2) or (M, 2) float64 leader position [m] (per robot: as received; only pinned rows count).
        theta_t, v_t: (1,) or (M,) float64 heading [rad] and speed [m/s] targets (the leader's, or each
            robot's slot path's).
        dr: (M, 2) float64 rotated slot offsets R(theta_r) d_i [m].
        in_ptr: (M + 1,) int64, edge_src: (E,) int64: the in-edges (CSR). eta: (M,) float64 h_i + s_i.
        pinning: (M,) float64 s_i.
        neighbor_q: (E, 4) float64 in-neighbour poses as received over each edge, used when ``received``;
            otherwise the true ``q[edge_src]`` are used (pass any (0, 4) array).
        cos_th, sin_th: (M,) float64 cos and sin of ``q[:, 2]``.

    Returns:
        (M, 4) float64 errors (m, m, rad, m/s), e_theta wrapped to [-pi, pi).
    """
    m = q.shape[0]
    out = np.empty((m, 4))
    shared_p = p_r.shape[0] == 1
    shared_t = theta_t.shape[0] == 1
    for i in range(m):
        yx = q[i, 0] - dr[i, 0]
        yy = q[i, 1] - dr[i, 1]
        sx = 0.0
        sy = 0.0
        for e in range(in_ptr[i], in_ptr[i + 1]):
            j = edge_src[e]
            if received:
                sx += neighbor_q[e, 0] - dr[j, 0]
                sy += neighbor_q[e, 1] - dr[j, 1]
            else:
                sx += q[j, 0] - dr[j, 0]
                sy += q[j, 1] - dr[j, 1]
        r = 0 if shared_p else i
        ex = sx - eta[i] * yx + pinning[i] * p_r[r, 0]
        ey = sy - eta[i] * yy + pinning[i] * p_r[r, 1]
        c, s = cos_th[i], sin_th[i]
        out[i, 0] = c * ex + s * ey
        out[i, 1] = c * ey - s * ex
        t = 0 if shared_t else i
        out[i, 2] = wrap(theta_t[t] - q[i, 2])
        out[i, 3] = v_t[t] - q[i, 3]
    return out


@kernel
def stage_cost(e: np.ndarray, u: np.ndarray, q_weights: np.ndarray, r_weights: np.ndarray, in_ptr: np.ndarray,
               edge_src: np.ndarray) -> np.ndarray:
    """r_i = ||x_Ni||^2_Q + ||u_i||^2_R (eq. 5): own weighted squared error, the in-neighbours', the input's.

    Args:
        e: (M, 4) float64 errors. u: (M, 2) float64 inputs. q_weights: (4,) float64 diag(Q).
        r_weights: (2,) float64 diag(R). in_ptr, edge_src: the in-edges (CSR, int64).

    Returns:
        (M,) float64 stage costs.
    """
    m = e.shape[0]
    own = np.empty(m)
    for i in range(m):
        acc = 0.0
        for c in range(4):
            acc += e[i, c] * e[i, c] * q_weights[c]
        own[i] = acc
    out = np.empty(m)
    for i in range(m):
        nb = 0.0
        for k in range(in_ptr[i], in_ptr[i + 1]):
            nb += own[edge_src[k]]
        ru = u[i, 0] * u[i, 0] * r_weights[0] + u[i, 1] * u[i, 1] * r_weights[1]
        out[i] = own[i] + nb + ru
    return out


@kernel
def slot_error_norms(q: np.ndarray, p_r: np.ndarray, dr: np.ndarray) -> np.ndarray:
    """||delta_i|| = ||p_i - (p_r + dr_i)|| [m], (M,) float64, from poses q (M, 4), p_r (2,), dr (M, 2)."""
    m = q.shape[0]
    out = np.empty(m)
    for i in range(m):
        out[i] = math.hypot(q[i, 0] - (p_r[0] + dr[i, 0]), q[i, 1] - (p_r[1] + dr[i, 1]))
    return out


@kernel
def rotate_offsets(offsets: np.ndarray, cos_r: float, sin_r: float) -> np.ndarray:
    """R(theta_r) d_i for every slot: offsets (M, 2) float64 [m] and cos, sin of theta_r -> (M, 2) float64 [m]."""
    m = offsets.shape[0]
    out = np.empty((m, 2))
    for i in range(m):
        out[i, 0] = cos_r * offsets[i, 0] + sin_r * -offsets[i, 1]
        out[i, 1] = cos_r * offsets[i, 1] + sin_r * offsets[i, 0]
    return out
