"""Formation error (corrected eq. 23), its discrete error model (eq. 25) in control-affine form, the
Jacobians and the inverse map error -> pose (spec §1.4-1.6, §3.3). Everything is vectorised over robots.

Shapes: ``M`` robots, ``E`` graph edges. Poses ``q`` (M, 4) = (px, py, theta, v); errors ``e`` (M, 4) =
(e_x, e_y, e_theta, e_v); inputs ``u`` (M, 2) = (a, omega); offsets ``d`` (M, 2) in the leader frame.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .graph import Graph
from .kernels import formation as _kf
from .kinematics import wrap_angle

__all__ = [
    "SlotTargets",
    "error_jacobians",
    "error_model",
    "formation_error",
    "pose_from_error",
    "pose_jacobian",
    "rotation",
    "slot_errors",
    "slot_positions",
    "slot_targets",
]


def rotation(theta: np.ndarray | float) -> np.ndarray:
    """R(theta) of shape (..., 2, 2)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack((np.stack((c, -s), -1), np.stack((s, c), -1)), -2)


def _rotate(theta_r: float, d: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta_r), np.sin(theta_r)
    x = c * d[..., 0] - s * d[..., 1]
    y = s * d[..., 0] + c * d[..., 1]
    out = np.empty(x.shape + (2,), x.dtype)             # cheaper than np.stack for the env's small arrays
    out[..., 0] = x
    out[..., 1] = y
    return out


def slot_positions(p_r: np.ndarray, theta_r: float, offsets: np.ndarray) -> np.ndarray:
    """World positions p_r + R(theta_r) d_i of the formation slots, shape (M, 2)."""
    return np.asarray(p_r)[..., None, :] + _rotate(theta_r, offsets) if np.ndim(p_r) > 1 else \
        np.asarray(p_r) + _rotate(theta_r, offsets)


