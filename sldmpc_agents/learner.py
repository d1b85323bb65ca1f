"""The local barrier-based actor-critic learners of all robots, executed in one vectorised pass.

Row i of every weight array belongs to robot i and is read and written only by robot i's computation;
everything robot i uses about others arrives through :class:`sldmpc_agents.network.Network`
(in-neighbours' predicted poses and errors, collision partners' predicted positions, costates from the
robots that listen to it). Neighbourhoods are padded to the largest in-degree H with zeros, which leaves
every feature, gradient and update of a smaller neighbourhood unchanged (zero features get zero updates).

Per robot i (spec §4.2-4.5), with z = x_Ni / s_x and ρ = (k + N − τ)/N:

* actor (eq. 19):   u_i = sat(W_aᵀ [tanh z ; ρ tanh z] + L̂ ∇B_i)
* critic (eq. 14):  Ĵ_i = zᵀ (Ω⁰ + ρ Ω¹) z + W² B_i   (Ω the symmetric form of the monomial weights)
* desired value (16), desired control (20) summed over N̄_i, NLMS updates (18), (21).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .barrier import BarrierValues, barrier_arrays, lookahead_widening, shaped_penalty, stage_buffers, values_from
from .config import SLDMPCConfig
from .features import NUM_FEATURES
from .kernels import barrier as kbar
from .kernels import prediction as kpred
from .kernels import rollout as kroll
from .kernels.deploy import deploy_step
from .kernels.policy_net import NUM_INPUTS
from .kernels.sensing import near_obstacles
from .network import Network

__all__ = ["Rollout", "Weights", "TeamLearner", "StepContext"]

_NONE3 = np.zeros((1, 1, 2))
_NONE1 = np.zeros(1)
_NONE1B = np.zeros(1, dtype=np.bool_)


@dataclass
class Weights:
    """Stacked per-robot weights (axis 0 = robot).

    Attributes:
        actor: (M, 2n, 2) W_a. gain: (M, 2, 4) L̂. omega0, omega1: (M, n, n) symmetric critic matrices.
        barrier_weight: (M,) W²_c.
    """

    actor: np.ndarray
    gain: np.ndarray
    omega0: np.ndarray
    omega1: np.ndarray
    barrier_weight: np.ndarray
    obstacle: np.ndarray | None = None
    """(M, F, 2) W_o on the relative features of :mod:`sldmpc_agents.features` (None: zeros, filled in by the
    learner; policy files written before these features existed have none)."""

    def copy(self) -> "Weights":
        return Weights(self.actor.copy(), self.gain.copy(), self.omega0.copy(), self.omega1.copy(),
                       self.barrier_weight.copy(), None if self.obstacle is None else self.obstacle.copy())

    def restore_rows(self, other: "Weights", rows: np.ndarray | slice = slice(None), actor_only: bool = False) -> None:
        self.actor[rows] = other.actor[rows]
        self.gain[rows] = other.gain[rows]
        if self.obstacle is not None and other.obstacle is not None:
            self.obstacle[rows] = other.obstacle[rows]
        if not actor_only:
            self.omega0[rows] = other.omega0[rows]
            self.omega1[rows] = other.omega1[rows]
            self.barrier_weight[rows] = other.barrier_weight[rows]

    def toward(self, other: "Weights", alpha: float) -> "Weights":
        """The actor weights a fraction ``alpha`` of the way from these to ``other`` (critic: ``other``'s)."""
        out = other.copy()
        out.actor = self.actor + alpha * (other.actor - self.actor)
        out.gain = self.gain + alpha * (other.gain - self.gain)
        if self.obstacle is not None and other.obstacle is not None:
            out.obstacle = self.obstacle + alpha * (other.obstacle - self.obstacle)
        return out

    def max_abs(self) -> dict[str, float]:
        actor = max(np.abs(self.actor).max(), 0.0 if self.obstacle is None else np.abs(self.obstacle).max())
        return {"actor": float(actor), "gain": float(np.abs(self.gain).max()),
                "critic": float(max(np.abs(self.omega0).max(), np.abs(self.omega1).max(),
                                    np.abs(self.barrier_weight).max()))}

    def finite(self) -> bool:
        return all(np.all(np.isfinite(a)) for a in (self.actor, self.gain, self.omega0, self.omega1,
                                                     self.barrier_weight) + (() if self.obstacle is None else
                                                                             (self.obstacle,)))


@dataclass
class StepContext:
    """What every robot knows at the start of control step k (from its observation and the plan).

    Attributes:
        k: step index. pose: (M, 4) own measured poses. error: (M, 4) own errors e_i(k).
        leader_pos: (M, 2) leader position as received by each pinned robot (rows of unpinned robots unused).
        plan: (N + 1, 4) leader plan from k (heading and speed known to all).
        targets: (N + 1, M, 2) each robot's heading and speed targets per stage (``model.target_window``),
            or None for the leader's (``plan[:, 2:4]``, the paper's eq. 23).
        feedforward: (N, M, 2) the slot inputs (a*, omega*) per stage added to the policy's output under the slot
            reference (``model.target_inputs_window``), or None (the paper's policy, no feedforward).
        slot_shift: (N + 1, M, 2) world-frame offsets added to each robot's own error term η_i(p*_i − p_i)
            per stage — a detour's shift of its slot (:mod:`sldmpc_agents.detour`) plus the neighbour release's
            (:mod:`sldmpc_agents.release`) — or None.
    """

    k: int
    pose: np.ndarray
    error: np.ndarray
    leader_pos: np.ndarray
    plan: np.ndarray
    targets: np.ndarray | None = None
    feedforward: np.ndarray | None = None
    slot_shift: np.ndarray | None = None


@dataclass
class Rollout:
    """One predicted horizon (:func:`sldmpc_agents.kernels.rollout.rollout`): the team cost, the margins and,
    when recorded, every stage.

    Attributes:
        cost: (M,) each robot's share of J̄_N. margins: (M,) each robot's smallest margin s over stages 1..N.
        q, x: (N + 1, M, 4) predicted poses and errors; u, pre, sig: (N, M, 2) inputs, unsaturated policy outputs
            and (N, M, 2n) actor features (zeros for an open-loop plan).
        barrier: the stage-stacked barrier outputs (value (N+1, M), grad_x (N+1, M, 4), min_s, grad_pos,
            grad_theta, grad_speed, pair_grad (N+1, M, C, 4), features (N+1, M, F)); active: (N + 1,) whether any
            barrier term is active at the stage. features_used: whether the policy uses the relative features.
    """

    cost: np.ndarray
    margins: np.ndarray
    q: np.ndarray | None = None
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    pre: np.ndarray | None = None
    sig: np.ndarray | None = None
    barrier: tuple | None = None
    active: np.ndarray | None = None
    features_used: bool = False

    @property
    def total(self) -> float:
        return float(self.cost.sum())

    @property
    def bars(self) -> list[BarrierValues]:
        """The barrier of each stage as :class:`BarrierValues` (views of ``barrier``)."""
        if self.barrier is None:
            return []
        return [values_from(tuple(a[l] for a in self.barrier), self.active[l], self.features_used)
                for l in range(len(self.active))]


def shifted_error(error: np.ndarray, heading: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """``error`` (M, 4) with a world-frame shift (M, 2) of each robot's own error term added in its body frame
    (``heading``: (M,) robot headings): a :class:`StepContext` ``slot_shift`` stage applied to an error. A copy."""
    c, s = np.cos(heading), np.sin(heading)
    error = error.copy()
    error[:, 0] += c * shift[:, 0] + s * shift[:, 1]
    error[:, 1] += c * shift[:, 1] - s * shift[:, 0]
    return error


def _ff(ctx: StepContext, l: int) -> np.ndarray | None:
    """The feedforward of stage l (None without one)."""
    return None if ctx.feedforward is None else ctx.feedforward[min(l, len(ctx.feedforward) - 1)]


class TeamLearner:
    """All robots' SL-DMPC learners (see the module docstring)."""

    # the e_θ entry of ∇_x B when the config leaves it None (a learner built without a controller): the paper's
    # learner uses ∇_x B in the critic's ∇Ĵ too (eq. 20), where only the exact derivative is right;
    # SLDMPCConfig.resolved makes the same choice for learner="paper"
    default_heading = "error"
    uses_critic = True
    """Whether the learner evaluates the critic at the current state (the descent learner does not)."""

    def __init__(self, model, config: SLDMPCConfig, network: Network, weights: Weights | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.model = model
        self.cfg = config
        self.net = network
        m = model.num_robots
        self.m = m
        self.nb = 1 + network.max_neighbors
        self.n = 4 * self.nb
        self.horizon = model.horizon
        p, k = model.lqr(config.terminal_scale)
        self.P = p                                              # (M, 4, 4)
        self.K = k                                              # (M, 2, 4)
        self.q_pad = np.tile(model.q_weights, self.nb)          # (n,)
        self.r = model.r_weights
        self.r_inv = 1.0 / model.r_weights
        mask = np.full((self.n, self.n), 0.5)
        np.fill_diagonal(mask, 1.0)
        self.mono_mask = mask                                   # d Ω / d w for the monomial weights
        # Real (unpadded) entries of each robot's neighbourhood vector.
        valid = np.concatenate((np.ones((m, 1)), network.neighbor_mask), axis=1)      # (M, nb)
        self.valid = np.repeat(valid, 4, axis=1)                                      # (M, n)
        self.rng = np.random.default_rng() if rng is None else rng
        self._eta_col = model.graph.eta[:, None]
        self._nbr = np.ascontiguousarray(network.neighbor_index, dtype=np.int64)
        self._eta = np.ascontiguousarray(model.graph.eta, dtype=float)
        self._pin = np.ascontiguousarray(model.graph.pinning, dtype=float)
        self._offsets = np.ascontiguousarray(model.offsets, dtype=float)
        self._model_arrays(model)
        self.initial = self._initial_weights()
        self.w = self.initial.copy() if weights is None else weights.copy()
        if self.w.obstacle is None:
            self.w.obstacle = np.zeros_like(self.initial.obstacle)
        self._subsets: dict = {}
        self._subset_widening: tuple = (None, None)
        self._widening_for = None
        self._step_cons = model.constraints
        self._robot_buffer = config.guard_robot_buffer if config.learner != "paper" else 0.0
        self._features = config.obstacle_features and config.barrier_policy
        self._feature_ranges = (config.feature_range_obstacle, config.feature_range_robot) if self._features \
            else None
        self._terminal: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._state_weight = np.ascontiguousarray(model.graph.num_users[:, None] * model.q_weights[None], dtype=float)
        self._p_term = np.ascontiguousarray(self.P, dtype=float)
        self._backup_action: tuple[np.ndarray, np.ndarray] | None = None
        self._step_weights: Weights | None = None      # weights for this step only (the deployment shield)
        self._plan_u: np.ndarray | None = None         # inputs of a conflict plan for this step only
        self.policy_net = None
        """The distilled policy's network (:class:`sldmpc_agents.distill.PolicyNet`) added to the frozen policy's
        output by :meth:`act_deployed`, or None (the paper's explicit policy)."""
        self.record_inputs = False
        """Whether :meth:`act_deployed` keeps the network inputs and the policy's output without the network
        (``last_inputs`` (M, D), ``last_base`` (M, 2): what distillation regresses on)."""
        self.last_inputs = np.zeros((self.m, NUM_INPUTS))
        self.last_base = np.zeros((self.m, 2))
        self.stats = {"sweeps": 0, "guard_rejections": 0, "guard_fallbacks": 0, "guard_unsafe": 0, "guard_backups": 0, "guard_brakes": 0,
                      "forward_rollouts": 0,
                      "predicted_violations_accepted": 0, "nonfinite_events": 0}

    def set_model(self, model) -> None:
        """Another scenario's model with the same graph (other obstacles, duration): drop what was cached."""
        self.model = model
        self._subsets = {}
        self._step_cons = model.constraints
        self._model_arrays(model)

    def _model_arrays(self, model) -> None:
        """The model's data as the kernels take it (float64, contiguous)."""
        self._umax = np.ascontiguousarray(model.u_max, dtype=float)
        self._rw = np.ascontiguousarray(model.r_weights, dtype=float)
        lo, hi = model.speed_limits
        self._speed = (lo is not None, float(lo or 0.0), hi is not None, float(hi or 0.0))
        self._semi = model.prediction_integrator == "semi_implicit"
        self._bargs_for = None

    def _barrier_args(self) -> tuple:
        """The barrier kernel's settings for the obstacles of this step (``_step_cons``), cached per subset."""
        cons = self._step_cons
        if self._bargs_for is not cons:
            cfg = self.cfg
            oc, r_o, rho_o, la_o = barrier_arrays(cons, cfg.lookahead, self._widening_of(cons))
            if cfg.barrier_policy:
                braking = cfg.robot_braking or 0.0
                fr = self._feature_ranges or (1.0, 1.0)
                extra = (self._features, float(fr[0]), float(fr[1]), float(self._robot_buffer),
                         float(braking) / (2.0 * float(self.model.u_max[0])),
                         (cfg.barrier_heading or self.default_heading) == "pose")
            else:   # the shaped-cost ablation: the barrier's margins only (its penalty is the stage cost)
                extra = (False, 1.0, 1.0, 0.0, 0.0, False)
            self._bargs = (oc, r_o, rho_o, la_o, float(cons.robot_constraint_radius), float(cons.robot_activation_radius),
                           float(cfg.lookahead), float(cfg.delta)) + extra
            self._bargs_for = cons
        return self._bargs

    @property
    def _braking(self) -> bool:
        return bool(self.cfg.barrier_policy and (self.cfg.robot_braking or 0.0) > 0)

    # ------------------------------------------------------------------ initialisation (spec §4.6)
    def initial_gain(self) -> np.ndarray:
        sigma = self.model.turn_preference
        g = np.zeros((self.m, 2, 4))
        if self.cfg.barrier_policy:
            g[:, 0, 0] = 0.3
            g[:, 0, 3] = 1.0
            g[:, 1, 0] = -sigma
            g[:, 1, 1] = 1.0
            g[:, 1, 2] = 1.0
        return g

    def _initial_weights(self) -> Weights:
        m, n, sx, cfg = self.m, self.n, self.cfg.scale_x, self.cfg
        valid2 = np.concatenate((self.valid, self.valid), axis=1)                     # (M, 2n)
        vv = self.valid[:, :, None] * self.valid[:, None, :]
        if cfg.init == "random":
            a = cfg.random_init_scale
            actor = self.rng.uniform(-a, a, (m, 2 * n, 2)) * valid2[:, :, None]
            w0 = self.rng.uniform(-a, a, (m, n, n))
            w1 = self.rng.uniform(-a, a, (m, n, n))
            omega0 = self._sym(w0) * vv
            omega1 = self._sym(w1) * vv
            bw = self.rng.uniform(-a, a, m) if cfg.barrier_policy else np.zeros(m)
            bw = np.maximum(bw, 0.0)
        else:
            a = cfg.init_noise
            actor = self.rng.uniform(-a, a, (m, 2 * n, 2)) * valid2[:, :, None]
            actor[:, 0:4, :] += sx * np.transpose(self.K, (0, 2, 1))        # tanh(x/s)·s ≈ x: u ≈ K e
            omega0 = np.zeros((m, n, n))
            omega0[:, :4, :4] = sx * sx * self.P                            # Ĵ⁰ ≈ x_iᵀ P_i x_i
            omega0 += self._sym(self.rng.uniform(-a, a, (m, n, n))) * vv
            omega1 = self._sym(self.rng.uniform(-a, a, (m, n, n))) * vv
            bw = np.full(m, cfg.mu if cfg.barrier_policy else 0.0)
        return Weights(actor, self.initial_gain(), omega0, omega1, bw, np.zeros((m, NUM_FEATURES, 2)))

    def _sym(self, w: np.ndarray) -> np.ndarray:
        """Ω(w) from a monomial weight array (upper triangle used): Ω_aa = w_aa, Ω_ab = w_ab / 2."""
        up = np.triu(w, 1)
        return 0.5 * (up + np.transpose(up, (0, 2, 1))) + w * np.eye(w.shape[-1])

    # ------------------------------------------------------------------ pieces of a stage
    def _neigh(self, x: np.ndarray) -> np.ndarray:
        """x_Ni (M, n): own error then in-neighbours' (received over graph links), zero-padded."""
        return np.concatenate((x, self.net.gather("graph", x).reshape(self.m, -1)), axis=1)

    def _barrier(self, q: np.ndarray, x: np.ndarray, qr: np.ndarray) -> BarrierValues:
        """B_i, ∇_x B_i, margins and features of every robot at one stage (the compiled kernel); the partners'
        predicted positions (poses, with the speed-aware pair term) arrive over the collision links."""
        net = self.net
        net._count("collision", net._num_partner_links, 4 if self._braking else 2)
        q = np.ascontiguousarray(q, dtype=float)
        out = stage_buffers(self.m, net.max_partners)
        active = kbar.stage_barrier(q, np.ascontiguousarray(x, dtype=float), self._eta, net.partner_index,
                                    *self._barrier_args(), *out)
        bv = values_from(out, active, self._features)
        if self.cfg.barrier_policy:
            return bv
        # Shaped-cost ablation: no barrier in the policy or critic; the penalty goes into the stage cost.
        pen = shaped_penalty(self.model, q, q[net._partner_safe, :2] * net.partner_mask[..., None], net.partner_mask,
                             self.cfg.lookahead, self.cfg.shaping, self.cfg.shaping_kappa)
        return BarrierValues(pen, np.zeros_like(bv.grad_x), bv.min_s, active=False)

    def _actor(self, x: np.ndarray, grad_x: np.ndarray, rho: float, w: Weights,
               backup: tuple[np.ndarray, ...] | None = None, q: np.ndarray | None = None,
               features: np.ndarray | None = None, raw: bool = False, ff: np.ndarray | None = None
               ) -> tuple[np.ndarray, ...]:
        """u = sat(W_aᵀ σ_a + L̂ ∇B + W_oᵀ φ) (eq. 19 plus the relative features) of every robot from its own
        error x (M, 4) and its in-neighbours' (received), and σ_a. ``backup = (alpha (M,), brake (M,) bool[, yaw
        (M,)])`` scales the formation term of some robots and makes others brake (the guard's last resorts;
        needs the poses q). ``raw`` also returns the unsaturated ũ: (u, σ_a, ũ). The compiled
        :func:`sldmpc_agents.kernels.prediction.actor_stage`."""
        m = self.m
        u, pre, sig = np.empty((m, 2)), np.empty((m, 2)), np.empty((m, 2 * self.n))
        alpha, brake, yaw = self._backup_arrays(backup)
        kpred.actor_stage(np.ascontiguousarray(x, dtype=float), self._nbr, np.ascontiguousarray(grad_x, dtype=float),
                          features if features is not None else np.zeros((m, NUM_FEATURES)), features is not None,
                          float(rho), w.actor, w.gain, w.obstacle, float(self.cfg.scale_x), backup is not None, alpha,
                          brake, yaw, _NONE3[0] if ff is None else np.ascontiguousarray(ff, dtype=float), ff is not None,
                          self._umax, float(self.model.dt), np.ascontiguousarray(ctx_pose(q, m)), u, pre, sig)
        if raw:
            return u, sig, pre
        return u, sig

    def _backup_arrays(self, backup) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if backup is None:
            return _NONE1, _NONE1B, _NONE1
        alpha = np.ascontiguousarray(backup[0], dtype=float)
        brake = np.ascontiguousarray(backup[1], dtype=np.bool_)
        yaw = np.ascontiguousarray(backup[2], dtype=float) if len(backup) > 2 else np.zeros(self.m)
        return alpha, brake, yaw

    def _predict(self, q: np.ndarray, u: np.ndarray, ctx: StepContext, l: int) -> tuple[np.ndarray, np.ndarray]:
        """Own pose one step ahead, then the error from the in-neighbours' predicted positions (spec §1.6),
        received over the graph links (the compiled :func:`sldmpc_agents.kernels.prediction.predict_stage`)."""
        self.net._count("graph", self.model.graph.num_edges, 2)
        q1, x1 = np.empty((self.m, 4)), np.empty((self.m, 4))
        has_lo, lo, has_hi, hi = self._speed
        shift = ctx.slot_shift
        kpred.predict_stage(np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(u, dtype=float),
                            float(self.model.dt), self._semi, has_lo, lo, has_hi, hi, self._nbr, self._eta,
                            self._offsets, self._pin, _c(ctx.leader_pos), _c(ctx.plan[0]), _c(ctx.plan[l + 1]),
                            _NONE3[0] if ctx.targets is None else _c(ctx.targets[l + 1]), ctx.targets is not None,
                            _NONE3[0] if shift is None else _c(shift[min(l + 1, len(shift) - 1)]), shift is not None,
                            q1, x1)
        return q1, x1

    def kernel_rollout(self, ctx: StepContext, w: Weights | None = None, record: bool = False,
                       backup: tuple | None = None, perturb: np.ndarray | None = None,
                       sequence: np.ndarray | None = None, band: bool = True, mu: float | None = None,
                       stage_features: bool | None = None, terminal_stop: bool | None = None) -> Rollout:
        """Predict and cost the horizon in one compiled call (:func:`sldmpc_agents.kernels.rollout.rollout`)
        with weights ``w`` (default: the current ones); ``perturb`` (N, M, 2) is added to the policy's
        unsaturated output at each stage (for gradient checks); ``sequence`` (N, M, 2) replaces the policy by
        these inputs (an open-loop plan; ``band``: within the conflict plan's speed band). The messages the
        stages exchange are counted as the robots would send them."""
        w = self.w if w is None else w
        cfg = self.cfg
        self._stage0(ctx)
        mu = cfg.mu if mu is None else mu
        m, nhor = self.m, self.horizon
        net = self.net
        e = self.model.graph.num_edges
        # per stage: the in-neighbours' predicted positions and errors, the partners' positions (poses)
        net._count("graph", nhor * e, 2)
        net._count("graph", nhor * e, 4)
        net._count("collision", nhor * net._num_partner_links, 4 if self._braking else 2)
        alpha, brake, yaw = self._backup_arrays(backup)
        has_lo, lo, has_hi, hi = self._speed
        vm, vr = cfg.plan_speed_margin, cfg.plan_reverse_speed
        shaped = not cfg.barrier_policy
        res = kroll.rollout(
            _c(ctx.pose), _c(ctx.error), _c(ctx.plan), _NONE3 if ctx.targets is None else _c(ctx.targets),
            ctx.targets is not None, _NONE3 if ctx.feedforward is None else _c(ctx.feedforward),
            ctx.feedforward is not None, _NONE3 if ctx.slot_shift is None else _c(ctx.slot_shift),
            ctx.slot_shift is not None, self._offsets, self._eta, self._pin, _c(ctx.leader_pos), self._nbr,
            net.partner_index, *self._barrier_args(), w.actor, w.gain, w.obstacle, float(cfg.scale_x),
            bool(cfg.stage_features if stage_features is None else stage_features), backup is not None, alpha,
            brake, yaw, perturb is not None, _NONE3 if perturb is None else _c(perturb), sequence is not None,
            _NONE3 if sequence is None else _c(sequence), bool(band and (np.isfinite(vm) or np.isfinite(vr))),
            float(vm), float(vr), 0.0 if shaped else float(mu), self._rw, self._state_weight, self._p_term,
            self._umax, float(self.model.dt), self._semi, has_lo, lo, has_hi, hi,
            bool(cfg.terminal_stop if terminal_stop is None else terminal_stop),
            bool(record or shaped))
        cost, worst, active = res[0], res[1], res[2]
        if shaped:      # the ablation's stage cost carries the env's shaped penalty instead of the barrier
            q_all = res[3]
            qs = q_all.reshape(-1, 4)
            idx = net._partner_safe
            partners = (q_all[:, idx, :2] * net.partner_mask[None, :, :, None]).reshape(-1, idx.shape[1], 2)
            mask = np.broadcast_to(net.partner_mask, (nhor + 1,) + net.partner_mask.shape).reshape(partners.shape[:2])
            pen = shaped_penalty(self.model, qs, partners, mask, cfg.lookahead, cfg.shaping,
                                 cfg.shaping_kappa).reshape(nhor + 1, m)
            cost = cost + mu * pen[1:].sum(axis=0)
            active = np.zeros_like(active)
        out = Rollout(cost, worst)
        if record:
            out.q, out.x, out.u, out.pre, out.sig = res[3:8]
            out.barrier = res[8:16]
            out.active = active
            out.features_used = self._features
        return out

    # ------------------------------------------------------------------ rollouts
    def forward(self, ctx: StepContext, w: Weights | None = None) -> float:
        """Forward-only rollout over the horizon with weights ``w``; the smallest constraint margin s seen
        at predicted stages k+1..k+N over all robots (the guard's check, Definition 3)."""
        return float(self.forward_margins(ctx, w).min())

    def forward_margins(self, ctx: StepContext, w: Weights | None = None,
                        backup: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Each robot's smallest margin s of its own real constraints over the predicted stages, (M,)."""
        self.stats["forward_rollouts"] += 1
        return self.kernel_rollout(ctx, w, backup=backup, stage_features=True, terminal_stop=False).margins

    def _near_constraints(self, pose: np.ndarray):
        """The obstacles any robot could reach within the horizon (activation radius, look-ahead, feature range
        and the distance it can travel), as a subset of the published constraints; every other obstacle has
        zero barrier, gradient and features at every predicted stage of this step, so leaving it out changes
        nothing but the time."""
        cons = self.model.constraints
        if cons.num_obstacles == 0:
            return cons
        t = self.horizon * self.model.dt
        speed, a_max = np.abs(pose[:, 3]).max(), self.model.u_max[0]
        travel = (speed + 0.5 * a_max * t) * t
        if self.cfg.terminal_stop:          # the descent guard's braking point beyond the horizon
            travel += (speed + a_max * t) ** 2 / (2.0 * a_max)
        reach = cons.obstacle_activation_radii + self.cfg.lookahead + travel + \
            max(self.cfg.feature_range_obstacle - (cons.obstacle_activation_radii.min() -
                                                   cons.obstacle_constraint_radii.max()), 0.0) + 1e-6
        near = near_obstacles(_c(pose[:, :2]), _c(cons.obstacle_centers), _c(reach))
        key = near.tobytes()
        if key not in self._subsets:
            if near.all():
                hit = cons
            else:
                hit = replace(cons, obstacle_centers=cons.obstacle_centers[near],
                              obstacle_radii=cons.obstacle_radii[near],
                              obstacle_constraint_radii=cons.obstacle_constraint_radii[near],
                              obstacle_activation_radii=cons.obstacle_activation_radii[near])
            if len(self._subsets) > 256:
                self._subsets.clear()
            self._subsets[key] = (hit, None if hit is cons else self._map_widening()[near])
        self._subset_widening = self._subsets[key]
        return self._subset_widening[0]

    def _map_widening(self) -> np.ndarray:
        """The look-ahead widening of every published obstacle, computed once per model (the gaps are between any
        two of them; a subset of the map takes its share)."""
        if self._widening_for is not self.model.constraints:
            self._widening = self._widening_of_set(self.model.constraints)
            self._widening_for = self.model.constraints
        return self._widening

    def _widening_of(self, cons) -> np.ndarray:
        """The look-ahead widening of the obstacles of ``cons``: the published set or this step's subset of it."""
        if cons is self.model.constraints:
            return self._map_widening()
        sub, widening = self._subset_widening
        return widening if sub is cons and widening is not None else self._widening_of_set(cons)

    def _widening_of_set(self, cons) -> np.ndarray:
        """:func:`sldmpc_agents.barrier.lookahead_widening` of ``cons`` with this config's ``lookahead_gaps`` and
        ``lookahead_circle``."""
        cfg = self.cfg
        return lookahead_widening(np.asarray(cons.obstacle_centers, float).reshape(-1, 2),
                                  np.asarray(cons.obstacle_constraint_radii, float).reshape(-1), cfg.lookahead,
                                  cfg.route_gap, gaps=cfg.lookahead_gaps, passing=cfg.lookahead_circle == "pass")

    def _stage0(self, ctx: StepContext) -> tuple[np.ndarray, BarrierValues]:
        """x_Ni(k) and the barrier at the current state: the same for every sweep, check and the applied
        control of a step, so exchanged and computed once per step (cached on the context)."""
        hit = ctx.__dict__.get("_stage0")
        if hit is None:
            self._step_cons = self._near_constraints(ctx.pose)
            if self.uses_critic or self.cfg.learner == "paper":    # the critic needs x_Ni (the policy gathers its own)
                xn = self._neigh(ctx.error)
            else:
                xn = None
                self.net._count("graph", self.model.graph.num_edges, 4)
            hit = (xn, self._barrier(ctx.pose, ctx.error, ctx.plan[0]))
            ctx.__dict__["_stage0"] = hit
        return hit

    def sweep(self, ctx: StepContext) -> np.ndarray:
        """One learning sweep over the horizon (Algorithm 1 inner loop); returns Ĵ_i(τ) of shape (N, M)."""
        cfg, w, m, nhor = self.cfg, self.w, self.m, self.horizon
        sx, mu = cfg.scale_x, cfg.mu
        q, x = ctx.pose, ctx.error
        xn, bar = self._stage0(ctx)
        j_hist = np.zeros((nhor, m))
        term = self._terminal
        dt = self.model.dt
        c_bar = mu if cfg.barrier_policy else 1.0          # weight of B (or of the shaped penalty) in the costs
        exact_costate = cfg.costate_gradient == "prediction"
        if term is not None and cfg.q_c2 > 0:
            xt, zt, bt = term
            # the terminal target is fixed during a sweep (x^prev(k+N) is held constant)
            target_t = np.einsum("ma,mab,mb->m", xt, self.P, xt) + c_bar * bt
            outer_t = zt[:, :, None] * zt[:, None, :] * self.mono_mask
        ud = np.empty((m, 2))
        for l in range(nhor):
            rho = (nhor - l) / nhor
            _, sig, pre = self._actor(x, bar.grad_x, rho, w, features=bar.features, raw=True, ff=_ff(ctx, l))
            u = self.model.saturate(pre)       # (the published saturation, as the desired control's below)
            q1, x1 = self._predict(q, u, ctx, l)
            xn1 = self._neigh(x1)
            bar1 = self._barrier(q1, x1, ctx.plan[l + 1])
            # critic at τ (parameters before this stage's update)
            zc = xn / sx
            oz = np.matmul(w.omega0 + rho * w.omega1, zc[:, :, None])[:, :, 0]
            j_now = (zc * oz).sum(1) + w.barrier_weight * bar.value
            if l < nhor - 1:
                rho1 = (nhor - l - 1) / nhor
                zc1 = xn1 / sx
                oz1 = np.matmul(w.omega0 + rho1 * w.omega1, zc1[:, :, None])[:, :, 0]
                j_next = (zc1 * oz1).sum(1) + w.barrier_weight * bar1.value
                grad = (2.0 / sx) * oz1.reshape(m, self.nb, 4)
                grad[:, 0] += w.barrier_weight[:, None] * bar1.grad_x
            else:  # τ + 1 = k + N: the exact terminal cost, own state only
                px1 = np.matmul(self.P, x1[:, :, None])[:, :, 0]
                j_next = (x1 * px1).sum(1) + c_bar * bar1.value
                grad = np.zeros((m, self.nb, 4))
                grad[:, 0] = 2.0 * px1 + (mu * bar1.grad_x if cfg.barrier_policy else 0.0)
            # costates λ_{j->i}: own block plus the blocks sent back by the robots that listen to i
            lam = grad[:, 0] + self.net.scatter_sum(grad[:, 1:]) if self.nb > 1 else grad[:, 0]
            du = u if ctx.feedforward is None else u - _ff(ctx, l)        # slot reference: ||u - u*||_R
            r_bar = xn * xn @ self.q_pad + du * du @ self.r + c_bar * bar.value
            eps_c = r_bar + j_next - j_now
            # desired control (20): g_iᵀ λ with g_i = Δt [[0, e_y], [0, −e_x], [0, −1], [−1, 0]]
            ud[:, 0] = -dt * lam[:, 3]
            xg = x1 if exact_costate else x      # where the ω column of ∂x(τ+1)/∂u(τ) is evaluated
            ud[:, 1] = dt * (xg[:, 1] * lam[:, 0] - xg[:, 0] * lam[:, 1] - lam[:, 2])
            ud = self.model.saturate(-0.5 * self.r_inv * ud)
            eps_a = ud - u
            # critic update (18), semi-gradient, NLMS-normalised
            zz = zc * zc
            s2 = zz.sum(1)
            phi2 = 0.5 * (s2 * s2 + (zz * zz).sum(1))
            hn = 1.0 + phi2 * (1.0 + rho * rho) + bar.value ** 2 if cfg.normalize else 1.0
            step = (cfg.gamma_c * cfg.q_c1) * eps_c / hn
            if term is not None and cfg.q_c2 > 0:
                # ε^T with the same pre-update weights as ε_c: one joint step on the loss (17)
                ozt = np.matmul(w.omega0, zt[:, :, None])[:, :, 0]
                jt = (zt * ozt).sum(1) + w.barrier_weight * bt
                stept = (cfg.gamma_c * cfg.q_c2) * (target_t - jt) / hn
            outer = zc[:, :, None] * zc[:, None, :] * self.mono_mask
            w.omega0 += step[:, None, None] * outer
            w.omega1 += (step * rho)[:, None, None] * outer
            if cfg.barrier_policy:
                w.barrier_weight += step * bar.value
            if term is not None and cfg.q_c2 > 0:
                w.omega0 += stept[:, None, None] * outer_t
                if cfg.barrier_policy:
                    w.barrier_weight += stept * bt
            np.maximum(w.barrier_weight, 0.0, out=w.barrier_weight)
            # actor update (21a), (21b)
            sn = 1.0 + (sig * sig).sum(1) if cfg.normalize else 1.0
            w.actor += (cfg.gamma_a / sn)[:, None, None] * sig[:, :, None] * eps_a[:, None, :] if cfg.normalize \
                else cfg.gamma_a * sig[:, :, None] * eps_a[:, None, :]
            if cfg.learn_L and cfg.barrier_policy:
                gn = 1.0 + (bar.grad_x * bar.grad_x).sum(1) if cfg.normalize else 1.0
                w.gain += (cfg.gamma_L / gn)[:, None, None] * eps_a[:, :, None] * bar.grad_x[:, None, :] \
                    if cfg.normalize else cfg.gamma_L * eps_a[:, :, None] * bar.grad_x[:, None, :]
            if cfg.weight_cap > 0:
                norm = np.sqrt(np.sum(w.actor ** 2, axis=(1, 2)))
                w.actor *= np.minimum(1.0, cfg.weight_cap / np.maximum(norm, 1e-12))[:, None, None]
            j_hist[l] = j_now
            q, x, xn, bar = q1, x1, xn1, bar1
        self._terminal = (x, xn / sx, bar.value)
        self.stats["sweeps"] += 1
        return j_hist

    # ------------------------------------------------------------------ one control step
    def learn_step(self, ctx: StepContext) -> None:
        """T_max sweeps with the convergence test and the guard (spec §4.7)."""
        cfg = self.cfg
        self._backup_action = None
        snapshot = self.w.copy()
        prev = None
        for _ in range(cfg.sweeps):
            j = self.sweep(ctx)
            if prev is not None:
                delta = np.abs(j - prev).sum(axis=0)
                if np.max(delta / (1.0 + np.abs(j).sum(axis=0))) < cfg.tolerance:
                    break
            prev = j
        if not self.w.finite():
            self.stats["nonfinite_events"] += 1
            self.w = snapshot
            return
        if not cfg.guard:
            if self.forward(ctx) <= 0.0:
                self.stats["predicted_violations_accepted"] += 1
            return
        # The flags of all robots are OR-ed by flooding over the graph: one violation anywhere rejects all.
        if self.forward(ctx) > 0.0:
            return
        self.stats["guard_rejections"] += 1
        self.w = snapshot
        if self.forward(ctx) > 0.0:
            return
        self.stats["guard_fallbacks"] += 1
        self.w.restore_rows(self.initial, actor_only=True)
        margins = self.forward_margins(ctx)
        if margins.min() > 0.0:
            return
        if cfg.guard_backup:
            margins = self._backup(ctx, margins)
        if margins.min() <= 0.0:
            self.stats["guard_unsafe"] += 1
            self.stats["predicted_violations_accepted"] += 1

    def _backup(self, ctx: StepContext, margins: np.ndarray) -> np.ndarray:
        """Last resorts when even u⁰ is predicted to violate a constraint (beyond the spec, which applies u⁰
        anyway): the robots whose own constraints are flagged first weaken their formation term — so the
        barrier term dominates — and, if that is not enough, brake to a stop. Robots flagged by a check join
        the set; each check is one more forward rollout, done only in this rare case."""
        flagged = margins <= 0.0
        alpha = np.ones(self.m)
        brake = np.zeros(self.m, dtype=bool)
        for level in (0.5, 0.2, 0.0, "brake", "brake"):
            if level == "brake":
                brake = brake | flagged
            else:
                alpha = np.where(flagged, level, alpha)
            margins = self.forward_margins(ctx, backup=(alpha, brake))
            if margins.min() > 0.0:
                break
            flagged = flagged | (margins <= 0.0)
        self._backup_action = (alpha, brake)
        self.stats["guard_backups"] += 1
        self.stats["guard_brakes"] += int(brake.any())
        return margins

    def act_deployed(self, ctx: StepContext, sense: bool = True) -> np.ndarray:
        """The frozen explicit policy's input (M, 2) in one compiled call
        (:func:`sldmpc_agents.kernels.deploy.deploy_step`): the same numbers as :meth:`act` without a guard.
        With ``sense`` the robots also link to the robots they sense (the network's collision sets; a KD-tree in
        Python above 256 robots). All obstacles are evaluated (those out of reach contribute nothing)."""
        net, cfg = self.net, self.cfg
        m = self.m
        fast = sense and m <= 256
        if sense and not fast:
            net.connect_collision_sets(ctx.pose[:, :2])
        if m < 2 or net.max_partners == 0:
            net.partner_index.fill(-1)
            fast = False
        cons = self.model.constraints
        self._step_cons = cons
        args = self._barrier_args()
        u = np.empty((m, 2))
        ff = _ff(ctx, 0)
        pn = self.policy_net
        net_args = (_NONE1, _NONE1, _NONE3[0], _NONE1, _NONE3[0], _NONE1, 0, 0.0, 1.0) if pn is None else \
            pn.kernel_args()
        links = deploy_step(_c(ctx.pose), _c(ctx.error), self._eta, self._nbr, fast, float(net._sensing_radius),
                            min(net.max_partners, m - 1), net.partner_index, *args, self.w.actor, self.w.gain,
                            self.w.obstacle, float(cfg.scale_x), _NONE3[0] if ff is None else _c(ff), ff is not None,
                            self._umax, float(self.model.dt), self._pin, pn is not None, *net_args,
                            self.record_inputs, self.last_inputs, self.last_base, u)
        if fast:
            net._partners_changed()
            net._count("collision_link", links, 2)
        # what the step exchanged: in-neighbours' errors, the sensed partners' positions (poses)
        net._count("graph", self.model.graph.num_edges, 4)
        net._count("collision", net._num_partner_links, 4 if self._braking else 2)
        return u

    def act(self, ctx: StepContext) -> np.ndarray:
        """The applied control u_i(k) = sat(W_aᵀ σ_a(x_Ni(k), ρ = 1) + L̂ ∇B_i(x_i(k))) (eq. 19), (M, 2)."""
        xn, bar = self._stage0(ctx)
        if self._plan_u is not None:          # the guard's conflict plan for this step
            return self._plan_u.copy()
        w = self.w if self._step_weights is None else self._step_weights
        u, _ = self._actor(ctx.error, bar.grad_x, 1.0, w, self._backup_action, ctx.pose, bar.features,
                           ff=_ff(ctx, 0))
        return u


def _c(a) -> np.ndarray:
    """A float64 C-contiguous array (what the kernels are compiled for)."""
    return np.ascontiguousarray(a, dtype=float)


def ctx_pose(q: np.ndarray | None, m: int) -> np.ndarray:
    """The poses a braking robot's stop is computed from (zeros when no backup needs them)."""
    return np.zeros((m, 4)) if q is None else np.asarray(q, dtype=float)
