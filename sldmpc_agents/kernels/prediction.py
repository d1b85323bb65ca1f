"""One predicted stage, compiled: the explicit policy (eq. 19) and the robots' prediction model.

The policy of robot i at stage l (ρ the time-to-go fraction of spec §4.2):

    z = tanh(x_Ni / s_x),  σ_a = [z ; ρ z],  ũ_i = α_i W_aᵀ σ_a + L̂ ∇B_i + W_oᵀ φ_i (+ u*_i),  u_i = sat(ũ_i)

with x_Ni the robot's own error then its in-neighbours' (zero where padded), α_i the guard's weakening of the
formation term, and a braking robot's input replaced by a full stop with the yaw rate of its side step. The
prediction: each robot steps its own pose (Euler, or semi-implicit: speed first), then computes its error of
eq. (23) from its in-neighbours' predicted positions, the leader's plan and its slot:

    ε_i = Σ_j c_ij (p_j − R_r d_j) − η_i (p_i − R_r d_i) + s_i p_r (+ shift_i),
    x_i = [R(θ_i)ᵀ ε_i ; wrap(θ*_i − θ_i) ; v*_i − v_i]
"""

from __future__ import annotations

import math

import numpy as np

from . import jit

__all__ = ["actor_stage", "predict_stage", "wrap"]

TWO_PI = 2.0 * math.pi


@jit
def wrap(a: float) -> float:
    """An angle mapped to [−π, π) [rad]."""
    return (a + math.pi) % TWO_PI - math.pi


@jit
def actor_stage(x: np.ndarray, neighbor_index: np.ndarray, grad_x: np.ndarray, features: np.ndarray,
                use_features: bool, rho: float, actor: np.ndarray, gain: np.ndarray, obstacle: np.ndarray,
                scale_x: float, use_backup: bool, alpha: np.ndarray, brake: np.ndarray, yaw: np.ndarray,
                ff: np.ndarray, use_ff: bool, umax: np.ndarray, dt: float, q: np.ndarray,
                u: np.ndarray, pre: np.ndarray, sig: np.ndarray) -> None:
    """The policy's input of every robot at one stage.

    Args:
        x: (M, 4) errors; neighbor_index: (M, H) int64 in-neighbours (−1: padding).
        grad_x: (M, 4) ∇_x B; features: (M, F) relative features (read only with ``use_features``).
        rho: time-to-go fraction of the stage. actor, gain, obstacle: (M, 2n, 2) W_a, (M, 2, 4) L̂, (M, F, 2) W_o.
        scale_x: s_x. use_backup, alpha, brake, yaw: the guard's last resort ((M,), (M,) bool, (M,) [rad/s]).
        ff: (M, 2) slot feedforward u*_i (read only with ``use_ff``). umax: (2,) input limits. dt: Δt [s].
        q: (M, 4) poses (a braking robot's speed).

    Outputs (in place): u (M, 2) saturated inputs, pre (M, 2) unsaturated ũ, sig (M, 2n) σ_a.
    """
    m = x.shape[0]
    h = neighbor_index.shape[1]
    n = 4 * (1 + h)
    nf = features.shape[1]
    z = np.empty((m, 4))                 # tanh(x_j / s_x) once per robot: what its listeners' features hold
    for j in range(m):
        for a in range(4):
            z[j, a] = math.tanh(x[j, a] / scale_x)
    for i in range(m):
        for a in range(4):
            sig[i, a] = z[i, a]
            sig[i, n + a] = rho * z[i, a]
        for s in range(h):
            j = neighbor_index[i, s]
            for a in range(4):
                zj = z[j, a] if j >= 0 else 0.0
                sig[i, 4 * (s + 1) + a] = zj
                sig[i, n + 4 * (s + 1) + a] = rho * zj
        l0 = 0.0
        l1 = 0.0
        for f in range(2 * n):
            sf = sig[i, f]
            l0 += sf * actor[i, f, 0]
            l1 += sf * actor[i, f, 1]
        for a in range(2):
            learned = l0 if a == 0 else l1
            if use_backup:
                learned *= alpha[i]
            val = learned + (gain[i, a, 0] * grad_x[i, 0] + gain[i, a, 1] * grad_x[i, 1]
                             + gain[i, a, 2] * grad_x[i, 2] + gain[i, a, 3] * grad_x[i, 3])
            if use_features:
                extra = 0.0
                for f in range(nf):
                    extra += features[i, f] * obstacle[i, f, a]
                val += extra
            if use_ff:
                val = val + ff[i, a]
            pre[i, a] = val
            u[i, a] = min(max(val, -umax[a]), umax[a])
        if use_backup and brake[i]:
            # stop as fast as the limits allow (heading held, or the yield rule's side step)
            u[i, 0] = min(max(-q[i, 3] / dt, -umax[0]), umax[0])
            u[i, 1] = yaw[i]


