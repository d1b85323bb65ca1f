"""SL-DMPC settings (spec §4.10). Every default is the spec's; the docstring of each field says where from."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Literal

__all__ = ["SLDMPCConfig"]


# fields that may be None (JSON null): the feature they set is off, or (robot_braking, barrier_heading) its value
# depends on the deployment mode (SLDMPCConfig.resolved)
PREVIEW_DISTANCE = 2.5
"""The online lane preview's distance [m] (``SLDMPCConfig.preview_distance``)."""

_OPTIONAL = frozenset({"neighbor_release", "robot_braking", "barrier_heading", "preview_distance", "lookahead_circle"})
# (barrier_heading, lookahead_circle: a string or None)
_OPTIONAL_FLOATS = frozenset({"neighbor_release", "robot_braking", "preview_distance"})


@dataclass(frozen=True)
class SLDMPCConfig:
    """Hyper-parameters of the barrier-based distributed actor-critic (paper eqs. 7-21)."""

    learner: Literal["descent", "paper", "none"] = "descent"
    """How the actor learns. ``"descent"`` (default): each robot's horizon cost J̄_N is differentiated exactly
    by an adjoint pass through the prediction and the barrier (costates along reverse graph links), the actor
    takes a trust-region step along that gradient and a backtracking line search keeps it only if J̄_N falls
    and every predicted margin stays positive (:mod:`sldmpc_agents.descent`). ``"paper"``: the paper-literal
    actor-critic (critic eqs. 14-18, actor regressed on the desired control of eq. 20). ``"none"``: the initial
    policy u⁰ with the same guard and no learning (the reference that shows what learning adds)."""
    mu: float = 0.5
    """Barrier weight μ in the stage and terminal costs (eq. 7). With ``terminal_stop``, μ = 1 lowered S1's J_cl
    by 13 % (L4 met) but the `mixed` sweep got worse (README, "Decisions and deviations")."""
    scale_x: float = 2.0
    """Feature scale s_x: actor z = tanh(x / s_x), critic z = x / s_x."""
    gamma_c: float = 0.05
    """Critic learning rate γ_c (NLMS-normalised, eq. 18)."""
    gamma_a: float = 0.05
    """Actor learning rate γ_a (NLMS-normalised, eq. 21a)."""
    gamma_L: float = 0.01
    """Learning rate of the barrier gain L̂ (eq. 21b; a separate rate, spec §4.5)."""
    q_c1: float = 1.0
    """Weight of the stage error in the critic loss (eq. 17)."""
    q_c2: float = 0.1
    """Weight of the terminal-consistency error in the critic loss (eq. 17)."""
    normalize: bool = True
    """NLMS normalisation of the updates (False: the raw gradient rule of the paper)."""
    sweeps: int = 1
    """T_max: learning sweeps over the horizon per time step (Algorithm 1's while loop)."""
    tolerance: float = 1e-3
    """ε̄: relative convergence threshold of the sweeps."""
    lookahead: float = 0.3
    """ℓ: look-ahead distance of the obstacle barrier point [m] (0: the paper-literal position barrier)."""
    lookahead_gaps: bool = True
    """Next to a gap narrower than 4ℓ between two constraint circles the look-ahead term widens them by a quarter
    of the gap instead of ℓ (:func:`sldmpc_agents.barrier.lookahead_widening`), so that a gap one robot fits
    through is not closed to its look-ahead point (issue 26: ``clutter`` gates). False: ℓ everywhere."""
    lookahead_circle: Literal["full", "pass"] | None = None
    """How far the look-ahead term widens an obstacle's circles at most: ``"full"`` by ℓ (spec §3.4), ``"pass"``
    by √(r² + ℓ²) − r (r the constraint radius) where the obstacle's constraint circle touches no other's (walls
    and clusters keep ℓ), so that a robot passing alongside at the constraint, heading along its tangent, has its
    look-ahead point on the widened circle: the term still turns a robot heading at the obstacle, but no longer
    asks for ~0.25 m more clearance than the constraint when passing (on ``paper_real`` the online learner
    passed 0.93 m from the centre of an obstacle of constraint radius 0.575 m; DMPC 0.58 m). None (the default)
    is resolved by :meth:`resolved`: ``"pass"`` online, where the guard's predicted rollouts keep the constraint,
    ``"full"`` for an explicit policy acting without the guard."""
    delta: float = 0.05
    """Relaxation threshold δ of the log barrier (quadratic extension below it)."""
    guard: bool = True
    """Reject a sweep whose forward rollout violates a constraint (spec §4.7)."""
    costate_gradient: Literal["error_model", "prediction"] = "error_model"
    """∂x_i(τ+1)/∂u_i(τ) in the desired control (20): g_i(x_i(τ)) of eq. (25) as the spec says, or the exact
    derivative of the pose-based prediction (the ω column evaluated at x_i(τ+1))."""
    delay_compensation: bool = True
    """Advance delayed messages to the current step before computing e_i: the leader's position by the plan,
    in-neighbours' poses by dead reckoning at their received speed and heading (uses the message ages of the
    observation; nothing changes without delays)."""
    guard_backup: bool = True
    """When even u⁰ is predicted unsafe, let the flagged robots weaken their formation term, then brake
    (beyond the spec, which applies u⁰ regardless; False restores the spec's behaviour)."""
    init: Literal["lqr", "random"] = "lqr"
    """Initial actor/critic: the safe LQR actor and P critic (spec §4.6) or the paper-literal random weights."""
    init_noise: float = 0.02
    """Half-width of the uniform noise added to the LQR initialisation."""
    random_init_scale: float = 0.05
    """Half-width of the uniform random weights for ``init = "random"``."""
    terminal_scale: float = 1.0
    """Multiplier of P_i = DARE(A_ii, B_i, |N̄_i| Q, R)."""
    weight_cap: float = 0.0
    """Optional Frobenius cap on W_a (0: off)."""
    learn_L: bool = True
    """Update L̂ (False: ablation (a), a fixed potential-field gain)."""
    barrier_policy: bool = True
    """Keep the barrier structure in policy and critic (False: the shaped-cost ablation, L̂ = 0, no W² B)."""
    shaping: Literal["none", "ipf", "apf"] = "none"
    """Penalty moved into the stage cost when ``barrier_policy`` is False (spec §5.3)."""
    shaping_kappa: float = 100.0
    """κ of the shaped penalty."""
    learn: bool = True
    """Learn online; False deploys the current weights (one forward pass per robot per step)."""
    obstacle_features: bool = True
    """Give the actor the obstacle- and neighbour-relative features of :mod:`sldmpc_agents.features` (their
    weights start at zero, so u⁰ is unchanged)."""
    feature_range_obstacle: float = 2.0
    """How far beyond an obstacle's constraint radius its features start [m]."""
    feature_range_robot: float = 0.4
    """How far beyond the inter-robot constraint radius a neighbour's features start [m] (below the 1 m
    formation spacing, so they are silent in formation)."""
    trust_radius: float = 0.5
    """Descent learner: initial bound on the change of any input over the horizon per update [input units]."""
    trust_radius_max: float = 2.0
    """Descent learner: the trust radius grows after full steps up to this bound."""
    descent_iterations: int = 5
    """Descent learner: accepted descent steps per control step at most (the next starts from the last)."""
    quiet_steps: int = 5
    """Descent learner: after a step that found no update worth taking, skip learning for up to this many steps
    while the predicted horizon cost keeps falling (the guard's check still runs every step; 0: never skip)."""
    line_search_steps: int = 3
    """Descent learner: step halvings tried before an update is rejected."""
    descent_tolerance: float = 1e-4
    """Descent learner: skip the line search when the predicted decrease is below this fraction of J̄_N."""
    closed_loop_gradient: bool = True
    """Descent learner: differentiate through the policy's feedback on the formation errors (the gradient of
    the predicted cost with respect to the weights) rather than through an open-loop input sequence."""
    stage_features: bool = True
    """The actor's time-to-go features ρ·z inside the horizon (spec §4.2). False: the descent learner predicts
    with the stationary policy it applies (ρ = 1 at every stage), so J̄_N is the closed-loop cost of the next
    N steps under the current weights."""
    terminal_stop: bool = False
    """Descent learner's guard (and the shield): a predicted horizon is safe only if every robot could also
    brake to a stop at full deceleration from its last predicted state without violating an obstacle
    constraint — a terminal condition, since a safe horizon that ends at speed in front of an obstacle can
    have no safe continuation (with μ = 1 and without it, a robot was driven into the pocket between two
    overlapping obstacles). Off by default: measured only together with μ = 1 (README)."""
    robot_braking: float | None = None
    """κ of the speed-aware inter-robot barrier: the pair term is evaluated on d − κ c₊²/(2 a_max), c the pair's
    closing speed, so a robot closing fast on another feels the barrier (and brakes) at the distance braking
    needs rather than at the fixed activation radius (at 1.8 m/s the stopping distance exceeds the gap between
    activation and constraint radius); the partners then send their poses, not only their positions. 0: the
    paper's position barrier. The guard's margins stay on the real distance. None (the default) is resolved
    when the controller is built (:meth:`resolved`): 1 where the explicit policy acts without the online guard
    (the ``offline`` and ``shielded`` modes and offline training), 0 online, where the guard's predicted
    rollouts keep pairs apart and the term cost success on the mixed family (README, "Decisions")."""
    barrier_heading: Literal["error", "pose"] | None = None
    """The e_θ entry of ∇B in the policy's L̂∇B term: ``"pose"`` (−∂B/∂θ at the robot's position: only the
    look-ahead point turns) or ``"error"`` (the paper's ∂B/∂e_θ with e_xy held fixed, which also rotates the pose
    about the slot and so grows with the formation error: 2.3 m from its slot, it turned a frozen policy into an
    obstacle; 20 m from it, held up between two obstacles, it made the yaw rate chatter between its limits and
    the robot stayed there). The horizon cost and its adjoint are the same in both. None (the default) means
    ``"pose"`` in every mode (:meth:`resolved`), except with ``learner="paper"``, whose critic gradient (eq. 20)
    uses the same ∇_x B and needs the exact entry: ``"error"``. Policy files written before the field existed
    load ``"error"``."""
    guard_robot_buffer: float = 0.15
    """Descent learner and u⁰ reference: the guard requires predicted inter-robot margins s > this buffer
    rather than > 0 (0.15 ≈ 5 cm beyond r_c with the default radii), because the other robot's plan can
    change before the prediction comes true; obstacles do not move and keep s > 0."""
    plan_iterations: int = 10
    """Guard: descent iterations of the open-loop conflict plan tried when even u⁰ is predicted unsafe."""
    plan_barrier_weight: float = 50.0
    """Guard: barrier weight μ of the conflict plan's cost (large: the plan is about getting apart first)."""
    plan_speed_margin: float = 1.0
    """Guard: the conflict plan keeps each robot's predicted speed at most v_ref + margin (v_ref: its slot's
    reference speed). Descending on J̄_N with a large barrier weight otherwise gets apart by speeding up: a
    robot accelerated to 4 m/s (v_ref 0.9) to outrun a conflict and then could not stop for an obstacle."""
    plan_reverse_speed: float = 0.0
    """Guard: the conflict plan keeps each robot's predicted speed at least −this [m/s]: by default it brakes a
    robot to a stop but does not back it up. Backing out of a conflict in a cluster took a robot where it was not
    looking: on ``mixed`` seed 118 one was turned round and backed into the gap between two obstacles, and stayed
    there for 25 s (with 1.0, the previous bound)."""
    yield_yaw_rate: float = 1.0
    """Yaw rate [rad/s] of a robot that yields to a robot in front of it (it brakes and steps aside to pass)."""
    detour: bool = True
    """A robot stalled behind an obstacle shifts its own slot sideways until it has passed it
    (:mod:`sldmpc_agents.detour`): the policy's attractive and barrier terms otherwise balance there for good."""
    stall_speed: float = 0.1
    """Detour: a robot has stalled when its speed along its reference heading stays below this [m/s] for
    ``stall_time`` with an obstacle between it and its slot within the activation radius and its slot further
    away than ``stall_error``."""
    stall_time: float = 1.0
    """Detour: how long [s] a robot must stand before it is considered stalled."""
    stall_error: float = 0.3
    """Detour: the slot distance [m] (estimated from the robot's own error) below which standing is not a stall."""
    detour_clearance: float = 0.5
    """Detour: where the shifted lane passes the obstacle, as a fraction of the way from its constraint circle
    (0) to its activation circle (1)."""
    detour_reach: float = 4.0
    """Detour: a detouring robot's slot is drawn back to at most this many activation radii ahead of it (never
    nearer than the obstacle's far activation edge), so the shifted lane steers it round the obstacle."""
    preview_distance: float | None = None
    """Lane preview (:meth:`sldmpc_agents.detour.Detour.preview`): a robot whose lane runs into an obstacle less
    than this far [m] ahead of its slot shifts its slot sideways, ramped in over this distance (0: off). None
    (the default) is resolved when the controller is built (:meth:`resolved`): ``PREVIEW_DISTANCE`` (2.5 m)
    online, 0 where the explicit policy acts without the online guard (``offline``, ``shielded``, offline
    training): frozen, the barrier already pushes the robot wide of the obstacle and the shifted slot only adds to
    the detour (u⁰'s mean validation J_cl 186 against 177 on ``paper_sim``, 57 against 39 on ``paper_real``)."""
    preview_clearance: float = 0.15
    """Lane preview: the shifted lane passes this far [m] outside the obstacle's constraint circle."""
    route: bool = True
    """Routes round obstacle clusters (:mod:`sldmpc_agents.route`): a robot whose lane runs into a group of
    obstacles with no passable gap shifts its lane past the group's end, on a side it keeps until it is past.
    Runs where the lane preview does (``preview_distance`` > 0: online by default)."""
    route_range: float = 5.0
    """Route: the range [m] within which a robot senses obstacles (to their constraint circles; the env's default
    ``obstacle_sensing_radius``). It looks for blocking clusters up to ``preview_distance`` ahead of itself or its
    slot."""
    route_gap: float = 0.1
    """Route: two obstacles whose constraint circles are less than this far apart [m] (a physical gap below a
    robot's width plus both margins plus this) close the gap between them: one cluster."""
    route_clearance: float = 0.3
    """Route: the routed lane and the route's waypoints pass this far [m] outside the constraint circles."""
    route_max_shift: float = 4.0
    """Route: the largest lateral lane shift [m] a route may take; a side needing more is infeasible. 4 m covers
    the ends of walls and pockets across one or two lanes; round the far ends of a gate's wall (6-9 m beyond the
    formation) with 8 m the whole team made for the same corner and two robots collided there
    (``clutter`` seed 2)."""
    detour_timeout: float = 15.0
    """Detour: drop a shift after this long [s] even if the obstacle has not been passed."""
    neighbor_release: float | None = 1.0
    """A neighbour more than this far [m] behind its slot (along the robot's reference heading) pulls back on a
    robot's formation error as one this far behind (:mod:`sldmpc_agents.release`), so one robot held up behind
    an obstacle does not hold up everyone downstream of it. Online mode only (offline training and frozen
    deployment keep the paper's error). None: the paper's linear coupling."""
    learn_near_constraints: bool = True
    """Descent learner: only robots with an obstacle or robot within feature range (without features: an
    active barrier) somewhere on their predicted horizon learn; the others run u⁰ (their actor rows are
    restored). False (``sldmpc-everywhere``) learns everywhere: a lower closed-loop cost on the paper's
    scenario, but the learned correction slows a chain's settling into its slots (README, "Scenario
    families")."""
    reset_to_initial: bool = True
    """Descent learner: predict the horizon with u⁰ too at every step and restart from u⁰ when it is cheaper
    (one more rollout per step; keeps weights learned for earlier states from dragging the policy)."""
    offline_learning_rate: float = 3e-4
    """Offline training (:func:`sldmpc_agents.controller.train_offline`): Adam step size on the actor weights."""
    gain_step_scale: float = 0.2
    """Descent learner: relative step size of L̂ against the other actor weights (∇B is large and rare)."""

    def __post_init__(self) -> None:
        for name in ("mu", "scale_x", "delta", "plan_speed_margin"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SLDMPCConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("gamma_c", "gamma_a", "gamma_L", "q_c1", "q_c2", "tolerance", "lookahead", "init_noise",
                     "random_init_scale", "weight_cap", "shaping_kappa"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SLDMPCConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.delta < 1:
            raise ValueError(f"SLDMPCConfig.delta must be in (0, 1), got {self.delta!r}")
        if self.learner not in ("descent", "paper", "none"):
            raise ValueError(f"SLDMPCConfig.learner must be 'descent', 'paper' or 'none', got {self.learner!r}")
        for name in ("stall_speed", "stall_time", "stall_error", "detour_reach", "detour_timeout"):
            if not (isinstance(getattr(self, name), (int, float)) and getattr(self, name) > 0):
                raise ValueError(f"SLDMPCConfig.{name} must be a positive number, got {getattr(self, name)!r}")
        if self.neighbor_release is not None and not (isinstance(self.neighbor_release, (int, float))
                                                      and self.neighbor_release > 0):
            raise ValueError(f"SLDMPCConfig.neighbor_release must be a positive number or None, "
                             f"got {self.neighbor_release!r}")
        for name in ("route_range", "route_clearance", "route_max_shift"):
            if not (isinstance(getattr(self, name), (int, float)) and getattr(self, name) > 0):
                raise ValueError(f"SLDMPCConfig.{name} must be a positive number, got {getattr(self, name)!r}")
        if not (isinstance(self.route_gap, (int, float)) and self.route_gap >= 0):
            raise ValueError(f"SLDMPCConfig.route_gap must be a number >= 0 [m], got {self.route_gap!r}")
        for name in ("preview_distance", "preview_clearance"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and value >= 0):
                raise ValueError(f"SLDMPCConfig.{name} must be a number >= 0, got {value!r}")
        if not 0 <= self.detour_clearance <= 1:
            raise ValueError(f"SLDMPCConfig.detour_clearance must be in [0, 1], got {self.detour_clearance!r}")
        if self.robot_braking is not None and not (isinstance(self.robot_braking, (int, float))
                                                   and self.robot_braking >= 0):
            raise ValueError(f"SLDMPCConfig.robot_braking must be a number >= 0 or None, got {self.robot_braking!r}")
        if not self.plan_reverse_speed >= 0:
            raise ValueError(f"SLDMPCConfig.plan_reverse_speed must be >= 0, got {self.plan_reverse_speed!r}")
        if not 0 <= self.guard_robot_buffer < 1:
            raise ValueError(f"SLDMPCConfig.guard_robot_buffer must be in [0, 1), got {self.guard_robot_buffer!r}")
        for name in ("feature_range_obstacle", "feature_range_robot", "trust_radius", "trust_radius_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SLDMPCConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not self.gain_step_scale >= 0 or not self.descent_tolerance >= 0:
            raise ValueError("SLDMPCConfig.gain_step_scale and descent_tolerance must be >= 0")
        if self.quiet_steps < 0:
            raise ValueError(f"SLDMPCConfig.quiet_steps must be >= 0, got {self.quiet_steps!r}")
        if self.descent_iterations < 1:
            raise ValueError(f"SLDMPCConfig.descent_iterations must be >= 1, got {self.descent_iterations!r}")
        if self.line_search_steps < 1:
            raise ValueError(f"SLDMPCConfig.line_search_steps must be >= 1, got {self.line_search_steps!r}")
        if not self.barrier_policy and self.learner == "descent":
            raise ValueError("SLDMPCConfig.barrier_policy=False (the shaped-cost ablation) needs learner='paper'")
        if self.sweeps < 1:
            raise ValueError(f"SLDMPCConfig.sweeps must be >= 1, got {self.sweeps!r}")
        if self.init not in ("lqr", "random"):
            raise ValueError(f"SLDMPCConfig.init must be 'lqr' or 'random', got {self.init!r}")
        if self.lookahead_circle not in ("full", "pass", None):
            raise ValueError(f"SLDMPCConfig.lookahead_circle must be 'full' or 'pass', got {self.lookahead_circle!r}")
        if self.barrier_heading not in ("error", "pose", None):
            raise ValueError(f"SLDMPCConfig.barrier_heading must be 'error' or 'pose', got {self.barrier_heading!r}")
        if self.costate_gradient not in ("error_model", "prediction"):
            raise ValueError(f"SLDMPCConfig.costate_gradient must be 'error_model' or 'prediction', "
                             f"got {self.costate_gradient!r}")
        if self.shaping not in ("none", "ipf", "apf"):
            raise ValueError(f"SLDMPCConfig.shaping must be 'none', 'ipf' or 'apf', got {self.shaping!r}")
        if not self.terminal_scale > 0:
            raise ValueError(f"SLDMPCConfig.terminal_scale must be > 0, got {self.terminal_scale!r}")

    def resolved(self, mode: str) -> "SLDMPCConfig":
        """This config with the defaults that depend on the deployment mode filled in: for an explicit policy
        acting without the online guard (``offline``, ``shielded``, ``train``) ``robot_braking`` 1, online 0;
        ``barrier_heading`` ``"pose"`` in every mode (``"error"`` for ``learner="paper"``); ``preview_distance``
        ``PREVIEW_DISTANCE`` online, 0 otherwise; ``lookahead_circle`` ``"pass"`` online, ``"full"`` otherwise."""
        online = mode == "online"
        fill = {}
        if self.preview_distance is None:
            fill["preview_distance"] = PREVIEW_DISTANCE if online else 0.0
        if self.robot_braking is None:
            fill["robot_braking"] = 0.0 if online else 1.0
        if self.lookahead_circle is None:
            fill["lookahead_circle"] = "pass" if online else "full"
        if self.barrier_heading is None:
            # the paper learner's critic gradient (eq. 20) needs the exact ∂B/∂e_θ
            fill["barrier_heading"] = "error" if self.learner == "paper" else "pose"
        return replace(self, **fill) if fill else self

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data) -> "SLDMPCConfig":
        """The config of a dict of fields (as :meth:`to_dict` writes; missing fields take their defaults).

        Every value must have its field's JSON type: a bool for the switches, an integer (not a bool) for the
        counts, a finite number (not a bool) for the reals, a string for the choices.

        Raises:
            ValueError: ``data`` is not a dict, has a key that is not a field, a value of the wrong type, or a
                value ``__post_init__`` rejects (the message names the field).
        """
        if not isinstance(data, dict):
            raise ValueError(f"SLDMPCConfig fields must be a dict, got {type(data).__name__}")
        known = {f.name: f.default for f in fields(cls)}
        unknown = sorted(str(k) for k in data if k not in known)
        if unknown:
            raise ValueError(f"unknown SLDMPCConfig fields {', '.join(map(repr, unknown[:5]))}"
                             + (f" (and {len(unknown) - 5} more)" if len(unknown) > 5 else ""))
        values = {}
        for name, value in data.items():
            default = known[name]
            if value is None and name in _OPTIONAL:
                values[name] = value
                continue
            if isinstance(default, bool):
                ok, kind = isinstance(value, bool), "true or false"
            elif isinstance(default, int):
                ok, kind = isinstance(value, int) and not isinstance(value, bool), "an integer"
            elif isinstance(default, float) or name in _OPTIONAL_FLOATS:
                ok, kind = isinstance(value, (int, float)) and not isinstance(value, bool), "a finite number"
                if name in _OPTIONAL:
                    kind += " or null"
                try:
                    ok = ok and math.isfinite(value)
                except OverflowError:                   # an integer beyond the float range
                    ok = False
                value = float(value) if ok else value
            else:
                ok, kind = isinstance(value, str), "a string"
            if not ok:
                text = repr(value) if isinstance(value, (bool, int, float)) else type(value).__name__
                raise ValueError(f"SLDMPCConfig.{name} must be {kind}, got {text[:40]}")
            values[name] = value
        return cls(**values)
