"""The exact gradient of J̄_N by the backward (costate) pass, and the descent learner's weight step, compiled.

In pose coordinates, with A_i, B_i the Jacobians of the Euler prediction (:mod:`sldmpc_agents.descent`):

    λ_i(N) = ∂c_N/∂q_i(N),   λ_i(l) = ∂c_l/∂q_i(l) + A_i(l)ᵀ λ_i(l+1),   ∂J̄_N/∂u_i(l) = 2 R (u_i(l) − u*_i) + B_iᵀ λ_i(l+1)

The parts of ∂c/∂q_i that belong to other robots arrive over links: R(θ_j) ∂c_j/∂e_j,xy back along each reverse
graph link, the pair barrier's partner derivative back along each collision link, and (closed loop) the policy's
feedback blocks ∂J/∂x_Nj back along the reverse graph links.
"""

from __future__ import annotations

import math

import numpy as np

from . import jit

__all__ = ["gradient", "direction"]


@jit
def _state_gradient(q: np.ndarray, x: np.ndarray, terminal: bool, p_term: np.ndarray, state_weight: np.ndarray,
                    extra: np.ndarray, use_extra: bool, neighbor_index: np.ndarray, eta: np.ndarray,
                    barrier: bool, mu: float, grad_pos: np.ndarray, grad_theta: np.ndarray,
                    grad_speed: np.ndarray, pair_grad: np.ndarray, partner_index: np.ndarray, kp: int,
                    geps: np.ndarray, out: np.ndarray) -> None:
    """``out`` (M, 4) += ∂c/∂q_i of one stage's team cost (state terms, barrier terms, received parts)."""
    m = q.shape[0]
    h = neighbor_index.shape[1]
    g = np.empty((m, 4))
    for i in range(m):
        for a in range(4):
            if terminal:
                row = 0.0
                for b in range(4):
                    row += p_term[i, a, b] * x[i, b]
                gx = 2.0 * row
            else:
                gx = 2.0 * (state_weight[i, a] * x[i, a])
            if use_extra:
                gx = gx + extra[i, a]
            g[i, a] = gx
        c = math.cos(q[i, 2])
        s = math.sin(q[i, 2])
        geps[i, 0] = c * g[i, 0] - s * g[i, 1]
        geps[i, 1] = s * g[i, 0] + c * g[i, 1]
    part = np.zeros((m, 2))
    for j in range(m):
        for slot in range(h):
            i = neighbor_index[j, slot]
            if i >= 0:                        # j listens to i: j's part of ∂c/∂p_i goes back to i
                part[i, 0] += geps[j, 0]
                part[i, 1] += geps[j, 1]
    for i in range(m):
        d0 = -eta[i] * geps[i, 0]
        d1 = -eta[i] * geps[i, 1]
        if h > 0:
            d0 += part[i, 0]
            d1 += part[i, 1]
        d2 = g[i, 0] * x[i, 1] - g[i, 1] * x[i, 0] - g[i, 2]
        d3 = -g[i, 3]
        if barrier:
            d0 += mu * grad_pos[i, 0]
            d1 += mu * grad_pos[i, 1]
            d2 += mu * grad_theta[i]
            d3 += mu * grad_speed[i]
        out[i, 0] += d0
        out[i, 1] += d1
        out[i, 2] += d2
        out[i, 3] += d3
    if barrier:
        for j in range(m):
            for slot in range(partner_index.shape[1]):
                i = partner_index[j, slot]
                if i >= 0:                    # j senses i: its pair term's derivative in i's state goes to i
                    for a in range(kp):
                        out[i, a] += mu * pair_grad[j, slot, a]


