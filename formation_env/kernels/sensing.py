"""One compiled call per env step: observations, true errors and the safety quantities of the current state.

Composes :mod:`.formation`, :mod:`.constraints` and :mod:`.observation`. With perfect sensing (``exact``) the
measured and the true geometry coincide and are computed once.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import kernel
from .constraints import nearest_obstacles, obstacle_safety, robot_neighbors
from .formation import formation_error, slot_error_norms
from .observation import observe


@kernel
def _cos_sin(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = q.shape[0]
    c, s = np.empty(m), np.empty(m)
    for i in range(m):
        c[i] = math.cos(q[i, 2])
        s[i] = math.sin(q[i, 2])
    return c, s


@kernel
def sense(q: np.ndarray, meas: np.ndarray, exact: bool, p_r: np.ndarray, p_recv: np.ndarray, plan: np.ndarray,
          dr: np.ndarray, in_ptr: np.ndarray, edge_src: np.ndarray, edge_dst: np.ndarray, edge_slot: np.ndarray,
          eta: np.ndarray, pinning: np.ndarray, received: bool, recv_q: np.ndarray, age_r: np.ndarray,
          age_e: np.ndarray, size: int, h: int, kr: int, ko: int, sensing_radius: float,
          robot_constraint_radius: float, robot_radius: float, centers: np.ndarray, radii: np.ndarray,
          constraint_radii: np.ndarray, obstacle_sensing_radius: float):
    """Observations (M, size), true errors (M, 4) and the safety infos of the state (all float64 unless said).

    Args:
        q: (M, 4) true poses. meas: (M, 4) measured poses (``q`` itself when ``exact``).
        p_r: (2,) true leader position [m]. p_recv: (1, 2) or (M, 2) leader position the robots hold.
        plan: (1, 4) or (M, 4) targets (theta*, v*, omega*, a*) (see :func:`.observation.observe`).
        dr: (M, 2) rotated slot offsets R(theta_r) d_i [m].
        in_ptr (M + 1,), edge_src, edge_dst, edge_slot (E,): the graph's CSR arrays (int64). eta, pinning: (M,).
        received: use the held messages ``recv_q`` (E, 4) for the neighbours (imperfect links); also writes the
            ages ``age_r`` (M,) and ``age_e`` (E,) [steps].
        size, h, kr, ko: the observation layout. sensing_radius, robot_constraint_radius, robot_radius: [m].
        centers (K, 2), radii (K,), constraint_radii (K,): obstacles [m]. obstacle_sensing_radius: [m].

    Returns:
        obs (M, size), e_true (M, 4), clearance (M,) [m] (inf without obstacles), d_rob (M,) [m] (inf when
        alone), cost (M,) violated constraints, collision (M,) bool, slot error norms (M,) [m].
    """
    c, s = _cos_sin(meas)
    tht = plan[:, 0].copy()
    vt = plan[:, 1].copy()
    e = formation_error(meas, p_recv, tht, vt, dr, in_ptr, edge_src, eta, pinning, recv_q, received, c, s)
    kr_eff = min(kr, max(q.shape[0] - 1, 0))
    ko_eff = min(ko, centers.shape[0])
    # the measured geometry for the observation, then (with noise) the true one for the safety infos; one
    # call site of robot_neighbors (with two, the compiled step measured 2-3x slower at 10,000 robots)
    robots, robot_d2 = np.empty((0, 0), np.int64), np.empty((0, 0))
    d_rob, nv_rob = np.empty(0), np.empty(0, np.int64)
    for geometry in range(1 if exact else 2):
        pos = (meas if geometry == 0 else q)[:, :2].copy()
        d_rob, nv_rob, near, near_d2 = robot_neighbors(pos, sensing_radius, robot_constraint_radius,
                                                       kr_eff if geometry == 0 else 0)
        if geometry == 0:
            robots, robot_d2 = near, near_d2
    obstacles, obstacle_d = nearest_obstacles(meas[:, :2].copy(), centers, ko_eff)
    obs = observe(size, h, kr, ko, e, meas, p_recv, plan, pinning, edge_dst, edge_slot, recv_q, received, edge_src,
                  c, s, robots, robot_d2, sensing_radius, obstacles, obstacle_d, centers, radii,
                  obstacle_sensing_radius, received, age_r, age_e)
    if exact and not received:
        e_true = e
    else:
        ct, st = (c, s) if exact else _cos_sin(q)
        p1 = np.empty((1, 2))
        p1[0, 0], p1[0, 1] = p_r[0], p_r[1]
        e_true = formation_error(q, p1, tht, vt, dr, in_ptr, edge_src, eta, pinning, recv_q, False, ct, st)
    m = q.shape[0]
    p_true = q[:, :2].copy()
    if centers.shape[0]:
        clear, nv_obs = obstacle_safety(p_true, centers, radii, robot_radius, constraint_radii)
    else:
        clear, nv_obs = np.full(m, np.inf), np.zeros(m, np.int64)
    cost = np.empty(m)
    collision = np.empty(m, np.bool_)
    for i in range(m):
        cost[i] = float(nv_obs[i] + nv_rob[i])
        collision[i] = d_rob[i] < 2.0 * robot_radius or clear[i] < 0.0
    return obs, e_true, clear, d_rob, cost, collision, slot_error_norms(q, p_r, dr)


@kernel
def sense_copies(q: np.ndarray, p_r: np.ndarray, plan: np.ndarray, dr: np.ndarray, in_ptr: np.ndarray,
                 edge_src: np.ndarray, edge_dst: np.ndarray, edge_slot: np.ndarray, eta: np.ndarray,
                 pinning: np.ndarray, size: int, h: int, kr: int, ko: int, sensing_radius: float,
                 robot_constraint_radius: float, robot_radius: float, centers: np.ndarray, radii: np.ndarray,
                 constraint_radii: np.ndarray, obstacle_sensing_radius: float):
    """:func:`sense` of K copies of one scenario with perfect sensing, stacked on a leading axis.

    Args:
        q: (K, M, 4) true poses. p_r: (K, 2) leader positions [m]. plan: (K, 1, 4) leader targets (theta_r,
            v_r, omega_r, a_r). dr: (K, M, 2) rotated slot offsets [m]. The rest: as :func:`sense`.

    Returns:
        obs (K, M, size), errors (K, M, 4), clearance, d_rob, cost (K, M), collision (K, M) bool, slot error
        norms (K, M), as :func:`sense` per copy.
    """
    kn, m = q.shape[0], q.shape[1]
    obs = np.empty((kn, m, size))
    err = np.empty((kn, m, 4))
    clear, d_rob, cost, slot = np.empty((kn, m)), np.empty((kn, m)), np.empty((kn, m)), np.empty((kn, m))
    collision = np.empty((kn, m), np.bool_)
    none4, none1 = np.zeros((0, 4)), np.zeros(0)
    for c in range(kn):
        qc = q[c].copy()
        o, e, cl, d, co, col, sl = sense(qc, qc, True, p_r[c].copy(), p_r[c:c + 1].copy(), plan[c].copy(),
                                         dr[c].copy(), in_ptr, edge_src, edge_dst, edge_slot, eta, pinning, False,
                                         none4, none1, none1, size, h, kr, ko, sensing_radius,
                                         robot_constraint_radius, robot_radius, centers, radii, constraint_radii,
                                         obstacle_sensing_radius)
        obs[c], err[c], clear[c], d_rob[c], cost[c], collision[c], slot[c] = o, e, cl, d, co, col, sl
    return obs, err, clear, d_rob, cost, collision, slot
