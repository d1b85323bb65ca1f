"""Kernel of the ParallelEnv's flat observation rows (layout: ``formation_env.model.ObservationLayout``).

``[error(4) | pose(4) | leader px, py, theta*, v*, omega*, a*(6) | pinned(1) | H x (valid, px, py, theta, v) |
Kr x (valid, dx, dy) | Ko x (valid, dx, dy, radius) | ages (1 + H)]``, float64, body-frame offsets [m].
"""

from __future__ import annotations

import numpy as np

from ._jit import kernel


@kernel
def observe(size: int, h: int, kr: int, ko: int, e: np.ndarray, meas: np.ndarray, p_r: np.ndarray,
            plan: np.ndarray, pinning: np.ndarray, edge_dst: np.ndarray, edge_slot: np.ndarray,
            neighbor_q: np.ndarray, received: bool, edge_src: np.ndarray, cos_th: np.ndarray, sin_th: np.ndarray,
            robots: np.ndarray, robot_d2: np.ndarray, sensing_radius: float, obstacles: np.ndarray,
            obstacle_d: np.ndarray, centers: np.ndarray, radii: np.ndarray, obstacle_sensing_radius: float,
            ages: bool, age_r: np.ndarray, age_e: np.ndarray) -> np.ndarray:
    """(M, size) float64 observations of every robot.

    Args:
        size, h, kr, ko: row length, H (max in-degree), Kr and Ko of the layout.
        e: (M, 4) errors. meas: (M, 4) measured poses. p_r: (1, 2) or (M, 2) leader position [m] (shared or
            as received; written for pinned robots only, as ``s_i p_r``). plan: (1, 4) or (M, 4) targets
            (theta* [rad], v* [m/s], omega* [rad/s], a* [m/s^2]). pinning: (M,) s_i.
        edge_dst, edge_slot, edge_src: (E,) int64 receiver, its neighbour slot, sender of each edge.
        neighbor_q: (E, 4) received poses, used when ``received`` (else ``meas[edge_src]``).
        cos_th, sin_th: (M,) of the measured headings (the body frame).
        robots, robot_d2: (M, >= min(kr, M - 1)) int64 / float64 nearest robots and squared distances
            (:func:`formation_env.kernels.constraints.robot_neighbors`); valid below ``sensing_radius``.
        obstacles, obstacle_d: (M, >= min(ko, K)) int64 / float64 nearest obstacles and centre distances;
            valid below ``obstacle_sensing_radius``. centers: (K, 2), radii: (K,) float64.
        ages: write the message ages. age_r: (M,) leader-link ages, age_e: (E,) edge ages [steps].
    """
    m = e.shape[0]
    obs = np.zeros((m, size))
    nb0 = 15
    rb0 = nb0 + 5 * h
    ob0 = rb0 + 3 * kr
    ag0 = ob0 + 4 * ko
    shared_p = p_r.shape[0] == 1
    shared_t = plan.shape[0] == 1
    kr_used = min(kr, robots.shape[1])
    ko_used = min(ko, obstacles.shape[1])
    rs2 = sensing_radius * sensing_radius
    for i in range(m):
        row = obs[i]
        for c in range(4):
            row[c] = e[i, c]
            row[4 + c] = meas[i, c]
        r = 0 if shared_p else i
        row[8] = pinning[i] * p_r[r, 0]
        row[9] = pinning[i] * p_r[r, 1]
        t = 0 if shared_t else i
        for c in range(4):
            row[10 + c] = plan[t, c]
        row[14] = pinning[i]
        c_i, s_i = cos_th[i], sin_th[i]
        for t in range(kr_used):
            j = robots[i, t]
            if j >= 0 and robot_d2[i, t] < rs2:
                rx = meas[j, 0] - meas[i, 0]
                ry = meas[j, 1] - meas[i, 1]
                row[rb0 + 3 * t] = 1.0
                row[rb0 + 3 * t + 1] = c_i * rx + s_i * ry
                row[rb0 + 3 * t + 2] = c_i * ry - s_i * rx
        for t in range(ko_used):
            o = obstacles[i, t]
            if o >= 0:
                valid = 1.0 if obstacle_d[i, t] < obstacle_sensing_radius else 0.0
                rx = centers[o, 0] - meas[i, 0]
                ry = centers[o, 1] - meas[i, 1]
                row[ob0 + 4 * t] = valid
                row[ob0 + 4 * t + 1] = valid * (c_i * rx + s_i * ry)
                row[ob0 + 4 * t + 2] = valid * (c_i * ry - s_i * rx)
                row[ob0 + 4 * t + 3] = valid * radii[o]
        if ages:
            obs[i, ag0] = pinning[i] * age_r[i]
    for k in range(edge_dst.shape[0]):
        i = edge_dst[k]
        b = nb0 + 5 * edge_slot[k]
        obs[i, b] = 1.0
        for c in range(4):
            obs[i, b + 1 + c] = neighbor_q[k, c] if received else meas[edge_src[k], c]
        if ages:
            obs[i, ag0 + 1 + edge_slot[k]] = age_e[k]
    return obs
