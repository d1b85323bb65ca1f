"""A whole predicted horizon in one compiled call: the policy (or an open-loop plan), the prediction, the
barrier at every stage, each robot's share of the barrier-augmented horizon cost of eq. (7)

    J̄_N,i = Σ_{l=0}^{N−1} ( ‖u_i(l) − u*_i(l)‖²_R + [l > 0] (|N̄_i| ‖x_i(l)‖²_Q + μ B_i(l)) )
            + ‖x_i(N)‖²_{P_i} + μ B_i(N)

and its smallest predicted margin over stages 1..N (the guard's check, Definition 3).
"""

from __future__ import annotations

import math

import numpy as np

from . import jit
from .barrier import stage_barrier
from .prediction import actor_stage, predict_stage

__all__ = ["rollout", "stop_margins"]


@jit
def stop_margins(q: np.ndarray, amax: float, oc: np.ndarray, r_o: np.ndarray, rho_o: np.ndarray,
                 out: np.ndarray) -> None:
    """``out`` (M,) ← min(out, the smallest obstacle margin s at the point each robot stands after braking at
    full deceleration ``amax`` [m/s²] from pose q (M, 4), heading held) — ``SLDMPCConfig.terminal_stop``."""
    for i in range(q.shape[0]):
        v = q[i, 3]
        reach = v * abs(v) / (2.0 * amax)          # signed: a robot reversing stops behind
        bx = q[i, 0] + reach * math.cos(q[i, 2])
        by = q[i, 1] + reach * math.sin(q[i, 2])
        for t in range(oc.shape[0]):
            dx = bx - oc[t, 0]
            dy = by - oc[t, 1]
            r2 = r_o[t] * r_o[t]
            s = (dx * dx + dy * dy - r2) / (rho_o[t] * rho_o[t] - r2)
            out[i] = min(out[i], s)


