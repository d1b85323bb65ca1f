"""The leader-follower formation ParallelEnv."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from .kernels import formation as _kf
from .kernels import kinematics as _kk
from .kernels import messages as _km
from .kernels import sensing as _ks
from .kinematics import integrator_code, wrap_angle
from .model import FormationModel
from .scenario import Scenario, ScenarioError, _show, load_scenario

__all__ = ["FormationEnv", "WorldState", "check_reset_args", "real_array"]

_REAL_KINDS = "fiu"       # numpy dtype kinds taken as numbers: float, signed and unsigned integer


def real_array(value: Any, what: str) -> np.ndarray:
    """``value`` as a float64 array, refusing anything that is not plainly real numbers.

    Booleans, complex numbers (whose imaginary part a float conversion would drop), strings, datetimes,
    objects and Python integers beyond the float range raise instead of being converted.

    Args:
        value: an array or a (nested) list/tuple of Python or numpy real numbers.
        what: the name used in the error, e.g. ``"action of agent 'robot_1'"``.

    Raises:
        ValueError: naming ``what``, the offending type and value.
    """
    if isinstance(value, (list, tuple)):
        for v in value:
            if isinstance(v, (list, tuple)):
                real_array(v, what)
            elif isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"{what} must be real numbers, got an element of type {type(v).__name__}: "
                                 f"{_show(value)}")
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError, OverflowError) as err:
        raise ValueError(f"{what} is not an array of real numbers ({err}): {_show(value)}") from None
    if arr.dtype.kind not in _REAL_KINDS:
        why = "out of the float range" if arr.dtype.kind == "O" and isinstance(value, (list, tuple)) else "not real"
        raise ValueError(f"{what} must be real numbers, got dtype {arr.dtype} ({why}): {_show(value)}")
    return arr.astype(np.float64, copy=False)


def check_reset_args(seed: Any, options: Any) -> int | None:
    """Validate ``reset(seed, options)`` as Gymnasium does; returns the seed as a Python int (or None).

    Raises:
        TypeError: ``seed`` is not None or an integer (Python or numpy; bools, floats, strings and arrays are
            refused), or ``options`` is not None or a dict.
        ValueError: ``seed`` is negative.
    """
    if seed is not None:
        if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
            raise TypeError(f"seed must be None or a non-negative integer, got {type(seed).__name__} {_show(seed)}")
        if seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        seed = int(seed)
    if options is not None and not isinstance(options, dict):
        raise TypeError(f"options must be None or a dict, got {type(options).__name__} {_show(options)}")
    return seed


@dataclass(frozen=True)
class WorldState:
    """A read-only snapshot of the true world, for recording, metrics and rendering (not for controllers).

    Attributes:
        step: k. time: k * dt [s].
        poses: (M, 4) true poses (px, py, theta, v). reference: (4,) leader state.
        actions: (M, 2) saturated inputs applied in the last step (zeros after reset).
    """

    step: int
    time: float
    poses: np.ndarray
    reference: np.ndarray
    actions: np.ndarray


class FormationEnv(ParallelEnv):
    """Leader-follower formation of unicycle robots with circular obstacles (PettingZoo ``ParallelEnv``).

    ## Description

    M follower robots (agents ``robot_1`` ... ``robot_M``) must hold their slots ``d_i`` (leader frame)
    around a virtual leader that drives a planned path, while avoiding static circular obstacles and
    each other. Robot i only knows its own measured pose, the states it receives from its in-neighbours
    in a directed graph (``c_ij = 1``: i listens to j), the leader's position if it is pinned
    (``s_i = 1``), the mission plan (leader heading and speed), and what it senses nearby. This is the
    system of Zhang et al., "Barrier Function-based Safe Reinforcement Learning for Formation Control of
    Mobile Robots", ICRA 2022; ``spec.md`` fixes the details the paper leaves open.

    Each robot follows eq. (22): ``ṗx = v cos θ, ṗy = v sin θ, θ̇ = ω, v̇ = a``, integrated per step with
    the scenario's ``integrator`` (``euler`` by default; ``semi_implicit``; ``rk4`` with sub-steps).

    ## Action Space

    ``Box([-a_max, -ω_max], [a_max, ω_max], (2,), float64)`` per agent:

    | index | action | unit | default bound |
    |---|---|---|---|
    | 0 | longitudinal acceleration a | m/s² | ±3 |
    | 1 | yaw rate ω | rad/s | ±3 |

    Out-of-range actions are clipped to the bounds (the clipped value is what the plant and the reward
    see). NaN/inf, values beyond the float range, non-real types (bool, complex, str, datetime, object), a
    wrong shape, a missing or an unknown agent raise ``ValueError`` naming the agent, and leave the state and
    the random generator unchanged.

    ## Observation Space

    ``Box(size,)`` float64 per agent, the same layout for every agent (``env.model.observation``;
    ``env.model.observation.unpack(obs)`` gives named arrays). H = max in-degree of the graph,
    Kr = ``max_observed_robots``, Ko = ``max_observed_obstacles``.

    | index | observation | unit |
    |---|---|---|
    | 0-3 | formation error e_i = (e_x, e_y, e_θ, e_v) (corrected eq. 23, body frame), from robot i's own information | m, m, rad, m/s |
    | 4-7 | measured own pose (px, py, θ, v), world frame | m, m, rad, m/s |
    | 8-13 | leader position px_r, py_r (0 unless pinned), then the robot's targets θ*, v*, ω*, a*: the leader's θ_r, v_r, ω_r, a_r, or under ``formation.reference = "slot"`` its own slot path's (``model.targets``) | m, m, rad, m/s, rad/s, m/s² |
    | 14 | pinned s_i | - |
    | 15 + 5h .. | in-neighbour slot h < H: (valid, px, py, θ, v) as received, ascending robot index | -, m, m, rad, m/s |
    | then 3 per slot | nearest robots within ``sensing_radius``: (valid, dx, dy) in the body frame | -, m, m |
    | then 4 per slot | nearest obstacles within ``obstacle_sensing_radius``: (valid, dx, dy, radius), body frame | -, m, m, m |
    | last 1 + H | age of the received leader position (0 unless pinned), then of each in-neighbour slot | steps |

    Invalid slots are all zeros. With ``imperfections`` on, received states are delayed (``delay``: exactly
    d steps or ``U{0..d}``; ``delay_max`` = d is the uniform one), lost in bursts of ``drop_burst`` steps that
    start with probability ``drop_prob`` per step and link (the last received one is kept, one step older), and
    every measured pose carries Gaussian noise; the ages say how old each received message is (as a timestamp
    on a real radio message would), so a controller can compensate.

    ## Rewards

    ``reward_i = -r_i = -(||x_Ni(k)||²_Q + ||u_i(k)||²_R)`` (the stage cost of eq. 5) with the true errors at
    the start of the step, ``x_Ni`` = errors of robot i and its in-neighbours, ``Q = diag(q)`` per state,
    ``R = diag(r)``.

    ## Costs and info

    ``infos[agent]`` holds: ``cost`` (Safety-Gymnasium convention, > 0 iff a safety constraint is violated:
    the number of obstacles closer than the constraint radius r_o plus robots closer than r_c),
    ``collision`` (physical contact with an obstacle or robot), ``obstacle_clearance`` (gap between the robot's
    disc and the nearest obstacle's disc, m; inf without obstacles), ``robot_distance`` (centre distance to the
    nearest robot, m; inf when alone), ``formation_error`` (||δ_i||, world-frame slot error, m), ``error``
    (true e_i), ``slot_offset`` ((2,) the slot d_i(k) in force, leader frame, m), ``step`` (k, also after reset).

    ## Changes of shape

    ``formation.transform`` (:class:`~formation_env.scenario.ShapeChange`) changes the formation's shape along
    the reference and restores it after (e.g. two columns to single file through a gate), blended smoothly over
    arc length. Observation errors, rewards, costs, ``formation_error`` and the metrics are all measured
    against the slots in force d_i(k), which the env publishes each step in ``infos[agent]["slot_offset"]``
    and, for every step of the plan, as ``env.model.offsets_at(k)`` / ``env.model.offsets_window(k, n)`` (part
    of the mission plan, like the reference: a robot knows its own and its in-neighbours' slots without a
    message). The heading and speed targets stay those of ``formation.reference``: under ``"leader"`` a robot
    that holds its moving slot during a blend sees e_v of the slot's own drift (at most 1.5 v_r |d' - d| /
    blend). Without ``transform`` nothing changes (``slot_offset`` is ``model.offsets``).

    ## Starting State

    The scenario's ``initial``: fixed poses, or a seeded random draw around the slots in force at the start
    (``model.offsets_at(0)``: the formation's own unless a change of shape has begun) with rejection of
    starts closer than ``min_robot_distance`` to another robot or ``min_obstacle_distance`` to an obstacle.
    The leader starts at ``reference.start`` with speed ``reference.speed``.

    ``reset(seed=None, options=None)``: ``seed`` is None (continue the current generator) or a non-negative
    integer (Python or numpy); another type raises ``TypeError``, a negative one ``ValueError``, both naming
    ``seed``. No options are used: ``options`` must be None or a dict (its keys are ignored; PettingZoo's
    ``parallel_api_test`` passes one), anything else raises ``TypeError``.

    ## Episode End

    * Termination: only with ``terminate_on_collision = true``, all agents at the first physical collision.
    * Truncation: all agents after ``round(duration / dt)`` steps.

    ## Arguments

    ``FormationEnv(scenario="paper_sim", render_mode=None, **overrides)``: a built-in name, a TOML path or a
    :class:`Scenario`; ``overrides`` replace scenario fields (``dt=0.1``, ``imperfections={"delay_max": 2}``).
    ``render_mode``: ``"rgb_array"`` (an (H, W, 3) uint8 frame, headless) or ``"human"`` (a window where a
    display exists).

    ## Batched array API

    ``reset_arrays(seed, options) -> (obs (M, D), infos)`` and ``step_arrays(actions (M, 2)) -> (obs (M, D),
    rewards (M,), costs (M,), terminated, truncated, infos)`` do the same as ``reset``/``step`` without per-agent
    dicts (row i is agent ``robot_{i+1}``; ``infos`` maps each key above to an (M,) or (M, 4) array, ``step`` to
    k). The dict API is built on them and gives bitwise the same numbers. For large teams (thousands of robots)
    the dicts cost more than the step itself.

    ## The published model

    ``env.model`` (:class:`FormationModel`) gives a controller everything model-based control needs:
    Δt, N, Q, R, limits, graph, offsets, reference plan, f_i, g_i and Jacobians, the inverse map, the LQR
    data and the constraints. Controllers should need nothing else.

    ## Version History

    * v0: initial release. Later in v0 (nothing changes for an existing scenario): ``infos[agent]["slot_offset"]``
      and the opt-in ``formation.transform`` (errors, rewards and costs against the shape in force).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20, "name": "formation_v0",
                "is_parallelizable": True}

    def __init__(self, scenario: str | os.PathLike | Scenario = "paper_sim", render_mode: str | None = None,
                 **overrides: Any) -> None:
        scn = load_scenario(scenario)
        if overrides:
            scn = scn.replace(**overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, "
                             f"got {render_mode!r}")
        self.scenario: Scenario = scn
        self.model: FormationModel = FormationModel.from_scenario(scn)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": max(1, int(round(1.0 / scn.dt)))}
        self.possible_agents = list(self.model.agents)
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        lo, hi = self.model.observation.bounds()
        self._obs_space = gymnasium.spaces.Box(lo, hi, dtype=np.float64)
        self._act_space = gymnasium.spaces.Box(-self.model.u_max, self.model.u_max, dtype=np.float64)
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}
        m = self.model.num_robots
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (4 * m + 4,), dtype=np.float64)
        self._kernel_args_init(scn)
        self._u_shape = (m, 2)
        self._rng = np.random.default_rng()
        self._renderer = None
        self._trail: list[np.ndarray] = []
        self._q = np.zeros((m, 4))
        self._k = 0
        self._u = np.zeros((m, 2))
        self._done = True

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._obs_space

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._act_space

    def _check_agent(self, agent: str) -> int:
        if agent not in self._index:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents[0]} .. "
                             f"{self.possible_agents[-1]}")
        return self._index[agent]

    def _kernel_args_init(self, scn: Scenario) -> None:
        """The constant arrays the per-step kernels read (contiguous float64 / int64), gathered once."""
        mdl = self.model
        g = mdl.graph
        lay = mdl.observation
        cons = mdl.constraints
        f8, i8 = np.float64, np.int64
        self._in_ptr = np.ascontiguousarray(g._in_ptr, i8)
        self._edge_src = np.ascontiguousarray(g.edge_src, i8)
        self._edge_dst = np.ascontiguousarray(g.edge_dst, i8)
        self._edge_slot = np.ascontiguousarray(g.edge_slot, i8)
        self._eta = np.ascontiguousarray(g.eta, f8)
        self._pinning = np.ascontiguousarray(g.pinning, f8)
        self._layout = (lay.size, lay.max_neighbors, lay.max_robots, lay.max_obstacles)
        self._centers = np.ascontiguousarray(cons.obstacle_centers, f8).reshape(-1, 2)
        self._radii = np.ascontiguousarray(cons.obstacle_radii, f8)
        self._constraint_radii = np.ascontiguousarray(cons.obstacle_constraint_radii, f8)
        self._radius_args = (cons.sensing_radius, cons.robot_constraint_radius, cons.robot_radius)
        self._obstacle_sensing = float(scn.safety.obstacle_sensing_radius)
        self._offsets = np.ascontiguousarray(mdl.offsets, f8)
        ref = mdl.reference_states
        self._ref_cos, self._ref_sin = np.cos(ref[:, 2]), np.sin(ref[:, 2])
        # leader-reference targets of every plan step: (theta_r, v_r, omega_r, a_r), the observation's order
        n_in = len(mdl.reference_inputs)
        idx = np.minimum(np.arange(len(ref)), n_in - 1)
        self._leader_plan = np.stack((ref[:, 2], ref[:, 3], mdl.reference_inputs[idx, 1],
                                      mdl.reference_inputs[idx, 0]), -1)[:, None, :].copy()
        lo, hi = mdl.speed_limits
        self._plant = (float(scn.dt), integrator_code(scn.integrator), int(scn.rk4_substeps),
                       -math.inf if lo is None else float(lo), math.inf if hi is None else float(hi))
        imp = scn.imperfections
        self._noise_std = np.array([imp.noise_std[0], imp.noise_std[0], imp.noise_std[1], imp.noise_std[2]])
        self._no_edges4 = np.zeros((0, 4))
        self._no_age = np.zeros(0)

    # ------------------------------------------------------------------ reset / step
    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.reset_arrays(seed=seed, options=options)
        return dict(zip(self.possible_agents, obs)), self._infos(infos)

    def reset_arrays(self, seed: int | None = None, options: dict | None = None
                     ) -> tuple[np.ndarray, dict[str, Any]]:
        """:meth:`reset` with arrays instead of per-agent dicts (the batched API, for large teams).

        Returns:
            observations (M, D) (row i is agent ``robot_{i+1}``'s observation) and the infos as arrays:
            ``{"step": int, "cost": (M,), "collision": (M,) bool, "obstacle_clearance": (M,),
            "robot_distance": (M,), "formation_error": (M,), "error": (M, 4)}``. The dict API is built on these
            and gives the same numbers.
        """
        seed = check_reset_args(seed, options)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._k = 0
        self._q_r = self.model.reference(0).copy()
        self._q = self._initial_poses()
        self._u = np.zeros((self.model.num_robots, 2))
        self._done = False
        self.agents = self.possible_agents[:]
        self._trail = [self._q[:, :2].copy()]
        imp = self.scenario.imperfections
        self._imperfect = imp.active
        meas = self._measure()
        if self._imperfect:
            # ring buffers of the last max_delay + 1 measurements (row _head newest), filled with the first
            self._hist = np.repeat(meas[None], imp.max_delay + 1, axis=0)
            self._hist_pr = np.repeat(self._q_r[None, :2], imp.max_delay + 1, axis=0)
            self._head = 0
            # steps each link (edges, then leader links) stays down in the current burst of drops
            self._down = np.zeros(self.model.graph.num_edges + self.model.num_robots, dtype=np.int64)
            self._recv_q = meas[self.model.graph.edge_src].copy()
            self._recv_pr = np.repeat(self._q_r[None, :2], self.model.num_robots, axis=0)
            self._age_e = np.zeros(self.model.graph.num_edges)
            self._age_r = np.zeros(self.model.num_robots)
        obs, self._e_true, safety = self._sense(meas)
        return obs, self._info_arrays(self._e_true, *safety)

    def _initial_poses(self) -> np.ndarray:
        ic = self.scenario.initial
        if ic.kind == "fixed":
            return np.array(ic.poses, dtype=float)
        m = self.model.num_robots
        qr = self._q_r
        c, s = np.cos(qr[2]), np.sin(qr[2])
        obst = self.model.constraints.obstacle_centers
        start_slots = self.model.offsets_at(0)         # the slots in force at the start (formation.transform)
        out = np.zeros((m, 4))
        # Robots already placed, hashed into square cells at least min_robot_distance wide: a robot closer
        # than that to p lies in p's cell or one of its 8 neighbours, so each check is O(1) instead of O(i)
        # (the draws, their order and every decision are those of the all-pairs check).
        d_min = ic.min_robot_distance
        cell = max(d_min, 1e-6)
        grid: dict[tuple[int, int], list[int]] = {}
        for i in range(m):  # sequential rejection: each robot is redrawn against those already placed
            by_obstacle: dict[int, int] = {}     # rejections per obstacle, for the error message
            for _ in range(ic.max_tries):
                dx = ic.lag + self._rng.uniform(-ic.lag_spread, ic.lag_spread)
                dy = self._rng.uniform(-ic.lateral_spread, ic.lateral_spread)
                d = start_slots[i] + (dx, dy)
                p = qr[:2] + (c * d[0] - s * d[1], s * d[0] + c * d[1])
                gx, gy = math.floor(p[0] / cell), math.floor(p[1] / cell)
                if i and d_min > 0:
                    near = [j for a in (gx - 1, gx, gx + 1) for b in (gy - 1, gy, gy + 1)
                            for j in grid.get((a, b), ())]
                    if near and np.min(np.hypot(*(out[near, :2] - p).T)) < d_min:
                        continue
                if len(obst):
                    dist = np.hypot(*(obst - p).T)
                    k = int(np.argmin(dist))
                    if dist[k] < ic.min_obstacle_distance:
                        by_obstacle[k] = by_obstacle.get(k, 0) + 1
                        continue
                th = qr[2] + self._rng.uniform(-ic.heading_spread, ic.heading_spread)
                out[i] = (p[0], p[1], wrap_angle(th), self._rng.uniform(*ic.speed_range))
                grid.setdefault((gx, gy), []).append(i)
                break
            else:
                blame = ""
                if by_obstacle:
                    k, n = max(by_obstacle.items(), key=lambda kv: kv[1])
                    blame = f"; {n} draws were too close to obstacles[{k}] at {tuple(obst[k].round(3).tolist())}"
                robots = ic.max_tries - sum(by_obstacle.values())
                blame += f"; {robots} too close to robots already placed" if robots else ""
                raise ScenarioError(
                    f"scenario field 'initial': could not place robot_{i + 1} in {ic.max_tries} draws "
                    f"(min_robot_distance={ic.min_robot_distance}, min_obstacle_distance="
                    f"{ic.min_obstacle_distance}{blame}); widen the spreads or lower the thresholds")
        return out

    def _actions_to_array(self, actions: dict) -> np.ndarray:
        # Fast path for a complete dict of real-valued numpy arrays: a dtype-kind check per agent and one
        # conversion; anything else (lists, other types, bad values) takes the checked path below, which names
        # the offending agent.
        if isinstance(actions, dict) and len(actions) == len(self._index):
            try:
                rows = [actions[a] for a in self.possible_agents]
            except KeyError:
                rows = None
            if rows is not None and all(type(r) is np.ndarray and r.dtype.kind in _REAL_KINDS for r in rows):
                try:
                    u = np.array(rows, dtype=float)
                except ValueError:                      # ragged shapes
                    u = None
                if u is not None and u.shape == self._u_shape and np.isfinite(u).all():
                    return u
        return self._actions_to_array_checked(actions)

    def _actions_to_array_checked(self, actions: dict) -> np.ndarray:
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> (2,) array, got {type(actions).__name__}")
        unknown = [a for a in actions if a not in self._index]
        if unknown:
            raise ValueError(f"unknown agent {_show(unknown[0])} in actions; agents are {self.possible_agents[0]} .. "
                             f"{self.possible_agents[-1]}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for agent {missing[0]!r} (every live agent must act each step)")
        u = np.empty((self.model.num_robots, 2))
        for a, i in self._index.items():  # building the (M, 2) array from the PettingZoo dict
            ai = real_array(actions[a], f"action of agent {a!r}")
            if ai.shape != (2,):
                raise ValueError(f"action of agent {a!r} must have shape (2,) = (a, omega), got {ai.shape}")
            u[i] = ai
        if not np.all(np.isfinite(u)):
            bad = self.possible_agents[int(np.flatnonzero(~np.isfinite(u).all(axis=1))[0])]
            raise ValueError(f"action of agent {bad!r} is not finite: {_show(actions[bad])}")
        return u

    def step(self, actions: dict):
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        obs, rew, _, term, trunc, infos = self._step(self._actions_to_array(actions))
        names = self.possible_agents
        rewards = dict(zip(names, rew.tolist()))
        terminations = dict.fromkeys(names, term)
        truncations = dict.fromkeys(names, trunc and not term)
        return dict(zip(names, obs)), rewards, terminations, truncations, self._infos(infos)

    def step_arrays(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, bool, dict]:
        """:meth:`step` with arrays instead of per-agent dicts (the batched API, for large teams).

        Args:
            actions: (M, 2) inputs (a, omega), row i for agent ``robot_{i+1}``; clipped as in :meth:`step`.
                A wrong shape, a non-real dtype or a NaN/inf row raise ``ValueError`` naming the agent, with the
                state unchanged.

        Returns:
            observations (M, D), rewards (M,), safety costs (M,) (``infos[agent]["cost"]``), terminated (bool,
            every agent alike), truncated (bool; False when terminated), and the infos as arrays (see
            :meth:`reset_arrays`). The dict API is built on this method and gives the same numbers.
        """
        if self._done:
            raise RuntimeError("step_arrays() called on a finished episode; call reset_arrays() first")
        obs, rew, cost, term, trunc, infos = self._step(self._check_action_array(actions))
        return obs, rew, cost, term, trunc and not term, infos

    def _check_action_array(self, actions: Any) -> np.ndarray:
        if not isinstance(actions, np.ndarray):
            actions = real_array(actions, "actions")
        if actions.dtype.kind not in _REAL_KINDS:
            raise ValueError(f"actions must be real numbers, got dtype {actions.dtype}")
        if actions.shape != self._u_shape:
            raise ValueError(f"actions must have shape {self._u_shape} = (M, (a, omega)), got {actions.shape}")
        u = actions.astype(np.float64, copy=False)
        finite = np.isfinite(u).all(axis=1)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise ValueError(f"action of agent {self.possible_agents[i]!r} (row {i}) is not finite: {u[i].tolist()}")
        return u

    def _step(self, u_raw: np.ndarray):
        """One step from a validated (M, 2) input: the one implementation behind both APIs."""
        m = self.model
        u = m.saturate(u_raw)
        rew = -m.stage_cost(self._e_true, u)
        self._q = _kk.integrate(self._q, u, *self._plant)
        self._u = u
        self._k += 1
        self._q_r = m.reference(self._k).copy()
        if self.render_mode is not None:            # the trail is only ever drawn (400 x M x 2 floats)
            self._trail.append(self._q[:, :2].copy())
            if len(self._trail) > 400:
                del self._trail[0]
        meas = self._measure()
        if self._imperfect:
            self._receive(meas)
        obs, self._e_true, safety = self._sense(meas)
        infos = self._info_arrays(self._e_true, *safety)
        term = self.scenario.terminate_on_collision and bool(safety[3].any())
        trunc = self._k >= m.num_steps
        if term or trunc:
            self._done = True
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rew, infos["cost"], term, trunc, infos

    # ------------------------------------------------------------------ sensing and messages
    def _measure(self) -> np.ndarray:
        if not self._imperfect or not any(self.scenario.imperfections.noise_std):
            return self._q
        return _km.add_noise(self._q, self._rng.normal(size=self._q.shape), self._noise_std)

    def _receive(self, meas: np.ndarray) -> None:
        """This step's messages: the draws of the env's generator (delays, then drop starts), then the kernel."""
        imp = self.scenario.imperfections
        ne, m = len(self._edge_src), self.model.num_robots
        self._head = (self._head + 1) % len(self._hist)
        self._hist[self._head] = meas
        self._hist_pr[self._head] = self._q_r[:2]
        delay = imp.delay_model
        if delay.kind == "uniform":
            d_e = self._rng.integers(0, delay.steps + 1, size=ne)
            d_r = self._rng.integers(0, delay.steps + 1, size=m)
        else:                                         # "fixed" (or "none": 0); no draw, so no rng use
            d_e = np.full(ne, delay.max_steps, dtype=np.int64)
            d_r = np.full(m, delay.max_steps, dtype=np.int64)
        drops = imp.drop_prob > 0
        link_u = self._rng.random(ne + m) if drops else self._no_age
        _km.receive(self._hist, self._hist_pr, self._head, self._edge_src, d_e.astype(np.int64, copy=False),
                    d_r.astype(np.int64, copy=False), self._k, drops, link_u, float(imp.drop_prob),
                    int(imp.drop_burst), self._down, self._recv_q, self._recv_pr, self._age_e, self._age_r)

    def _sense(self, meas: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple]:
        """Observations, true errors and the safety quantities (see :meth:`_infos`) of the current state.

        One kernel call (:func:`formation_env.kernels.sensing.sense`); this method gathers its inputs.
        """
        m = self.model
        q, qr = self._q, self._q_r
        k_ref = min(self._k, len(self._ref_cos) - 1)       # the step model.reference(k) clamps to
        # R(theta_r) d_i, bitwise as formation._rotate: (c d0 + s (-d1), c d1 + s d0)
        dr = _kf.rotate_offsets(self._slots_in_force(), self._ref_cos[k_ref], self._ref_sin[k_ref])
        if m.reference_mode == "slot":
            tg = m.targets(self._k)
            plan = np.stack((tg.heading, tg.speed, tg.yaw_rate, tg.accel), -1)
        else:
            plan = self._leader_plan[k_ref]
        if self._imperfect:
            p_recv, recv_q, age_r, age_e = self._recv_pr, self._recv_q, self._age_r, self._age_e
        else:
            p_recv, recv_q, age_r, age_e = qr[None, :2], self._no_edges4, self._no_age, self._no_age
        obs, e_true, clear, d_rob, cost, collision, slot = _ks.sense(
            q, meas, meas is q, qr[:2].copy(), p_recv, plan, dr, self._in_ptr, self._edge_src, self._edge_dst,
            self._edge_slot, self._eta, self._pinning, self._imperfect, recv_q, age_r, age_e, *self._layout,
            *self._radius_args, self._centers, self._radii, self._constraint_radii, self._obstacle_sensing)
        return obs, e_true, (clear, d_rob, cost, collision, slot)

    def _slots_in_force(self) -> np.ndarray:
        """d_i(k) (M, 2): the formation's offsets, or those of a change of shape under way (contiguous)."""
        if not self.model.shape_changes:
            return self._offsets
        return np.ascontiguousarray(self.model.offsets_at(self._k), np.float64)

    def _info_arrays(self, e, clear, d_rob, cost, collision, slot) -> dict[str, Any]:
        return {"step": self._k, "cost": cost, "collision": collision, "obstacle_clearance": clear,
                "robot_distance": d_rob, "formation_error": slot, "error": e.copy(),   # (e is env state)
                "slot_offset": self.model.offsets_at(self._k).copy()}    # (fresh: callers keep their infos)

    def _infos(self, arrays: dict[str, Any]) -> dict[str, dict]:
        """Per-agent info dicts from :meth:`_info_arrays` (the PettingZoo form)."""
        k = arrays["step"]
        return {a: {"step": k, "cost": co, "collision": col, "obstacle_clearance": cl, "robot_distance": dr,
                    "formation_error": sl, "error": ei, "slot_offset": so}
                for a, co, col, cl, dr, sl, ei, so in zip(self.possible_agents, arrays["cost"].tolist(),
                                                          arrays["collision"].tolist(),
                                                          arrays["obstacle_clearance"].tolist(),
                                                          arrays["robot_distance"].tolist(),
                                                          arrays["formation_error"].tolist(), arrays["error"],
                                                          arrays["slot_offset"])}

    # ------------------------------------------------------------------ observers
    @property
    def world(self) -> WorldState:
        """True world snapshot (copies), for recording and rendering."""
        return WorldState(self._k, self._k * self.scenario.dt, self._q.copy(), self._q_r.copy(), self._u.copy())

    def state(self) -> np.ndarray:
        """Global state: true poses (M * 4,) followed by the leader state (4,)."""
        return np.concatenate((self._q.ravel(), self._q_r))

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self._renderer is None:
            from .render import FormationRenderer
            self._renderer = FormationRenderer(self.scenario, self.model, mode=self.render_mode)
        # the crowd view draws no trails: do not copy 400 x M positions for it
        trail = None if self._renderer.crowd else np.array(self._trail)
        frame = self._renderer.draw(self.world, trail)
        return frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