@jit
def predict_stage(q: np.ndarray, u: np.ndarray, dt: float, semi_implicit: bool, has_lo: bool, v_lo: float,
                  has_hi: bool, v_hi: float, neighbor_index: np.ndarray, eta: np.ndarray, offsets: np.ndarray,
                  pinning: np.ndarray, leader_pos: np.ndarray, plan0: np.ndarray, plan1: np.ndarray,
                  targets1: np.ndarray, use_targets: bool, shift1: np.ndarray, use_shift: bool,
                  q1: np.ndarray, x1: np.ndarray) -> None:
    """Every robot's pose and error one step ahead.

    Args:
        q: (M, 4) poses, u: (M, 2) inputs (saturated) at stage l. dt: Δt [s].
        semi_implicit: speed first, then position with the new speed (else explicit Euler).
        has_lo, v_lo, has_hi, v_hi: optional speed limits applied after the step [m/s].
        neighbor_index: (M, H) in-neighbours (−1: padding); eta: (M,) η_i; offsets: (M, 2) slots d_i [m];
        pinning: (M,) s_i; leader_pos: (M, 2) leader position as each pinned robot received it at stage 0.
        plan0, plan1: (4,) the leader's plan at stages 0 and l + 1.
        targets1: (M, 2) per-robot heading and speed targets at l + 1 (``use_targets``; else the plan's).
        shift1: (M, 2) world-frame shift of each robot's own error term at l + 1 (``use_shift``).

    Outputs (in place): q1 (M, 4) poses, x1 (M, 4) errors at stage l + 1.
    """
    m = q.shape[0]
    h = neighbor_index.shape[1]
    cr = math.cos(plan1[2])
    sr = math.sin(plan1[2])
    for i in range(m):
        th = q[i, 2]
        v2 = q[i, 3] + dt * u[i, 0]
        vv = v2 if semi_implicit else q[i, 3]
        q1[i, 0] = q[i, 0] + dt * vv * math.cos(th)
        q1[i, 1] = q[i, 1] + dt * vv * math.sin(th)
        q1[i, 2] = wrap(th + dt * u[i, 1])
        if has_lo:
            v2 = max(v2, v_lo)
        if has_hi:
            v2 = min(v2, v_hi)
        q1[i, 3] = v2
    for i in range(m):
        # y_j = p_j − R_r d_j: what a slot-aligned formation makes equal for all robots
        yx = q1[i, 0] - (cr * offsets[i, 0] - sr * offsets[i, 1])
        yy = q1[i, 1] - (sr * offsets[i, 0] + cr * offsets[i, 1])
        sx = 0.0
        sy = 0.0
        for s in range(h):
            j = neighbor_index[i, s]
            if j >= 0:
                sx += q1[j, 0] - (cr * offsets[j, 0] - sr * offsets[j, 1])
                sy += q1[j, 1] - (sr * offsets[j, 0] + cr * offsets[j, 1])
        ex = sx - eta[i] * yx + pinning[i] * (leader_pos[i, 0] + (plan1[0] - plan0[0]))
        ey = sy - eta[i] * yy + pinning[i] * (leader_pos[i, 1] + (plan1[1] - plan0[1]))
        if use_shift:
            ex += shift1[i, 0]
            ey += shift1[i, 1]
        c1 = math.cos(q1[i, 2])
        s1 = math.sin(q1[i, 2])
        x1[i, 0] = c1 * ex + s1 * ey
        x1[i, 1] = c1 * ey - s1 * ex
        if use_targets:
            x1[i, 2] = wrap(targets1[i, 0] - q1[i, 2])
            x1[i, 3] = targets1[i, 1] - q1[i, 3]
        else:
            x1[i, 2] = wrap(plan1[2] - q1[i, 2])
            x1[i, 3] = plan1[3] - q1[i, 3]