def slot_errors(q: np.ndarray, q_r: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """World-frame slot errors delta_i = p_i - (p_r + R_r d_i) (spec §6); the one home of this quantity.

    Args:
        q: (..., M, 4) poses. q_r: (..., 4) leader states (the same leading axes, e.g. time).
        offsets: (M, 2) formation offsets d_i.

    Returns:
        (..., M, 2) [m].
    """
    q, q_r = np.asarray(q), np.asarray(q_r)
    if q_r.ndim == 1:
        return q[:, :2] - slot_positions(q_r[:2], q_r[2], offsets)
    return q[..., :2] - (q_r[..., None, :2] + _rotate(q_r[..., 2, None], offsets))


class SlotTargets(NamedTuple):
    """Per-robot heading, speed and their rates that the error asks each robot to track (each (M,)).

    Under ``formation.reference = "leader"`` (the paper's eq. 23) these are the leader's theta_r, v_r, a_r,
    omega_r for every robot; under ``"slot"`` they are those of robot i's own slot path p_r + R(theta_r) d_i.
    """

    heading: np.ndarray
    """theta*_i [rad]."""
    speed: np.ndarray
    """v*_i [m/s] (>= 0)."""
    accel: np.ndarray
    """a*_i = d v*_i / dt over the coming step [m/s^2]."""
    yaw_rate: np.ndarray
    """omega*_i = d theta*_i / dt over the coming step [rad/s]."""


def slot_targets(q_r: np.ndarray, omega_r: np.ndarray | float, offsets: np.ndarray,
                 offsets_rate: np.ndarray | None = None) -> np.ndarray:
    """Heading and speed of every slot path p_r + R(theta_r) d_i (issue 11; spec §1.4).

    A slot at offset d = (d_x, d_y) in the leader frame moves with the world velocity
    ``v_r t(theta_r) + omega_r S R(theta_r) d``, i.e. at heading ``theta_r + atan2(omega_r d_x, v_r - omega_r d_y)``
    and speed ``hypot(v_r - omega_r d_y, omega_r d_x)``. On a straight reference (omega_r = 0) both equal the
    leader's. While the shape changes (``formation.transform``) the slot also moves in the leader frame, at
    ``offsets_rate`` ḋ: the world velocity gains R(theta_r) ḋ.

    Args:
        q_r: (..., 4) leader states (px, py, theta_r, v_r). omega_r: (...) leader yaw rates [rad/s].
        offsets: (M, 2) slots d_i, or (..., M, 2) the slots in force at each leader state.
        offsets_rate: (..., M, 2) ḋ_i in the leader frame [m/s] (None: a rigid shape).

    Returns:
        (..., M, 2) = (theta*_i wrapped to [-pi, pi), v*_i).
    """
    q_r = np.asarray(q_r, float)
    om = np.asarray(omega_r, float)[..., None]
    v = q_r[..., 3, None]
    fwd = v - om * offsets[..., 1]            # (offsets may carry the leading axes: a shape per step)
    side = om * offsets[..., 0]
    if offsets_rate is not None:
        fwd = fwd + offsets_rate[..., 0]
        side = side + offsets_rate[..., 1]
    out = np.empty(np.broadcast_shapes(fwd.shape, side.shape) + (2,))
    out[..., 0] = wrap_angle(q_r[..., 2, None] + np.arctan2(side, fwd))
    out[..., 1] = np.hypot(fwd, side)
    return out


def formation_error(q: np.ndarray, p_r: np.ndarray, theta_r: float, v_r: float, offsets: np.ndarray,
                    graph: Graph, neighbor_q: np.ndarray | None = None,
                    targets: SlotTargets | np.ndarray | None = None) -> np.ndarray:
    """e_i of the corrected eq. (23) for every robot.

    ``e_i = [R(theta_i)^T eps_i ; wrap(theta_r - theta_i) ; v_r - v_i]`` with
    ``eps_i = sum_j c_ij (p_j - p_i + R_r(d_i - d_j)) + s_i (p_r - p_i + R_r d_i)``.

    Args:
        q: (M, 4) poses of the robots as robot i knows its own pose.
        p_r: (2,) leader position, or (M, 2) as received by each robot (only pinned rows are used).
        theta_r, v_r: leader heading and speed (the mission plan every robot knows).
        offsets: (M, 2) slots d_i in the leader frame.
        graph: the communication graph.
        neighbor_q: optional (E, 4) in-neighbour poses as received over each edge (``graph.edge_src`` ->
            ``graph.edge_dst``); default: the true ``q[edge_src]``.
        targets: optional per-robot heading and speed targets, a :class:`SlotTargets` or an (M, 2) array
            (theta*_i, v*_i); they replace theta_r, v_r in e_theta and e_v (``formation.reference = "slot"``).
            The position part always uses the leader's frame R(theta_r).

    Returns:
        (M, 4) errors, e_theta wrapped to [-pi, pi).
    """
    q = np.ascontiguousarray(q, np.float64)
    th = np.float64(theta_r)
    dr = _kf.rotate_offsets(np.ascontiguousarray(offsets, np.float64), np.cos(th), np.sin(th))
    pair = _target_pair(targets)
    if pair is None:
        theta_t, v_t = np.array([th]), np.array([v_r], np.float64)
    else:
        theta_t, v_t = (np.ascontiguousarray(np.broadcast_to(t, q.shape[:1]), np.float64) for t in pair)
    received = neighbor_q is not None
    nbr = np.ascontiguousarray(neighbor_q, np.float64) if received else np.zeros((0, 4))
    return _kf.formation_error(q, np.ascontiguousarray(p_r, np.float64).reshape(-1, 2), theta_t, v_t, dr,
                               graph._in_ptr, graph.edge_src, graph.eta, graph.pinning, nbr, received,
                               np.cos(q[:, 2]), np.sin(q[:, 2]))


def _target_pair(targets) -> tuple[np.ndarray, np.ndarray] | None:
    if targets is None:
        return None
    if isinstance(targets, SlotTargets):
        return targets.heading, targets.speed
    t = np.asarray(targets, float)
    return t[:, 0], t[:, 1]


def error_model(e: np.ndarray, graph: Graph, dt: float, v_r: float, omega_r: float = 0.0, a_r: float = 0.0,
                frame_offsets: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Control-affine discrete error model ``e(k+1) = f(e_N(k)) + g(e(k)) u(k)`` (eq. 25, spec §1.6).

    Args:
        e: (M, 4) current errors.
        graph: communication graph (f_i depends on in-neighbours' e_theta, e_v).
        dt: interval [s]; v_r, omega_r, a_r: leader speed, yaw rate and acceleration.
        frame_offsets: optional (M, 2) ``D_i = sum_j c_ij (d_i - d_j) + s_i d_i``. When given and
            omega_r != 0, adds the rotating-leader-frame term ``dt omega_r R(e_theta) S D_i`` that eq. (25)
            omits (spec §1.5 item 3). Off by default, as in the paper.

    Returns:
        f of shape (M, 4) and g of shape (M, 4, 2).
    """
    src, dst = graph.edge_src, graph.edge_dst
    th_i = e[:, 2]
    d_th = th_i[dst] - th_i[src]
    v_src = v_r - e[src, 3]
    sx = graph.edge_sum(np.stack((v_src * np.cos(d_th), v_src * np.sin(d_th)), -1))
    s = graph.pinning
    fx = sx[:, 0] + s * v_r * np.cos(th_i) - graph.eta * (v_r - e[:, 3])
    fy = sx[:, 1] + s * v_r * np.sin(th_i)
    f = e + dt * np.stack((fx, fy, np.full_like(fx, omega_r), np.full_like(fx, a_r)), -1)
    if frame_offsets is not None and omega_r != 0.0:
        sd = np.stack((-frame_offsets[:, 1], frame_offsets[:, 0]), -1)      # S D_i
        c, sn = np.cos(th_i), np.sin(th_i)
        f[:, 0] += dt * omega_r * (c * sd[:, 0] - sn * sd[:, 1])
        f[:, 1] += dt * omega_r * (sn * sd[:, 0] + c * sd[:, 1])
    g = np.zeros(e.shape[:1] + (4, 2))
    g[:, 0, 1] = dt * e[:, 1]
    g[:, 1, 1] = -dt * e[:, 0]
    g[:, 2, 1] = -dt
    g[:, 3, 0] = -dt
    return f, g


def _input_map(e: np.ndarray, dt: float) -> np.ndarray:
    g = np.zeros(e.shape[:1] + (4, 2))
    g[:, 0, 1] = dt * e[:, 1]
    g[:, 1, 1] = -dt * e[:, 0]
    g[:, 2, 1] = -dt
    g[:, 3, 0] = -dt
    return g


def _slot_terms(e: np.ndarray, graph: Graph, targets: SlotTargets):
    """Per-edge angles of the slot error model: alpha = (theta*_j - theta*_i) + e_theta_i, beta = alpha -
    e_theta_j, and the in-neighbours' speeds v_j = v*_j - e_v_j (j = edge_src, i = edge_dst)."""
    src, dst = graph.edge_src, graph.edge_dst
    h = np.asarray(targets.heading, float)
    alpha = wrap_angle(h[src] - h[dst]) + e[dst, 2]
    beta = alpha - e[src, 2]
    v_j = targets.speed[src] - e[src, 3]
    return alpha, beta, v_j


def slot_error_model(e: np.ndarray, graph: Graph, dt: float, targets: SlotTargets
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The error model of ``formation.reference = "slot"``: ``e(k+1) = f(e_N(k)) + g(e(k)) u(k)``.

    With z_i = v*_i t(theta*_i) - v_i t(theta_i) (slot velocity minus robot velocity) the position part
    obeys ``d eps_i / dt = eta_i z_i - sum_j c_ij z_j`` exactly (the slot velocity already holds the rotation
    of the leader frame that eq. (25) drops), so in robot i's frame

    ``f_xy = e_xy + dt [eta_i v*_i t(e_theta_i) - eta_i v_i (1, 0) - sum_j c_ij (v*_j t(alpha_ij) - v_j t(beta_ij))]``

    with ``alpha_ij = theta*_j - theta*_i + e_theta_i``, ``beta_ij = alpha_ij - e_theta_j``, ``t(a) = (cos a, sin a)``;
    ``f_theta = e_theta + dt omega*_i``, ``f_v = e_v + dt a*_i``; g as in eq. (25). Under the leader reference
    (theta*_i = theta_r, v*_i = v_r) this is eq. (25) itself.

    Args:
        e: (M, 4) errors. targets: the robots' :class:`SlotTargets` at this step.

    Returns:
        f (M, 4) and g (M, 4, 2).
    """
    alpha, beta, v_j = _slot_terms(e, graph, targets)
    vs = np.asarray(targets.speed, float)
    eta = graph.eta
    th = e[:, 2]
    sx = graph.edge_sum(np.stack((v_j * np.cos(beta) - vs[graph.edge_src] * np.cos(alpha),
                                  v_j * np.sin(beta) - vs[graph.edge_src] * np.sin(alpha)), -1))
    fx = sx[:, 0] + eta * vs * np.cos(th) - eta * (vs - e[:, 3])
    fy = sx[:, 1] + eta * vs * np.sin(th)
    f = e + dt * np.stack((fx, fy, np.broadcast_to(targets.yaw_rate, fx.shape),
                           np.broadcast_to(targets.accel, fx.shape)), -1)
    return f, _input_map(e, dt)


def slot_error_jacobians(e: np.ndarray, u: np.ndarray, graph: Graph, dt: float, targets: SlotTargets
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jacobians of :func:`slot_error_model` ``f + g u``, laid out as :func:`error_jacobians`."""
    alpha, beta, v_j = _slot_terms(e, graph, targets)
    src = graph.edge_src
    vs = np.asarray(targets.speed, float)
    eta = graph.eta
    th = e[:, 2]
    ca, sa, cb, sb = np.cos(alpha), np.sin(alpha), np.cos(beta), np.sin(beta)
    # d/d e_theta_i of the edge sum: -v*_j t'(alpha) + v_j t'(beta), t'(a) = (-sin a, cos a)
    dx = graph.edge_sum(vs[src] * sa - v_j * sb)
    dy = graph.edge_sum(-vs[src] * ca + v_j * cb)
    m = e.shape[0]
    a_self = np.tile(np.eye(4), (m, 1, 1))
    a_self[:, 0, 2] += dt * (dx - eta * vs * np.sin(th))
    a_self[:, 1, 2] += dt * (dy + eta * vs * np.cos(th))
    a_self[:, 0, 3] += dt * eta
    a_self[:, 0, 1] += dt * u[:, 1]
    a_self[:, 1, 0] -= dt * u[:, 1]
    a_edge = np.zeros((len(src), 4, 4))
    a_edge[:, 0, 2] = dt * v_j * sb
    a_edge[:, 1, 2] = -dt * v_j * cb
    a_edge[:, 0, 3] = -dt * cb
    a_edge[:, 1, 3] = -dt * sb
    return a_self, a_edge, _input_map(e, dt)


def error_jacobians(e: np.ndarray, u: np.ndarray, graph: Graph, dt: float, v_r: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jacobians of ``f + g u`` (spec §1.6).

    Returns:
        ``A_self`` (M, 4, 4) = d(f_i + g_i u_i)/d x_i, ``A_edge`` (E, 4, 4) = d f_i / d x_j for each edge
        (j = ``graph.edge_src``, i = ``graph.edge_dst``), and ``B`` (M, 4, 2) = g_i.
    """
    src, dst = graph.edge_src, graph.edge_dst
    th = e[:, 2]
    d_th = th[dst] - th[src]
    v_j = v_r - e[src, 3]
    cs, sn = np.cos(d_th), np.sin(d_th)
    s = graph.pinning
    sum_sn = graph.edge_sum(v_j * sn)
    sum_cs = graph.edge_sum(v_j * cs)
    m = e.shape[0]
    a_self = np.tile(np.eye(4), (m, 1, 1))
    a_self[:, 0, 2] += dt * (-sum_sn - s * v_r * np.sin(th))
    a_self[:, 0, 3] += dt * graph.eta
    a_self[:, 1, 2] += dt * (sum_cs + s * v_r * np.cos(th))
    a_self[:, 0, 1] += dt * u[:, 1]
    a_self[:, 1, 0] -= dt * u[:, 1]
    a_edge = np.zeros((len(src), 4, 4))
    a_edge[:, 0, 2] = dt * v_j * sn
    a_edge[:, 0, 3] = -dt * cs
    a_edge[:, 1, 2] = -dt * v_j * cs
    a_edge[:, 1, 3] = -dt * sn
    _, b = error_model(e, graph, dt, v_r)
    return a_self, a_edge, b


def context(q_neighbors_sum: np.ndarray, p_r: np.ndarray, theta_r: float, offsets: np.ndarray, graph: Graph
            ) -> np.ndarray:
    """kappa_i = sum_j c_ij (p_j + R_r(d_i - d_j)) + s_i (p_r + R_r d_i), given ``q_neighbors_sum`` =
    sum_j c_ij (p_j - R_r d_j) (M, 2). Shape (M, 2)."""
    dr = _rotate(theta_r, offsets)
    return q_neighbors_sum + graph.eta[:, None] * dr + graph.pinning[:, None] * p_r


def pose_from_error(e: np.ndarray, neighbor_positions: np.ndarray, p_r: np.ndarray, theta_r: float, v_r: float,
                    offsets: np.ndarray, graph: Graph, targets: SlotTargets | np.ndarray | None = None
                    ) -> np.ndarray:
    """Inverse of eq. (23) with the neighbours and leader held fixed (spec §3.3).

    Args:
        e: (M, 4) errors.
        neighbor_positions: (M, 2) positions used for the in-neighbours' terms (row j is robot j's position).
        p_r, theta_r, v_r: leader position (2,) or (M, 2), heading, speed.
        targets: per-robot (theta*_i, v*_i) as in :func:`formation_error` (``formation.reference = "slot"``).

    Returns:
        (M, 4) poses with ``formation_error(pose, ..., targets=targets) == e``.
    """
    dr = _rotate(theta_r, offsets)
    kappa = context(graph.neighbor_sum(neighbor_positions - dr), p_r, theta_r, offsets, graph)
    tp = _target_pair(targets)
    if tp is not None:
        theta_r, v_r = tp
    th = wrap_angle(theta_r - e[:, 2])
    c, s = np.cos(th), np.sin(th)
    eps = np.stack((c * e[:, 0] - s * e[:, 1], s * e[:, 0] + c * e[:, 1]), -1)
    p = (kappa - eps) / graph.eta[:, None]
    return np.concatenate((p, th[:, None], (v_r - e[:, 3])[:, None]), axis=1)


def pose_jacobian(e: np.ndarray, theta: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """G_i = d q_i / d x_i of the inverse map (spec §3.3), shape (M, 4, 4).

    ``theta`` is the robot heading theta_i = theta_r - e_theta (M,), ``eta`` = h_i + s_i (M,).
    """
    m = e.shape[0]
    rot = rotation(theta)                                         # (M, 2, 2)
    g = np.zeros((m, 4, 4))
    g[:, :2, :2] = -rot / eta[:, None, None]
    sxy = np.stack((-e[:, 1], e[:, 0]), -1)                       # S e_xy
    g[:, :2, 2] = np.einsum("mab,mb->ma", rot, sxy) / eta[:, None]
    g[:, 2, 2] = -1.0
    g[:, 3, 3] = -1.0
    return g
