"""The leader-follower formation ParallelEnv."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
import scipy.sparse as sp
from scipy.spatial import cKDTree

from . import formation as _fm
from .constraints import _DENSE_MAX
from .kinematics import integrate, wrap_angle
from .model import FormationModel
from .scenario import Scenario, ScenarioError, _show, load_scenario

__all__ = ["FormationEnv", "WorldState", "check_reset_args", "real_array"]

_LEXSORT_PAIRS = 8_000      # below this many sensed pairs one lexsort beats grouping them by robot (measured in a step)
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
    (true e_i), ``step`` (k, also after reset).

    ## Starting State

    The scenario's ``initial``: fixed poses, or a seeded random draw around the slots with rejection of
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

    * v0: initial release.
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
        g = self.model.graph
        # Slot of each edge inside its receiver's neighbour block (edges are sorted by receiver, sender).
        slot = g.edge_slot
        self._edge_slot = slot
        # Observation entries that never change (pinning flag, in-neighbour valid flags), copied each step,
        # and the flat positions of the received neighbour poses, so that one np.put fills them.
        lay = self.model.observation
        tmpl = np.zeros((m, lay.size))
        sl = lay.slices                                   # the one layout: model.ObservationLayout
        tmpl[:, sl["pinned"].start] = g.pinning
        nb0 = sl["neighbors"].start + 5 * slot
        tmpl[g.edge_dst, nb0] = 1.0
        self._obs_template = tmpl
        self._nb_flat = (g.edge_dst * lay.size + nb0 + 1)[:, None] + np.arange(4)
        self._rows = np.arange(m)[:, None]
        self._row_starts = self._rows * m                 # flat index of each row of an (M, M) array
        self._obs_slices = sl
        r0 = sl["reference"].start                         # leader (px, py | theta, v | omega, a)
        self._obs_cols = (sl["error"], sl["pose"], slice(r0, r0 + 2), slice(r0 + 2, r0 + 4), slice(r0 + 4, r0 + 6))
        # read-only constants returned where a quantity does not apply (no obstacles, a single robot)
        self._infs, self._zeros = np.full(m, np.inf), np.zeros(m)
        self._infs.setflags(write=False)
        self._zeros.setflags(write=False)
        ref = self.model.reference_states
        self._ref_cos, self._ref_sin = np.cos(ref[:, 2]), np.sin(ref[:, 2])
        off = self.model.offsets
        self._offsets_perp = np.stack((-off[:, 1], off[:, 0]), -1)
        self._inf_diag = np.where(np.eye(m, dtype=bool), np.inf, 0.0) if m <= _DENSE_MAX else None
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
            self._hist = np.repeat(meas[None], imp.max_delay + 1, axis=0)
            self._hist_pr = np.repeat(self._q_r[None, :2], imp.max_delay + 1, axis=0)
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
                d = self.model.offsets[i] + (dx, dy)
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
        u = self.model.saturate(u_raw)
        m = self.model
        rew = -m.stage_cost(self._e_true, u)
        scn = self.scenario
        self._q = integrate(self._q, u, scn.dt, scn.integrator, scn.rk4_substeps, m.speed_limits)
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
        term = scn.terminate_on_collision and bool(safety[3].any())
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
        sp, sth, sv = self.scenario.imperfections.noise_std
        noise = self._rng.normal(size=self._q.shape) * np.array([sp, sp, sth, sv])
        meas = self._q + noise
        meas[:, 2] = wrap_angle(meas[:, 2])
        return meas

    def _receive(self, meas: np.ndarray) -> None:
        imp = self.scenario.imperfections
        g = self.model.graph
        self._hist = np.roll(self._hist, 1, axis=0)
        self._hist[0] = meas
        self._hist_pr = np.roll(self._hist_pr, 1, axis=0)
        self._hist_pr[0] = self._q_r[:2]
        ne, m = g.num_edges, self.model.num_robots
        delay = imp.delay_model
        if delay.kind == "uniform":
            d_e = self._rng.integers(0, delay.steps + 1, size=ne)
            d_r = self._rng.integers(0, delay.steps + 1, size=m)
        else:                                         # "fixed" (or "none": 0); no draw, so no rng use
            d_e = np.full(ne, delay.max_steps)
            d_r = np.full(m, delay.max_steps)
        new_q = self._hist[d_e, g.edge_src]
        new_pr = self._hist_pr[d_r]
        # the history starts filled with the first measurement, so nothing is older than the episode
        age_e = np.minimum(d_e, self._k).astype(float)
        age_r = np.minimum(d_r, self._k).astype(float)
        if imp.drop_prob > 0:
            # a link that is up starts a burst of drop_burst lost steps with probability drop_prob
            start = (self._down == 0) & (self._rng.random(ne + m) < imp.drop_prob)
            self._down[start] = imp.drop_burst
            lost = self._down > 0
            self._down[lost] -= 1
            keep_e, keep_r = lost[:ne], lost[ne:]
            new_q = np.where(keep_e[:, None], self._recv_q, new_q)
            new_pr = np.where(keep_r[:, None], self._recv_pr, new_pr)
            # a lost message leaves the last one received, one step older
            age_e = np.where(keep_e, self._age_e + 1.0, age_e)
            age_r = np.where(keep_r, self._age_r + 1.0, age_r)
        self._recv_q, self._recv_pr = new_q, new_pr
        self._age_e, self._age_r = age_e, age_r

    def _sense(self, meas: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, tuple]:
        """Observations, true errors and the safety quantities (see :meth:`_infos`) of the current state.

        What both the observations and the safety infos need (rotated slot offsets, cos/sin of the headings,
        pairwise robot distances, obstacle offsets) is computed once; with perfect sensing (``meas is
        self._q``) the measured and the true geometry coincide and are shared.
        """
        m = self.model
        g = m.graph
        q, qr = self._q, self._q_r
        exact = meas is q
        k_ref = min(self._k, len(self._ref_cos) - 1)       # the step model.reference(k) clamps to
        # R(theta_r) d_i, bitwise as formation._rotate: (c d0 + s (-d1), c d1 + s d0)
        dr = self._ref_cos[k_ref] * m.offsets + self._ref_sin[k_ref] * self._offsets_perp
        cs = (np.cos(meas[:, 2]), np.sin(meas[:, 2]))
        # per-robot heading/speed targets of formation.reference = "slot" (None: the leader's, eq. 23)
        tg = m.targets(self._k) if m.reference_mode == "slot" else None
        tp = None if tg is None else (tg.heading, tg.speed)
        if self._imperfect:
            nbr_q, p_r = self._recv_q, self._recv_pr
            e = _fm._formation_error(meas, p_r, qr[2], qr[3], dr, g, nbr_q, cs, tp)
            e_true = _fm._formation_error(q, qr[:2], qr[2], qr[3], dr, g, None, cs if exact else None, tp)
        else:
            nbr_q, p_r = meas[g.edge_src], qr[:2]
            # the sum over in-neighbours of their true poses gives the same numbers as the per-edge sum
            e = e_true = _fm._formation_error(meas, p_r, qr[2], qr[3], dr, g, None, cs, tp)
        n = len(meas)
        obs = self._obs_template.copy()
        c_err, c_pose, c_lead, c_plan, c_inputs = self._obs_cols
        obs[:, c_err] = e
        obs[:, c_pose] = meas
        obs[:, c_lead] = g._pin_col * p_r
        if tg is None:
            obs[:, c_plan] = qr[2:4]
            obs[:, c_inputs] = m.reference_inputs[min(self._k, len(m.reference_inputs) - 1), ::-1]
        else:
            obs[:, c_plan] = np.stack(tp, -1)
            obs[:, c_inputs] = np.stack((tg.yaw_rate, tg.accel), -1)
        if g.num_edges:
            np.put(obs, self._nb_flat, nbr_q)
        sl = self._obs_slices
        if self._imperfect:
            a0 = sl["ages"].start
            obs[:, a0] = g.pinning * self._age_r
            obs[g.edge_dst, a0 + 1 + self._edge_slot] = self._age_e
        p_meas = meas[:, :2]
        # the sensing slots are written straight into (M, K, width) views of the observation rows
        rb = obs[:, sl["robots"]].reshape(n, -1, 3)
        ob = obs[:, sl["obstacles"]].reshape(n, -1, 4)
        d_rob, n_rob = self._robot_geometry(p_meas, cs, rb, safety=exact)
        clear, n_obs = self._obstacle_geometry(p_meas, cs, ob, safety=exact)
        if not exact:
            d_rob, n_rob = self._robot_geometry(q[:, :2], None, None, safety=True)
            clear, n_obs = self._obstacle_geometry(q[:, :2], None, None, safety=True)
        # (the constant arrays stand for "no obstacles" / "no violation": skip arithmetic on them)
        cost = self._zeros if n_obs is self._zeros and n_rob is self._zeros else (n_obs + n_rob).astype(float)
        collision = d_rob < 2 * m.constraints.robot_radius
        if clear is not self._infs:
            collision |= clear < 0
        slot = q[:, :2] - (qr[:2] + dr)                      # world-frame slot errors (model.slot_errors)
        safety = (clear, d_rob, cost, collision, np.hypot(slot[:, 0], slot[:, 1]))
        return obs, e_true, safety

    def _robot_geometry(self, p: np.ndarray, cs: tuple[np.ndarray, np.ndarray] | None, slots: np.ndarray | None,
                        safety: bool) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Robot-robot sensing and safety from one neighbour search.

        Args:
            p: (M, 2) positions. cs: (cos, sin) of the headings, (M,) each: the observation's body frame.
            slots: (M, Kr, 3) zeroed view to fill with the nearest robots (valid, dx, dy), or None.
            safety: compute the safety quantities.

        Returns:
            nearest-robot distance (M,) (inf when alone) and the number of robots closer than r_c (M,),
            or (None, None) unless ``safety``.
        """
        cons = self.model.constraints
        n = len(p)
        kr = 0 if slots is None else slots.shape[1]
        d_rob = n_viol = None
        if n < 2:
            return (self._infs, self._zeros) if safety else (None, None)
        rc = cons.robot_constraint_radius
        rs = cons.sensing_radius
        if n <= _DENSE_MAX:
            # (M, M) arrays, column by column: on tiny arrays numpy's cost is per call, not per element
            x, y = p[:, 0], p[:, 1]
            dx, dy = x - x[:, None], y - y[:, None]                # p_j - p_i
            d2 = dx * dx + dy * dy + self._inf_diag                # as ConstraintSet: |p_i - p_j|^2, self = inf
            if safety:
                d_rob = np.sqrt(np.minimum.reduce(d2, axis=1))
                # a Python min over <= 64 floats is cheaper than a numpy reduction
                n_viol = (d2 < rc * rc).sum(axis=1) if min(d_rob.tolist()) < rc else self._zeros
            if kr:
                # nearest first, ties by ascending index (stable); robots beyond the sensing radius are invalid
                kk = min(kr, n - 1)
                flat = np.argsort(d2, axis=1, kind="stable")[:, :kk] + self._row_starts
                valid = d2.take(flat) < rs * rs
                rx, ry = dx.take(flat), dy.take(flat)              # (M, kk) world frame
                c, s = cs[0].repeat(kk).reshape(n, kk), cs[1].repeat(kk).reshape(n, kk)
                slots[:, :kk, 0] = valid
                slots[:, :kk, 1] = np.where(valid, c * rx + s * ry, 0.0)
                slots[:, :kk, 2] = np.where(valid, c * ry - s * rx, 0.0)
            return d_rob, n_viol
        # Large M: one KD-tree and one pair search (within the sensing radius) per step serve the
        # observation, the nearest-robot distances and the constraint counts.
        tree = cKDTree(p)
        pairs = tree.query_pairs(rs, output_type="ndarray")
        ii = np.concatenate((pairs[:, 0], pairs[:, 1]))
        jj = np.concatenate((pairs[:, 1], pairs[:, 0]))
        rel = p[jj] - p[ii]
        if safety:
            sq = rel * rel
            d2 = sq[:, 0] + sq[:, 1]                 # the squared distance the KD-tree compares and returns
            d2_min = np.full(n, np.inf)
            np.minimum.at(d2_min, ii, d2)
            d_rob = np.sqrt(d2_min)
            lonely = np.flatnonzero(d2_min == np.inf)      # no robot within the sensing radius: ask the tree
            if len(lonely):
                d_rob[lonely] = tree.query(p[lonely], k=2)[0][:, 1]
            n_viol = self._zeros
            if (d_rob < rc).any():
                # pairs with |p_i - p_j| <= r_c, as ConstraintSet.collision_pairs(p, r_c) finds them
                n_viol = (np.bincount(ii[d2 <= rc * rc], minlength=n) if rc <= rs
                          else np.bincount(cons.collision_pairs(p, rc)[0], minlength=n))
        if kr and 0 < len(ii) < _LEXSORT_PAIRS:
            dist = np.hypot(rel[:, 0], rel[:, 1])
            order = np.lexsort((jj, dist, ii))               # by robot, nearest first, ties by index
            ii, rel = ii[order], rel[order]
            counts = np.bincount(ii, minlength=n)
            rank = np.arange(len(ii)) - (np.cumsum(counts) - counts)[ii]
            sel = rank < kr
            ii, rank, rel = ii[sel], rank[sel], rel[sel]
            c, s = cs[0][ii], cs[1][ii]
            slots[ii, rank, 0] = 1.0
            slots[ii, rank, 1] = c * rel[:, 0] + s * rel[:, 1]
            slots[ii, rank, 2] = c * rel[:, 1] - s * rel[:, 0]
        elif kr and len(ii):
            # the same order for many pairs: pairs grouped by robot (CSR, columns sorted), then a stable sort
            # of each robot's few distances in an (M, max degree) block; O(P log deg), not a lexsort of all P
            npair = len(ii)
            dist = np.hypot(rel[:, 0], rel[:, 1])
            by_row = sp.csr_matrix((np.arange(1, npair + 1), (ii, jj)), shape=(n, n))
            by_row.sort_indices()
            e = by_row.data - 1                              # pair indices in (i, j) order
            cnt = np.diff(by_row.indptr)
            rows = np.repeat(np.arange(n), cnt)
            col = np.arange(npair) - by_row.indptr[rows]
            width = int(cnt.max())
            block = np.full((n, width), np.inf)
            block[rows, col] = dist[e]
            pair_of = np.full((n, width), -1)
            pair_of[rows, col] = e
            order = np.argsort(block, axis=1, kind="stable")[:, :kr]
            sel = np.take_along_axis(pair_of, order, axis=1)     # (M, <= Kr) pair index, -1 where none
            r_i, rank = np.nonzero(sel >= 0)
            rel = rel[sel[r_i, rank]]
            c, s = cs[0][r_i], cs[1][r_i]
            slots[r_i, rank, 0] = 1.0
            slots[r_i, rank, 1] = c * rel[:, 0] + s * rel[:, 1]
            slots[r_i, rank, 2] = c * rel[:, 1] - s * rel[:, 0]
        return d_rob, n_viol

    def _obstacle_geometry(self, p: np.ndarray, cs: tuple[np.ndarray, np.ndarray] | None, slots: np.ndarray | None,
                           safety: bool) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Obstacle sensing and safety from one (M, K) offset computation.

        Args:
            p, cs: as :meth:`_robot_geometry`. slots: (M, Ko, 4) zeroed view to fill with the nearest
                obstacles (valid, dx, dy, radius), or None.

        Returns:
            clearance (M,) (inf without obstacles) and the number of violated obstacle constraints (M,),
            or (None, None) unless ``safety``.
        """
        cons = self.model.constraints
        n = len(p)
        ko = 0 if slots is None else slots.shape[1]
        if not cons.num_obstacles:
            return (self._infs, self._zeros) if safety else (None, None)
        rel = cons.obstacle_centers[None, :, :] - p[:, None, :]               # (M, K, 2)
        clear = n_viol = None
        if safety:
            d_obs = np.sqrt(np.einsum("mkc,mkc->mk", rel, rel))               # as ConstraintSet
            clear = (d_obs - cons.obstacle_radii - cons.robot_radius).min(axis=1)
            n_viol = (d_obs < cons.obstacle_constraint_radii).sum(axis=1)
        if ko:
            dist = np.hypot(rel[..., 0], rel[..., 1])
            kk = min(ko, cons.num_obstacles)
            order = np.argsort(dist, axis=1)[:, :kk]
            rows = self._rows
            valid = dist[rows, order] < self.scenario.safety.obstacle_sensing_radius
            rx, ry = rel[rows, order, 0], rel[rows, order, 1]
            c, s = cs[0][:, None], cs[1][:, None]
            slots[:, :kk, 0] = valid
            slots[:, :kk, 1] = valid * (c * rx + s * ry)
            slots[:, :kk, 2] = valid * (c * ry - s * rx)
            slots[:, :kk, 3] = valid * cons.obstacle_radii[order]
        return clear, n_viol

    def _info_arrays(self, e, clear, d_rob, cost, collision, slot) -> dict[str, Any]:
        return {"step": self._k, "cost": cost, "collision": collision, "obstacle_clearance": clear,
                "robot_distance": d_rob, "formation_error": slot, "error": e.copy()}   # (e is env state)

    def _infos(self, arrays: dict[str, Any]) -> dict[str, dict]:
        """Per-agent info dicts from :meth:`_info_arrays` (the PettingZoo form)."""
        k = arrays["step"]
        return {a: {"step": k, "cost": co, "collision": col, "obstacle_clearance": cl, "robot_distance": dr,
                    "formation_error": sl, "error": ei}
                for a, co, col, cl, dr, sl, ei in zip(self.possible_agents, arrays["cost"].tolist(),
                                                      arrays["collision"].tolist(),
                                                      arrays["obstacle_clearance"].tolist(),
                                                      arrays["robot_distance"].tolist(),
                                                      arrays["formation_error"].tolist(), arrays["error"])}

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