@jit
def rollout(q0: np.ndarray, x0: np.ndarray, plan: np.ndarray, targets: np.ndarray, use_targets: bool,
            ff: np.ndarray, use_ff: bool, shift: np.ndarray, use_shift: bool,
            offsets: np.ndarray, eta: np.ndarray, pinning: np.ndarray, leader_pos: np.ndarray,
            neighbor_index: np.ndarray, partner_index: np.ndarray,
            oc: np.ndarray, r_o: np.ndarray, rho_o: np.ndarray, la_o: np.ndarray, r_c: float, rho_c: float,
            lookahead: float, delta: float, use_features: bool, f_obs: float, f_rob: float,
            robot_buffer: float, kb: float, heading_pose: bool,
            actor: np.ndarray, gain: np.ndarray, obstacle: np.ndarray, scale_x: float, stage_features: bool,
            use_backup: bool, alpha: np.ndarray, brake: np.ndarray, yaw: np.ndarray,
            use_perturb: bool, perturb: np.ndarray, use_sequence: bool, sequence: np.ndarray,
            band: bool, v_margin: float, v_reverse: float,
            mu: float, r_w: np.ndarray, state_weight: np.ndarray, p_term: np.ndarray, umax: np.ndarray, dt: float,
            semi_implicit: bool, has_lo: bool, v_lo: float, has_hi: bool, v_hi: float, terminal_stop: bool,
            record: bool):
    """Predict and cost the horizon for every robot.

    Args (shapes; M robots, N stages, H in-neighbour slots, C collision slots, K obstacles, n = 4(1 + H)):
        q0, x0: (M, 4) measured poses and errors at stage 0. plan: (N + 1, 4) the leader's plan.
        targets: (N + 1, M, 2) per-robot heading/speed targets (``use_targets``). ff: (S, M, 2) the slot
            feedforward u* (``use_ff``; stage l uses row min(l, S − 1)). shift: (S', M, 2) world-frame shifts of
            each robot's own error term (``use_shift``; stage l uses row min(l, S' − 1)).
        offsets (M, 2), eta (M,), pinning (M,), leader_pos (M, 2): the slots, η_i, s_i and the received leader
            position. neighbor_index (M, H), partner_index (M, C): the graph's and collision sets' links.
        oc, r_o, rho_o, la_o, r_c, rho_c, lookahead, delta, use_features, f_obs, f_rob, robot_buffer, kb,
            heading_pose: the barrier's data (:func:`sldmpc_agents.kernels.barrier.stage_barrier`).
        actor (M, 2n, 2), gain (M, 2, 4), obstacle (M, F, 2), scale_x, stage_features: the policy (ρ = 1 at
            every stage unless ``stage_features``).
        use_backup, alpha, brake, yaw: the guard's last resort applied at every stage.
        use_perturb, perturb (N, M, 2): added to ũ before saturation (gradient checks).
        use_sequence, sequence (N, M, 2): an open-loop plan instead of the policy; ``band`` limits its
            acceleration so the speed stays in [−v_reverse, |v_ref| + v_margin].
        mu: barrier weight μ. r_w (2,), state_weight (M, 4) = |N̄_i| Q, p_term (M, 4, 4): the cost weights.
        umax (2,), dt, semi_implicit, has_lo, v_lo, has_hi, v_hi: the inputs' and the prediction's settings.
        terminal_stop: also require a safe braking point after stage N.
        record: keep every stage (else only two stage buffers are used and the arrays hold no history).

    Returns:
        (cost (M,), margins (M,), active (N + 1,) bool — whether any barrier term was active at the stage,
        Q (S, M, 4), X (S, M, 4), U (S − 1, M, 2), PRE (S − 1, M, 2), SIG (S − 1, M, 2n),
        value (S, M), grad_x (S, M, 4), min_s (S, M), grad_pos (S, M, 2), grad_theta (S, M),
        grad_speed (S, M), pair_grad (S, M, C, 4), features (S, M, F)) with S = N + 1 when ``record``, else 2.
    """
    m = q0.shape[0]
    nhor = plan.shape[0] - 1
    h = neighbor_index.shape[1]
    n = 4 * (1 + h)
    npart = partner_index.shape[1]
    nf = obstacle.shape[1]
    ns = nhor + 1 if record else 2
    Q = np.empty((ns, m, 4))
    X = np.empty((ns, m, 4))
    U = np.empty((max(ns - 1, 1), m, 2))
    PRE = np.empty((max(ns - 1, 1), m, 2))
    SIG = np.empty((max(ns - 1, 1), m, 2 * n))
    BV = np.empty((ns, m))
    BGX = np.empty((ns, m, 4))
    BMS = np.empty((ns, m))
    BGP = np.empty((ns, m, 2))
    BGT = np.empty((ns, m))
    BGS = np.empty((ns, m))
    BPG = np.empty((ns, m, npart, 4))
    BF = np.empty((ns, m, nf))
    active = np.zeros(nhor + 1, dtype=np.bool_)
    cost = np.zeros(m)
    worst = np.full(m, np.inf)
    Q[0] = q0
    X[0] = x0
    active[0] = stage_barrier(Q[0], X[0], eta, partner_index, oc, r_o, rho_o, la_o, r_c, rho_c, lookahead, delta,
                              use_features, f_obs, f_rob, robot_buffer, kb, heading_pose, BV[0], BGX[0], BMS[0],
                              BGP[0], BGT[0], BGS[0], BPG[0], BF[0])
    nff = ff.shape[0]
    nsh = shift.shape[0]
    for l in range(nhor):
        cur = l if record else l % 2
        nxt = l + 1 if record else (l + 1) % 2
        ucur = l if record else 0
        u = U[ucur]
        pre = PRE[ucur]
        sig = SIG[ucur]
        ffl = ff[min(l, nff - 1)] if use_ff else ff[0]
        q = Q[cur]
        if use_sequence:
            for i in range(m):
                a = sequence[l, i, 0]
                if band:
                    v_ref = targets[l, i, 1] if use_targets else plan[l, 3]
                    hi = min(max((abs(v_ref) + v_margin - q[i, 3]) / dt, -umax[0]), umax[0])
                    lo = min(max((-v_reverse - q[i, 3]) / dt, -umax[0]), umax[0])
                    a = min(max(a, lo), hi)
                u[i, 0] = a
                u[i, 1] = sequence[l, i, 1]
                pre[i, 0] = a
                pre[i, 1] = sequence[l, i, 1]
            for i in range(m):
                for f in range(2 * n):
                    sig[i, f] = 0.0
        else:
            rho = (nhor - l) / nhor if stage_features else 1.0
            actor_stage(X[cur], neighbor_index, BGX[cur], BF[cur], use_features, rho, actor, gain, obstacle,
                        scale_x, use_backup, alpha, brake, yaw, ffl, use_ff, umax, dt, q, u, pre, sig)
        if use_perturb:
            for i in range(m):
                for a in range(2):
                    pre[i, a] = pre[i, a] + perturb[l, i, a]
                    u[i, a] = min(max(pre[i, a], -umax[a]), umax[a])
        x = X[cur]
        for i in range(m):
            d0 = u[i, 0] - ffl[i, 0] if use_ff else u[i, 0]
            d1 = u[i, 1] - ffl[i, 1] if use_ff else u[i, 1]
            cost[i] += d0 * d0 * r_w[0] + d1 * d1 * r_w[1]
            if l > 0:
                sw = 0.0
                for a in range(4):
                    sw += x[i, a] * x[i, a] * state_weight[i, a]
                cost[i] += sw + mu * BV[cur, i]
        predict_stage(q, u, dt, semi_implicit, has_lo, v_lo, has_hi, v_hi, neighbor_index, eta, offsets, pinning,
                      leader_pos, plan[0], plan[l + 1], targets[l + 1] if use_targets else targets[0],
                      use_targets, shift[min(l + 1, nsh - 1)] if use_shift else shift[0], use_shift,
                      Q[nxt], X[nxt])
        active[l + 1] = stage_barrier(Q[nxt], X[nxt], eta, partner_index, oc, r_o, rho_o, la_o, r_c, rho_c, lookahead,
                                      delta, use_features, f_obs, f_rob, robot_buffer, kb, heading_pose, BV[nxt],
                                      BGX[nxt], BMS[nxt], BGP[nxt], BGT[nxt], BGS[nxt], BPG[nxt], BF[nxt])
        for i in range(m):
            worst[i] = min(worst[i], BMS[nxt, i])
    last = nhor if record else nhor % 2
    x = X[last]
    for i in range(m):
        px = 0.0
        for a in range(4):
            row = 0.0
            for b in range(4):
                row += p_term[i, a, b] * x[i, b]
            px += x[i, a] * row
        cost[i] += px + mu * BV[last, i]
    if terminal_stop:
        stop_margins(Q[last], umax[0], oc, r_o, rho_o, worst)
    return cost, worst, active, Q, X, U, PRE, SIG, BV, BGX, BMS, BGP, BGT, BGS, BPG, BF
