"""CBF-QP safety filter on the local LQR nominal: a decentralised discrete-time control-barrier baseline.

Each robot i, independently and from its own observation only, takes the nominal input of
:class:`baselines.nominal.LQRController`, ``u_nom,i = sat(K_i e_i)`` (spec §2.1), and replaces it by the
input closest to it that satisfies a discrete-time CBF condition for every active obstacle and inter-robot
constraint t::

    u_i = argmin_u ||u - u_ref,i||²_W
          s.t.  h_t(q_i⁺(u); c_t⁺) >= (1 - γ_t) h_t(q_i; c_t)     (linearised at u_nom,i, see below)
                |u| <= u_max

``q_i⁺(u) = model.predict(q_i, u)`` is the published one-step prediction (the plant itself in the nominal
case), c_t the obstacle centre or the other robot's position, c_t⁺ where it is predicted after the step.
``u_ref = u_nom`` except for the turn preference below. W = ``input_weights``; γ_t = γ for obstacles and
``robot_responsibility · γ`` for robots.

**Barrier (h >= 0 is safe).** :mod:`formation_env.constraints` uses ``h_env = r² - ||π - c||² <= 0`` as
safe; this filter uses a *distance* barrier of the opposite sign (in metres, so that γ, tolerances and the
fallback's violation have a plain meaning), on a speed-dependent look-ahead point, the "whisker" tip::

    L(v) = ℓ + τ v                       (signed whisker length [m]; negative when reversing)
    π(q) = p + L(v) (cos θ, sin θ)       (whisker tip)
    h(q) = ||π(q) - c|| - (r + |L(v)|)

``r`` is the scenario's constraint radius (obstacle: ``obstacle_constraint_radii`` = r_o; robot:
``robot_constraint_radius`` = r_c). Every point x of the segment [p, π] is within |L| of π, so the triangle
inequality gives ``||x - c|| >= ||π - c|| - |L| >= r`` whenever ``h >= 0``: the robot *and* the path it
would coast along for τ seconds (plus ℓ) are outside the constraint disc, and ``h >= 0`` implies no
constraint violation. With ``τ = 0`` this is spec §3.1's look-ahead barrier (point ``p + ℓ e_θ``, radius
``r_o + ℓ``) in distance instead of squared form; ``ℓ = τ = 0`` is the plain position barrier.

**Why the speed term (relative degree).** Position depends on (a, ω) only through two integrators: under
Euler, ``p⁺ = p + Δt v e_θ`` does not depend on the input at all, so a one-step CBF on p has a zero input
gradient. The fixed look-ahead point (τ = 0) fixes this for ω only: ``π⁺ = p⁺ + ℓ e_{θ+Δtω}`` depends on ω
but not on a, and with an obstacle dead ahead even the ω-gradient vanishes by symmetry. With τ > 0 the tip
also depends on ``v⁺ = v + Δt a`` through ``L(v⁺)``, and ``∂h/∂v = τ (n·e_θ - sign L) `` (n the unit vector
from c to π) is <= 0 when moving forward: braking always helps unless the robot already points away. So
``h(q⁺(u))`` has a non-zero gradient w.r.t. both a and ω and the condition is an ordinary relative-degree-one
discrete CBF. π is the look-ahead point of the pose the robot reaches by coasting (u = 0) for τ seconds; for
τ = Δt the one-step condition on it is exactly a two-step condition on the fixed look-ahead point. Braking
alone can hold ``h`` head-on when ``2 τ a_max > v`` (τ = 0.3 s covers v < 1.8 m/s with a_max = 3). ℓ is
applied to obstacles only (spec §3.1: on robot pairs it would keep the barrier violated inside the 1 m
formation spacing); robots get the speed term alone (``robot_lookahead = 0``).

**Linearisation.** ``h(q⁺(u))`` is nonlinear in u (ω rotates e_θ). It is linearised at the nominal input,
``h⁺(u) ≈ h⁺(u_nom) + gᵀ(u - u_nom)`` with ``g = ∂h/∂q(q⁺) ∂q⁺/∂u`` (analytic), giving one linear row
``gᵀu >= b`` per constraint. The error is second order, ~ Δt² |L| Δω² / 2 (a few mm at Δt = 0.05 s);
``sqp_iterations > 1`` re-linearises at the previous solution and removes it. If u_nom already satisfies
every (exact) condition the filter returns u_nom unchanged, without a solver call.

**Inter-robot constraints.** The robots in the robot's own observation (``robot_world_positions()`` where
``robot_valid``) are discs of radius r_c. Their velocities are not observed, so by default they are
estimated by differencing their sensed positions over consecutive steps (nearest-slot matching, see
:meth:`CBFController.estimate_robot_velocities`) and predicted at constant velocity over the step
(``robot_motion = "constant_velocity"``); ``"static"`` ignores their motion. The robot covers the share
``ρ = robot_responsibility`` of each pair: it assumes the other moves by ``ρ Δt v̂_j`` and may use ``ρ γ``
of the decay. ``ρ = 1`` (default): each robot alone keeps the condition against the other's predicted
motion, and the other's own reaction only adds margin. ``ρ = 0.5`` with ``"static"`` is the standard
decentralised split (each robot takes half the decay, as for two robots sharing one symmetric barrier);
here the two robots' whisker barriers are different functions, so the split holds only to first order
in L, and it performed worse in closed loop. None of this is a guarantee against non-cooperating robots.

**Activation.** Obstacle o is included when ``||π - o|| < ρ_o + |L|`` (spec §3.1's look-ahead activation
radius ``ρ_o + ℓ`` at τ = 0). Robot j is included when ``||p_i - p_j|| < ρ_c`` (0.9 m, below the 1 m
formation spacing, so formation neighbours do not brake each other) or when, at the current closing speed,
it would reach r_c within ``robot_activation_time`` (a fast approach is seen early enough to brake).

**Turn preference.** Head-on, ``∂h/∂ω = 0``: the QP would only brake and the robot would stop in front of
the obstacle (the classic CBF deadlock; it happens in paper_sim, where the obstacles sit on the lanes).
While an active obstacle lies ahead (``(o - p)·e_θ > 0``) within ``r + |L|`` of the heading line, the
reference yaw rate is ``ω_ref = σ_i max(σ_i ω_nom, β)`` (turn the preferred way at least at rate β) with
``σ_i = model.turn_preference[i]`` and ``β = turn_bias``; an additive bias is not enough, since the nominal
turning back toward its lane can cancel it and park the robot in front of the obstacle. It matters only when
the filter intervenes (u_nom violates a condition).

**Solver and fallback.** One OSQP instance per robot, set up once with a fixed sparsity (input bounds plus
one row per possible constraint; inactive rows keep zero-valued entries with ``l = -inf``); each step only
``q``, ``Ax``, ``l`` and ``u`` are updated. Rows are normalised to unit gradient norm. If the QP is
infeasible (OSQP certifies it, or a violated row has no input authority), a second instance solves the
least-violating problem ``min ||u - u_ref||²_W + ρ_v Σ_t s_t²`` s.t. ``g_tᵀu + s_t >= b_t``, ``s_t >= 0``,
bounds, with one slack per row in metres of barrier (ρ_v = ``violation_penalty``), so a row the robot can
hardly influence does not excuse violating the others. (A quadratic slack penalty rather than an exact L1
one: OSQP does not converge on the L1 version with the large weights it needs.) If that fails too, the robot brakes toward standstill and
turns to raise its most critical barrier. Every fallback counts in ``stats()["infeasible"]``. Solvers and
the velocity memory are rebuilt in :meth:`CBFController.reset`, so episodes are bitwise reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from formation_env.evaluation import observation_array

__all__ = ["CBFConfig", "CBFController", "ConstraintRows", "whisker_barrier"]

# Numerical floor below which a normalised row has no input authority.
_TINY = 1e-12


@dataclass(frozen=True)
class CBFConfig:
    """Settings of the CBF-QP filter (radii and activation radii come from the scenario, spec §3.1).

    γ is a rate per step, so the same γ decays twice as fast per second at Δt = 0.05 s as at 0.1 s.
    """

    gamma: float = 0.1
    """Discrete CBF rate γ in (0, 1]: h may shrink by at most the fraction γ per step."""
    lookahead: float = 0.3
    """ℓ [m]: fixed whisker length for obstacle constraints (spec §3.1)."""
    lookahead_time: float = 0.3
    """τ [s]: speed-dependent whisker length ``τ v``; gives the constraint an a-gradient."""
    robot_lookahead: float = 0.0
    """ℓ for inter-robot constraints [m] (spec §3.1: look-ahead on obstacles only)."""
    robot_lookahead_time: float = 0.3
    """τ for inter-robot constraints [s]."""
    robot_motion: str = "constant_velocity"
    """How sensed robots move during the step: "constant_velocity" (estimated from consecutive
    observations) or "static"."""
    robot_speed_gate: float = 5.0
    """Largest speed [m/s] for matching a sensed robot to the previous step's (gate = this · Δt)."""
    robot_activation_radius: float | None = None
    """Include sensed robots closer than this [m] (None: the scenario's rho_c)."""
    robot_activation_time: float = 0.3
    """Also include sensed robots that would reach r_c within this time at the current closing speed [s]
    (0: distance only)."""
    robot_responsibility: float = 1.0
    """ρ in (0, 1]: share of an inter-robot condition a robot covers: ρ of the other's predicted motion
    and ρ γ of the decay (1: all of it; 0.5 with ``robot_motion="static"``: the standard half split)."""
    avoid_robots: bool = True
    """Include inter-robot constraints (False: obstacles only)."""
    input_weights: tuple[float, float] = (1.0, 1.0)
    """W = diag(w_a, w_ω) of the QP objective ``||u - u_ref||²_W``."""
    turn_bias: float = 1.0
    """β [rad/s]: least yaw rate toward ``model.turn_preference`` while an active obstacle lies ahead."""
    sqp_iterations: int = 1
    """Linearisations per step: 1 = at u_nom only; k > 1 re-linearises at the previous solution."""
    violation_penalty: float = 1e6
    """ρ_v of the least-violating fallback QP [1/m²]: a 1 cm violation costs as much as |u - u_ref| = 10."""
    eps: float = 1e-9
    """OSQP absolute and relative tolerance."""
    max_iter: int = 20000
    """OSQP iteration limit per solve."""

    def __post_init__(self) -> None:
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"CBFConfig.gamma must be in (0, 1], got {self.gamma!r}")
        for name in ("lookahead", "lookahead_time", "robot_lookahead", "robot_lookahead_time", "turn_bias"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"CBFConfig.{name} must be finite and >= 0, got {getattr(self, name)!r}")
        if not 0.0 < self.robot_responsibility <= 1.0:
            raise ValueError(f"CBFConfig.robot_responsibility must be in (0, 1], got {self.robot_responsibility!r}")
        if len(self.input_weights) != 2 or min(self.input_weights) <= 0:
            raise ValueError(f"CBFConfig.input_weights must be two positive weights, got {self.input_weights!r}")
        if self.robot_activation_radius is not None and not self.robot_activation_radius > 0:
            raise ValueError(f"CBFConfig.robot_activation_radius must be > 0 or None, "
                             f"got {self.robot_activation_radius!r}")
        if not np.isfinite(self.robot_activation_time) or self.robot_activation_time < 0:
            raise ValueError(f"CBFConfig.robot_activation_time must be finite and >= 0, "
                             f"got {self.robot_activation_time!r}")
        if self.robot_motion not in ("constant_velocity", "static"):
            raise ValueError(f"CBFConfig.robot_motion must be 'constant_velocity' or 'static', "
                             f"got {self.robot_motion!r}")
        if not self.robot_speed_gate > 0:
            raise ValueError(f"CBFConfig.robot_speed_gate must be > 0, got {self.robot_speed_gate!r}")
        if self.sqp_iterations < 1:
            raise ValueError(f"CBFConfig.sqp_iterations must be >= 1, got {self.sqp_iterations!r}")
        if self.violation_penalty <= 0:
            raise ValueError(f"CBFConfig.violation_penalty must be > 0, got {self.violation_penalty!r}")
        if not 0.0 < self.eps < 1e-2:
            raise ValueError(f"CBFConfig.eps must be in (0, 1e-2), got {self.eps!r}")
        if self.max_iter < 1:
            raise ValueError(f"CBFConfig.max_iter must be >= 1, got {self.max_iter!r}")


