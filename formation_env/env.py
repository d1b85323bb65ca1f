"""The leader-follower formation ParallelEnv."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from .kinematics import integrate, wrap_angle
from .model import FormationModel
from .scenario import Scenario, ScenarioError, load_scenario

__all__ = ["FormationEnv", "WorldState"]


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
    see). NaN/inf, a wrong shape, a missing or an unknown agent raise ``ValueError`` naming the agent,
    and leave the state unchanged.

    ## Observation Space

    ``Box(size,)`` float64 per agent, the same layout for every agent (``env.model.observation``;
    ``env.model.observation.unpack(obs)`` gives named arrays). H = max in-degree of the graph,
    Kr = ``max_observed_robots``, Ko = ``max_observed_obstacles``.

    | index | observation | unit |
    |---|---|---|
    | 0-3 | formation error e_i = (e_x, e_y, e_θ, e_v) (corrected eq. 23, body frame), from robot i's own information | m, m, rad, m/s |
    | 4-7 | measured own pose (px, py, θ, v), world frame | m, m, rad, m/s |
    | 8-13 | leader (px_r, py_r, θ_r, v_r, ω_r, a_r); px_r, py_r are 0 unless pinned | m, m, rad, m/s, rad/s, m/s² |
    | 14 | pinned s_i | - |
    | 15 + 5h .. | in-neighbour slot h < H: (valid, px, py, θ, v) as received, ascending robot index | -, m, m, rad, m/s |
    | then 3 per slot | nearest robots within ``sensing_radius``: (valid, dx, dy) in the body frame | -, m, m |
    | then 4 per slot | nearest obstacles within ``obstacle_sensing_radius``: (valid, dx, dy, radius), body frame | -, m, m, m |

    Invalid slots are all zeros. With ``imperfections`` on, received states are delayed by
    ``U{0..delay_max}`` steps, lost with ``drop_prob`` (the last received one is kept), and every
    measured pose carries Gaussian noise.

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

    ## Episode End

    * Termination: only with ``terminate_on_collision = true``, all agents at the first physical collision.
    * Truncation: all agents after ``round(duration / dt)`` steps.

    ## Arguments

    ``FormationEnv(scenario="paper_sim", render_mode=None, **overrides)``: a built-in name, a TOML path or a
    :class:`Scenario`; ``overrides`` replace scenario fields (``dt=0.1``, ``imperfections={"delay_max": 2}``).
    ``render_mode``: ``"rgb_array"`` (an (H, W, 3) uint8 frame, headless) or ``"human"`` (a window where a
    display exists).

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
        slot = np.zeros(g.num_edges, dtype=int)
        for e in range(1, g.num_edges):
            slot[e] = slot[e - 1] + 1 if g.edge_dst[e] == g.edge_dst[e - 1] else 0
        self._edge_slot = slot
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
            self._hist = np.repeat(meas[None], imp.delay_max + 1, axis=0)
            self._hist_pr = np.repeat(self._q_r[None, :2], imp.delay_max + 1, axis=0)
            self._recv_q = meas[self.model.graph.edge_src].copy()
            self._recv_pr = np.repeat(self._q_r[None, :2], self.model.num_robots, axis=0)
        obs = self._observe(meas)
        self._e_true = self.model.formation_error(self._q, self._q_r)
        infos = self._infos(self._e_true, *self._safety())
        return obs, infos

    def _initial_poses(self) -> np.ndarray:
        ic = self.scenario.initial
        if ic.kind == "fixed":
            return np.array(ic.poses, dtype=float)
        m = self.model.num_robots
        qr = self._q_r
        c, s = np.cos(qr[2]), np.sin(qr[2])
        obst = self.model.constraints.obstacle_centers
        out = np.zeros((m, 4))
        for i in range(m):  # sequential rejection: each robot is redrawn against those already placed
            for _ in range(ic.max_tries):
                dx = ic.lag + self._rng.uniform(-ic.lag_spread, ic.lag_spread)
                dy = self._rng.uniform(-ic.lateral_spread, ic.lateral_spread)
                d = self.model.offsets[i] + (dx, dy)
                p = qr[:2] + (c * d[0] - s * d[1], s * d[0] + c * d[1])
                if i and np.min(np.hypot(*(out[:i, :2] - p).T)) < ic.min_robot_distance:
                    continue
                if len(obst) and np.min(np.hypot(*(obst - p).T)) < ic.min_obstacle_distance:
                    continue
                th = qr[2] + self._rng.uniform(-ic.heading_spread, ic.heading_spread)
                out[i] = (p[0], p[1], wrap_angle(th), self._rng.uniform(*ic.speed_range))
                break
            else:
                raise ScenarioError(
                    f"scenario field 'initial': could not place robot_{i + 1} in {ic.max_tries} draws "
                    f"(min_robot_distance={ic.min_robot_distance}, min_obstacle_distance="
                    f"{ic.min_obstacle_distance}); widen the spreads or lower the thresholds")
        return out

    def _actions_to_array(self, actions: dict) -> np.ndarray:
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> (2,) array, got {type(actions).__name__}")
        unknown = [a for a in actions if a not in self._index]
        if unknown:
            raise ValueError(f"unknown agent {unknown[0]!r} in actions; agents are {self.possible_agents[0]} .. "
                             f"{self.possible_agents[-1]}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for agent {missing[0]!r} (every live agent must act each step)")
        u = np.empty((self.model.num_robots, 2))
        for a, i in self._index.items():  # building the (M, 2) array from the PettingZoo dict
            try:
                ai = np.asarray(actions[a], dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"action of agent {a!r} is not numeric: {actions[a]!r}") from None
            if ai.shape != (2,):
                raise ValueError(f"action of agent {a!r} must have shape (2,) = (a, omega), got {ai.shape}")
            u[i] = ai
        if not np.all(np.isfinite(u)):
            bad = self.possible_agents[int(np.flatnonzero(~np.isfinite(u).all(axis=1))[0])]
            raise ValueError(f"action of agent {bad!r} is not finite: {actions[bad]!r}")
        return u

    def step(self, actions: dict):
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        u = self.model.saturate(self._actions_to_array(actions))
        m = self.model
        rew = -m.stage_cost(self._e_true, u)
        scn = self.scenario
        self._q = integrate(self._q, u, scn.dt, scn.integrator, scn.rk4_substeps, m.speed_limits)
        self._u = u
        self._k += 1
        self._q_r = m.reference(self._k).copy()
        self._trail.append(self._q[:, :2].copy())
        if len(self._trail) > 400:
            del self._trail[0]
        meas = self._measure()
        if self._imperfect:
            self._receive(meas)
        obs = self._observe(meas)
        self._e_true = e_true = m.formation_error(self._q, self._q_r)
        safety = self._safety()
        infos = self._infos(e_true, *safety)
        collided = bool(safety[3].any())
        term = scn.terminate_on_collision and collided
        trunc = self._k >= m.num_steps
        names = self.agents
        rewards = dict(zip(names, rew.tolist()))
        terminations = dict.fromkeys(names, term)
        truncations = dict.fromkeys(names, trunc and not term)
        if term or trunc:
            self._done = True
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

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
        d_e = self._rng.integers(0, imp.delay_max + 1, size=ne)
        d_r = self._rng.integers(0, imp.delay_max + 1, size=m)
        new_q = self._hist[d_e, g.edge_src]
        new_pr = self._hist_pr[d_r]
        if imp.drop_prob > 0:
            keep_e = self._rng.random(ne) < imp.drop_prob
            keep_r = self._rng.random(m) < imp.drop_prob
            new_q = np.where(keep_e[:, None], self._recv_q, new_q)
            new_pr = np.where(keep_r[:, None], self._recv_pr, new_pr)
        self._recv_q, self._recv_pr = new_q, new_pr

    def _observe(self, meas: np.ndarray) -> dict[str, np.ndarray]:
        m = self.model
        g = m.graph
        lay = m.observation
        n = m.num_robots
        qr = self._q_r
        if self._imperfect:
            nbr_q, p_r = self._recv_q, self._recv_pr
        else:
            nbr_q, p_r = meas[g.edge_src], qr[:2]
        e = m.formation_error(meas, qr, neighbor_q=nbr_q, p_r=p_r)
        obs = np.zeros((n, lay.size))
        sl = lay.slices
        obs[:, 0:4] = e
        obs[:, 4:8] = meas
        pin = g.pinning
        obs[:, 8:10] = pin[:, None] * (p_r if np.ndim(p_r) == 2 else p_r[None, :])
        k = min(self._k, len(m.reference_inputs) - 1)
        obs[:, 10] = qr[2]
        obs[:, 11] = qr[3]
        obs[:, 12] = m.reference_inputs[k, 1]
        obs[:, 13] = m.reference_inputs[k, 0]
        obs[:, 14] = pin
        if g.num_edges:
            nb = obs[:, sl["neighbors"]].reshape(n, lay.max_neighbors, 5)
            nb[g.edge_dst, self._edge_slot, 0] = 1.0
            nb[g.edge_dst, self._edge_slot, 1:] = nbr_q
            obs[:, sl["neighbors"]] = nb.reshape(n, -1)
        c, s = np.cos(meas[:, 2]), np.sin(meas[:, 2])
        if lay.max_robots and n > 1:
            rb = np.zeros((n, lay.max_robots, 3))
            ii, jj = m.constraints.collision_pairs(meas[:, :2])
            if len(ii):
                rel = meas[jj, :2] - meas[ii, :2]
                dist = np.hypot(rel[:, 0], rel[:, 1])
                # nearest first within each robot: sort pairs by (i, distance) and rank them
                order = np.lexsort((dist, ii))
                ii, jj, rel = ii[order], jj[order], rel[order]
                starts = np.searchsorted(ii, ii, side="left")
                rank = np.arange(len(ii)) - starts
                sel = rank < lay.max_robots
                ii, rank, rel = ii[sel], rank[sel], rel[sel]
                rb[ii, rank, 0] = 1.0
                rb[ii, rank, 1] = c[ii] * rel[:, 0] + s[ii] * rel[:, 1]
                rb[ii, rank, 2] = -s[ii] * rel[:, 0] + c[ii] * rel[:, 1]
            obs[:, sl["robots"]] = rb.reshape(n, -1)
        cons = m.constraints
        if lay.max_obstacles and cons.num_obstacles:
            rel = cons.obstacle_centers[None, :, :] - meas[:, None, :2]               # (M, K, 2)
            dist = np.hypot(rel[..., 0], rel[..., 1])
            kk = min(lay.max_obstacles, cons.num_obstacles)
            order = np.argsort(dist, axis=1)[:, :kk]
            rows = np.arange(n)[:, None]
            d_sel = dist[rows, order]
            valid = d_sel < self.scenario.safety.obstacle_sensing_radius
            r_sel = rel[rows, order]
            ob = np.zeros((n, lay.max_obstacles, 4))
            ob[:, :kk, 0] = valid
            ob[:, :kk, 1] = valid * (c[:, None] * r_sel[..., 0] + s[:, None] * r_sel[..., 1])
            ob[:, :kk, 2] = valid * (-s[:, None] * r_sel[..., 0] + c[:, None] * r_sel[..., 1])
            ob[:, :kk, 3] = valid * cons.obstacle_radii[order]
            obs[:, sl["obstacles"]] = ob.reshape(n, -1)
        return dict(zip(self.possible_agents, obs))

    def _safety(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(obstacle clearance, nearest-robot distance, cost, collision, slot error) per robot."""
        cons = self.model.constraints
        p = self._q[:, :2]
        n = len(p)
        rr = cons.robot_radius
        if cons.num_obstacles:
            d_obs = cons.obstacle_distances(p)
            clear = (d_obs - cons.obstacle_radii - rr).min(axis=1)
            n_obs_viol = (d_obs < cons.obstacle_constraint_radii).sum(axis=1)
        else:
            clear = np.full(n, np.inf)
            n_obs_viol = np.zeros(n)
        d_rob = cons.nearest_robot_distance(p)
        if n > 1 and np.any(d_rob < cons.robot_constraint_radius):
            ii, _ = cons.collision_pairs(p, cons.robot_constraint_radius)
            n_rob_viol = np.bincount(ii, minlength=n)
        else:
            n_rob_viol = np.zeros(n)
        cost = (n_obs_viol + n_rob_viol).astype(float)
        collision = (clear < 0) | (d_rob < 2 * rr)
        return clear, d_rob, cost, collision, np.hypot(*self.model.slot_errors(self._q, self._q_r).T)

    def _infos(self, e, clear, d_rob, cost, collision, slot) -> dict[str, dict]:
        k = self._k
        cl, dr, co, col, sl = clear.tolist(), d_rob.tolist(), cost.tolist(), collision.tolist(), slot.tolist()
        return {a: {"step": k, "cost": co[i], "collision": col[i], "obstacle_clearance": cl[i],
                    "robot_distance": dr[i], "formation_error": sl[i], "error": e[i]}
                for i, a in enumerate(self.possible_agents)}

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
        frame = self._renderer.draw(self.world, np.array(self._trail))
        return frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
