"""SL-DMPC's actor learning by descent on the exact horizon cost: Theorem 1's monotone decrease, checked.

At every step k each robot i predicts the horizon with its current explicit policy (eq. 19 plus the relative
features), exchanging predicted poses with its neighbours as in the paper's learner, and accumulates its share
of the barrier-augmented horizon cost of eq. (7)

    J̄_N = Σ_{l=0}^{N−1} Σ_i ( |N̄_i| ‖x_i(l)‖²_Q + ‖u_i(l)‖²_R + μ B_i(l) ) + Σ_i ( ‖x_i(N)‖²_{P_i} + μ B_i(N) )

(Σ_i ‖x_Ni‖²_{Q_i} = Σ_i |N̄_i| ‖x_i‖²_Q; the l = 0 state term is a constant and left out). A backward
(adjoint) pass then gives every robot the exact gradient of J̄_N with respect to its own control sequence:

    λ_i(N) = ∂c_N/∂q_i(N),   λ_i(l) = ∂c_l/∂q_i(l) + A_i(l)ᵀ λ_i(l+1),   ∂J̄_N/∂u_i(l) = 2 R u_i(l) + B_iᵀ λ_i(l+1)

in pose coordinates (A_i, B_i the Jacobians of the Euler prediction). The cost of robot j depends on the
positions of the robots it listens to (eq. 23) and an inter-robot barrier on both robots of the pair, so the
parts of ∂c/∂q_i that belong to neighbours arrive as messages: j sends R(θ_j) ∂c_j/∂e_j,xy back along each
reverse graph link, and the negative pair-barrier gradient back along each collision link (both counted in
the network audit). Nothing is differentiated by a framework: the rollout, the adjoint pass and the weight step
are the compiled kernels of :mod:`sldmpc_agents.kernels`; this class decides what to try and keeps what holds.

The update: each robot turns its gradient into a target change of its inputs, Δu(l) = −∂J̄_N/∂u(l) / (2R)
(the Newton step of the input cost), clipped to its trust radius and zeroed where an input is saturated; it
maps that target onto its weights by the chain rule through the features (W_a: σ_a, L̂: ∇B, W_o: φ), scaled to
match the target in the least-squares sense. A backtracking line search over the step then predicts the
horizon again with the candidate weights: the update is accepted only if J̄_N decreases (Armijo) and every
predicted constraint margin stays positive — or, for a robot already inside a constraint, does not get
worse. Otherwise the previous weights are kept. Every step logs J̄_N before and after.
"""

from __future__ import annotations

import numpy as np

from .kernels import adjoint as kadj
from .kernels import rollout as kroll
from .learner import _NONE1B, _NONE3, Rollout, StepContext, TeamLearner, Weights, _c

__all__ = ["DescentLearner", "Rollout"]