def whisker_barrier(q: np.ndarray, centers: np.ndarray, radii: np.ndarray, lookahead: np.ndarray,
                    lookahead_time: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Distance barrier on the speed-dependent look-ahead point (module docstring), h >= 0 safe.

    Args:
        q: (M, 4) poses (px, py, θ, v) [m, m, rad, m/s].
        centers: (M, K, 2) disc centres per robot [m].
        radii: (M, K) or (K,) constraint radii r [m].
        lookahead: (K,) fixed whisker length ℓ per constraint [m].
        lookahead_time: (K,) or scalar τ per constraint [s].

    Returns:
        h (M, K) = ||π - c|| - r - |L| [m] with L = ℓ + τ v, and dh/dq (M, K, 4) (at L = 0 the
        one-sided derivative for L > 0).
    """
    c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
    head = np.stack((c, s), -1)[:, None, :]                           # (M, 1, 2)
    perp = np.stack((-s, c), -1)[:, None, :]
    tau = np.broadcast_to(np.asarray(lookahead_time, float), np.shape(lookahead))[None, :]
    length = np.asarray(lookahead, float)[None, :] + tau * q[:, 3:4]     # signed L, (M, K)
    sign = np.where(length >= 0, 1.0, -1.0)
    diff = q[:, None, :2] + length[..., None] * head - centers         # π - c, (M, K, 2)
    dist = np.sqrt(np.einsum("mkc,mkc->mk", diff, diff))
    n = diff / np.maximum(dist, _TINY)[..., None]
    h = dist - radii - sign * length
    grad = np.empty(h.shape + (4,))
    grad[..., :2] = n
    grad[..., 2] = length * np.einsum("mkc,mkc->mk", n, np.broadcast_to(perp, n.shape))
    grad[..., 3] = tau * (np.einsum("mkc,mkc->mk", n, np.broadcast_to(head, n.shape)) - sign)
    return h, grad


@dataclass(frozen=True)
class ConstraintRows:
    """The linearised CBF conditions of all robots at one step (row t of robot i: ``g[i,t]·u >= b[i,t]``).

    Slots 0..K-1 are the obstacles of ``model.constraints``; slots K..K+Kr-1 the sensed robots.

    Attributes:
        h: (M, T) barrier now [m]. h_next: (M, T) barrier after the step with the linearisation input.
        g: (M, T, 2) gradient of h_next w.r.t. (a, ω) [m / (m/s²), m / (rad/s)].
        b: (M, T) right-hand side ``(1 - γ_t) h - h_next + g·u_lin`` [m].
        decay: (M, T) the factor 1 - γ_t.
        active: (M, T) constraint included (activation rule in the module docstring).
        u_lin: (M, 2) input the rows are linearised at.
    """

    h: np.ndarray
    h_next: np.ndarray
    g: np.ndarray
    b: np.ndarray
    decay: np.ndarray
    active: np.ndarray
    u_lin: np.ndarray


class CBFController:
    """Decentralised CBF-QP safety filter around the local LQR nominal (see the module docstring).

    Uses only each robot's own observation (measured pose, error, sensed robots) and ``env.model``
    (gains, Δt, prediction integrator, limits, obstacle data, turn preference).

    Args:
        model: the published :class:`formation_env.FormationModel`.
        config: :class:`CBFConfig`.
    """

    name = "cbf"

    def __init__(self, model, config: CBFConfig = CBFConfig()) -> None:
        if model.prediction_integrator not in ("euler", "semi_implicit"):
            raise ValueError(f"CBFController needs an 'euler' or 'semi_implicit' prediction model, got "
                             f"{model.prediction_integrator!r}")
        self.model = model
        self.config = config
        self.agents = list(model.agents)
        _, self.gains = model.lqr()                                    # (M, 2, 4), u = K e
        cons = model.constraints
        self._num_obs = cons.num_obstacles
        self._num_rob = model.observation.max_robots if (config.avoid_robots and model.num_robots > 1) else 0
        nt = self._num_obs + self._num_rob
        self._ell = np.concatenate((np.full(self._num_obs, config.lookahead),
                                    np.full(self._num_rob, config.robot_lookahead)))
        self._tau = np.concatenate((np.full(self._num_obs, config.lookahead_time),
                                    np.full(self._num_rob, config.robot_lookahead_time)))
        self._radius = np.concatenate((cons.obstacle_constraint_radii, np.full(self._num_rob,
                                                                               cons.robot_constraint_radius)))
        # activation: obstacles on the whisker tip (rho_o + |L|), robots on the position (rho_c)
        self._act_radius = np.concatenate((cons.obstacle_activation_radii,
                                           np.full(self._num_rob, cons.robot_activation_radius
                                                   if config.robot_activation_radius is None
                                                   else config.robot_activation_radius)))
        gamma = np.concatenate((np.full(self._num_obs, config.gamma),
                                np.full(self._num_rob, config.gamma * config.robot_responsibility)))
        self._decay = 1.0 - gamma
        self._w = np.asarray(config.input_weights, float)
        self._num_rows = nt
        self._solvers: list[osqp.OSQP] = []
        self._soft: list[osqp.OSQP] = []
        self.reset()

    @classmethod
    def from_env(cls, env, config: CBFConfig = CBFConfig()) -> "CBFController":
        """Build from an env's public model."""
        return cls(env.model, config)

    # ------------------------------------------------------------------ protocol
    def reset(self, seed: int | None = None) -> None:
        """Clear the statistics and rebuild the solvers (no randomness is used; ``seed`` is ignored)."""
        self._stats = {"robot_steps": 0, "qps": 0, "active_constraints": 0, "max_active": 0, "infeasible": 0,
                       "interventions": 0, "solver_failures": 0}
        self._prev_robots: tuple[np.ndarray, np.ndarray] | None = None
        m = self.model.num_robots
        self._solvers = [self._make_solver(soft=False) for _ in range(m)] if self._num_rows else []
        self._soft = [self._make_solver(soft=True) for _ in range(m)] if self._num_rows else []

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Per-agent observations -> per-agent filtered actions (a, ω), shape (2,) each."""
        return dict(zip(self.agents, self.act_arrays(observations)))

    def act_arrays(self, observations: np.ndarray) -> np.ndarray:
        """(M, D) observations -> (M, 2) filtered inputs (the batched form of :meth:`act`)."""
        obs = self.model.observation.unpack(observation_array(observations, self.model))
        u_nom = self.nominal(obs.error, obs.reference[:, 5:3:-1] if self.model.reference_mode == "slot" else None)
        pos, ok = obs.robot_world_positions(), obs.robot_valid > 0.5
        vel = self.estimate_robot_velocities(pos, ok)
        u, _ = self.filter(obs.pose, u_nom, pos, ok, vel)
        return u

    def stats(self) -> dict[str, int]:
        """Counters since :meth:`reset`.

        ``robot_steps``: filter calls x robots; ``qps``: QPs posed (robot-steps whose nominal input violated
        an active condition; when the turn-biased reference already satisfies the rows it is the minimiser
        and OSQP is not called); ``active_constraints``: active constraints summed over robot-steps;
        ``max_active``: most active constraints of one robot in one step; ``infeasible``: QPs that needed
        the fallback; ``interventions``: robot-steps with ``||u - u_nom|| > 1e-6``; ``solver_failures``:
        OSQP returned neither a solution nor an infeasibility certificate.
        """
        return dict(self._stats)

    # ------------------------------------------------------------------ pieces (public for tests)
    def estimate_robot_velocities(self, positions: np.ndarray, valid: np.ndarray) -> np.ndarray | None:
        """Velocities of the sensed robots by differencing their positions over one step.

        Sensed slots carry no identity (they are sorted by distance), so each current slot is matched to
        the nearest slot of the previous step if that one is closer than ``robot_speed_gate · Δt``;
        unmatched robots (new in range) get zero velocity. No smoothing: with measurement noise σ_p the
        estimate has noise ~ √2 σ_p / Δt. Stateful: call once per step; :meth:`reset` clears the memory.

        Args:
            positions: (M, Kr, 2) sensed robots' world positions [m].
            valid: (M, Kr) bool.

        Returns:
            (M, Kr, 2) velocity estimates [m/s] (None with ``robot_motion = "static"``).
        """
        if self.config.robot_motion == "static":
            return None
        pos = np.asarray(positions, float)
        ok = np.asarray(valid, bool)
        vel = np.zeros_like(pos)
        prev = self._prev_robots
        if prev is not None and pos.shape[1]:
            p_pos, p_ok = prev
            d = np.linalg.norm(pos[:, :, None, :] - p_pos[:, None, :, :], axis=-1)   # (M, Kr, Kr)
            d = np.where(p_ok[:, None, :], d, np.inf)
            j = np.argmin(d, axis=2)
            dmin = np.take_along_axis(d, j[..., None], axis=2)[..., 0]
            matched = ok & (dmin < self.config.robot_speed_gate * self.model.dt)
            disp = pos - np.take_along_axis(p_pos, j[..., None], axis=1)
            vel = np.where(matched[..., None], disp / self.model.dt, 0.0)
        self._prev_robots = (pos.copy(), ok.copy())
        return vel

    def nominal(self, e: np.ndarray, feedforward: np.ndarray | None = None) -> np.ndarray:
        """u_nom = sat(K_i e_i [+ u*_i]): (M, 4) errors -> (M, 2) inputs (same as :class:`LQRController`;
        ``feedforward`` (M, 2) is the slot input u*_i under ``formation.reference = "slot"``)."""
        u = np.einsum("mij,mj->mi", self.gains, e)
        return self.model.saturate(u if feedforward is None else u + feedforward)

    def constraint_rows(self, q: np.ndarray, u_lin: np.ndarray, robot_positions: np.ndarray | None = None,
                        robot_valid: np.ndarray | None = None, robot_velocities: np.ndarray | None = None
                        ) -> ConstraintRows:
        """Linearise every CBF condition of every robot at ``u_lin``.

        Args:
            q: (M, 4) measured poses.
            u_lin: (M, 2) inputs to linearise at (within the bounds).
            robot_positions: (M, Kr, 2) sensed robots' world positions [m] (None: no robots).
            robot_valid: (M, Kr) 1 where the slot holds a sensed robot.
            robot_velocities: (M, Kr, 2) their velocities [m/s]: the centre moves by Δt·v in the step
                (None: static).

        Returns:
            The :class:`ConstraintRows`.
        """
        q = np.asarray(q, float)
        m = q.shape[0]
        obs_c = np.broadcast_to(self.model.constraints.obstacle_centers[None], (m, self._num_obs, 2))
        if self._num_rob:
            if robot_positions is None:
                rob_c = np.zeros((m, self._num_rob, 2))
                rob_ok = np.zeros((m, self._num_rob), bool)
            else:
                rob_c = np.asarray(robot_positions, float)[:, :self._num_rob]
                rob_ok = np.asarray(robot_valid)[:, :self._num_rob] > 0.5
        else:
            rob_c, rob_ok = np.zeros((m, 0, 2)), np.zeros((m, 0), bool)
        centers = np.concatenate((obs_c, rob_c), axis=1)
        centers_next = centers
        if self._num_rob and robot_velocities is not None:
            # the robot covers its share rho of the pair: rho of the other's motion and rho of the decay
            share = self.config.robot_responsibility
            step = share * self.model.dt * np.asarray(robot_velocities, float)[:, :self._num_rob]
            centers_next = np.concatenate((obs_c, rob_c + step), axis=1)
        tau = self._tau
        h, _ = whisker_barrier(q, centers, self._radius, self._ell, tau)
        # activation: obstacles on the whisker tip (||π - o|| = h + r + |L|), robots on the position
        length = np.abs(self._ell[None, :] + tau[None, :] * q[:, 3:4])
        tip_dist = h + self._radius + length
        pos_dist = np.hypot(*(q[:, None, :2] - centers).transpose(2, 0, 1))
        k = self._num_obs
        near = pos_dist[:, k:] < self._act_radius[None, k:]
        if self._num_rob and self.config.robot_activation_time > 0:
            # also robots that would reach r_c within the activation time at the current closing speed
            rel_v = (q[:, 3:4] * np.stack((np.cos(q[:, 2]), np.sin(q[:, 2])), -1))[:, None, :]
            if robot_velocities is not None:
                rel_v = rel_v - np.asarray(robot_velocities, float)[:, :self._num_rob]
            towards = (centers[:, k:] - q[:, None, :2]) / np.maximum(pos_dist[:, k:], _TINY)[..., None]
            closing = np.einsum("mkc,mkc->mk", rel_v, towards)
            near |= pos_dist[:, k:] - self._radius[None, k:] < self.config.robot_activation_time * closing
        active = np.concatenate((tip_dist[:, :k] < self._act_radius[None, :k] + length[:, :k], rob_ok & near),
                                axis=1)
        q_next = self.model.predict(q, u_lin)
        h_next, grad_next = whisker_barrier(q_next, centers_next, self._radius, self._ell, tau)
        g = np.einsum("mtq,mqu->mtu", grad_next, self._input_jacobian(q, u_lin))
        decay = np.broadcast_to(self._decay[None], h.shape)
        b = decay * h - h_next + np.einsum("mtu,mu->mt", g, u_lin)
        return ConstraintRows(h=h, h_next=h_next, g=g, b=b, decay=decay, active=active, u_lin=u_lin)

    def reference_input(self, q: np.ndarray, u_nom: np.ndarray, rows: ConstraintRows) -> np.ndarray:
        """u_ref (M, 2): u_nom, with ω turned toward σ_i at rate >= β where an active obstacle lies ahead."""
        u_ref = np.array(u_nom, float)
        beta = self.config.turn_bias
        if beta == 0.0 or self._num_obs == 0:
            return u_ref
        k = self._num_obs
        rel = self.model.constraints.obstacle_centers[None] - q[:, None, :2]          # (M, K, 2)
        c, s = np.cos(q[:, 2])[:, None], np.sin(q[:, 2])[:, None]
        ahead = c * rel[..., 0] + s * rel[..., 1]
        lateral = -s * rel[..., 0] + c * rel[..., 1]
        length = np.abs(self._ell[None, :k] + self._tau[None, :k] * q[:, 3:4])
        in_lane = rows.active[:, :k] & (ahead > 0) & (np.abs(lateral) < self._radius[None, :k] + length)
        sigma = self.model.turn_preference
        # turn the preferred way at least at rate beta; an additive bias could be cancelled by the nominal
        # turning back toward the lane, which leaves the robot parked in front of the obstacle
        turned = sigma * np.maximum(sigma * u_ref[:, 1], beta)
        u_ref[:, 1] = np.where(in_lane.any(axis=1), turned, u_ref[:, 1])
        return self.model.saturate(u_ref)

    def filter(self, q: np.ndarray, u_nom: np.ndarray, robot_positions: np.ndarray | None = None,
               robot_valid: np.ndarray | None = None, robot_velocities: np.ndarray | None = None
               ) -> tuple[np.ndarray, ConstraintRows]:
        """The safety filter for all robots: (M, 4) poses and (M, 2) nominal inputs -> (M, 2) safe inputs.

        The sensed robots are given as in :meth:`constraint_rows`. Robots without a violated active
        condition get ``u_nom`` unchanged (saturated). Also returns the rows of the last linearisation (for
        diagnostics and tests).
        """
        q = np.asarray(q, float)
        m = self.model.num_robots
        if q.shape != (m, 4):
            raise ValueError(f"filter: q must have shape ({m}, 4) (one pose per robot), got {q.shape}")
        u_nom = np.asarray(u_nom, float)
        if u_nom.shape != (m, 2):
            raise ValueError(f"filter: u_nom must have shape ({m}, 2), got {u_nom.shape}")
        u_nom = self.model.saturate(u_nom)
        u = u_nom.copy()
        rows = self.constraint_rows(q, u_nom, robot_positions, robot_valid, robot_velocities)
        n_act = rows.active.sum(axis=1)
        st = self._stats
        st["robot_steps"] += m
        st["active_constraints"] += int(n_act.sum())
        st["max_active"] = max(st["max_active"], int(n_act.max(initial=0)))
        u_ref = self.reference_input(q, u_nom, rows)
        # The nominal input is kept exactly when it meets every active condition (exact, not linearised)
        todo = np.flatnonzero(np.any(rows.active & (rows.h_next < rows.decay * rows.h), axis=1))
        for it in range(self.config.sqp_iterations):
            for i in todo:  # one small QP per robot: the only Python loop over agents
                u[i] = self._solve(i, q[i], rows, u_ref[i], count=it == 0)
            if it + 1 < self.config.sqp_iterations and len(todo):
                rows = self.constraint_rows(q, u, robot_positions, robot_valid, robot_velocities)
        st["interventions"] += int(np.sum(np.linalg.norm(u - u_nom, axis=1) > 1e-6))
        return u, rows

    # ------------------------------------------------------------------ solver
    def _input_jacobian(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """∂q⁺/∂u (M, 4, 2) of ``model.predict`` (Euler or semi-implicit, with the optional speed clip)."""
        dt = self.model.dt
        m = q.shape[0]
        jac = np.zeros((m, 4, 2))
        jac[:, 2, 1] = dt
        dv = np.full(m, dt)
        lo, hi = self.model.speed_limits
        v_next = q[:, 3] + dt * u[:, 0]
        if lo is not None:
            dv = np.where(v_next < lo, 0.0, dv)
        if hi is not None:
            dv = np.where(v_next > hi, 0.0, dv)
        jac[:, 3, 0] = dv
        if self.model.prediction_integrator == "semi_implicit":  # p⁺ uses v⁺, so a moves p directly
            jac[:, 0, 0] = dt * dt * np.cos(q[:, 2])
            jac[:, 1, 0] = dt * dt * np.sin(q[:, 2])
        return jac

    def _make_solver(self, soft: bool) -> osqp.OSQP:
        """OSQP instance with a fixed sparsity, set up once; later steps only update values.

        Hard QP: variables (a, ω); rows = the two input bounds, then one row per constraint slot
        ``ĝ·u >= b̂`` (unit-normalised). Soft QP: variables (a, ω, s_1..s_T); rows = input bounds,
        ``s_t >= 0``, then ``g_t·u + s_t >= b_t`` in metres of barrier, cost ``||u - u_ref||²_W + ρ_v Σ s_t²``.
        Inactive slots keep their (zero-valued) entries with ``l = -inf``.
        """
        nt, w = self._num_rows, self._w
        n = 2 + nt if soft else 2
        first = n  # first constraint row
        cols = [np.concatenate(([j], first + np.arange(nt))) for j in range(2)]
        if soft:
            cols += [np.array([2 + t, first + t]) for t in range(nt)]
        indptr = np.concatenate(([0], np.cumsum([len(c) for c in cols])))
        indices = np.concatenate(cols)
        # explicit ones: scipy keeps every listed entry, so the pattern survives zero-valued updates
        a_mat = sp.csc_matrix((np.ones(len(indices)), indices, indptr), shape=(n + nt, n))
        p_diag = np.concatenate((2.0 * w, np.full(n - 2, 2.0 * self.config.violation_penalty)))
        p_mat = sp.csc_matrix((p_diag, np.arange(n), np.arange(n + 1)), shape=(n, n))
        lo, hi = self._bounds(soft, np.full(nt, -np.inf))
        solver = osqp.OSQP()
        solver.setup(p_mat, np.zeros(n), a_mat, lo, hi, verbose=False, polishing=True, warm_starting=False,
                     eps_abs=self.config.eps, eps_rel=self.config.eps, max_iter=self.config.max_iter)
        return solver

    def _bounds(self, soft: bool, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nt = self._num_rows
        extra = nt if soft else 0
        lo = np.concatenate((-self.model.u_max, np.zeros(extra), b))
        hi = np.concatenate((self.model.u_max, np.full(extra, np.inf), np.full(nt, np.inf)))
        return lo, hi

    def _solve(self, i: int, q_i: np.ndarray, rows: ConstraintRows, u_ref: np.ndarray, count: bool) -> np.ndarray:
        """Solve robot i's QP (fallbacks included) and return its input (2,)."""
        st = self._stats
        if count:
            st["qps"] += 1
        act = rows.active[i]
        g = np.where(act[:, None], rows.g[i], 0.0)
        b = np.where(act, rows.b[i], -np.inf)
        norm = np.linalg.norm(g, axis=1)
        ok = norm > _TINY
        # rows without input authority: harmless if already satisfied, otherwise the QP is infeasible
        hopeless = bool(np.any(act & ~ok & (b > 0)))
        g_n = np.where(ok[:, None], g / np.where(ok, norm, 1.0)[:, None], 0.0)
        b_n = np.where(ok, b / np.where(ok, norm, 1.0), -np.inf)
        box = self.model.u_max
        finite = np.isfinite(b_n)
        if not hopeless and np.all(g_n[finite] @ u_ref >= b_n[finite]):
            return u_ref.copy()  # the turn-biased reference is feasible: it is the minimiser
        if not hopeless:
            x, status = self._run(self._solvers[i], g_n, b_n, -2.0 * self._w * u_ref, soft=False)
            if status == "solved":
                return np.clip(x[:2], -box, box)
            if status != "infeasible":
                st["solver_failures"] += 1
        if count:
            st["infeasible"] += 1
        q_soft = np.concatenate((-2.0 * self._w * u_ref, np.zeros(self._num_rows)))
        x, status = self._run(self._soft[i], g, b, q_soft, soft=True)
        if status == "solved":
            return np.clip(x[:2], -box, box)
        st["solver_failures"] += 1
        return self._brake_and_turn(i, q_i, rows)

    def _run(self, solver: osqp.OSQP, g: np.ndarray, b: np.ndarray, q: np.ndarray, soft: bool
             ) -> tuple[np.ndarray | None, str]:
        """Update the values of a prepared solver, solve, and classify the result."""
        nt = self._num_rows
        parts = [np.concatenate(([1.0], g[:, 0])), np.concatenate(([1.0], g[:, 1]))]
        if soft:
            parts.append(np.ones(2 * nt))  # s_t: its bound row and its constraint row (interleaved by column)
        lo, hi = self._bounds(soft, b)
        solver.update(q=q, Ax=np.concatenate(parts), l=lo, u=hi)
        res = solver.solve(raise_error=False)
        status = res.info.status_val
        if status in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE):
            return (np.array(res.x), "solved") if np.all(np.isfinite(res.x)) else (None, "failed")
        if status in (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            return None, "infeasible"
        return None, "failed"

    def _brake_and_turn(self, i: int, q_i: np.ndarray, rows: ConstraintRows) -> np.ndarray:
        """Last resort: brake toward standstill at full rate and turn so as to raise the most critical h."""
        a_max, om_max = self.model.u_max
        slack = np.where(rows.active[i], rows.h_next[i] - rows.decay[i] * rows.h[i], np.inf)
        t = int(np.argmin(slack))
        turn = np.sign(rows.g[i, t, 1]) or self.model.turn_preference[i]
        # stop, do not reverse: reversing flips the whisker to the rear and loses the a-gradient
        return np.array([-np.clip(q_i[3] / self.model.dt, -a_max, a_max), turn * om_max])
