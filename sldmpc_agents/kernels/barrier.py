"""The barrier of one predicted stage for every robot (spec §3.2-3.3), compiled.

For one constraint with squared distance ``w = ||π − c||²``, constraint radius r and activation radius ρ,
``s = (w − r²) / (ρ² − r²)`` and

    β(s) = 0                                       s ≥ 1
         = −ln s + s − 1                           δ < s < 1
         = ½[((s − 2δ)/δ)² − 1] − ln δ + s − 1     s ≤ δ   (quadratic relaxation)

``B_i`` sums β over the obstacles at the robot's position and at its look-ahead point ``p + ℓ(cos θ, sin θ)``
and over the robots of its collision set. With the speed-aware pair term (``kb`` > 0) a pair closing at speed c
is evaluated on ``w_eff = d_eff |d_eff|``, ``d_eff = d − kb c²``. The relative actor features of
:mod:`sldmpc_agents.features` come from the same distances.
"""

from __future__ import annotations

import math

import numpy as np

from . import jit

__all__ = ["beta", "beta_array", "stage_barrier", "NUM_FEATURES"]

NUM_FEATURES = 10
"""F: 5 obstacle terms, then 5 robot terms (:mod:`sldmpc_agents.features`)."""


@jit
def beta(s: float, delta: float) -> tuple[float, float]:
    """β(s) and dβ/ds of one constraint (see the module docstring)."""
    if s >= 1.0:
        return 0.0, 0.0
    if s <= delta:
        q = (s - 2.0 * delta) / delta
        return 0.5 * (q * q - 1.0) - math.log(delta) + s - 1.0, q / delta + 1.0
    return -math.log(s) + s - 1.0, 1.0 - 1.0 / s