class DescentLearner(TeamLearner):
    """All robots' descent learners (see the module docstring); the guard and initialisation are the
    paper learner's, the critic is not used."""

    uses_critic = False
    default_heading = "pose"   # the adjoint does not use ∇_x B's e_θ entry (see SLDMPCConfig.barrier_heading)

    def __init__(self, model, config, network, weights: Weights | None = None, rng=None) -> None:
        super().__init__(model, config, network, weights, rng)
        self.trust = np.full(self.m, config.trust_radius)
        self.state_weight = model.graph.num_users[:, None] * model.q_weights[None]     # |N̄_i| Q, (M, 4)
        # Priority for the yield rule of the guard: the robot further ahead in the formation keeps going.
        order = np.lexsort((np.arange(self.m), -model.offsets[:, 0]))
        self.rank = np.empty(self.m, dtype=int)
        self.rank[order] = np.arange(self.m)
        self._last_plan: tuple[int, np.ndarray] | None = None
        self._adam: list | None = None
        self._converged, self._converged_count, self._quiet, self._last_total = False, 0, 0, np.inf
        self.valid_actor = np.concatenate((self.valid, self.valid), axis=1)     # real rows of W_a (M, 2n)
        self.log: list[tuple[int, float, float]] = []
        """(k, J̄_N before, J̄_N after) of every control step that learned (after = before when no update was
        accepted; the J̄_N of the weights in force, after a reset to u⁰ when u⁰ was cheaper)."""
        self.stats.update({"descent_accepted": 0, "descent_rejected": 0, "descent_converged": 0,
                           "descent_decrease": 0.0, "guard_yields": 0, "guard_plans": 0, "gradients": 0,
                           "initial_resets": 0, "shield_interventions": 0, "descent_skipped": 0})

    # ------------------------------------------------------------------ prediction
    def rollout(self, ctx: StepContext, w: Weights | None = None, record: bool = False,
                backup: tuple[np.ndarray, np.ndarray] | None = None, perturb: np.ndarray | None = None,
                sequence: np.ndarray | None = None, mu: float | None = None) -> Rollout:
        """Predict the horizon with weights ``w`` (default: the current ones) and cost it; ``perturb``
        (N, M, 2) is added to the policy's unsaturated output at each stage (for gradient checks);
        ``sequence`` (N, M, 2) replaces the policy by these inputs (an open-loop plan, within the speed band of
        :meth:`_speed_band`)."""
        self.stats["forward_rollouts"] += 1
        return self.kernel_rollout(ctx, w, record, backup, perturb, sequence, mu=mu)

    def stop_margin(self, q: np.ndarray) -> np.ndarray:
        """(M,) the smallest obstacle margin s at the point where each robot would stand after braking at full
        deceleration, heading held, from the pose q (M, 4) (the horizon's last predicted one): the terminal
        condition of ``SLDMPCConfig.terminal_stop``. Obstacles only: they stay where they are, while a
        neighbour's last predicted state is its plan, not a commitment."""
        out = np.full(len(q), np.inf)
        oc, r_o, rho_o = self._barrier_args()[:3]
        kroll.stop_margins(_c(q), float(self.model.u_max[0]), oc, r_o, rho_o, out)
        return out

    def sequence_cost(self, ctx: StepContext, u_seq: np.ndarray) -> float:
        """J̄_N of an open-loop input sequence (N, M, 2) (already within the limits): the function whose
        gradient :meth:`gradient` returns (for tests)."""
        return self.kernel_rollout(ctx, sequence=u_seq, band=False).total

    # ------------------------------------------------------------------ adjoint
    def gradient(self, ctx: StepContext, ro: Rollout, w: Weights | None = None,
                 closed_loop: bool = False, mu: float | None = None) -> np.ndarray:
        """∂J̄_N/∂u_i(l) (N, M, 2) of a recorded rollout (the compiled :func:`sldmpc_agents.kernels.adjoint.gradient`).

        ``closed_loop=False``: the inputs held as an open-loop sequence. ``closed_loop=True``: the gradient with
        respect to the *unsaturated* policy output ũ_i(l) when the later inputs follow the policy, i.e. the
        costates also carry the policy's feedback through the formation errors x_Ni (eq. 19's W_aᵀσ_a term;
        each robot sends the blocks of its neighbours back along the reverse links). Zero on saturated inputs.
        The feedback through L̂∇B and the relative features is not differentiated (it needs the barrier's
        Hessian); the line search keeps every accepted step a decrease regardless.
        """
        w = self.w if w is None else w
        self.stats["gradients"] = self.stats.get("gradients", 0) + 1
        mu = self.cfg.mu if mu is None else mu
        net, nhor = self.net, self.horizon
        use_barrier = bool(self.cfg.barrier_policy)
        kp = 4 if self._braking else 2
        # the messages of the backward pass: costate parts along reverse graph links (and, closed loop, the
        # policy's feedback blocks), pair-barrier derivatives back along the collision links where active
        e = self.model.graph.num_edges
        if self.nb > 1:
            net._count("reverse", nhor * e, 2)
            if closed_loop:
                net._count("reverse", (nhor - 1) * e, 4)
        if use_barrier and net.max_partners:
            act = ro.active
            net._count("collision_reverse", int(act[1:].sum()) * net._num_partner_links, kp)
        b = ro.barrier
        ff = ctx.feedforward
        return kadj.gradient(ro.q, ro.x, ro.u, ro.pre, ro.sig, b[3], b[4], b[5], b[6], ro.active, use_barrier, kp,
                             _NONE3 if ff is None else _c(ff), ff is not None, self._nbr, net.partner_index,
                             self._eta, self._p_term, self._state_weight, self._rw, self._umax, float(self.model.dt),
                             float(self.cfg.scale_x), w.actor, bool(closed_loop), bool(self.cfg.stage_features),
                             float(mu))

    # ------------------------------------------------------------------ the update
    def _direction(self, ro: Rollout, grad: np.ndarray, frozen: np.ndarray | None = None
                   ) -> tuple[Weights, np.ndarray, float]:
        """Weight step (as a Weights of increments), its first-order input change (N, M, 2) and the predicted
        change of J̄_N; ``frozen`` (M,) robots do not move (the compiled
        :func:`sldmpc_agents.kernels.adjoint.direction`)."""
        b = ro.barrier
        d_actor, d_gain, d_obs, pred, dj = kadj.direction(
            ro.pre, grad, ro.sig, b[1][:-1], b[7][:-1], bool(self._features), bool(self.cfg.learn_L),
            float(self.cfg.gain_step_scale), self._umax, self._rw, np.ascontiguousarray(self.trust, dtype=float),
            _NONE1B if frozen is None else np.ascontiguousarray(frozen, dtype=np.bool_), frozen is not None)
        step = Weights(d_actor, d_gain, np.zeros(0), np.zeros(0), np.zeros(0), d_obs)
        return step, pred, float(dj)

    def _candidate(self, step: Weights, alpha: float) -> Weights:
        w = self.w.copy()
        w.actor += alpha * step.actor
        w.gain += alpha * step.gain
        w.obstacle += alpha * step.obstacle
        if self.cfg.weight_cap > 0:
            norm = np.sqrt(np.sum(w.actor ** 2, axis=(1, 2)))
            w.actor *= np.minimum(1.0, self.cfg.weight_cap / np.maximum(norm, 1e-12))[:, None, None]
        return w

    @staticmethod
    def _violating(margins: np.ndarray, now: np.ndarray) -> np.ndarray:
        """(M,) robots whose predicted margin does not stay positive — or, for a robot inside a constraint
        already, shrinks."""
        return ~((margins > 0.0) | ((now <= 0.0) & (margins >= now)))

    @classmethod
    def _safe(cls, margins: np.ndarray, now: np.ndarray) -> bool:
        """No robot is :meth:`_violating`."""
        return not cls._violating(margins, now).any()

    def learn_step(self, ctx: StepContext) -> None:
        """One step of learning and safety checking (the paper learner's sweeps and guard for
        ``learner="paper"``)."""
        cfg = self.cfg
        if cfg.learner == "paper":
            return super().learn_step(ctx)
        self._backup_action = None
        self._plan_u = None
        now = self._stage0(ctx)[1].min_s
        learning = cfg.learner == "descent" and cfg.learn
        ro = self.rollout(ctx, record=True)
        base_safe = self._safe(ro.margins, now)
        if learning and base_safe and self._settled(ro.total):
            # Nothing worth learning was found at the previous step and the predicted cost keeps falling along
            # the same trajectory: the previous step's certificate carries over (re-checked every few steps).
            self._quiet += 1
            self._last_total = ro.total
            self.stats["descent_skipped"] += 1
            self.log.append((ctx.k, ro.total, ro.total))
            return
        self._quiet = 0
        far = None
        if learning and cfg.learn_near_constraints:
            # Away from constraints the learned correction buys little and biases the formation's slow mode (a
            # chain settles slowly into its slots); robots with nothing in feature range (without features:
            # no active barrier) over the horizon run u⁰.
            near = ro.barrier[7].any(axis=(0, 2)) if self._features else (ro.barrier[0] > 0).any(axis=0)
            far = ~near
            if far.any() and not self._at_initial(far):
                self.w.restore_rows(self.initial, far, actor_only=True)
                ro = self.rollout(ctx, record=True)
                base_safe = self._safe(ro.margins, now)
            if far.all():
                learning = False
        if learning and cfg.reset_to_initial and not self._at_initial():
            # u⁰ is a policy too: when it predicts a cheaper safe horizon than the learned one, start from it
            w0 = self._u0_weights()
            r0 = self.rollout(ctx, w0, record=True)
            if self._safe(r0.margins, now) and (r0.total < ro.total or not base_safe):
                self.w, ro, base_safe = w0, r0, True
                self.stats["initial_resets"] = self.stats.get("initial_resets", 0) + 1
        if learning:
            self.stats["sweeps"] += 1
            accepted = None
            before = ro.total
            for _ in range(cfg.descent_iterations):
                nxt = self._descend(ctx, ro, base_safe, now, frozen=far)
                if nxt is None:
                    break
                accepted, ro, base_safe = nxt, nxt, True
            self.log.append((ctx.k, before, ro.total if accepted is not None else before))
            self._converged = accepted is None and self.stats["descent_converged"] > self._converged_count
            self._converged_count = self.stats["descent_converged"]
            self._last_total = ro.total
            if accepted is not None:
                return
        if base_safe:
            return
        if not cfg.guard:
            self.stats["predicted_violations_accepted"] += 1
            return
        # the guard: the current policy is predicted to violate a constraint
        self.stats["guard_rejections"] += 1
        if self._at_initial() and ro.u is not None:
            w0, r0 = self.w, ro                     # the prediction just made is u⁰'s
        else:
            w0 = self._u0_weights()
            r0 = self.rollout(ctx, w0, record=True)
        self.stats["guard_fallbacks"] += 1
        self.w = w0
        if self._safe(r0.margins, now):
            return
        if not cfg.guard_backup:        # the spec's behaviour: apply u⁰ regardless
            self.stats["guard_unsafe"] += 1
            self.stats["predicted_violations_accepted"] += 1
            return
        if self._plan(ctx, r0, now):
            return
        margins = self._resolve(ctx, r0.margins, now, w0)
        if not self._safe(margins, now):
            self.stats["guard_unsafe"] += 1
            self.stats["predicted_violations_accepted"] += 1

    # ------------------------------------------------------------------ offline training
    def weight_gradient(self, ro: Rollout, grad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The chain rule from ∂J̄_N/∂ũ (N, M, 2) to the actor weights: (∂/∂W_a, ∂/∂L̂, ∂/∂W_o)."""
        sig, gx, phi = ro.sig, ro.barrier[1][:-1], ro.barrier[7][:-1]
        g_a = np.einsum("lmf,lmu->mfu", sig, grad)
        g_l = np.einsum("lmu,lmf->muf", grad, gx) if self.cfg.learn_L else np.zeros_like(self.w.gain)
        g_o = np.einsum("lmf,lmu->mfu", phi, grad) if self._features else np.zeros_like(self.w.obstacle)
        return g_a, g_l, g_o

    def train_step(self, ctx: StepContext) -> None:
        """One step of offline learning: every robot moves its weights along the exact closed-loop gradient of
        the horizon cost predicted from the current state, with Adam (a step size that does not depend on the
        scale of J̄_N, which spans four orders of magnitude between a scrambled start and cruise). The weights
        are shared across the states of all episodes, so the frozen result is the policy that is good on
        average over what training visited, not one adapted to the last state. The guard still checks what is
        applied during training (the shield: u⁰, a conflict plan or the yield rule for this step only)."""
        cfg = self.cfg
        self._backup_action = None
        self._plan_u = None
        self._step_weights = None
        ro = self.rollout(ctx, record=True)
        if np.isfinite(ro.total):
            grad = self.gradient(ctx, ro, closed_loop=cfg.closed_loop_gradient)
            blocks = self.weight_gradient(ro, grad)
            if self._adam is None:
                self._adam = [(np.zeros_like(b), np.zeros_like(b)) for b in blocks] + [0]
            t = self._adam[-1] + 1
            self._adam[-1] = t
            b1, b2 = 0.9, 0.999
            steps = []
            for (m1, m2), g in zip(self._adam[:-1], blocks):
                m1 *= b1
                m1 += (1 - b1) * g
                m2 *= b2
                m2 += (1 - b2) * g * g
                steps.append(cfg.offline_learning_rate * (m1 / (1 - b1 ** t)) / (np.sqrt(m2 / (1 - b2 ** t)) + 1e-8))
            cand = self.w.copy()
            cand.actor -= steps[0] * (self.valid_actor[:, :, None])
            cand.gain -= cfg.gain_step_scale * steps[1]
            cand.obstacle -= steps[2]
            if cand.finite():
                self.w = cand
            self.stats["sweeps"] += 1
        self.shield_step(ctx)

    def shield_step(self, ctx: StepContext) -> None:
        """The one-rollout shield of the ``shielded`` deployment mode: predict the horizon with the frozen
        policy; if a constraint would be violated, use u⁰ for this step, or the guard's last resorts if u⁰ is
        unsafe too. The frozen weights never change."""
        self._backup_action = None
        self._step_weights = None
        self._plan_u = None
        now = self._stage0(ctx)[1].min_s
        if self._safe(self.rollout(ctx).margins, now):
            return
        self.stats["shield_interventions"] = self.stats.get("shield_interventions", 0) + 1
        w0 = self._u0_weights()
        r0 = self.rollout(ctx, w0)
        frozen = self.w
        if not self._safe(r0.margins, now):
            self.w = w0
            if not self._plan(ctx, r0, now):
                margins = self._resolve(ctx, r0.margins, now, w0)
                if not self._safe(margins, now):
                    self.stats["guard_unsafe"] += 1
        self._step_weights = w0
        self.w = frozen

    def _settled(self, total: float) -> bool:
        """The previous learning step found no descent worth taking, this prediction costs no more than that
        one did, and fewer than ``cfg.quiet_steps`` steps were skipped in a row."""
        return (self.cfg.quiet_steps > 0 and self._converged and self._quiet < self.cfg.quiet_steps
                and total <= self._last_total * (1.0 + 1e-6))

    def _u0_weights(self) -> Weights:
        """The current weights with the actor (W_a, L̂, W_o) reset to u⁰'s; the critic is kept."""
        w0 = self.w.copy()
        w0.restore_rows(self.initial, actor_only=True)
        return w0

    def _at_initial(self, rows: np.ndarray | slice = slice(None)) -> bool:
        """Whether the actor (of ``rows``) is u⁰'s (then u⁰'s prediction is the one just made: no need to
        repeat it)."""
        w, w0 = self.w, self.initial
        return (np.array_equal(w.actor[rows], w0.actor[rows]) and np.array_equal(w.gain[rows], w0.gain[rows])
                and not w.obstacle[rows].any())

    def _descend(self, ctx: StepContext, ro: Rollout, base_safe: bool, now: np.ndarray,
                 frozen: np.ndarray | None = None) -> Rollout | None:
        """Try a descent step from the weights that produced ``ro`` (``frozen`` robots keep theirs); the
        accepted candidate's (recorded) rollout, or None (the weights are then unchanged)."""
        cfg = self.cfg
        if not np.isfinite(ro.total):
            self.stats["nonfinite_events"] += 1
            return None
        grad = self.gradient(ctx, ro, closed_loop=cfg.closed_loop_gradient)
        step, pred, dj = self._direction(ro, grad, frozen)
        before = ro.total
        if base_safe and -dj <= cfg.descent_tolerance * (1.0 + before):
            self.stats["descent_converged"] += 1
            return None
        alpha = 1.0
        for _ in range(cfg.line_search_steps):
            cand = self._candidate(step, alpha)
            rc = self.rollout(ctx, cand, record=True)
            ok = self._safe(rc.margins, now) and np.isfinite(rc.total)
            if ok and (not base_safe or rc.total <= before + 1e-4 * alpha * dj):
                if not cand.finite():
                    self.stats["nonfinite_events"] += 1
                    break
                self.w = cand
                grow = 1.5 if alpha == 1.0 else 1.0
                moved = step.actor.any(axis=(1, 2)) | step.obstacle.any(axis=(1, 2))
                self.trust = np.where(moved, np.minimum(self.trust * grow, cfg.trust_radius_max), self.trust)
                self.stats["descent_accepted"] += 1
                self.stats["descent_decrease"] += before - rc.total
                return rc
            alpha *= 0.5
        self.trust = np.maximum(self.trust * 0.5, 1e-3)
        self.stats["descent_rejected"] += 1
        return None

    # ------------------------------------------------------------------ the guard's last resorts
    def _plan(self, ctx: StepContext, r0: Rollout, now: np.ndarray) -> bool:
        """Resolve a predicted conflict the way a DMPC step would: descend on J̄_N over the open-loop input
        sequence (the exact adjoint gradient, projected on the input limits), starting from u⁰'s inputs or
        the previous conflict plan shifted by a step, with a line search that accepts a step only if it lowers
        J̄_N without shrinking the worst margin of a robot below what is safe. The barrier terms of J̄_N push
        the robots apart and the formation terms keep them going, so a conflict is resolved by moving, not by
        stopping. True if a safe plan was found; its first inputs are applied this step."""
        cfg = self.cfg
        umax = self.model.u_max
        mu = cfg.plan_barrier_weight
        starts = [np.array(self.rollout(ctx, record=True, w=self.w).u) if r0.u is None else np.array(r0.u)]
        if self._last_plan is not None and self._last_plan[0] == ctx.k - 1:
            prev = self._last_plan[1]
            starts.append(np.concatenate((prev[1:], prev[-1:]), axis=0))
        best = None
        for seq in starts:
            ro = self.rollout(ctx, record=True, sequence=seq, mu=mu)
            if best is None or self._plan_key(ro, now) < self._plan_key(best, now):
                best, best_seq = ro, seq
        ro, seq = best, best_seq
        step = 0.5 / self.r / (1.0 + mu)
        for _ in range(cfg.plan_iterations):
            if self._safe(ro.margins, now):
                break
            g = self.gradient(ctx, ro, mu=mu)
            # the Newton step of the input cost, within a trust region on the input change
            alpha, moved = min(1.0, 1.0 / max(float(np.abs(step * g).max()), 1e-12)), False
            for _ in range(cfg.line_search_steps + 2):
                cand = np.clip(seq - alpha * step * g, -umax, umax)
                rc = self.rollout(ctx, record=True, sequence=cand, mu=mu)
                if self._plan_key(rc, now) < self._plan_key(ro, now):
                    seq, ro, moved = cand, rc, True
                    break
                alpha *= 0.5
            if not moved:
                break
        self.stats["guard_plans"] = self.stats.get("guard_plans", 0) + 1
        if not self._safe(ro.margins, now):
            return False
        self._plan_u = ro.u[0]            # the first inputs as predicted (within the speed band)
        self._last_plan = (ctx.k, seq)
        return True

    @staticmethod
    def _plan_key(ro: Rollout, now: np.ndarray) -> tuple[float, float]:
        """Order of plans (smaller is better): first by how far the robots are from their margin requirements,
        then by J̄_N."""
        need = np.where(now <= 0.0, now, 1e-6)
        return (float(np.maximum(need - ro.margins, 0.0).sum()), ro.total)

    def _partner_frame(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each collision partner in the robot's body frame, from its own heading and the partner's sensed
        position: (in front, within ±70° of the heading (M, C) bool; lateral offset (M, C); squared distance)."""
        d = self.net.gather("collision", pose[:, :2]) - pose[:, None, :2]
        c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
        d2 = (d * d).sum(-1)
        ahead = (self.net.partner_mask > 0) & (c * d[..., 0] + s * d[..., 1] > 0.35 * np.sqrt(np.maximum(d2, 1e-18)))
        return ahead, c * d[..., 1] - s * d[..., 0], d2

    def _resolve(self, ctx: StepContext, margins: np.ndarray, now: np.ndarray, w0: Weights) -> np.ndarray:
        """When even u⁰ is predicted unsafe, resolve the conflict instead of halting everyone: first, in every
        flagged pair of robots only the one behind (lower formation priority) yields — brakes — while the one
        ahead goes on with its policy; then the robots still flagged (by obstacles) weaken their formation term
        so that the barrier term dominates. No robot that is ahead in a conflict is ever made to stop, so a
        chaser can always be outrun and a conflict always has a robot that keeps moving. The choice holds for
        this step only: the next step starts again from the learned policy."""
        self.w = w0
        flagged = self._violating(margins, now)
        alpha = np.ones(self.m)
        brake = np.zeros(self.m, dtype=bool)
        yaw = np.zeros(self.m)
        partners, valid = self.net.partner_index, self.net.partner_mask > 0
        safe_idx = np.maximum(partners, 0)
        for level in ("yield", 0.5, 0.0):
            if level == "yield":
                # A flagged robot yields to a flagged partner that is in front of it (it is the chaser); when
                # each is in front of the other (head-on), the one lower in the formation order yields.
                ahead, lateral, dist2 = self._partner_frame(ctx.pose)
                ahead_back = np.zeros_like(ahead)          # whether I am in front of my partner (its view)
                for c in range(partners.shape[1]):
                    j = safe_idx[:, c]
                    back = (self.net.partner_index[j] == np.arange(self.m)[:, None]) & ahead[j]
                    ahead_back[:, c] = back.any(axis=1)
                pf = valid & flagged[safe_idx]
                gives = pf & ahead & (~ahead_back | (self.rank[safe_idx] < self.rank[:, None]))   # (M, C)
                yields = flagged & gives.any(axis=1)
                if not yields.any():
                    continue
                brake = brake | yields
                # ... and steers to pass: away from the side of the nearest robot it yields to
                d2 = np.where(gives, dist2, np.inf)
                side = np.take_along_axis(lateral, d2.argmin(axis=1)[:, None], axis=1)[:, 0]
                side = np.where(np.abs(side) > 0.05, -np.sign(side), self.model.turn_preference)
                yaw = np.where(yields, self.cfg.yield_yaw_rate * side, yaw)
                self.stats["guard_yields"] += int(yields.sum())
            else:
                alpha = np.where(flagged & ~brake, level, alpha)
            margins = self.rollout(ctx, w0, backup=(alpha, brake, yaw)).margins
            bad = self._violating(margins, now)
            if not bad.any():
                break
            flagged = flagged | bad
        self._backup_action = (alpha, brake, yaw)
        self.stats["guard_backups"] += 1
        self.stats["guard_brakes"] += int(brake.any())
        return margins
