"""Classic numerical DMPC baseline: cooperative distributed NMPC with Jacobi iterations (spec §5.1).

Every robot i owns one nonlinear program, built once with CasADi and solved at every step:

* decision variables: its input sequence ``U_i = (u_i(k) .. u_i(k+N-1))`` (N, 2) and, because the NLP is
  written in multiple-shooting form, its predicted poses ``q_i(k) .. q_i(k+N)`` (N+1, 4);
* dynamics: the model's prediction integrator (``model.prediction_integrator``, Euler by default);
* objective: the part of the global cost (eq. 5 plus the terminal costs ``||x_j(k+N)||^2_{P_j}``) that
  depends on ``U_i``. The errors ``x_l`` that move with ``U_i`` are those of ``l`` in ``N̄_i`` (robot i
  and the robots that listen to it); all other robots' plans are frozen at the previous Jacobi iterate
  (Stewart-Venkat-Rawlings cooperative scheme). ``DMPCConfig.cost_weighting`` chooses how often each of
  these errors is counted (see there);
* hard constraints for ``tau = k+1 .. k+N``: ``||p_i - o||^2 >= r_o^2`` for every obstacle and
  ``||p_i - p_j^{(p-1)}||^2 >= r_c^2`` for the robots j of the collision set C_i (robots within the
  sensing radius, at most ``max_partners``), plus ``|u| <= u_max``. If the hard problem fails (infeasible
  or not converged) it is re-solved with slack variables penalised by ``slack_penalty * ||s||_1`` (one
  slack per obstacle and per partner, shared over the horizon: the deepest violation is penalised).

Each Jacobi iteration relaxes ``U_i^p = w U_i^* + (1 - w) U_i^{p-1}``; after ``max_iterations``
iterations the first input is applied. The next step starts its Jacobi iterate from the shifted plan
(ending with the local LQR input), and each solver from its own shifted last optimum (poses and inputs).

Solvers (``DMPCConfig.solver``): IPOPT (tol 1e-6, max_iter 200), or CasADi's ``sqpmethod`` with the
``qrqp`` active-set QP solver, exact Hessian with its negative eigenvalues clipped (the obstacle
constraints are concave, and qrqp needs convex QPs). Build time is spent in the constructor only.

Communication (what each NLP is allowed to see): per iteration robot j sends its predicted poses
``q_j(k..k+N)`` (N+1, 4) to its in-neighbours, out-neighbours and collision-set partners, and its
predicted consensus vector ``eps_j(k..k+N)`` (N+1, 2) of eq. (23) to its in-neighbours (they need it for
the part of j's error that they move). :meth:`DMPCController.act` delivers these messages through an
explicit per-agent inbox, built only from those links. All robots' NLPs are solved one after another in
a Python loop because this is one process; on real robots they would run in parallel, one per robot.
The messages are exchanged inside the controller, instantly: the env's simulated message delays only
affect what the observations contain.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from formation_env import wrap_angle

__all__ = ["DMPCConfig", "DMPCController", "formation_error_casadi", "formation_error_np"]


def _solve(solver, **args):
    """``solver(**args)``, with a Ctrl-C during the solve raised as ``KeyboardInterrupt`` (CasADi reports it as a
    ``RuntimeError`` ending in "KeyboardInterrupt", which would read as a failed run and print a traceback)."""
    try:
        return solver(**args)
    except RuntimeError as err:
        if str(err).rstrip().endswith("KeyboardInterrupt"):
            raise KeyboardInterrupt from None
        raise


@dataclass(frozen=True)
class DMPCConfig:
    """Settings of the DMPC baseline (defaults: spec §5.1, real-time variant)."""

    solver: Literal["ipopt", "sqp"] = "ipopt"
    """NLP solver: ``"ipopt"`` (interior point) or ``"sqp"`` (CasADi ``sqpmethod`` with the ``qrqp`` QP solver)."""
    max_iterations: int = 1
    """Jacobi iterations p_max per step (1: real-time variant; 3: the spec's iterated variant)."""
    relaxation: float = 0.5
    """w in ``U^p = w U^* + (1 - w) U^{p-1}`` (0 < w <= 1; 1 applies each local optimum unrelaxed)."""
    max_partners: int = 4
    """Collision-set slots per NLP (nearest robots within the sensing radius; farther ones are dropped)."""
    cost_weighting: Literal["global", "local"] = "global"
    """How often the error x_l (l in N̄_i) is counted in agent i's stage cost. ``"global"``: |N̄_l| times,
    exactly as in the global cost sum_j ||x_Nj||^2 (the cooperative scheme); ``"local"``: as often as it
    appears in sum_{j in N̄_i} ||x_Nj||^2, the literal formula of spec §5.1."""
    slack_penalty: float = 1e4
    """Weight of ||slack||_1 in the soft fallback problem."""
    tol: float = 1e-6
    """IPOPT tolerance (``ipopt.tol``); for SQP the primal/dual tolerances."""
    max_solver_iterations: int = 200
    """IPOPT ``max_iter``; SQP uses ``min(this, 50)`` major iterations."""
    constraint_margin: float = 1e-3
    """Added to every constraint radius inside the NLP [m]: absorbs the solvers' constraint tolerance
    (IPOPT accepts violations of 1e-4 in the squared distances), so that the closed loop stays outside
    r_o and r_c and not just within tolerance of them."""
    solver_options: dict | None = None
    """Extra CasADi ``nlpsol`` options merged over the defaults (e.g. ``{"ipopt.max_iter": 100}``)."""
    terminal_lqr_warm_start: bool = True
    """When shifting the plan, append ``K_i e_i(k+N)`` (local LQR) instead of repeating the last input."""
    solver_guess: Literal["solution", "iterate"] = "solution"
    """Initial guess of each NLP solve. ``"solution"``: the robot's last NLP optimum (inputs and poses,
    shifted by one step at a new time step; multiple shooting absorbs the defect at the current pose).
    ``"iterate"``: the relaxed Jacobi iterate and its rollout, which can violate the non-convex obstacle
    constraints and then stalls the SQP solver."""

    def __post_init__(self) -> None:
        if self.solver not in ("ipopt", "sqp"):
            raise ValueError(f"DMPCConfig.solver must be 'ipopt' or 'sqp', got {self.solver!r}")
        if not isinstance(self.max_iterations, int) or self.max_iterations < 1:
            raise ValueError(f"DMPCConfig.max_iterations must be an integer >= 1, got {self.max_iterations!r}")
        if not 0.0 < self.relaxation <= 1.0:
            raise ValueError(f"DMPCConfig.relaxation must be in (0, 1], got {self.relaxation!r}")
        if not isinstance(self.max_partners, int) or self.max_partners < 0:
            raise ValueError(f"DMPCConfig.max_partners must be an integer >= 0, got {self.max_partners!r}")
        if self.cost_weighting not in ("global", "local"):
            raise ValueError(f"DMPCConfig.cost_weighting must be 'global' or 'local', got {self.cost_weighting!r}")
        if not self.slack_penalty > 0:
            raise ValueError(f"DMPCConfig.slack_penalty must be > 0, got {self.slack_penalty!r}")
        if not self.constraint_margin >= 0:
            raise ValueError(f"DMPCConfig.constraint_margin must be >= 0, got {self.constraint_margin!r}")
        if not self.tol > 0:
            raise ValueError(f"DMPCConfig.tol must be > 0, got {self.tol!r}")
        if self.solver_guess not in ("solution", "iterate"):
            raise ValueError(f"DMPCConfig.solver_guess must be 'solution' or 'iterate', got {self.solver_guess!r}")
        if not isinstance(self.max_solver_iterations, int) or self.max_solver_iterations < 1:
            raise ValueError(f"DMPCConfig.max_solver_iterations must be an integer >= 1, "
                             f"got {self.max_solver_iterations!r}")


# ---------------------------------------------------------------------------------------------------
# Symbolic building blocks
# ---------------------------------------------------------------------------------------------------


def _error_from_eps(eps, q, theta_r, v_r):
    """[R(theta)^T eps ; theta_r - theta ; v_r - v] for one robot (CasADi or float inputs)."""
    c, s = ca.cos(q[2]), ca.sin(q[2])
    return ca.vertcat(c * eps[0] + s * eps[1], -s * eps[0] + c * eps[1], theta_r - q[2], v_r - q[3])


def formation_error_casadi(q, kappa, eta, theta_r, v_r):
    """Corrected eq. (23) for one robot, symbolic (the CasADi twin of ``formation_env.formation``).

    ``eps_i = kappa_i - eta_i p_i`` with the context ``kappa_i = sum_j c_ij (p_j + R_r(d_i - d_j)) +
    s_i (p_r + R_r d_i)``, which holds everything robot i receives; then ``e_i = [R(theta_i)^T eps_i ;
    theta_r - theta_i ; v_r - v_i]``. The heading error is not wrapped: the caller keeps theta_i within
    pi of theta_r (the NLP needs a smooth function).

    Args:
        q: (4,) pose (px, py, theta, v) [m, m, rad, m/s], SX/MX/DM or array.
        kappa: (2,) context [m].
        eta: h_i + s_i.
        theta_r, v_r: leader heading [rad] and speed [m/s].

    Returns:
        (4, 1) error e_i.
    """
    eps = ca.vertcat(kappa[0] - eta * q[0], kappa[1] - eta * q[1])
    return _error_from_eps(eps, q, theta_r, v_r)


def _step_casadi(q, u, dt: float, method: str):
    """One prediction step (spec §1.2) without angle wrapping."""
    th, v = q[2], q[3]
    v_pos = v + dt * u[0] if method == "semi_implicit" else v
    return ca.vertcat(q[0] + dt * v_pos * ca.cos(th), q[1] + dt * v_pos * ca.sin(th), th + dt * u[1],
                      v + dt * u[0])


def _rollout(q0: np.ndarray, u: np.ndarray, dt: float, method: str) -> np.ndarray:
    """Predicted poses (M, N+1, 4) from poses (M, 4) and input plans (M, N, 2), heading unwrapped."""
    m, n = u.shape[:2]
    q = np.empty((m, n + 1, 4))
    q[:, 0] = q0
    semi = method == "semi_implicit"
    for t in range(n):  # the horizon recursion is sequential; robots are vectorised
        th, v = q[:, t, 2], q[:, t, 3]
        v_new = v + dt * u[:, t, 0]
        v_pos = v_new if semi else v
        q[:, t + 1, 0] = q[:, t, 0] + dt * v_pos * np.cos(th)
        q[:, t + 1, 1] = q[:, t, 1] + dt * v_pos * np.sin(th)
        q[:, t + 1, 2] = th + dt * u[:, t, 1]
        q[:, t + 1, 3] = v_new
    return q


class _Layout:
    """Named blocks of a flat vector; a numpy (T, d) block in C order equals CasADi's vec of (d, T)."""

    def __init__(self) -> None:
        self.blocks: list[tuple[str, int, int]] = []
        self.syms: dict[str, ca.SX] = {}

    def add(self, name: str, rows: int, cols: int) -> ca.SX:
        sym = ca.SX.sym(name, rows, cols)
        self.blocks.append((name, rows, cols))
        self.syms[name] = sym
        return sym

    @property
    def vector(self) -> ca.SX:
        return ca.vertcat(*[ca.vec(self.syms[n]) for n, _, _ in self.blocks]) if self.blocks else ca.SX(0, 1)

    @property
    def size(self) -> int:
        return sum(r * c for _, r, c in self.blocks)

    def pack(self, values: dict[str, np.ndarray]) -> np.ndarray:
        out = [np.asarray(values[n], float).reshape(c, r).ravel() for n, r, c in self.blocks]
        return np.concatenate(out) if out else np.zeros(0)

    def unpack(self, vec: np.ndarray, name: str) -> np.ndarray:
        off = 0
        for n, r, c in self.blocks:
            if n == name:
                return np.asarray(vec[off:off + r * c]).reshape(c, r)
            off += r * c
        raise KeyError(name)


# ---------------------------------------------------------------------------------------------------
# One robot's NLP
# ---------------------------------------------------------------------------------------------------


class _AgentProblem:
    """The NLP of robot i, built once (hard and soft versions), solved with new parameters every call."""

    def __init__(self, model, i: int, cfg: DMPCConfig) -> None:
        g = model.graph
        n = model.horizon
        self.i, self.n = i, n
        self.out = g.out_neighbors(i)
        self.n_partners = cfg.max_partners
        cons = model.constraints
        self.n_obs = cons.num_obstacles
        p_mats, _ = model.lqr()
        qw, rw = model.q_weights, model.r_weights
        users = g.users(i)
        if cfg.cost_weighting == "global":
            weight = {l: float(g.num_users[l]) for l in users}
        else:  # count x_l in sum_{j in N̄_i} ||x_Nj||^2
            weight = {l: float(sum(1 for j in users if l in g.neighborhood(j))) for l in users}
        eta = float(g.eta[i])

        self.par = par = _Layout()
        q0 = par.add("q0", 4, 1)
        ref = par.add("ref", 2, n + 1)                       # own targets theta*_i, v*_i (heading unwrapped)
        ref_out = [par.add(f"ref_out{j}", 2, n + 1) for j in self.out]    # out-neighbour j's targets
        uff = par.add("uff", 2, n)                           # slot input u*_i (0 under the leader reference)
        kappa = par.add("kappa", 2, n + 1)                   # own context of eq. (23)
        nbr_q = [par.add(f"q_out{j}", 4, n + 1) for j in self.out]
        nbr_b = [par.add(f"b_out{j}", 2, n + 1) for j in self.out]    # eps_j - p_i at the last iterate
        partners = par.add("partners", 2, n * self.n_partners) if self.n_partners else None

        var = _Layout()
        x = var.add("x", 4, n + 1)
        u = var.add("u", 2, n)
        self.var = var

        cost = 0
        dyn = [x[:, 0] - q0]
        h_obs, h_rob = [], []
        r_o2 = (cons.obstacle_constraint_radii + cfg.constraint_margin) ** 2
        r_c2 = (cons.robot_constraint_radius + cfg.constraint_margin) ** 2
        for t in range(n + 1):
            # (targets: the leader's theta_r, v_r, or each robot's own slot's under formation.reference = "slot")
            e_own = formation_error_casadi(x[:, t], kappa[:, t], eta, ref[0, t], ref[1, t])
            errs = [(i, e_own)]
            for j, qj, bj, rj in zip(self.out, nbr_q, nbr_b, ref_out):
                # eps_j is affine in p_i: the rest of j's sum was sent by j (as eps_j minus i's old term)
                errs.append((j, _error_from_eps(bj[:, t] + x[:2, t], qj[:, t], rj[0, t], rj[1, t])))
            for l, e in errs:
                if t < n:
                    cost += weight[l] * ca.dot(qw * e, e)
                else:
                    cost += ca.mtimes([e.T, ca.DM(p_mats[l]), e])
            if t < n:
                du = u[:, t] - uff[:, t]                     # ||u - u*||_R: no price on staying in the slot
                cost += ca.dot(rw * du, du)
                dyn.append(x[:, t + 1] - _step_casadi(x[:, t], u[:, t], model.dt, model.prediction_integrator))
            if t >= 1:
                p = x[:2, t]
                for k in range(self.n_obs):
                    d = p - ca.DM(cons.obstacle_centers[k])
                    h_obs.append(ca.dot(d, d) - r_o2[k])
                for c in range(self.n_partners):
                    d = p - partners[:, c * n + t - 1]
                    h_rob.append(ca.dot(d, d) - r_c2)
        g_dyn = ca.vertcat(*dyn)
        g_ineq = ca.vertcat(*h_obs, *h_rob) if (h_obs or h_rob) else ca.SX(0, 1)
        self.n_dyn, self.n_ineq = g_dyn.shape[0], g_ineq.shape[0]
        self.n_var = var.size
        # constraint order: obstacles (t-major, obstacle-minor), then partners (t-major, partner-minor)

        # variable bounds: inputs boxed, poses free except optional speed limits
        lo, hi = model.speed_limits
        x_lo, x_hi = np.full((n + 1, 4), -np.inf), np.full((n + 1, 4), np.inf)
        if lo is not None:
            x_lo[1:, 3] = lo
        if hi is not None:
            x_hi[1:, 3] = hi
        u_max = np.broadcast_to(model.u_max, (n, 2))
        lbx = var.pack({"x": x_lo, "u": -u_max})
        ubx = var.pack({"x": x_hi, "u": u_max})
        self.lbx, self.ubx = lbx, ubx

        opts = {**self._solver_options(cfg), **(cfg.solver_options or {})}
        plugin = "ipopt" if cfg.solver == "ipopt" else "sqpmethod"
        w = var.vector
        self._h_fn = ca.Function(f"dmpc_h_{i}", [w, par.vector], [g_ineq])
        hard = {"x": w, "p": par.vector, "f": cost, "g": ca.vertcat(g_dyn, g_ineq)}
        self.hard = ca.nlpsol(f"dmpc_hard_{i}", plugin, hard, opts)
        # Soft version: one slack s >= 0 per obstacle and per partner slot, shared by all stages
        # (h(tau) + s >= 0), penalised in l1. A slack per stage would make the l1 penalty the summed
        # violation, which a robot that starts inside r_o minimises by driving through the obstacle at
        # full speed; a shared slack penalises the deepest violation, so it backs off instead.
        self.n_slack = self.n_obs + self.n_partners
        s = ca.SX.sym("s", self.n_slack)
        s_stage = ca.vertcat(ca.repmat(s[:self.n_obs], n, 1), ca.repmat(s[self.n_obs:], n, 1))
        soft = {"x": ca.vertcat(w, s), "p": par.vector, "f": cost + cfg.slack_penalty * ca.sum1(s),
                "g": ca.vertcat(g_dyn, g_ineq + s_stage)}
        self.soft = ca.nlpsol(f"dmpc_soft_{i}", plugin, soft, opts)
        self._lam_hard = None                                # multiplier warm start (SQP)
        self._sqp = cfg.solver == "sqp"

    @staticmethod
    def _solver_options(cfg: DMPCConfig) -> dict:
        if cfg.solver == "ipopt":
            return {"ipopt.tol": cfg.tol, "ipopt.max_iter": cfg.max_solver_iterations, "ipopt.print_level": 0,
                    "ipopt.sb": "yes", "print_time": False}
        # The Lagrangian Hessian is indefinite once a (concave) obstacle constraint is active, and qrqp
        # needs convex QPs: clip its negative eigenvalues (without this, SQP stalls at obstacles).
        return {"qpsol": "qrqp", "convexify_strategy": "eigen-clip",
                "print_header": False, "print_iteration": False, "print_status": False, "print_time": False,
                # A QP that needs more than 50 active-set iterations comes from a stalled SQP iterate; the
                # cap bounds the time (seconds otherwise) and the outcome is the same fallback.
                "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                                  "error_on_fail": False, "max_iter": 50},
                "tol_pr": cfg.tol, "tol_du": cfg.tol, "max_iter": min(cfg.max_solver_iterations, 50),
                "error_on_fail": False}


    def solve(self, params: np.ndarray, x_guess: np.ndarray, u_guess: np.ndarray, active: np.ndarray
              ) -> "_Solution":
        """Solve with parameters ``params`` and the warm start (N+1, 4) poses, (N, 2) inputs.

        ``active`` (max_partners,) masks the partner slots: an inactive slot's constraints get lbg = -inf,
        so one NLP serves any number of partners up to ``max_partners``.
        """
        n = self.n
        lbg = np.zeros(self.n_dyn + self.n_ineq)
        ubg = np.zeros(self.n_dyn + self.n_ineq)
        ubg[self.n_dyn:] = np.inf
        if self.n_partners:
            rob = lbg[self.n_dyn + n * self.n_obs:].reshape(n, self.n_partners)
            rob[:, ~active] = -np.inf
        w0 = self.var.pack({"x": x_guess, "u": u_guess})
        args = {"x0": w0, "p": params, "lbx": self.lbx, "ubx": self.ubx, "lbg": lbg, "ubg": ubg}
        if self._sqp and self._lam_hard is not None:
            args["lam_g0"], args["lam_x0"] = self._lam_hard
        t0 = time.perf_counter()
        sol = _solve(self.hard, **args)
        stats = self.hard.stats()
        wsol = np.asarray(sol["x"]).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(wsol)))
        status = str(stats.get("return_status", "unknown"))
        if ok:
            if self._sqp:
                self._lam_hard = (np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel())
            return _Solution(self.var.unpack(wsol, "u"), self.var.unpack(wsol, "x"), float(sol["f"]), True,
                             status, False, True, time.perf_counter() - t0)
        self._lam_hard = None
        # Slacks start at the warm start's violations, so the soft problem starts feasible in the
        # inequalities; the dynamics are met by construction of the warm start.
        h0 = np.asarray(self._h_fn(w0, params)).ravel()
        h0[lbg[self.n_dyn:] == -np.inf] = 0.0
        viol = np.maximum(0.0, -h0)
        s0 = np.concatenate((viol[:n * self.n_obs].reshape(n, self.n_obs).max(axis=0, initial=0.0),
                             viol[n * self.n_obs:].reshape(n, self.n_partners).max(axis=0, initial=0.0)))
        lbx = np.concatenate((self.lbx, np.zeros(self.n_slack)))
        ubx = np.concatenate((self.ubx, np.full(self.n_slack, np.inf)))
        sol = _solve(self.soft, x0=np.concatenate((w0, s0)), p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        wsol = np.asarray(sol["x"]).ravel()[:self.n_var]
        soft_ok = bool(self.soft.stats().get("success", False)) and bool(np.all(np.isfinite(wsol)))
        return _Solution(self.var.unpack(wsol, "u") if soft_ok else None,
                         self.var.unpack(wsol, "x") if soft_ok else None, float(sol["f"]), False, status, True,
                         soft_ok, time.perf_counter() - t0)


@dataclass(frozen=True)
class _Solution:
    u: np.ndarray | None          # (N, 2) optimal inputs, None if even the soft problem failed
    x: np.ndarray | None          # (N+1, 4) the poses the solver predicts with them
    objective: float              # optimal local objective (with the slack penalty if soft)
    hard_ok: bool                 # the hard-constrained problem converged
    hard_status: str              # the solver's return status of the hard problem
    used_slack: bool              # the soft fallback was solved
    ok: bool                      # a usable solution came back (hard, or soft fallback)
    seconds: float                # wall time of the solver call(s)


# ---------------------------------------------------------------------------------------------------
# The controller
# ---------------------------------------------------------------------------------------------------


class DMPCController:
    """Cooperative distributed NMPC with Jacobi iterations (spec §5.1); meets the Controller protocol.

    Built from the published model only (:meth:`from_env`); at run time it reads only the observations.
    Build time (all NLPs, CasADi code generation of derivatives) happens in the constructor and is not
    part of any timing.

    Attributes:
        last_objective: (M,) optimal local objective of each robot's last NLP solve.
        last_plan: (M, N, 2) input plans after the last Jacobi iteration [m/s^2, rad/s].
        last_prediction: (M, N+1, 4) the poses predicted from them (heading unwrapped).
    """

    def __init__(self, model, config: DMPCConfig = DMPCConfig()) -> None:
        self.model = model
        self.config = config
        self.agents = list(model.agents)
        self.name = f"dmpc_{config.solver}_p{config.max_iterations}"
        g = model.graph
        self._in = [g.in_neighbors(i) for i in range(model.num_robots)]
        self._out = [g.out_neighbors(i) for i in range(model.num_robots)]
        self._gains = model.lqr()[1]
        self._problems = [_AgentProblem(model, i, config) for i in range(model.num_robots)]
        self._solve_s: list[float] = []
        self._agent_step_s: list[float] = []
        self._statuses: Counter = Counter()
        self._counts = Counter()
        self._events: list[dict] = []
        self._max_events = 100
        self.reset()

    @classmethod
    def from_env(cls, env, config: DMPCConfig = DMPCConfig()) -> "DMPCController":
        """Build from ``env.model`` (the env's public model; nothing else of the env is read)."""
        return cls(env.model, config)

    # ------------------------------------------------------------------ protocol
    def reset(self, seed: int | None = None) -> None:
        """Start an episode: step counter to 0, no warm start (the first plan starts from zero inputs)."""
        m, n = self.model.num_robots, self.model.horizon
        self._k = 0
        self._plan = np.zeros((m, n, 2))
        self.last_plan = self._plan.copy()
        self.last_prediction = np.zeros((m, n + 1, 4))
        self.last_objective = np.full(m, np.nan)
        self._guess: list[tuple[np.ndarray, np.ndarray] | None] = [None] * m    # last NLP optimum (x, u)

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One step: p_max Jacobi iterations of all robots' NLPs, then every robot's first input.

        Args:
            observations: agent -> flat observation (``env.model.observation`` layout).

        Returns:
            agent -> (2,) input (a [m/s^2], omega [rad/s]), within ``model.u_max``.
        """
        model, cfg = self.model, self.config
        missing = [a for a in self.agents if a not in observations]
        if missing:
            raise ValueError(f"no observation for agent {missing[0]!r}")
        obs = model.observation.unpack(np.stack([observations[a] for a in self.agents]))
        m, n, dt = model.num_robots, model.horizon, model.dt
        ref_q, _ = model.reference_window(self._k)
        th_r = np.unwrap(ref_q[:, 2])
        # per-robot heading/speed targets (N+1, M, 2), headings unwrapped along the horizon
        tgt = model.target_window(self._k, n)
        tgt[..., 0] = np.unwrap(tgt[..., 0], axis=0)
        uff = (model.target_inputs_window(self._k, n) if model.reference_mode == "slot"
               else np.zeros((n, m, 2)))
        c, s = np.cos(th_r), np.sin(th_r)
        # the slots in force over the horizon (formation.transform; the fixed offsets otherwise)
        d = model.offsets_window(self._k, n) if model.shape_changes else model.offsets[None]
        rd = np.stack((c[:, None] * d[..., 0] - s[:, None] * d[..., 1],
                       s[:, None] * d[..., 0] + c[:, None] * d[..., 1]), -1)   # (N+1, M, 2) R_r d_i
        # Own measured poses, heading moved within pi of the own target so the NLP's unwrapped error is right.
        q0 = obs.pose.copy()
        q0[:, 2] = tgt[0, :, 0] - wrap_angle(tgt[0, :, 0] - q0[:, 2])
        # A pinned robot knows p_r(k) (received) and the plan's displacement over the horizon.
        p_r = obs.reference[:, None, :2] + (ref_q[None, :, :2] - ref_q[None, :1, :2])  # (M, N+1, 2)
        eta, pin = model.graph.eta, model.graph.pinning

        def consensus(traj: np.ndarray) -> np.ndarray:
            # kappa_i (M, N+1, 2) from the in-neighbours' predicted positions (what i received)
            kap = eta[None, :, None] * rd + pin[None, :, None] * np.swapaxes(p_r, 0, 1)
            kap = np.swapaxes(kap, 0, 1).copy()
            for i in range(m):
                for j in self._in[i]:
                    kap[i] += traj[j, :, :2] - rd[:, j]
            return kap

        plan = self._plan
        traj = _rollout(q0, plan, dt, model.prediction_integrator)
        kappa = consensus(traj)
        partners = self._collision_sets(q0[:, :2])
        step_time = np.zeros(m)
        guess = [None] * m
        for i, g in enumerate(self._guess):
            if g is not None and cfg.solver_guess == "solution":
                xg, ug = g
                x_sh = np.concatenate((q0[i:i + 1], xg[2:], xg[-1:]), 0)      # defect only at the start
                x_sh[-1] = _rollout(xg[-1:], ug[-1:][None], dt, model.prediction_integrator)[0, -1]
                guess[i] = (x_sh, np.concatenate((ug[1:], ug[-1:]), 0))
        for _ in range(cfg.max_iterations):
            # messages of this iteration: predicted poses and consensus vectors eps_j = kappa_j - eta_j p_j
            eps = kappa - eta[:, None, None] * traj[:, :, :2]
            new_plan = plan.copy()
            for i in range(m):  # one NLP per robot; on the robots these solves run in parallel
                t0 = time.perf_counter()
                inbox = {j: (traj[j], eps[j]) for j in (*self._in[i], *self._out[i], *partners[i])}
                prob = self._problems[i]
                values = {"q0": q0[i], "ref": tgt[:, i], "kappa": kappa[i], "uff": uff[:, i]}
                for j in self._out[i]:
                    qj, epsj = inbox[j]
                    values[f"ref_out{j}"] = tgt[:, j]
                    values[f"q_out{j}"] = qj
                    values[f"b_out{j}"] = epsj - traj[i, :, :2]      # j's sum without i's old term
                active = np.zeros(prob.n_partners, bool)
                if prob.n_partners:
                    slots = np.zeros((prob.n_partners, n, 2))
                    for c_idx, j in enumerate(partners[i]):
                        slots[c_idx] = inbox[j][0][1:, :2]
                        active[c_idx] = True
                    values["partners"] = slots                        # partner-major, as in the NLP
                params = prob.par.pack(values)
                xg, ug = guess[i] if guess[i] is not None else (traj[i], plan[i])
                sol = prob.solve(params, xg, ug, active)
                self._record(sol, i)
                if sol.ok:
                    new_plan[i] = cfg.relaxation * sol.u + (1.0 - cfg.relaxation) * plan[i]
                    self.last_objective[i] = sol.objective
                    if cfg.solver_guess == "solution":
                        guess[i] = (sol.x, sol.u)
                step_time[i] += time.perf_counter() - t0
            plan = new_plan
            traj = _rollout(q0, plan, dt, model.prediction_integrator)
            kappa = consensus(traj)
        self._agent_step_s.extend(step_time.tolist())
        self._guess = [g if g is None else (g[0].copy(), g[1].copy()) for g in guess]
        self.last_plan = plan.copy()
        self.last_prediction = traj.copy()
        u = model.saturate(plan[:, 0])
        # warm start of the next step: shift, and end with the local LQR input at the predicted last error
        shifted = np.empty_like(plan)
        shifted[:, :-1] = plan[:, 1:]
        if cfg.terminal_lqr_warm_start:
            e_n = np.stack([formation_error_np(traj[i, -1], kappa[i, -1], eta[i], tgt[-1, i, 0], tgt[-1, i, 1])
                            for i in range(m)])
            # (+ the slot input under the slot reference: the warm start must not pull the plan off the curve)
            shifted[:, -1] = model.saturate(np.einsum("mij,mj->mi", self._gains, e_n) + uff[-1])
        else:
            shifted[:, -1] = plan[:, -1]
        self._plan = shifted
        self._k += 1
        return dict(zip(self.agents, u))

    # ------------------------------------------------------------------ helpers
    def _collision_sets(self, p: np.ndarray) -> list[tuple[int, ...]]:
        """C_i: robots whose broadcast position is within the sensing radius, nearest first, at most
        ``max_partners`` (the positions every robot measures of itself and broadcasts one hop)."""
        k = self.config.max_partners
        if k == 0 or len(p) < 2:
            return [()] * len(p)
        r = self.model.constraints.sensing_radius
        d2 = np.sum((p[:, None] - p[None]) ** 2, -1)
        np.fill_diagonal(d2, np.inf)
        out = []
        for i in range(len(p)):
            near = np.flatnonzero(d2[i] < r * r)
            near = near[np.argsort(d2[i, near])]
            if len(near) > k:
                self._counts["partners_dropped"] += len(near) - k
            out.append(tuple(int(j) for j in near[:k]))
        return out

    def _record(self, sol: _Solution, i: int) -> None:
        self._counts["solves"] += 1
        self._solve_s.append(sol.seconds)
        if not sol.hard_ok:
            self._statuses[sol.hard_status] += 1
            if len(self._events) < self._max_events:
                self._events.append({"step": self._k, "agent": self.agents[i], "status": sol.hard_status,
                                     "soft_ok": sol.ok, "ms": 1e3 * sol.seconds})
        if sol.used_slack:
            self._counts["slack_fallbacks"] += 1
        if not sol.ok:
            self._counts["solver_failures"] += 1

    def stats(self) -> dict:
        """Counters and timings since construction.

        Returns:
            solves (NLP solves, fallback re-solves counted with their hard solve), slack_fallbacks (hard
            problem failed, soft one solved), solver_failures (soft problem failed too; that robot kept
            its previous iterate), partners_dropped (robots in sensing range beyond ``max_partners``),
            hard_failure_statuses (return status -> count), failure_events (the first 100 hard
            failures: step, agent, status, whether the fallback worked, ms), median/p95/max_solve_ms (per solver call,
            fallback included), median/p95_agent_step_ms (one robot's whole computation in one step).
        """
        sv = np.array(self._solve_s) * 1e3
        ag = np.array(self._agent_step_s) * 1e3

        def q(a, pct):
            return float(np.percentile(a, pct)) if len(a) else float("nan")

        return {"solves": int(self._counts["solves"]), "slack_fallbacks": int(self._counts["slack_fallbacks"]),
                "solver_failures": int(self._counts["solver_failures"]),
                "partners_dropped": int(self._counts["partners_dropped"]),
                "hard_failure_statuses": dict(self._statuses), "failure_events": list(self._events),
                "median_solve_ms": q(sv, 50), "p95_solve_ms": q(sv, 95),
                "max_solve_ms": float(sv.max()) if len(sv) else float("nan"),
                "median_agent_step_ms": q(ag, 50), "p95_agent_step_ms": q(ag, 95)}


def formation_error_np(q: np.ndarray, kappa: np.ndarray, eta: float, theta_r: float, v_r: float) -> np.ndarray:
    """NumPy version of :func:`formation_error_casadi` (4,) for one robot."""
    ex, ey = kappa[0] - eta * q[0], kappa[1] - eta * q[1]
    c, s = np.cos(q[2]), np.sin(q[2])
    return np.array([c * ex + s * ey, -s * ex + c * ey, theta_r - q[2], v_r - q[3]])
