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

from .barrier import BarrierValues, evaluate_barrier, shaped_penalty
from .config import SLDMPCConfig
from .features import NUM_FEATURES
from .network import Network

__all__ = ["Weights", "TeamLearner", "StepContext"]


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
        # fused Euler prediction (see _predict) unless the model predicts otherwise or clips speeds
        self._fast = model.prediction_integrator == "euler" and model.speed_limits == (None, None)
        self._eta_col = model.graph.eta[:, None]
        self.initial = self._initial_weights()
        self.w = self.initial.copy() if weights is None else weights.copy()
        if self.w.obstacle is None:
            self.w.obstacle = np.zeros_like(self.initial.obstacle)
        self._subsets: dict = {}
        self._step_cons = model.constraints
        self._robot_buffer = config.guard_robot_buffer if config.learner != "paper" else 0.0
        self._features = config.obstacle_features and config.barrier_policy
        self._feature_ranges = (config.feature_range_obstacle, config.feature_range_robot) if self._features \
            else None
        self._terminal: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._backup_action: tuple[np.ndarray, np.ndarray] | None = None
        self._step_weights: Weights | None = None      # weights for this step only (the deployment shield)
        self._plan_u: np.ndarray | None = None         # inputs of a conflict plan for this step only
        self.stats = {"sweeps": 0, "guard_rejections": 0, "guard_fallbacks": 0, "guard_unsafe": 0, "guard_backups": 0, "guard_brakes": 0,
                      "forward_rollouts": 0,
                      "predicted_violations_accepted": 0, "nonfinite_events": 0}

    def set_model(self, model) -> None:
        """Another scenario's model with the same graph (other obstacles, duration): drop what was cached."""
        self.model = model
        self._subsets = {}
        self._step_cons = model.constraints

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
        # (None: a learner built without a controller, which resolves it per mode, is the online one)
        braking = (self.cfg.robot_braking or 0.0) if self.cfg.barrier_policy else 0.0
        # the speed-aware pair term needs the partners' headings and speeds, so they send their poses
        partners = self.net.gather("collision", q if braking > 0 else q[:, :2])
        if self.cfg.barrier_policy:
            return evaluate_barrier(self.model, q, x, qr, partners, self.net.partner_mask, self.cfg.lookahead,
                                    self.cfg.delta, self._feature_ranges, self._robot_buffer, self._step_cons,
                                    braking, self.cfg.barrier_heading or self.default_heading)
        bv = evaluate_barrier(self.model, q, x, qr, partners, self.net.partner_mask, self.cfg.lookahead,
                              self.cfg.delta)
        # Shaped-cost ablation: no barrier in the policy or critic; the penalty goes into the stage cost.
        pen = shaped_penalty(self.model, q, partners, self.net.partner_mask, self.cfg.lookahead, self.cfg.shaping,
                             self.cfg.shaping_kappa)
        return BarrierValues(pen, np.zeros_like(bv.grad_x), bv.min_s)

    def _actor(self, xn: np.ndarray, grad_x: np.ndarray, rho: float, w: Weights,
               backup: tuple[np.ndarray, np.ndarray] | None = None, q: np.ndarray | None = None,
               features: np.ndarray | None = None, raw: bool = False, ff: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """u = sat(W_aᵀ σ_a + L̂ ∇B + W_oᵀ φ) (eq. 19 plus the relative features) and σ_a. ``backup = (alpha
        (M,), brake (M,) bool)`` scales the formation term of some robots and makes others brake (the guard's
        last resorts; needs the poses q). ``raw`` also returns the unsaturated ũ: (u, σ_a, ũ)."""
        z = np.tanh(xn / self.cfg.scale_x)
        sig = np.concatenate((z, rho * z), axis=1)                                   # (M, 2n)
        learned = np.matmul(sig[:, None, :], w.actor)[:, 0, :]
        if backup is not None:
            learned *= backup[0][:, None]
        pre = learned + np.matmul(w.gain, grad_x[:, :, None])[:, :, 0]
        if features is not None:
            pre += np.matmul(features[:, None, :], w.obstacle)[:, 0, :]
        if ff is not None:       # slot reference: the input that keeps the robot in its slot, a constant
            pre = pre + ff
        u = self.model.saturate(pre)
        if backup is not None and backup[1].any():
            brake = backup[1]
            # stop as fast as the limits allow, heading held: a safe manoeuvre among static obstacles and
            # robots that also brake or move away
            u[brake, 0] = np.clip(-q[brake, 3] / self.model.dt, -self.model.u_max[0], self.model.u_max[0])
            # (a third entry: a yaw rate while braking, the side step of a robot that yields to one in front)
            u[brake, 1] = backup[2][brake] if len(backup) > 2 else 0.0
        if raw:
            return u, sig, pre
        return u, sig

    def _predict(self, q: np.ndarray, u: np.ndarray, ctx: StepContext, l: int) -> tuple[np.ndarray, np.ndarray]:
        """Own pose one step ahead, then the error from the in-neighbours' predicted poses (spec §1.6).

        With the Euler prediction model (the default) this is a fused version of ``model.predict`` followed
        by ``model.formation_error`` — the hot path of every stage, so it avoids their generality; a test
        checks both give the same numbers. The in-neighbour terms arrive through the network.
        """
        if not self._fast:
            q1 = self.model.predict(q, u)
            qr1 = ctx.plan[l + 1]
            pr1 = ctx.leader_pos + (qr1[:2] - ctx.plan[0, :2])
            x1 = self.model.formation_error(q1, qr1, neighbor_q=self.net.gather_edges(q1), p_r=pr1,
                                            targets=None if ctx.targets is None else ctx.targets[l + 1])
            if ctx.slot_shift is not None:
                x1 = shifted_error(x1, q1[:, 2], ctx.slot_shift[min(l + 1, len(ctx.slot_shift) - 1)])
            return q1, x1
        dr, spr = self._stage_offsets(ctx)
        dt = self.model.dt
        th = q[:, 2]
        dtv = dt * q[:, 3]
        q1 = np.empty_like(q)
        q1[:, 0] = q[:, 0] + dtv * np.cos(th)
        q1[:, 1] = q[:, 1] + dtv * np.sin(th)
        th1 = (th + dt * u[:, 1] + np.pi) % (2.0 * np.pi) - np.pi
        q1[:, 2] = th1
        q1[:, 3] = q[:, 3] + dt * u[:, 0]
        y = q1[:, :2] - dr[l + 1]                                   # position minus rotated slot offset
        eps = self.net.neighbor_sum(y) - self._eta_col * y + spr[l + 1]
        if ctx.slot_shift is not None:
            eps += ctx.slot_shift[min(l + 1, len(ctx.slot_shift) - 1)]
        c1, s1 = np.cos(th1), np.sin(th1)
        x1 = np.empty_like(q)
        x1[:, 0] = c1 * eps[:, 0] + s1 * eps[:, 1]
        x1[:, 1] = c1 * eps[:, 1] - s1 * eps[:, 0]
        if ctx.targets is None:
            x1[:, 2] = (ctx.plan[l + 1, 2] - th1 + np.pi) % (2.0 * np.pi) - np.pi
            x1[:, 3] = ctx.plan[l + 1, 3] - q1[:, 3]
        else:
            x1[:, 2] = (ctx.targets[l + 1, :, 0] - th1 + np.pi) % (2.0 * np.pi) - np.pi
            x1[:, 3] = ctx.targets[l + 1, :, 1] - q1[:, 3]
        return q1, x1

    def _stage_offsets(self, ctx: StepContext) -> tuple[np.ndarray, np.ndarray]:
        """Per stage: rotated offsets R(θ_r) d_i (N+1, M, 2) and s_i p̂_r (N+1, M, 2), cached on the context."""
        cache = ctx.__dict__.get("_offsets")
        if cache is None:
            th = ctx.plan[:, 2]
            c, s = np.cos(th)[:, None], np.sin(th)[:, None]
            d = self.model.offsets
            dr = np.stack((c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]), -1)
            pr = ctx.leader_pos[None] + (ctx.plan[:, None, :2] - ctx.plan[0, :2])
            cache = (dr, self.model.graph.pinning[None, :, None] * pr)
            ctx.__dict__["_offsets"] = cache
        return cache

    # ------------------------------------------------------------------ rollouts
    def forward(self, ctx: StepContext, w: Weights | None = None) -> float:
        """Forward-only rollout over the horizon with weights ``w``; the smallest constraint margin s seen
        at predicted stages k+1..k+N over all robots (the guard's check, Definition 3)."""
        return float(self.forward_margins(ctx, w).min())

    def forward_margins(self, ctx: StepContext, w: Weights | None = None,
                        backup: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Each robot's smallest margin s of its own real constraints over the predicted stages, (M,)."""
        w = self.w if w is None else w
        self.stats["forward_rollouts"] += 1
        q, x = ctx.pose, ctx.error
        xn, bar = self._stage0(ctx)
        worst = np.full(self.m, np.inf)
        for l in range(self.horizon):
            u, _ = self._actor(xn, bar.grad_x, (self.horizon - l) / self.horizon, w, backup, q, bar.features,
                               ff=_ff(ctx, l))
            q, x = self._predict(q, u, ctx, l)
            xn = self._neigh(x)
            bar = self._barrier(q, x, ctx.plan[l + 1])
            np.minimum(worst, bar.min_s, out=worst)
        return worst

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
        diff = pose[:, None, :2] - cons.obstacle_centers[None]
        near = ((diff * diff).sum(-1) < reach * reach).any(axis=0)
        key = near.tobytes()
        hit = self._subsets.get(key)
        if hit is None:
            if near.all():
                hit = cons
            else:
                hit = replace(cons, obstacle_centers=cons.obstacle_centers[near],
                              obstacle_radii=cons.obstacle_radii[near],
                              obstacle_constraint_radii=cons.obstacle_constraint_radii[near],
                              obstacle_activation_radii=cons.obstacle_activation_radii[near])
            if len(self._subsets) > 256:
                self._subsets.clear()
            self._subsets[key] = hit
        return hit

    def _stage0(self, ctx: StepContext) -> tuple[np.ndarray, BarrierValues]:
        """x_Ni(k) and the barrier at the current state: the same for every sweep, check and the applied
        control of a step, so exchanged and computed once per step (cached on the context)."""
        hit = ctx.__dict__.get("_stage0")
        if hit is None:
            self._step_cons = self._near_constraints(ctx.pose)
            hit = (self._neigh(ctx.error), self._barrier(ctx.pose, ctx.error, ctx.plan[0]))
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
            u, sig = self._actor(xn, bar.grad_x, rho, w, features=bar.features, ff=_ff(ctx, l))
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

    def act(self, ctx: StepContext) -> np.ndarray:
        """The applied control u_i(k) = sat(W_aᵀ σ_a(x_Ni(k), ρ = 1) + L̂ ∇B_i(x_i(k))) (eq. 19), (M, 2)."""
        xn, bar = self._stage0(ctx)
        if self._plan_u is not None:          # the guard's conflict plan for this step
            return self._plan_u.copy()
        w = self.w if self._step_weights is None else self._step_weights
        u, _ = self._actor(xn, bar.grad_x, 1.0, w, self._backup_action, ctx.pose, bar.features, ff=_ff(ctx, 0))
        return u
