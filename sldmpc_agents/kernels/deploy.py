"""The deployed explicit policy's step in one compiled call: sense, barrier, policy (eq. 19).

Frozen weights, no rollout, no guard: each robot links to the robots it senses (nearest first within the
sensing radius), evaluates its barrier and relative features at its measured pose, and applies
``u_i = sat(W_aᵀ σ_a(x_Ni, ρ = 1) + L̂ ∇B_i + W_oᵀ φ_i (+ u*_i))``; the distilled policy adds its gated network to
that input and saturates again, ``sat(u_i + g π_θ(f_i))`` (:mod:`sldmpc_agents.kernels.policy_net`).
"""

from __future__ import annotations

import numpy as np

from . import jit
from .barrier import stage_barrier
from .policy_net import NUM_INPUTS, net_forward, policy_inputs
from .prediction import actor_stage
from .sensing import nearest_partners

__all__ = ["deploy_step"]


@jit
def deploy_step(pose: np.ndarray, error: np.ndarray, eta: np.ndarray, neighbor_index: np.ndarray,
                sense: bool, sensing_radius: float, kmax: int, partner_index: np.ndarray,
                oc: np.ndarray, r_o: np.ndarray, rho_o: np.ndarray, la_o: np.ndarray, r_c: float, rho_c: float,
                lookahead: float,
                delta: float, use_features: bool, f_obs: float, f_rob: float, robot_buffer: float, kb: float,
                heading_pose: bool, actor: np.ndarray, gain: np.ndarray, obstacle: np.ndarray, scale_x: float,
                ff: np.ndarray, use_ff: bool, umax: np.ndarray, dt: float, pinning: np.ndarray, use_net: bool,
                net_mean: np.ndarray, net_std: np.ndarray, net_w1: np.ndarray, net_b1: np.ndarray,
                net_w2: np.ndarray, net_b2: np.ndarray, gate_mode: int, gate_lo: float, gate_hi: float,
                record: bool, inputs: np.ndarray, base: np.ndarray, u: np.ndarray) -> int:
    """Every robot's deployed input ``u`` (M, 2), written in place.

    Args:
        pose, error: (M, 4) measured poses and errors (as each robot computed its own). eta: (M,) η_i.
        neighbor_index: (M, H) in-neighbours (−1: padding).
        sense: fill ``partner_index`` (M, C) with the nearest ``kmax`` robots within ``sensing_radius`` [m]
            (else it holds the collision sets already, e.g. from a KD-tree for large teams).
        oc ... heading_pose: the barrier's data (:func:`sldmpc_agents.kernels.barrier.stage_barrier`).
        actor, gain, obstacle, scale_x: the frozen policy; ff (M, 2) the slot feedforward (``use_ff``).
        umax: (2,) input limits; dt: Δt [s]. pinning: (M,) s_i.
        use_net, net_*, gate_*: add the distilled network π_θ, gated
            (:func:`sldmpc_agents.kernels.policy_net.net_forward`).
        record: also write the network inputs into ``inputs`` (M, D) and the input without the network into
            ``base`` (M, 2) (what distillation regresses on).

    Returns:
        The number of collision links (messages of the sensing step).
    """
    m = pose.shape[0]
    npart = partner_index.shape[1]
    links = 0
    if sense:
        links = nearest_partners(pose[:, :2].copy(), sensing_radius, kmax, partner_index)
    else:
        for i in range(m):
            for c in range(npart):
                if partner_index[i, c] >= 0:
                    links += 1
    value = np.empty(m)
    grad_x = np.empty((m, 4))
    min_s = np.empty(m)
    grad_pos = np.empty((m, 2))
    grad_theta = np.empty(m)
    grad_speed = np.empty(m)
    pair_grad = np.empty((m, npart, 4))
    features = np.zeros((m, obstacle.shape[1]))
    stage_barrier(pose, error, eta, partner_index, oc, r_o, rho_o, la_o, r_c, rho_c, lookahead, delta, use_features,
                  f_obs, f_rob, robot_buffer, kb, heading_pose, value, grad_x, min_s, grad_pos, grad_theta,
                  grad_speed, pair_grad, features)
    pre = np.empty((m, 2))
    sig = np.empty((m, 8 * (1 + neighbor_index.shape[1])))
    none = np.zeros(1)
    actor_stage(error, neighbor_index, grad_x, features, use_features, 1.0, actor, gain, obstacle, scale_x, False,
                none, np.zeros(1, dtype=np.bool_), none, ff, use_ff, umax, dt, pose, u, pre, sig)
    if use_net or record:
        f = inputs if record else np.empty((m, NUM_INPUTS))
        policy_inputs(error, pose, neighbor_index, grad_x, features, pinning, eta, min_s, scale_x, f)
        for i in range(m):           # the network corrects the input u⁰ applies (bounded: well-posed targets)
            for a in range(2):
                pre[i, a] = u[i, a]
        if record:
            base[:, :] = pre
        if use_net:
            net_forward(f, net_mean, net_std, net_w1, net_b1, net_w2, net_b2, gate_mode, gate_lo, gate_hi, pre)
            for i in range(m):
                for a in range(2):
                    u[i, a] = min(max(pre[i, a], -umax[a]), umax[a])
    return links
