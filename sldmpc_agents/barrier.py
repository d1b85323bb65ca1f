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

__all__ = ["BarrierValues", "beta", "evaluate_barrier"]


def beta(s: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """β(s) and dβ/ds elementwise (see the module docstring)."""
    s = np.asarray(s, dtype=float)
    inner = (s > delta) & (s < 1.0)
    low = s <= delta
    safe = np.where(inner, s, 1.0)
    val = np.where(inner, -np.log(safe) + safe - 1.0, 0.0)
    der = np.where(inner, 1.0 - 1.0 / safe, 0.0)
    if np.any(low):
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
    """

    value: np.ndarray
    grad_x: np.ndarray
    min_s: np.ndarray


def evaluate_barrier(model, q: np.ndarray, e: np.ndarray, q_r: np.ndarray, partners: np.ndarray,
                     partner_mask: np.ndarray, lookahead: float, delta: float) -> BarrierValues:
    """B_i and ∇_x B_i for every robot (vectorised over robots and constraints).

    Args:
        model: the env's published :class:`formation_env.FormationModel`.
        q: (M, 4) each robot's own (predicted) pose.
        e: (M, 4) its (predicted) formation error (for the Jacobian G_i).
        q_r: (4,) leader state at this stage (heading for G_i).
        partners: (M, C, 2) positions of the robots in each collision set, as received (parameters).
        partner_mask: (M, C) 1 for a real partner, 0 for padding.
        lookahead: ℓ of the obstacle look-ahead point [m].
        delta: relaxation threshold δ.
    """
    cons = model.constraints
    m = q.shape[0]
    grad_q = np.zeros((m, 4))
    value = np.zeros(m)
    min_s = np.full(m, np.inf)
    if cons.num_obstacles:
        r = cons.obstacle_constraint_radii
        rho = cons.obstacle_activation_radii
        points = [(0.0, r, rho)] + ([(lookahead, r + lookahead, rho + lookahead)] if lookahead > 0 else [])
        for ell, rr, pp in points:
            h, dh = cons.obstacle_constraints(q, ell)            # h = r² − w
            span = pp * pp - rr * rr
            s = -h / span
            b, db = beta(s, delta)
            value += b.sum(axis=1)
            grad_q += np.einsum("mk,mkc->mc", -db / span, dh)
            if ell == 0.0:
                min_s = np.minimum(min_s, s.min(axis=1))
    if partners.shape[1]:
        rc, rhoc = cons.robot_constraint_radius, cons.robot_activation_radius
        span = rhoc * rhoc - rc * rc
        h, dh = cons.robot_constraints(q[:, None, :2], partners)  # (M, C), (M, C, 2)
        s = np.where(partner_mask > 0, -h / span, np.inf)
        b, db = beta(np.where(partner_mask > 0, s, 2.0), delta)
        value += (b * partner_mask).sum(axis=1)
        grad_q[:, :2] += np.einsum("mc,mcd->md", -db * partner_mask / span, dh)
        min_s = np.minimum(min_s, s.min(axis=1))
    gmat = model.pose_jacobian(e, q_r)                             # (M, 4, 4)
    grad_x = np.einsum("mab,ma->mb", gmat, grad_q)
    return BarrierValues(value, grad_x, min_s)


def shaped_penalty(model, q: np.ndarray, partners: np.ndarray, partner_mask: np.ndarray, lookahead: float,
                   kind: str, kappa: float) -> np.ndarray:
    """The cost-shaping penalties Φ_i of spec §5.3 on the same points, centres and radii as the barrier.

    ``ipf`` (impulsive potential field): κ · #constraints with distance < r_t + 0.3 m (piecewise constant).
    ``apf`` (Khatib-type): ½ κ Σ (1/(d − r) − 1/(ρ − r))² for d < ρ (d clipped just above r).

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
        if kind == "ipf":
            out += kappa * np.sum(mask * (d < r + 0.3), axis=1)
        elif kind == "apf":
            dd = np.maximum(d, np.asarray(r) + 1e-3)
            val = 0.5 * kappa * (1.0 / (dd - r) - 1.0 / (rho - r)) ** 2
            out += np.sum(mask * np.where(d < rho, val, 0.0), axis=1)
        else:
            raise ValueError(f"shaping must be 'none', 'ipf' or 'apf', got {kind!r}")
    return out