@jit
def gradient(Q: np.ndarray, X: np.ndarray, U: np.ndarray, PRE: np.ndarray, SIG: np.ndarray, BGP: np.ndarray,
             BGT: np.ndarray, BGS: np.ndarray, BPG: np.ndarray, active: np.ndarray, use_barrier: bool, kp: int,
             ff: np.ndarray, use_ff: bool, neighbor_index: np.ndarray, partner_index: np.ndarray,
             eta: np.ndarray, p_term: np.ndarray, state_weight: np.ndarray, r_w: np.ndarray, umax: np.ndarray,
             dt: float, scale_x: float, actor: np.ndarray, closed_loop: bool, stage_features: bool,
             mu: float) -> np.ndarray:
    """∂J̄_N/∂u_i(l) (N, M, 2) of a recorded rollout (:func:`sldmpc_agents.kernels.rollout.rollout` arrays).

    ``closed_loop``: the gradient with respect to the unsaturated policy output ũ_i(l) when the later inputs
    follow the policy (the costates carry the feedback through x_Ni of the W_aᵀσ_a term); zero on saturated
    inputs. Else the inputs are an open-loop sequence. ``use_barrier``: the barrier is in the cost (False for
    the shaped-cost ablation); ``active`` (N + 1,) which stages have an active term; ``kp`` the entries of a
    pair term's partner derivative that are sent back (2: position, 4: pose with the speed-aware term).
    """
    nhor = U.shape[0]
    m = Q.shape[1]
    h = neighbor_index.shape[1]
    n = 4 * (1 + h)
    grad = np.empty((nhor, m, 2))
    lam = np.zeros((m, 4))
    geps = np.empty((m, 2))
    extra = np.zeros((m, 4))
    _state_gradient(Q[nhor], X[nhor], True, p_term, state_weight, extra, False, neighbor_index, eta,
                    use_barrier and active[nhor], mu, BGP[nhor], BGT[nhor], BGS[nhor], BPG[nhor], partner_index,
                    kp, geps, lam)
    nff = ff.shape[0]
    for l in range(nhor - 1, -1, -1):
        ffl = ff[min(l, nff - 1)]
        for i in range(m):
            d0 = U[l, i, 0] - ffl[i, 0] if use_ff else U[l, i, 0]
            d1 = U[l, i, 1] - ffl[i, 1] if use_ff else U[l, i, 1]
            grad[l, i, 0] = 2.0 * r_w[0] * d0 + dt * lam[i, 3]
            grad[l, i, 1] = 2.0 * r_w[1] * d1 + dt * lam[i, 2]
            if closed_loop:
                for a in range(2):
                    if not abs(PRE[l, i, a]) < umax[a]:
                        grad[l, i, a] = 0.0
        if l == 0:
            break
        if closed_loop:
            rho = (nhor - l) / nhor if stage_features else 1.0
            for i in range(m):
                for a in range(4):
                    extra[i, a] = 0.0
            for i in range(m):
                for s in range(1 + h):
                    j = i if s == 0 else neighbor_index[i, s - 1]
                    if j < 0:
                        continue
                    for a in range(4):
                        f = 4 * s + a
                        z = SIG[l, i, f]
                        wa0 = actor[i, f, 0] + rho * actor[i, n + f, 0]
                        wa1 = actor[i, f, 1] + rho * actor[i, n + f, 1]
                        extra[j, a] += (1.0 - z * z) / scale_x * (wa0 * grad[l, i, 0] + wa1 * grad[l, i, 1])
        for i in range(m):
            c = math.cos(Q[l, i, 2])
            s = math.sin(Q[l, i, 2])
            lam_th = lam[i, 2] + dt * Q[l, i, 3] * (c * lam[i, 1] - s * lam[i, 0])
            lam_v = lam[i, 3] + dt * (c * lam[i, 0] + s * lam[i, 1])
            lam[i, 2] = lam_th
            lam[i, 3] = lam_v
        _state_gradient(Q[l], X[l], False, p_term, state_weight, extra, closed_loop, neighbor_index, eta,
                        use_barrier and active[l], mu, BGP[l], BGT[l], BGS[l], BPG[l], partner_index, kp, geps, lam)
    return grad


