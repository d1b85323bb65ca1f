"""The recentred, truncated, relaxed log barrier of spec §3.2 and its gradient in the error coordinates.

For one constraint with squared distance ``w = ||π − c||²``, constraint radius r and activation radius ρ,
``s = (w − r²) / (ρ² − r²)`` (s ≤ 0 violated, s ≥ 1 inactive) and

    β(s) = 0                                       s ≥ 1
         = −ln s + s − 1                           δ < s < 1
         = ½[((s − 2δ)/δ)² − 1] − ln δ + s − 1     s ≤ δ   (quadratic relaxation)

which is the log barrier of Definition 2 recentred on the activation circle: C¹, ≥ 0, zero value and slope at
s = 1. ``B_i`` sums β over the obstacles (robot position and look-ahead point) and the robots of the collision set;
``∇_x B_i = G_iᵀ ∇_q B_i`` maps the pose gradient to the error coordinates (spec §3.3). The numbers come from
the compiled kernel :mod:`sldmpc_agents.kernels.barrier`; this module gives it a vectorised Python face and holds
the shaped-cost ablation's penalties, which are the env's (:mod:`formation_env.constraints`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formation_env import apf_penalty, ipf_penalty

from .kernels import barrier as kbar
from .kernels.barrier import NUM_FEATURES

__all__ = ["BarrierValues", "barrier_arrays", "beta", "evaluate_barrier", "lookahead_widening", "received_rows",
           "shaped_penalty",
           "stage_buffers", "values_from"]

# The shaped-cost ablation's penalty settings (spec §5.3): IPF fires within 0.3 m of a constraint; the APF
# gap is floored at 1 mm, so a violated constraint costs a large finite amount (PPO's reward uses 5 cm).
IPF_MARGIN = 0.3
APF_MIN_GAP = 1e-3


def beta(s: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """β(s) and dβ/ds elementwise (see the module docstring; the kernel's :func:`kernels.barrier.beta`)."""
    s = np.asarray(s, dtype=float)
    val, der = kbar.beta_array(np.ascontiguousarray(s).reshape(-1), float(delta))
    return val.reshape(s.shape), der.reshape(s.shape)


@dataclass
class BarrierValues:
    """Barrier of every robot at one prediction stage.

    Attributes:
        value: (M,) B_i.
        grad_x: (M, 4) ∇_{x_i} B_i.
        min_s: (M,) smallest normalised margin s over the robot's real constraints — obstacle constraints at the
            robot position and inter-robot constraints, not the look-ahead terms, which are a shaping device of
            the barrier (≤ 0: violated; inf if none).
        grad_pos, grad_theta: (M, 2), (M,) ∇_q B_i in pose coordinates (position and heading; zero where no
            constraint is active) — what the adjoint pass of the descent learner needs.
        grad_speed: (M,) ∂B_i/∂v_i (zero unless the speed-aware pair term of a closing pair is active).
        pair_grad: (M, C, 4) the derivative of each collision-set term β_ic with respect to the partner's state as
            received — its position (entries 0-1; entries 2-3 are zero), or its pose with ``robot_braking`` —
            what the partner receives back over the collision link.
        features: (M, F) obstacle- and neighbour-relative actor features (:mod:`sldmpc_agents.features`), or
            None when the policy does not use them.
        active: whether any term of any robot is active (s < 1) at this stage.
    """

    value: np.ndarray
    grad_x: np.ndarray
    min_s: np.ndarray
    grad_pos: np.ndarray | None = None
    grad_theta: np.ndarray | None = None
    pair_grad: np.ndarray | None = None
    features: np.ndarray | None = None
    grad_speed: np.ndarray | None = None
    active: bool = True


LOOKAHEAD_GAP_SHARE = 0.25
"""The look-ahead term widens an obstacle's circles by at most this share of the gap to its nearest neighbour
(:func:`lookahead_widening`)."""


def lookahead_widening(centers: np.ndarray, r_o: np.ndarray, lookahead: float, closed: float = 0.1,
                       gaps: bool = True, passing: bool = False) -> np.ndarray:
    """How far [m] the look-ahead term widens each obstacle's circles, (K,): ℓ, or a quarter of the gap between
    its constraint circle and a neighbour's where that is less (``gaps``); a gap narrower than ``closed`` [m] (no
    robot is routed through it, ``SLDMPCConfig.route_gap``) narrows nothing: there is no way through to keep open.
    With ``passing`` (``SLDMPCConfig.lookahead_circle = "pass"``) an obstacle whose constraint circle touches no
    other's is widened by at most √(r² + ℓ²) − r.

    The look-ahead term checks the point ℓ ahead of a robot against circles widened by ℓ, so that a robot heading
    straight at an obstacle sees it as soon as its position term would. Between two obstacles whose constraint
    circles are less than 2ℓ apart the widened circles close the gap: a robot passing a gap that one robot fits
    through (a gate, 0.2-0.4 m to spare) had its look-ahead point deep in both barriers at once, braked and swung
    its heading at the full yaw rate there, and the robots queued behind it stood for good (issue 26, ``clutter``
    gates). Widened by a quarter of the gap the circles leave half of it to the look-ahead point, which still
    turns the robot back towards the gap's centre line when its heading swings; an obstacle more than 4ℓ from
    every other is seen as before. Widened by √(r² + ℓ²) − r, the look-ahead point of a robot passing
    tangentially at the constraint lies on the circle: the term still turns a robot heading at the obstacle but
    no longer holds a passing one ~0.25 m off; where constraint circles touch (walls, clusters) the full
    widening keeps robots off them sooner."""
    from scipy.spatial import cKDTree

    k = len(r_o)
    out = np.full(k, max(float(lookahead), 0.0))
    if lookahead <= 0:
        return out
    touching = np.zeros(k, dtype=bool)
    if k >= 2:
        # only pairs closer than this can narrow a widening or touch (a KD-tree: maps of thousands of obstacles)
        pairs = cKDTree(centers).query_pairs(lookahead / LOOKAHEAD_GAP_SHARE + 2.0 * float(r_o.max()),
                                             output_type="ndarray")
        if len(pairs):
            a, b = pairs[:, 0], pairs[:, 1]
            gap = np.hypot(*(centers[a] - centers[b]).T) - r_o[a] - r_o[b]
            touching[a[gap <= 0]] = True
            touching[b[gap <= 0]] = True
            if gaps:
                share = np.where(gap < closed, np.inf, LOOKAHEAD_GAP_SHARE * gap)
                np.minimum.at(out, a, share)
                np.minimum.at(out, b, share)
    if passing:
        out = np.where(touching, out, np.minimum(out, np.sqrt(r_o * r_o + lookahead * lookahead) - r_o))
    return out


def barrier_arrays(cons, lookahead: float, widening: np.ndarray | None = None, closed: float = 0.1
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The obstacle data of the kernels: (K, 2) centres, (K,) constraint and activation radii and (K,) look-ahead
    widenings [m] (float64, contiguous): ``widening`` if given (a subset's share of the whole map's: a gap is
    one between any two published obstacles), else :func:`lookahead_widening` of ``cons``."""
    oc = np.ascontiguousarray(cons.obstacle_centers, dtype=float).reshape(-1, 2)
    r_o = np.ascontiguousarray(cons.obstacle_constraint_radii, dtype=float).reshape(-1)
    la_o = lookahead_widening(oc, r_o, lookahead, closed) if widening is None else widening
    return (oc, r_o, np.ascontiguousarray(cons.obstacle_activation_radii, dtype=float).reshape(-1),
            np.ascontiguousarray(la_o, dtype=float).reshape(-1))


def evaluate_barrier(model, q: np.ndarray, e: np.ndarray, q_r: np.ndarray, partners: np.ndarray,
                     partner_mask: np.ndarray, lookahead: float, delta: float,
                     feature_ranges: tuple[float, float] | None = None, robot_buffer: float = 0.0,
                     constraints=None, robot_braking: float = 0.0, heading: str = "error") -> BarrierValues:
    """B_i and ∇_x B_i for every robot, from partner data as received (a call of the compiled
    :func:`sldmpc_agents.kernels.barrier.stage_barrier`; the learners call the kernel with the collision sets'
    index arrays directly).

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
        constraints: the obstacles to consider (default all of ``model.constraints``).
        robot_braking: κ ≥ 0 of the speed-aware inter-robot term: the pair barrier is evaluated on the distance
            less what braking the closing speed takes, d − κ c₊²/(2 a_max), c the rate at which the pair's
            distance shrinks (c₊ = max(c, 0); both robots run the same term, so κ = ½ shares the braking). 0:
            the paper's position barrier. The guard's margins (``min_s``) stay on the real distance.
        heading: the e_θ entry of ``grad_x``: ``"error"`` ∂B/∂e_θ with e_xy held fixed (the paper's), ``"pose"``
            −∂B/∂θ at the robot's position (``SLDMPCConfig.barrier_heading``).
    """
    cons = model.constraints if constraints is None else constraints
    q = np.ascontiguousarray(q, dtype=float)
    m = q.shape[0]
    partners = np.asarray(partners, dtype=float)
    npart = partners.shape[1]
    if robot_braking > 0 and npart and partners.shape[-1] != 4:
        raise ValueError(f"robot_braking needs the partners' poses (M, C, 4), got shape {partners.shape}")
    rows, index = received_rows(q, partners, partner_mask)
    out = stage_buffers(m, npart)
    oc, r_o, rho_o, la_o = barrier_arrays(cons, lookahead)
    active = kbar.stage_barrier(rows, np.ascontiguousarray(e, dtype=float), np.asarray(model.graph.eta, dtype=float),
                                index, oc, r_o, rho_o, la_o, float(cons.robot_constraint_radius),
                                float(cons.robot_activation_radius), float(lookahead), float(delta),
                                feature_ranges is not None,
                                *(feature_ranges if feature_ranges is not None else (1.0, 1.0)),
                                float(robot_buffer), float(robot_braking) / (2.0 * float(model.u_max[0])),
                                heading == "pose", *out)
    return values_from(out, active, feature_ranges is not None)


def received_rows(q: np.ndarray, partners: np.ndarray, partner_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's view of partner data as received: the poses q (M, 4) followed by one row per collision slot
    (positions (M, C, 2) or poses (M, C, 4); missing entries zero), and the (M, C) index of each slot's row
    (−1 where ``partner_mask`` is 0)."""
    m, npart = partners.shape[0], partners.shape[1]
    extra = np.zeros((m * npart, 4))
    if npart:
        extra[:, :partners.shape[-1]] = partners.reshape(m * npart, partners.shape[-1])
    index = np.where(np.asarray(partner_mask) > 0, m + np.arange(m * npart).reshape(m, npart), -1)
    return np.concatenate((q, extra)), index.astype(np.int64)


def stage_buffers(m: int, npart: int) -> tuple[np.ndarray, ...]:
    """Output arrays of one :func:`kernels.barrier.stage_barrier` call for M robots and C collision slots."""
    return (np.empty(m), np.empty((m, 4)), np.empty(m), np.empty((m, 2)), np.empty(m), np.empty(m),
            np.empty((m, npart, 4)), np.empty((m, NUM_FEATURES)))


def values_from(out: tuple[np.ndarray, ...], active: bool, features: bool) -> BarrierValues:
    """A :class:`BarrierValues` of the kernel's outputs (value, grad_x, min_s, grad_pos, grad_theta, grad_speed,
    pair_grad, features)."""
    value, grad_x, min_s, gpos, gth, gv, pair, feats = out
    return BarrierValues(value, grad_x, min_s, gpos, gth, pair, feats if features else None, gv, bool(active))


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
