"""The recentred, truncated, relaxed log barrier of spec §3.2 and its gradient in the error coordinates.

For one constraint with squared distance ``w = ||π − c||²``, constraint radius r and activation radius ρ,
``s = (w − r²) / (ρ² − r²)`` (s ≤ 0 violated, s ≥ 1 inactive) and

    β(s) = 0                                       s ≥ 1
         = −ln s + s − 1                           δ < s < 1
         = ½[((s − 2δ)/δ)² − 1] − ln δ + s − 1     s ≤ δ   (quadratic relaxation)

which is the log barrier of Definition 2 recentred on the activation circle: C¹, ≥ 0, zero value and slope at
s = 1. ``B_i`` sums β over the obstacles (robot position and look-ahead point) and the robots of the collision set;
``∇_x B_i = G_iᵀ ∇_q B_i`` maps the pose gradient to the error coordinates (spec §3.3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formation_env import apf_penalty, ipf_penalty

from .features import NUM_FEATURES, relative_terms

__all__ = ["BarrierValues", "beta", "evaluate_barrier", "obstacle_margins"]

# The shaped-cost ablation's penalty settings (spec §5.3): IPF fires within 0.3 m of a constraint; the APF
# gap is floored at 1 mm, so a violated constraint costs a large finite amount (PPO's reward uses 5 cm).
IPF_MARGIN = 0.3
APF_MIN_GAP = 1e-3


def beta(s: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """β(s) and dβ/ds elementwise (see the module docstring)."""
    s = np.asarray(s, dtype=float)
    active = s < 1.0
    if not active.any():          # the common case away from obstacles and neighbours: no barrier at all
        return np.zeros_like(s), np.zeros_like(s)
    safe = np.where(active & (s > delta), s, 1.0)
    val = np.where(active, -np.log(safe) + safe - 1.0, 0.0)
    der = np.where(active, 1.0 - 1.0 / safe, 0.0)
    low = s <= delta
    if low.any():
        q = (s - 2 * delta) / delta
        val = np.where(low, 0.5 * (q * q - 1.0) - np.log(delta) + s - 1.0, val)
        der = np.where(low, q / delta + 1.0, der)
    return val, der


@dataclass
class BarrierValues:
    """Barrier of every robot at one prediction stage.

    Attributes:
        value: (M,) B_i.
        grad_x: (M, 4) ∇_{x_i} B_i.
        min_s: (M,) smallest normalised margin s over the robot's real constraints — obstacle constraints at the
            robot position and inter-robot constraints, not the look-ahead terms, which are a shaping device of
            the barrier (≤ 0: violated; inf if none).
        grad_pos, grad_theta: (M, 2), (M,) ∇_q B_i in pose coordinates (position and heading; None when no
            constraint is active) — what the adjoint pass of the descent learner needs.
        grad_speed: (M,) ∂B_i/∂v_i (None when no term depends on the speed: ``robot_braking`` = 0, or no pair
            within reach is closing).
        pair_grad: (M, C, k) the derivative of each collision-set term β_ic with respect to the partner's state as
            received — its position (k = 2), or its pose (k = 4) with ``robot_braking`` — what the partner
            receives back over the collision link (None when none is active).
        features: (M, F) obstacle- and neighbour-relative actor features (:mod:`sldmpc_agents.features`), or
            None when the policy does not use them.
    """

    value: np.ndarray
    grad_x: np.ndarray
    min_s: np.ndarray
    grad_pos: np.ndarray | None = None
    grad_theta: np.ndarray | None = None
    pair_grad: np.ndarray | None = None
    features: np.ndarray | None = None
    grad_speed: np.ndarray | None = None


def evaluate_barrier(model, q: np.ndarray, e: np.ndarray, q_r: np.ndarray, partners: np.ndarray,
                     partner_mask: np.ndarray, lookahead: float, delta: float,
                     feature_ranges: tuple[float, float] | None = None, robot_buffer: float = 0.0,
                     constraints=None, robot_braking: float = 0.0, heading: str = "error") -> BarrierValues:
    """B_i and ∇_x B_i for every robot (vectorised over robots and constraints).

    All constraints of a robot — obstacles at its position, obstacles at its look-ahead point, the robots of
    its collision set — are stacked into one array so β is evaluated once.

    Args:
        model: the env's published :class:`formation_env.FormationModel`.
        q: (M, 4) each robot's own (predicted) pose.
        e: (M, 4) its (predicted) formation error (for the Jacobian G_i of spec §3.3).
        q_r: (4,) leader state at this stage (unused: G_i takes the robot's own heading).
        partners: (M, C, 2) positions of the robots in each collision set, as received — or (M, C, 4) their
            poses, needed with ``robot_braking``.
        partner_mask: (M, C) 1 for a real partner, 0 for padding.
        lookahead: ℓ of the obstacle look-ahead point [m] (0: position-only barrier).
        delta: relaxation threshold δ.
        feature_ranges: (obstacle, robot) ranges of the actor's relative features (:mod:`sldmpc_agents.features`),
            computed from the same distances; None: no features.
        robot_buffer: subtracted from the inter-robot margins in ``min_s`` (a guard that keeps robots further
            apart than their constraint: the other robot's plan can still change, an obstacle's cannot).
        constraints: the obstacles to consider (a subset of ``model.constraints`` that cannot matter otherwise
            is left out for speed); default all.
        robot_braking: κ ≥ 0 of the speed-aware inter-robot term: the pair barrier is evaluated on the distance
            less what braking the closing speed takes, d − κ c₊²/(2 a_max), c the rate at which the pair's
            distance shrinks (c₊ = max(c, 0); both robots run the same term, so κ = ½ shares the braking). 0:
            the paper's position barrier. The guard's margins (``min_s``) stay on the real distance.
        heading: the e_θ entry of ``grad_x``: ``"error"`` ∂B/∂e_θ with e_xy held fixed (the paper's), ``"pose"``
            −∂B/∂θ at the robot's position (``SLDMPCConfig.barrier_heading``).
    """
    cons = model.constraints if constraints is None else constraints
    m = q.shape[0]
    th = q[:, 2]
    c, sn = np.cos(th), np.sin(th)
    p = q[:, :2]
    k = cons.num_obstacles
    npart = partners.shape[1]
    span, r2 = _constants(cons, lookahead, npart)
    diffs = []
    if k:
        diffs.append(p[:, None, :] - cons.obstacle_centers[None])
        if lookahead > 0:
            pla = np.empty((m, 2))
            pla[:, 0] = p[:, 0] + lookahead * c
            pla[:, 1] = p[:, 1] + lookahead * sn
            diffs.append(pla[:, None, :] - cons.obstacle_centers[None])
    if npart:
        diffs.append(p[:, None, :] - partners[..., :2])
    feats = np.zeros((m, NUM_FEATURES)) if feature_ranges is not None else None
    if not diffs:
        return BarrierValues(np.zeros(m), np.zeros((m, 4)), np.full(m, np.inf), features=feats)
    diff = np.concatenate(diffs, axis=1) if len(diffs) > 1 else diffs[0]      # (M, T, 2)
    w = diff[..., 0] ** 2 + diff[..., 1] ** 2
    if feats is not None:
        if k:
            part = relative_terms(diff[:, :k], w[:, :k], cons.obstacle_constraint_radii, feature_ranges[0], None,
                                  c, sn)
            if part is not None:
                feats[:, :5] = part
        if npart:
            part = relative_terms(diff[:, -npart:], w[:, -npart:], cons.robot_constraint_radius, feature_ranges[1],
                                  partner_mask, c, sn)
            if part is not None:
                feats[:, 5:] = part
    s = (w - r2) / span
    if npart:
        s[:, -npart:] += _padding(partner_mask)                             # padded partners: inactive (+inf)
    # real constraints for the guard: obstacle positions and robots, not the look-ahead shaping terms
    if k and lookahead > 0:
        min_s = s[:, :k].min(axis=1)
        if npart:
            min_s = np.minimum(min_s, s[:, 2 * k:].min(axis=1) - robot_buffer)
    elif npart and robot_buffer:
        min_s = np.minimum(s[:, :s.shape[1] - npart].min(axis=1, initial=np.inf), s[:, -npart:].min(axis=1) - robot_buffer)
    else:
        min_s = s.min(axis=1)
    brake = None
    if npart and robot_braking > 0:
        if partners.shape[-1] != 4:
            raise ValueError(f"robot_braking needs the partners' poses (M, C, 4), got shape {partners.shape}")
        brake = _braking_terms(q, partners, diff[:, -npart:], w[:, -npart:], robot_braking / (2.0 * model.u_max[0]),
                               partner_mask, cons.robot_activation_radius)
        if brake is not None:
            s[:, -npart:] = (brake[0] - r2[-npart:]) / span[-npart:] + _padding(partner_mask)
    active = s < 1.0
    if not active.any():          # the common case away from obstacles and neighbours: no barrier at all
        return BarrierValues(np.zeros(m), np.zeros((m, 4)), min_s, features=feats)
    b, db = beta(s, delta)
    coef = 2.0 * db / span                                       # dβ/dw per constraint (span broadcasts)
    gth = np.zeros(m)
    gv = None
    if brake is None:
        gpos = np.einsum("mt,mtc->mc", coef, diff)               # ∇_p B (both points move with p)
        pair = -coef[:, -npart:, None] * diff[:, -npart:] if npart else None   # the pair term is of p_i − p_j
    else:
        # the speed-aware pair terms: dβ/dw_eff times ∂w_eff/∂(own pose) and, sent back, ∂w_eff/∂(partner pose)
        cb = 0.5 * coef[:, -npart:]
        _, dpos, dth, dv, partner = brake
        gpos = np.einsum("mt,mtc->mc", coef[:, :-npart], diff[:, :-npart]) + np.einsum("mt,mtc->mc", cb, dpos)
        gth = (cb * dth).sum(axis=1)
        gv = (cb * dv).sum(axis=1)
        pair = cb[..., None] * partner
    if k and lookahead > 0:
        gla = np.einsum("mt,mtc->mc", coef[:, k:2 * k], diff[:, k:2 * k])
        gth = gth + lookahead * (-sn * gla[:, 0] + c * gla[:, 1])     # look-ahead point moves with θ
    # ∇_x B = G_iᵀ ∇_q B with G_i of the inverse map: p = (κ − R(θ) e_xy)/η, θ = θ_r − e_θ
    eta = model.graph.eta
    grad_x = np.zeros((m, 4))
    grad_x[:, 0] = -(c * gpos[:, 0] + sn * gpos[:, 1]) / eta
    grad_x[:, 1] = -(-sn * gpos[:, 0] + c * gpos[:, 1]) / eta
    if heading == "pose":
        grad_x[:, 2] = -gth                                       # the position held
    else:
        # R(θ) S e_xy = R(θ) (−e_y, e_x)
        rsx = c * -e[:, 1] - sn * e[:, 0]
        rsy = sn * -e[:, 1] + c * e[:, 0]
        grad_x[:, 2] = (gpos[:, 0] * rsx + gpos[:, 1] * rsy) / eta - gth
    if gv is not None:
        grad_x[:, 3] = -gv                                        # e_v = v* − v
    return BarrierValues(b.sum(axis=1), grad_x, min_s, gpos, gth, pair, feats, gv)


def _braking_terms(q: np.ndarray, partners: np.ndarray, diff: np.ndarray, w: np.ndarray, kb: float,
                   mask: np.ndarray, rho: float):
    """The speed-aware inter-robot terms: w_eff = d_eff|d_eff| with d_eff = d − kb c₊², d = ‖p_i − p_j‖ and
    c = −(v_i t_i − v_j t_j)·n the closing speed (n = (p_i − p_j)/d, t the heading's unit vector), and the
    derivatives of w_eff with respect to the own position (M, C, 2), heading and speed (M, C), and to the
    partner's pose (M, C, 4). Where the pair is not closing, w_eff = w and the derivatives are the position
    barrier's (2 diff; the partner's −2 diff): the term changes nothing for robots that keep their distance.
    None when no real pair closing on each other is within the activation radius ``rho`` of d_eff (then the
    position barrier is exactly the term, and cheaper)."""
    ci, si, vi = np.cos(q[:, 2]), np.sin(q[:, 2]), q[:, 3]
    cj, sj, vj = np.cos(partners[..., 2]), np.sin(partners[..., 2]), partners[..., 3]
    rvx = (vi * ci)[:, None] - vj * cj
    rvy = (vi * si)[:, None] - vj * sj
    rvd = rvx * diff[..., 0] + rvy * diff[..., 1]                # = −c·d: negative where the pair closes
    closing_pair = (rvd < 0) & (mask > 0)
    if not closing_pair.any():
        return None
    d = np.sqrt(np.maximum(w, 1e-18))
    cpos = np.where(closing_pair, -rvd / d, 0.0)
    d_eff = d - kb * cpos * cpos
    if not (closing_pair & (d_eff < rho)).any():
        return None
    n = diff / d[..., None]
    w_eff = d_eff * np.abs(d_eff)
    a = 2.0 * np.abs(d_eff)                                      # ∂w_eff/∂d_eff
    b = -2.0 * kb * cpos                                         # ∂d_eff/∂c
    # ∂c/∂p_i = −(rv − (rv·n) n)/d, the partner's the opposite; ∂c/∂θ_i = −v_i t_i⊥·n, ∂c/∂v_i = −t_i·n,
    # ∂c/∂θ_j = v_j t_j⊥·n, ∂c/∂v_j = t_j·n
    rvn = rvx * n[..., 0] + rvy * n[..., 1]
    dcp = -np.stack((rvx - rvn * n[..., 0], rvy - rvn * n[..., 1]), axis=-1) / d[..., None]
    dpos = a[..., None] * (n + b[..., None] * dcp)
    tin = ci[:, None] * n[..., 0] + si[:, None] * n[..., 1]
    tpin = -si[:, None] * n[..., 0] + ci[:, None] * n[..., 1]
    tjn = cj * n[..., 0] + sj * n[..., 1]
    tpjn = -sj * n[..., 0] + cj * n[..., 1]
    ab = a * b
    partner = np.stack((-dpos[..., 0], -dpos[..., 1], ab * vj * tpjn, ab * tjn), axis=-1)
    return w_eff, dpos, ab * -(vi[:, None] * tpin), ab * -tin, partner


def obstacle_margins(cons, points: np.ndarray) -> np.ndarray:
    """(M, K) the normalised obstacle margins s = (‖π − c‖² − r²) / (ρ² − r²) of points π (M, 2), the same s as
    the barrier's position terms (≤ 0: violated, ≥ 1: outside the activation circle)."""
    span, r2 = _constants(cons, 0.0, 0)
    d = points[:, None, :] - cons.obstacle_centers[None]
    return ((d * d).sum(-1) - r2) / span


_PADDING: dict = {}


def _padding(mask: np.ndarray) -> np.ndarray:
    """0 where a collision slot holds a partner, +inf where it is padding (cached per mask object and content)."""
    key = id(mask)
    hit = _PADDING.get(key)
    # the network replaces its mask array whenever the collision sets change (never writes into it), so the
    # object identifies the content; the cache holds a reference, so an id cannot be reused while cached
    if hit is None or hit[0] is not mask:
        if len(_PADDING) > 64:
            _PADDING.clear()
        hit = (mask, np.where(mask > 0, 0.0, np.inf))
        _PADDING[key] = hit
    return hit[1]


_CONSTANTS: dict = {}


def _constants(cons, lookahead: float, npart: int) -> tuple[np.ndarray, np.ndarray]:
    """(ρ² − r², r²) per constraint column — obstacle positions, look-ahead points, partners — cached."""
    key = (id(cons), lookahead, npart)
    hit = _CONSTANTS.get(key)
    if hit is None or hit[0] is not cons:
        r, rho = cons.obstacle_constraint_radii, cons.obstacle_activation_radii
        span, r2 = [], []
        if cons.num_obstacles:
            span.append(rho * rho - r * r)
            r2.append(r * r)
            if lookahead > 0:
                rl, rhol = r + lookahead, rho + lookahead
                span.append(rhol * rhol - rl * rl)
                r2.append(rl * rl)
        rc, rhoc = cons.robot_constraint_radius, cons.robot_activation_radius
        span.append(np.full(npart, rhoc * rhoc - rc * rc))
        r2.append(np.full(npart, rc * rc))
        hit = (cons, np.concatenate(span), np.concatenate(r2))
        if len(_CONSTANTS) > 64:
            _CONSTANTS.clear()
        _CONSTANTS[key] = hit
    return hit[1], hit[2]


def shaped_penalty(model, q: np.ndarray, partners: np.ndarray, partner_mask: np.ndarray, lookahead: float,
                   kind: str, kappa: float) -> np.ndarray:
    """The cost-shaping penalties Φ_i of spec §5.3 on the same points, centres and radii as the barrier.

    ``ipf`` (impulsive potential field): κ · #constraints with distance < r_t + 0.3 m (piecewise constant).
    ``apf`` (Khatib-type): ½ κ Σ (1/(d − r) − 1/(ρ − r))² for d < ρ (gap d − r floored at 1 mm).
    The formulas are :func:`formation_env.constraints.ipf_penalty` / ``apf_penalty``.

    Returns:
        (M,) penalties (zeros for ``kind = "none"``).
    """
    m = q.shape[0]
    out = np.zeros(m)
    if kind == "none":
        return out
    cons = model.constraints
    terms = []   # (distance (M, T), constraint radius (T,) or scalar, activation radius, mask)
    if cons.num_obstacles:
        for ell in ((0.0, lookahead) if lookahead > 0 else (0.0,)):
            pts = cons.lookahead_points(q, ell)
            d = np.hypot(*(pts[:, None, :] - cons.obstacle_centers[None]).transpose(2, 0, 1))
            terms.append((d, cons.obstacle_constraint_radii + ell, cons.obstacle_activation_radii + ell,
                          np.ones_like(d)))
    if partners.shape[1]:
        d = np.hypot(*(q[:, None, :2] - partners).transpose(2, 0, 1))
        terms.append((d, cons.robot_constraint_radius, cons.robot_activation_radius, partner_mask))
    for d, r, rho, mask in terms:
        valid = np.asarray(mask) > 0.5
        if kind == "ipf":
            out += ipf_penalty(d, r, valid, kappa, margin=IPF_MARGIN)
        elif kind == "apf":
            out += apf_penalty(d, r, rho, valid, kappa, min_gap=APF_MIN_GAP)
        else:
            raise ValueError(f"shaping must be 'none', 'ipf' or 'apf', got {kind!r}")
    return out
