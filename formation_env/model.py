"""The model a controller may use: everything model-based control needs, nothing of the env's state.

:class:`FormationModel` is built once per scenario by the environment and published as ``env.model``.
It holds the timing (Δt, N), the cost weights (Q, R), input limits, the graph (N_i, N̄_i, c_ij, s_i,
offsets), the reference plan, the error model f_i, g_i and its Jacobians, the inverse map e_i -> pose
with its Jacobian G_i, the LQR data (P_i, K_i), the constraints (:class:`ConstraintSet`) and the
observation layout (:class:`ObservationLayout`) that turns the per-agent observation vectors back into
named arrays. All functions are vectorised over robots (axis 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from . import formation as _fm
from .constraints import ConstraintSet
from .graph import Graph
from .kernels import formation as _kf
from .kinematics import integrate
from .scenario import Scenario

__all__ = ["FormationModel", "ObservationBatch", "ObservationLayout"]


@dataclass(frozen=True)
class ObservationBatch:
    """Named views of the observations of all robots (axis 0 = robot, in ``model.agents`` order).

    Attributes:
        error: (M, 4) formation error e_i as robot i computes it from what it knows.
        pose: (M, 4) measured own pose (px, py, theta, v).
        reference: (M, 6) (px_r, py_r, theta_r, v_r, omega_r, a_r); px_r, py_r are 0 for unpinned robots.
        pinned: (M,) s_i.
        neighbor_valid: (M, H) 1 where the slot holds an in-neighbour.
        neighbor_pose: (M, H, 4) received in-neighbour poses (world frame), ascending neighbour index.
        robot_valid: (M, Kr) 1 where the slot holds a robot within the sensing radius.
        robot_rel: (M, Kr, 2) body-frame positions of the nearest robots [m].
        obstacle_valid: (M, Ko) 1 where the slot holds an obstacle within the obstacle sensing radius.
        obstacle_rel: (M, Ko, 2) body-frame positions of the nearest obstacle centres [m].
        obstacle_radius: (M, Ko) their physical radii [m].
        leader_age: (M,) how many steps old the received leader position is (0 for unpinned robots).
        neighbor_age: (M, H) how many steps old each received in-neighbour pose is (0 in padded slots).
    """

    error: np.ndarray
    pose: np.ndarray
    reference: np.ndarray
    pinned: np.ndarray
    neighbor_valid: np.ndarray
    neighbor_pose: np.ndarray
    robot_valid: np.ndarray
    robot_rel: np.ndarray
    obstacle_valid: np.ndarray
    obstacle_rel: np.ndarray
    obstacle_radius: np.ndarray
    leader_age: np.ndarray
    neighbor_age: np.ndarray

    def robot_world_positions(self) -> np.ndarray:
        """Sensed robots' world positions (M, Kr, 2) (invalid slots are meaningless)."""
        th = self.pose[:, 2]
        c, s = np.cos(th)[:, None], np.sin(th)[:, None]
        rx, ry = self.robot_rel[..., 0], self.robot_rel[..., 1]
        return np.stack((self.pose[:, None, 0] + c * rx - s * ry, self.pose[:, None, 1] + s * rx + c * ry), -1)