@jit
def beta_array(s: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`beta` of every entry of ``s`` (T,): (β (T,), dβ/ds (T,))."""
    val = np.empty_like(s)
    der = np.empty_like(s)
    for t in range(s.shape[0]):
        val[t], der[t] = beta(s[t], delta)
    return val, der


@jit
def _circle_term(dx: float, dy: float, r: float, rho: float, delta: float) -> tuple[float, float, float]:
    """(s, β(s), dβ/dw) of one circle constraint of radius r and activation radius ρ at offset (dx, dy) from its
    centre, w = dx² + dy²; β and its slope are 0 from the activation circle on (s ≥ 1)."""
    r2 = r * r
    span = rho * rho - r2
    s = (dx * dx + dy * dy - r2) / span
    if s >= 1.0:
        return s, 0.0, 0.0
    b, db = beta(s, delta)
    return s, b, 2.0 * db / span


@jit
def _feature_terms(dx: float, dy: float, w: float, radius: float, span: float, c: float, sn: float,
                   out: np.ndarray, col: int) -> None:
    """Add one constraint's a·[1, b_x, b_y, b_x b_y, b_x²] to ``out[col:col + 5]`` (zero beyond ``span``)."""
    reach = radius + span
    if not w < reach * reach:
        return
    dist = math.sqrt(w)
    t = (dist - radius) / span
    t = min(max(t, 0.0), 1.0)
    a = (1.0 - t) * (1.0 - t)
    inv = -a / max(dist, 1e-9)
    wx = dx * inv
    wy = dy * inv
    bx = c * wx + sn * wy
    by = c * wy - sn * wx
    safe = a if a > 0.0 else 1.0
    out[col] += a
    out[col + 1] += bx
    out[col + 2] += by
    out[col + 3] += bx * by / safe
    out[col + 4] += bx * bx / safe


@jit
def stage_barrier(q: np.ndarray, e: np.ndarray, eta: np.ndarray, partner_index: np.ndarray,
                  oc: np.ndarray, r_o: np.ndarray, rho_o: np.ndarray, la_o: np.ndarray, r_c: float, rho_c: float,
                  lookahead: float, delta: float, use_features: bool, f_obs: float, f_rob: float,
                  robot_buffer: float, kb: float, heading_pose: bool,
                  value: np.ndarray, grad_x: np.ndarray, min_s: np.ndarray, grad_pos: np.ndarray,
                  grad_theta: np.ndarray, grad_speed: np.ndarray, pair_grad: np.ndarray,
                  features: np.ndarray) -> bool:
    """B_i, its gradients, the guard's margin and the relative features of every robot at one stage.

    Args:
        q: (≥ M, 4) the robots' (predicted) poses [m, m, rad, m/s], robot i in row i; a partner's data is the
            row of ``q`` its index names (the value it sends over the collision link; rows beyond M may hold
            partners that are not robots of this team, e.g. for tests).
        e: (M, 4) their formation errors (for the e_θ entry of ∇_x B with the paper's heading convention).
        eta: (M,) η_i = h_i + s_i (the inverse map of spec §3.3).
        partner_index: (M, C) int64 collision-set members (rows of ``q``), −1 where padded; M is its length.
        oc, r_o, rho_o: (K, 2) obstacle centres, (K,) constraint and activation radii [m]. la_o: (K,) how far
            [m] the look-ahead term widens each obstacle's circles (ℓ where the obstacle stands alone, less where a
            gap next to it is narrow: :func:`sldmpc_agents.barrier.lookahead_widening`).
        r_c, rho_c: inter-robot constraint and activation radii [m].
        lookahead: ℓ [m] (0: no look-ahead terms). delta: relaxation threshold δ.
        use_features, f_obs, f_rob: compute the relative features, with these ranges beyond r [m].
        robot_buffer: subtracted from the inter-robot margins in ``min_s``.
        kb: κ/(2 a_max) of the speed-aware pair term (0: position barrier).
        heading_pose: the e_θ entry of ∇_x B is −∂B/∂θ at the position (True) or the paper's ∂B/∂e_θ.

    Outputs (written in place): value (M,) B_i; grad_x (M, 4) ∇_{x_i} B_i; min_s (M,) the smallest margin s of
    the real constraints (obstacles at the position, robots less ``robot_buffer``; inf if none); grad_pos (M, 2),
    grad_theta (M,), grad_speed (M,) ∇_q B_i; pair_grad (M, C, 4) ∂β_ic/∂(partner pose) sent back over the
    collision link (entries 2-3 zero without the speed-aware term); features (M, 10) (zeros if not used).

    Returns:
        Whether any term of any robot is active (s < 1).
    """
    m = partner_index.shape[0]
    k = oc.shape[0]
    npart = partner_index.shape[1]
    r_c2 = r_c * r_c
    span_c = rho_c * rho_c - r_c2
    any_active = False
    for i in range(m):
        px, py, th, v = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        c = math.cos(th)
        sn = math.sin(th)
        gpx = 0.0
        gpy = 0.0
        gth = 0.0
        gv = 0.0
        val = 0.0
        ms_obs = np.inf
        ms_rob = np.inf
        for f in range(features.shape[1]):
            features[i, f] = 0.0
        for t in range(k):
            dx = px - oc[t, 0]
            dy = py - oc[t, 1]
            s, b, coef = _circle_term(dx, dy, r_o[t], rho_o[t], delta)
            ms_obs = min(ms_obs, s)
            if use_features:
                _feature_terms(dx, dy, dx * dx + dy * dy, r_o[t], f_obs, c, sn, features[i], 0)
            if s < 1.0:
                any_active = True
                val += b
                gpx += coef * dx
                gpy += coef * dy
        if lookahead > 0.0 and k > 0:
            lx = px + lookahead * c
            ly = py + lookahead * sn
            glx = 0.0
            gly = 0.0
            for t in range(k):
                dx = lx - oc[t, 0]
                dy = ly - oc[t, 1]
                s, b, coef = _circle_term(dx, dy, r_o[t] + la_o[t], rho_o[t] + la_o[t], delta)
                if s < 1.0:
                    any_active = True
                    val += b
                    gpx += coef * dx
                    gpy += coef * dy
                    glx += coef * dx
                    gly += coef * dy
            gth += lookahead * (-sn * glx + c * gly)
        for slot in range(npart):
            pair_grad[i, slot, 0] = 0.0
            pair_grad[i, slot, 1] = 0.0
            pair_grad[i, slot, 2] = 0.0
            pair_grad[i, slot, 3] = 0.0
            j = partner_index[i, slot]
            if j < 0:
                continue
            dx = px - q[j, 0]
            dy = py - q[j, 1]
            w = dx * dx + dy * dy
            s = (w - r_c2) / span_c
            ms_rob = min(ms_rob, s)
            if use_features:
                _feature_terms(dx, dy, w, r_c, f_rob, c, sn, features[i], 5)
            braking = False
            d = 0.0
            d_eff = 0.0
            cpos = 0.0
            rvx = 0.0
            rvy = 0.0
            cj = 0.0
            sj = 0.0
            vj = 0.0
            if kb > 0.0:
                cj = math.cos(q[j, 2])
                sj = math.sin(q[j, 2])
                vj = q[j, 3]
                rvx = v * c - vj * cj
                rvy = v * sn - vj * sj
                rvd = rvx * dx + rvy * dy            # = −(closing speed)·d: negative where the pair closes
                if rvd < 0.0:
                    braking = True
                    d = math.sqrt(max(w, 1e-18))
                    cpos = -rvd / d
                    d_eff = d - kb * cpos * cpos
                    s = (d_eff * abs(d_eff) - r_c2) / span_c
            if s < 1.0:
                b, db = beta(s, delta)
                any_active = True
                val += b
                coef = 2.0 * db / span_c
                if braking:
                    cb = 0.5 * coef
                    nx = dx / d
                    ny = dy / d
                    a = 2.0 * abs(d_eff)                 # ∂w_eff/∂d_eff
                    bb = -2.0 * kb * cpos                # ∂d_eff/∂c
                    rvn = rvx * nx + rvy * ny
                    dcpx = -(rvx - rvn * nx) / d
                    dcpy = -(rvy - rvn * ny) / d
                    dposx = a * (nx + bb * dcpx)
                    dposy = a * (ny + bb * dcpy)
                    tin = c * nx + sn * ny
                    tpin = -sn * nx + c * ny
                    tjn = cj * nx + sj * ny
                    tpjn = -sj * nx + cj * ny
                    ab = a * bb
                    gpx += cb * dposx
                    gpy += cb * dposy
                    gth += cb * (ab * -(v * tpin))
                    gv += cb * (ab * -tin)
                    pair_grad[i, slot, 0] = cb * -dposx
                    pair_grad[i, slot, 1] = cb * -dposy
                    pair_grad[i, slot, 2] = cb * (ab * vj * tpjn)
                    pair_grad[i, slot, 3] = cb * (ab * tjn)
                else:
                    gpx += coef * dx
                    gpy += coef * dy
                    pair_grad[i, slot, 0] = -coef * dx
                    pair_grad[i, slot, 1] = -coef * dy
        value[i] = val
        min_s[i] = min(ms_obs, ms_rob - robot_buffer)
        grad_pos[i, 0] = gpx
        grad_pos[i, 1] = gpy
        grad_theta[i] = gth
        grad_speed[i] = gv
        inv_eta = eta[i]
        grad_x[i, 0] = -(c * gpx + sn * gpy) / inv_eta
        grad_x[i, 1] = -(-sn * gpx + c * gpy) / inv_eta
        if heading_pose:
            grad_x[i, 2] = -gth
        else:
            rsx = c * -e[i, 1] - sn * e[i, 0]
            rsy = sn * -e[i, 1] + c * e[i, 0]
            grad_x[i, 2] = (gpx * rsx + gpy * rsy) / inv_eta - gth
        grad_x[i, 3] = -gv
    return any_active