@jit
def direction(PRE: np.ndarray, grad: np.ndarray, SIG: np.ndarray, BGX: np.ndarray, BF: np.ndarray,
              use_features: bool, learn_gain: bool, gain_step_scale: float, umax: np.ndarray, r_w: np.ndarray,
              trust: np.ndarray, frozen: np.ndarray, use_frozen: bool):
    """The descent learner's weight step from ∂J̄_N/∂ũ (N, M, 2) of a recorded policy rollout.

    Each robot's target input change Δu(l) = −∂J̄_N/∂ũ(l) / (2R) (zero where saturated), clipped to its trust
    radius (M,), is mapped onto its weights by the chain rule through the features (W_a: σ_a (N, M, 2n),
    L̂: ∇_x B (stages 0..N−1 of ``BGX``), W_o: φ (``BF``)), scaled per robot to match the target in the
    least-squares sense and to stay within the trust radius; ``frozen`` robots do not move.

    Returns:
        (d_actor (M, 2n, 2), d_gain (M, 2, 4), d_obs (M, F, 2), pred (N, M, 2) the step's first-order input
        change, dj the predicted change of J̄_N).
    """
    nhor = grad.shape[0]
    m = grad.shape[1]
    n2 = SIG.shape[2]
    nf = BF.shape[2]
    target = np.zeros((nhor, m, 2))
    g = np.zeros((nhor, m, 2))
    for l in range(nhor):
        for i in range(m):
            for a in range(2):
                if abs(PRE[l, i, a]) < umax[a]:
                    g[l, i, a] = grad[l, i, a]
                t = -g[l, i, a] / (2.0 * r_w[a])
                target[l, i, a] = min(max(t, -trust[i]), trust[i])
    d_actor = np.zeros((m, n2, 2))
    d_gain = np.zeros((m, 2, 4))
    d_obs = np.zeros((m, nf, 2))
    pred = np.zeros((nhor, m, 2))
    dj = 0.0
    for i in range(m):
        for l in range(nhor):
            for a in range(2):
                t = target[l, i, a]
                for f in range(n2):
                    d_actor[i, f, a] += SIG[l, i, f] * t
                if learn_gain:
                    for b in range(4):
                        d_gain[i, a, b] += t * BGX[l, i, b]
                if use_features:
                    for f in range(nf):
                        d_obs[i, f, a] += BF[l, i, f] * t
        if learn_gain:
            for a in range(2):
                for b in range(4):
                    d_gain[i, a, b] *= gain_step_scale
        num = 0.0
        den = 0.0
        peak = 0.0
        for l in range(nhor):
            for a in range(2):
                if not abs(PRE[l, i, a]) < umax[a]:
                    continue
                p = 0.0
                for f in range(n2):
                    p += SIG[l, i, f] * d_actor[i, f, a]
                for b in range(4):
                    p += d_gain[i, a, b] * BGX[l, i, b]
                if use_features:
                    for f in range(nf):
                        p += BF[l, i, f] * d_obs[i, f, a]
                pred[l, i, a] = p
                num += p * target[l, i, a]
                den += p * p
                peak = max(peak, abs(p))
        scale = max(num, 0.0) / den if den > 0.0 else 0.0
        scale *= min(1.0, trust[i] / max(peak * scale, 1e-12))
        if use_frozen and frozen[i]:
            scale = 0.0
        for f in range(n2):
            d_actor[i, f, 0] *= scale
            d_actor[i, f, 1] *= scale
        for a in range(2):
            for b in range(4):
                d_gain[i, a, b] *= scale
        for f in range(nf):
            d_obs[i, f, 0] *= scale
            d_obs[i, f, 1] *= scale
        for l in range(nhor):
            for a in range(2):
                pred[l, i, a] *= scale
                dj += g[l, i, a] * pred[l, i, a]
    return d_actor, d_gain, d_obs, pred, dj