@dataclass(frozen=True)
class ObservationLayout:
    """Where each field sits in an agent's flat observation vector.

    ``[error(4) | pose(4) | reference(6) | pinned(1) | H x (valid, px, py, theta, v) |
    Kr x (valid, dx, dy) | Ko x (valid, dx, dy, radius) | ages (1 + H)]``; the ages, in steps, of the received
    leader position and in-neighbour poses come last (all 0 without message delays or drops).
    """

    max_neighbors: int
    max_robots: int
    max_obstacles: int

    @property
    def size(self) -> int:
        return 16 + 6 * self.max_neighbors + 3 * self.max_robots + 4 * self.max_obstacles

    @property
    def slices(self) -> dict[str, slice]:
        h, kr, ko = self.max_neighbors, self.max_robots, self.max_obstacles
        o1 = 15 + 5 * h
        o2 = o1 + 3 * kr
        return {"error": slice(0, 4), "pose": slice(4, 8), "reference": slice(8, 14), "pinned": slice(14, 15),
                "neighbors": slice(15, o1), "robots": slice(o1, o2), "obstacles": slice(o2, o2 + 4 * ko),
                "ages": slice(o2 + 4 * ko, o2 + 4 * ko + 1 + h)}

    def names(self) -> list[str]:
        """One label per observation entry, for documentation and debugging."""
        out = [f"error.{c}" for c in ("x", "y", "theta", "v")]
        out += [f"pose.{c}" for c in ("px", "py", "theta", "v")]
        out += [f"reference.{c}" for c in ("px", "py", "theta", "v", "omega", "a")] + ["pinned"]
        for k in range(self.max_neighbors):
            out += [f"neighbor{k}.{c}" for c in ("valid", "px", "py", "theta", "v")]
        for k in range(self.max_robots):
            out += [f"robot{k}.{c}" for c in ("valid", "dx", "dy")]
        for k in range(self.max_obstacles):
            out += [f"obstacle{k}.{c}" for c in ("valid", "dx", "dy", "radius")]
        out += ["leader.age"] + [f"neighbor{k}.age" for k in range(self.max_neighbors)]
        return out

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box bounds: angles in [-pi, pi], flags in [0, 1], radii >= 0, the rest unbounded."""
        lo = np.full(self.size, -np.inf)
        hi = np.full(self.size, np.inf)
        for i, n in enumerate(self.names()):
            if n.endswith("valid") or n == "pinned":
                lo[i], hi[i] = 0.0, 1.0
            elif n in ("error.theta", "pose.theta", "reference.theta") or n.endswith(".theta"):
                lo[i], hi[i] = -np.pi, np.pi
            elif n.endswith("radius") or n.endswith(".age"):
                lo[i] = 0.0
        return lo, hi

    def unpack(self, obs: np.ndarray) -> ObservationBatch:
        """Split observations of shape (M, size) (or (size,)) into an :class:`ObservationBatch`."""
        obs = np.atleast_2d(np.asarray(obs, dtype=float))
        if obs.shape[-1] != self.size:
            raise ValueError(f"observation has {obs.shape[-1]} entries, the layout expects {self.size}")
        sl = self.slices
        m = obs.shape[0]
        nb = obs[:, sl["neighbors"]].reshape(m, self.max_neighbors, 5)
        rb = obs[:, sl["robots"]].reshape(m, self.max_robots, 3)
        ob = obs[:, sl["obstacles"]].reshape(m, self.max_obstacles, 4)
        return ObservationBatch(
            error=obs[:, sl["error"]], pose=obs[:, sl["pose"]], reference=obs[:, sl["reference"]],
            pinned=obs[:, 14], neighbor_valid=nb[..., 0], neighbor_pose=nb[..., 1:],
            robot_valid=rb[..., 0], robot_rel=rb[..., 1:], obstacle_valid=ob[..., 0],
            obstacle_rel=ob[..., 1:3], obstacle_radius=ob[..., 3], leader_age=obs[:, sl["ages"].start],
            neighbor_age=obs[:, sl["ages"]][:, 1:])


@dataclass(frozen=True, eq=False)
class FormationModel:
    """Published model of a scenario (see the module docstring). Build with :meth:`from_scenario`.

    Attributes:
        scenario_name: the scenario it was built from.
        agents: agent names ``robot_1 .. robot_M`` (index i <-> ``agents[i]``).
        dt: sampling interval [s]. horizon: prediction horizon N [steps]. num_steps: episode length.
        graph: the communication graph (c_ij, s_i, N_i, N̄_i).
        offsets: (M, 2) slots d_i in the leader frame [m].
        turn_preference: (M,) sigma_i = sign(d_i,y) (+1 on ties): the side to pass an obstacle dead ahead.
        q_weights: (4,) per-state weights of Q_i. r_weights: (2,) diagonal of R_i.
        u_max: (2,) input bounds (a_max, omega_max).
        speed_limits: (v_min, v_max), None where off.
        prediction_integrator: the integrator a controller should predict with ("euler" unless the plant
            is "semi_implicit"; an RK4 plant stands for the real robot, predicted with Euler).
        constraints: the obstacle and inter-robot constraints.
        reference_states: (num_steps + horizon + 1, 4) leader plan (px, py, theta, v) per step.
        reference_inputs: (num_steps + horizon, 2) leader inputs (a_r, omega_r) per step.
        observation: the observation layout.
        reference_mode: ``"leader"`` (eq. 23: every robot tracks theta_r, v_r) or ``"slot"`` (robot i tracks
            the heading and speed of its own slot path; :meth:`targets`). Every error, error-model, Jacobian
            and inverse-map method below follows it, so a controller that uses them gets it for free.
        arc_length: (num_steps + horizon + 1,) the leader's arc length s along its plan at each step [m].
        shape_weights: (T, num_steps + horizon + 1) blend w_t(k) in [0, 1] of each change of shape of
            ``formation.transform`` (T = 0 without one).
        shape_deltas: (T, M, 2) d'_i - d_i of each change of shape [m].

    The shape in force: ``offsets_at(k) = offsets + sum_t w_t(k) shape_deltas[t]`` (:meth:`offsets_at`,
    :meth:`offsets_window`). It is part of the mission plan, like the reference: every robot knows its own slot
    and its in-neighbours' slots at every step without a message. The error, error-model and inverse-map
    methods that take a step ``k`` (or targets of a step) use it; ``offsets`` stays the formation's own shape.
    """

    scenario_name: str
    agents: tuple[str, ...]
    dt: float
    horizon: int
    num_steps: int
    graph: Graph
    offsets: np.ndarray
    turn_preference: np.ndarray
    q_weights: np.ndarray
    r_weights: np.ndarray
    u_max: np.ndarray
    speed_limits: tuple[float | None, float | None]
    prediction_integrator: str
    constraints: ConstraintSet
    reference_states: np.ndarray
    reference_inputs: np.ndarray
    observation: ObservationLayout
    reference_mode: str = "leader"
    arc_length: np.ndarray = field(default_factory=lambda: np.zeros(1))
    shape_weights: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    shape_deltas: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    _lqr_cache: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_scenario(cls, scn: Scenario) -> "FormationModel":
        m = scn.num_robots
        src, dst, pin = scn.formation.graph_arrays()
        graph = Graph.from_edges(m, src, dst, pin)
        offsets = np.asarray(scn.formation.offsets, float)
        sf = scn.safety
        radii = np.array([o.radius for o in scn.obstacles], float)
        r_o = radii + sf.robot_radius + sf.obstacle_margin
        cons = ConstraintSet(
            obstacle_centers=np.array([o.center for o in scn.obstacles], float).reshape(-1, 2),
            obstacle_radii=radii, robot_radius=sf.robot_radius, obstacle_constraint_radii=r_o,
            obstacle_activation_radii=r_o + sf.obstacle_activation,
            robot_constraint_radius=sf.robot_constraint_radius,
            robot_activation_radius=sf.robot_activation_radius, sensing_radius=sf.sensing_radius)
        q_ref, u_ref = scn.reference.plan(scn.dt, scn.num_steps + scn.horizon)
        arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(q_ref[:, :2], axis=0).T))))
        changes = scn.formation.transform
        weights = np.array([ch.weight(arc) for ch in changes]).reshape(len(changes), len(arc))
        deltas = np.array([ch.target_offsets(offsets) - offsets for ch in changes]).reshape(len(changes), m, 2)
        for a in (offsets, q_ref, u_ref, arc, weights, deltas):
            a.setflags(write=False)
        layout = ObservationLayout(graph.max_in_degree, scn.max_observed_robots, scn.max_observed_obstacles)
        sigma = np.where(offsets[:, 1] < 0, -1.0, 1.0)
        return cls(
            scenario_name=scn.name, agents=tuple(f"robot_{i + 1}" for i in range(m)), dt=scn.dt,
            horizon=scn.horizon, num_steps=scn.num_steps, graph=graph, offsets=offsets, turn_preference=sigma,
            q_weights=np.ascontiguousarray(scn.cost.q, float), r_weights=np.ascontiguousarray(scn.cost.r, float),
            u_max=np.array([scn.limits.accel_max, scn.limits.yaw_rate_max]),
            speed_limits=(scn.limits.speed_min, scn.limits.speed_max),
            prediction_integrator="semi_implicit" if scn.integrator == "semi_implicit" else "euler",
            constraints=cons, reference_states=q_ref, reference_inputs=u_ref, observation=layout,
            reference_mode=scn.reference_mode, arc_length=arc, shape_weights=weights, shape_deltas=deltas)

    # ------------------------------------------------------------------ sizes, weights
    @property
    def num_robots(self) -> int:
        return len(self.agents)

    def agent_index(self, agent: str) -> int:
        """Index of an agent name; ValueError naming it if unknown."""
        try:
            return self.agents.index(agent)
        except ValueError:
            raise ValueError(f"unknown agent {agent!r}; agents are robot_1 .. robot_{self.num_robots}") from None

    def stage_weight(self, i: int) -> np.ndarray:
        """Q_i = blkdiag over N_i of diag(q), shape (n_Ni, n_Ni) (N_i = self first, then ascending)."""
        return np.diag(np.tile(self.q_weights, len(self.graph.neighborhood(i))))

    @property
    def input_weight(self) -> np.ndarray:
        """R_i = diag(r), shape (2, 2) (the same for every robot)."""
        return np.diag(self.r_weights)

    def stage_cost(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        """r_i = ||x_Ni||^2_Q + ||u_i||^2_R for every robot (eq. 5), shape (M,)."""
        g = self.graph
        return _kf.stage_cost(np.ascontiguousarray(e, np.float64), np.ascontiguousarray(u, np.float64),
                              self.q_weights, self.r_weights, g._in_ptr, g.edge_src)

    def saturate(self, u: np.ndarray) -> np.ndarray:
        """Clip inputs to [-u_max, u_max]."""
        return np.minimum(np.maximum(u, -self.u_max), self.u_max)     # np.clip, without its call overhead

    # ------------------------------------------------------------------ shape in force
    @property
    def shape_changes(self) -> bool:
        """Whether the scenario changes the formation's shape along the reference (``formation.transform``)."""
        return len(self.shape_weights) > 0

    def offsets_at(self, k: int) -> np.ndarray:
        """The slots in force d_i(k) (M, 2) at step k [m] (held beyond the plan); ``offsets`` itself when no
        change of shape is under way."""
        if not self.shape_changes:
            return self.offsets
        w = self.shape_weights[:, min(max(k, 0), self.shape_weights.shape[1] - 1)]
        if not w.any():
            return self.offsets
        return self.offsets + np.tensordot(w, self.shape_deltas, 1)

    def offsets_table(self, steps: np.ndarray) -> np.ndarray:
        """The slots in force at each of ``steps`` (n,): (n, M, 2) [m] (steps clamped to the plan)."""
        steps = np.asarray(steps, dtype=np.int64)
        out = np.broadcast_to(self.offsets, (len(steps),) + self.offsets.shape).copy()
        if self.shape_changes:
            w = self.shape_weights[:, np.clip(steps, 0, self.shape_weights.shape[1] - 1)]      # (T, n)
            out += np.einsum("tn,tmc->nmc", w, self.shape_deltas)
        return out

    def offsets_window(self, k: int, n: int | None = None) -> np.ndarray:
        """The slots in force from step k to k + n (n defaults to the horizon): (n + 1, M, 2) [m]."""
        n = self.horizon if n is None else n
        return self.offsets_table(np.arange(k, k + n + 1))

    # ------------------------------------------------------------------ reference
    def reference(self, k: int) -> np.ndarray:
        """Leader state (px, py, theta, v) at step k (held at the last planned step beyond the plan)."""
        return self.reference_states[min(max(k, 0), len(self.reference_states) - 1)]

    def reference_window(self, k: int, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Leader states (n + 1, 4) and inputs (n, 2) from step k on (n defaults to the horizon)."""
        n = self.horizon if n is None else n
        idx = np.clip(np.arange(k, k + n + 1), 0, len(self.reference_states) - 1)
        uidx = np.clip(np.arange(k, k + n), 0, len(self.reference_inputs) - 1)
        return self.reference_states[idx], self.reference_inputs[uidx]

    def _target_table(self, k: np.ndarray) -> np.ndarray:
        """(theta*, v*) of every robot at plan steps k (n,) -> (n, M, 2)."""
        ks = np.clip(k, 0, len(self.reference_states) - 1)
        q_r = self.reference_states[ks]
        if self.reference_mode != "slot":
            return np.repeat(q_r[:, None, 2:4], self.num_robots, axis=1)
        om = self.reference_inputs[np.minimum(ks, len(self.reference_inputs) - 1), 1]
        if not self.shape_changes:
            return _fm.slot_targets(q_r, om, self.offsets)
        # the slot's own motion while the shape changes: to the next step's slot (none beyond the plan)
        d = self.offsets_table(ks)
        nxt = np.minimum(ks + 1, len(self.reference_states) - 1)
        return _fm.slot_targets(q_r, om, d, (self.offsets_table(nxt) - d) / self.dt)

    def targets(self, k: int) -> _fm.SlotTargets:
        """Per-robot heading/speed targets and their rates at step k (:class:`formation.SlotTargets`, each (M,)).

        ``"leader"``: theta_r, v_r, a_r, omega_r for every robot. ``"slot"``: those of robot i's slot path
        (:func:`formation_env.formation.slot_targets`); the rates are the finite differences to step k + 1, so
        the error model is exact along a rigid formation's motion.
        """
        if self.reference_mode != "slot":
            q_r = self.reference(k)
            a_r, om_r = self.reference_inputs[min(max(k, 0), len(self.reference_inputs) - 1)]
            m = self.num_robots
            return _fm.SlotTargets(np.full(m, q_r[2]), np.full(m, q_r[3]), np.full(m, a_r), np.full(m, om_r))
        t = self._target_table(np.array([k, k + 1]))
        rate = (_fm.wrap_angle(t[1, :, 0] - t[0, :, 0]), t[1, :, 1] - t[0, :, 1])
        if k + 1 > len(self.reference_states) - 1:      # beyond the plan the targets are held
            rate = (np.zeros(self.num_robots), np.zeros(self.num_robots))
        return _fm.SlotTargets(t[0, :, 0], t[0, :, 1], rate[1] / self.dt, rate[0] / self.dt)

    def target_inputs_window(self, k: int, n: int | None = None) -> np.ndarray:
        """(a*_i, omega*_i) of steps k .. k + n - 1, shape (n, M, 2): the inputs that keep a robot in its slot
        (the feedforward of a tracking controller under the slot reference)."""
        n = self.horizon if n is None else n
        t = self._target_table(np.arange(k, k + n + 1))
        out = np.empty((n, self.num_robots, 2))
        out[..., 0] = np.diff(t[..., 1], axis=0) / self.dt
        out[..., 1] = _fm.wrap_angle(np.diff(t[..., 0], axis=0)) / self.dt
        return out

    def target_window(self, k: int, n: int | None = None) -> np.ndarray:
        """(theta*_i, v*_i) from step k to k + n (n defaults to the horizon), shape (n + 1, M, 2)."""
        n = self.horizon if n is None else n
        return self._target_table(np.arange(k, k + n + 1))

    # ------------------------------------------------------------------ dynamics
    def predict(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step of the prediction model: poses (..., 4), saturated inputs (..., 2) -> next poses."""
        return integrate(q, u, self.dt, self.prediction_integrator, speed_limits=self.speed_limits)

    def _check_targets(self, targets, what: str):
        if targets is None and self.reference_mode == "slot":
            raise ValueError(f"{what}: this scenario uses formation.reference = 'slot'; pass targets="
                             "model.targets(k) (or model.target_window(k)[l]) for the step of q_r")
        return targets

    def formation_error(self, q: np.ndarray, q_r: np.ndarray, neighbor_q: np.ndarray | None = None,
                        p_r: np.ndarray | None = None, targets=None, k: int | None = None) -> np.ndarray:
        """e_i (corrected eq. 23) for poses q (M, 4) and leader state q_r (4,); see
        :func:`formation_env.formation.formation_error` for ``neighbor_q`` (per-edge received poses),
        ``p_r`` (per-robot received leader positions, (M, 2)) and ``targets`` (the per-robot (theta*, v*) of
        the same step, required under ``reference_mode == "slot"``). ``k``: the step of q_r, for the slots in
        force (:meth:`offsets_at`; None: the formation's own ``offsets``)."""
        targets = self._check_targets(targets, "formation_error")
        return _fm.formation_error(q, q_r[:2] if p_r is None else p_r, q_r[2], q_r[3], self._slots(k),
                                   self.graph, neighbor_q, targets)

    def _slots(self, k: int | None) -> np.ndarray:
        return self.offsets if k is None else self.offsets_at(k)

    def slot_errors(self, q: np.ndarray, q_r: np.ndarray, k: int | None = None) -> np.ndarray:
        """World-frame slot errors delta_i (M, 2) (spec §6), against the slots in force at step ``k`` (None: the
        formation's own ``offsets``)."""
        return _fm.slot_errors(q, q_r, self._slots(k))

    @property
    def frame_offsets(self) -> np.ndarray:
        """D_i = sum_j c_ij (d_i - d_j) + s_i d_i (M, 2), for the rotating-frame correction."""
        return self.graph.eta[:, None] * self.offsets - self.graph.neighbor_sum(self.offsets)

    def error_model(self, e: np.ndarray, k: int, frame_rotation: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """f (M, 4) and g (M, 4, 2) of ``e(k+1) = f(e_N(k)) + g(e(k)) u(k)`` (eq. 25) at step k."""
        if self.reference_mode == "slot":   # (exact along the slots: no frame-rotation term to add)
            return _fm.slot_error_model(e, self.graph, self.dt, self.targets(k))
        q_r = self.reference(k)
        a_r, om_r = self.reference_inputs[min(k, len(self.reference_inputs) - 1)]
        return _fm.error_model(e, self.graph, self.dt, q_r[3], om_r, a_r,
                               self.frame_offsets if frame_rotation else None)

    def error_jacobians(self, e: np.ndarray, u: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A_self (M,4,4), A_edge (E,4,4), B (M,4,2)): d(f+gu)/dx_i, df_i/dx_j per edge, g_i."""
        if self.reference_mode == "slot":
            return _fm.slot_error_jacobians(e, u, self.graph, self.dt, self.targets(k))
        return _fm.error_jacobians(e, u, self.graph, self.dt, self.reference(k)[3])

    def pose_from_error(self, e: np.ndarray, neighbor_positions: np.ndarray, q_r: np.ndarray,
                        targets=None, k: int | None = None) -> np.ndarray:
        """Inverse map (spec §3.3): poses (M, 4) whose error is e, given the positions (M, 2) used for
        the in-neighbour terms, the leader state q_r (4,), (``"slot"``) the targets of the same step and
        ``k`` its step for the slots in force (None: the formation's own ``offsets``)."""
        targets = self._check_targets(targets, "pose_from_error")
        return _fm.pose_from_error(e, neighbor_positions, q_r[:2], q_r[2], q_r[3], self._slots(k), self.graph,
                                   targets)

    def pose_jacobian(self, e: np.ndarray, q_r: np.ndarray, targets=None) -> np.ndarray:
        """G_i = d q_i / d x_i (M, 4, 4) of the inverse map."""
        targets = self._check_targets(targets, "pose_jacobian")
        heading = q_r[2] if targets is None else _fm._target_pair(targets)[0]
        return _fm.pose_jacobian(e, heading - e[:, 2], self.graph.eta)

    # ------------------------------------------------------------------ linear-quadratic data
    def linearization(self, v_r: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A_self, A_edge, B) of the error model at e = 0, u = 0 (spec §1.6)."""
        m = self.num_robots
        if self.reference_mode == "slot" and v_r is None:
            return _fm.slot_error_jacobians(np.zeros((m, 4)), np.zeros((m, 2)), self.graph, self.dt,
                                            self.targets(0))
        v = self.reference(0)[3] if v_r is None else v_r
        return _fm.error_jacobians(np.zeros((m, 4)), np.zeros((m, 2)), self.graph, self.dt, v)

    def lqr(self, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Terminal weights and local LQR gains (spec §2.1).

        ``P_i = DARE(A_ii, B_i, scale * |N̄_i| diag(q), R)`` and ``K_i`` with ``u = K_i e_i``.

        Returns:
            P (M, 4, 4) and K (M, 2, 4).
        """
        if scale not in self._lqr_cache:
            a, _, b = self.linearization()
            r = self.input_weight
            users = self.graph.num_users
            # Robots with the same (A_ii, B_i, |N̄_i|) have the same DARE: solve each distinct one once (a
            # large formation has a handful), so the cost is O(M log M) sorting plus a few small DAREs.
            key = np.concatenate((a.reshape(len(a), -1), b.reshape(len(b), -1), users[:, None]), axis=1)
            uniq, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
            ps, ks = [], []
            for i in first.tolist():
                q = scale * users[i] * np.diag(self.q_weights)
                p = scipy.linalg.solve_discrete_are(a[i], b[i], q, r)
                k = -np.linalg.solve(r + b[i].T @ p @ b[i], b[i].T @ p @ a[i])
                ps.append(p)
                ks.append(k)
            inverse = np.asarray(inverse).reshape(-1)
            self._lqr_cache[scale] = (np.array(ps)[inverse], np.array(ks)[inverse])
        p, k = self._lqr_cache[scale]
        return p.copy(), k.copy()
