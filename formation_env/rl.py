"""RL-ready spaces for the formation env: normalised float32 observations, [-1, 1] actions, an O(1) reward.

One job: the map between the env's physical quantities and what a stock RL library (Stable-Baselines3's
``MlpPolicy`` with its default hyper-parameters) expects. It is shared by the centralised Gymnasium adapter
(:mod:`formation_env.gym_adapter`), the ParallelEnv wrapper :class:`RLParallelEnv` and the native vector env
(:mod:`formation_env.vector_env`), so all three see the same numbers.

* **Observation** (per robot, :func:`rl_features`): the robot's own raw observation with the world-frame
  position and heading dropped (they grow along the path), received in-neighbour poses made relative to the
  own pose in the body frame, every entry divided by a documented scale (:class:`RLConfig`) and clipped to
  ``[-obs_clip, obs_clip]``; float32. Layout ``[e (4) | v, v_r, ω_r, a_r (4) | s (1) | H x (valid, Δx, Δy,
  Δθ, Δv) | Kr x (valid, dx, dy) | Ko x (valid, dx, dy, radius)]``; message ages are not included.
* **Action**: ``a ∈ [-1, 1]²`` per robot, float32; the env applies ``u = a * u_max`` (then clips, as ever).
* **Reward**: ``1 - min(Σ_i r_i / (M c_ref), 1)`` per step for the team (``r_i`` the stage cost of eq. 5,
  ``c_ref = cost_scale``), so it lies in ``[0, 1]``. Being never negative, it never makes "end the episode
  early" a way to stop paying cost when termination on lost formation is on (a lost formation forfeits the
  remaining steps' reward). The raw stage cost stays in ``info["stage_cost"]``.
* **Termination** on lost formation: when some robot's slot error ``||δ_i||`` exceeds
  ``max_formation_error`` (m), so random exploration does not drift for a whole episode and pile up 1e8
  returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from .env import FormationEnv, real_array
from .kinematics import wrap_angle
from .scenario import Scenario

__all__ = ["RLConfig", "RLParallelEnv", "agent_features", "feature_scales", "rl_feature_size", "rl_features"]


@dataclass(frozen=True)
class RLConfig:
    """Scales and switches of the RL view (every field a plain number, so it is easy to document and log).

    Attributes:
        max_formation_error: a robot's slot error ``||δ_i||`` [m] beyond which the formation counts as lost
            (must exceed the largest slot error of the start: paper_sim's is 3.1 m). 10 m: with 5 m, stock
            PPO's 30k-step run on paper_sim was cut off too early to learn much (README, "RL-ready").
        terminate_on_lost: end the episode (``terminated``) when the formation is lost.
        cost_scale: c_ref, the mean per-robot stage cost at and beyond which the reward is 0 (1 at zero cost);
            random actions on paper_sim cost about 37 per robot and step, the disordered start about 27.
        position_scale: divides formation errors and neighbour offsets [m].
        speed_scale: divides speeds and speed differences [m/s].
        obs_clip: normalised entries are clipped to ``[-obs_clip, obs_clip]`` (the observation Box bounds).
    """

    max_formation_error: float = 10.0
    terminate_on_lost: bool = True
    cost_scale: float = 100.0
    position_scale: float = 2.0
    speed_scale: float = 2.0
    obs_clip: float = 5.0

    def __post_init__(self) -> None:
        for name in ("max_formation_error", "cost_scale", "position_scale", "speed_scale", "obs_clip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"RLConfig.{name} must be a positive finite number, got {v!r}")
        if not isinstance(self.terminate_on_lost, bool):
            raise ValueError(f"RLConfig.terminate_on_lost must be a bool, got {self.terminate_on_lost!r}")

    def reward(self, stage_cost_sum: np.ndarray | float, num_robots: int) -> np.ndarray | float:
        """The team reward ``1 - min(Σ r_i / (M c_ref), 1)`` from the summed stage cost."""
        return 1.0 - np.minimum(np.asarray(stage_cost_sum) / (num_robots * self.cost_scale), 1.0)


def rl_feature_size(layout) -> int:
    """F, the length of one robot's :func:`rl_features` for an observation layout."""
    return 9 + 5 * layout.max_neighbors + 3 * layout.max_robots + 4 * layout.max_obstacles


def agent_features(layout, observations: dict[str, np.ndarray], agents, scales: np.ndarray,
                   clip: float) -> tuple[list[str], np.ndarray]:
    """:func:`rl_features` of a PettingZoo observation dict: the agents of ``agents`` that have an observation (in
    that order) and their (n, F) features — what a policy controller's ``act`` starts from."""
    present = [a for a in agents if a in observations]
    return present, rl_features(layout, np.stack([observations[a] for a in present]), scales, clip)


def rl_features(layout, obs: np.ndarray, scales: np.ndarray, clip: float) -> np.ndarray:
    """Normalised per-robot features from raw observations (the module docstring gives the layout).

    Args:
        layout: ``env.model.observation``.
        obs: raw observations, shape (..., D) (any leading axes: robots, env copies).
        scales: (F,) divisors, :func:`feature_scales`.
        clip: the clip bound.

    Returns:
        (..., F) float32.
    """
    obs = np.asarray(obs, dtype=float)
    lead = obs.shape[:-1]
    sl = layout.slices
    h, kr, ko = layout.max_neighbors, layout.max_robots, layout.max_obstacles
    pose = obs[..., sl["pose"]]
    th = pose[..., 2:3]
    c, s = np.cos(th), np.sin(th)
    nb = obs[..., sl["neighbors"]].reshape(*lead, h, 5)
    valid = nb[..., 0]
    rx, ry = nb[..., 1] - pose[..., 0:1], nb[..., 2] - pose[..., 1:2]
    nb_feat = np.stack((valid, valid * (c * rx + s * ry), valid * (c * ry - s * rx),
                        valid * wrap_angle(nb[..., 3] - th), valid * (nb[..., 4] - pose[..., 3:4])), axis=-1)
    ref = obs[..., sl["reference"]]
    out = np.concatenate((obs[..., sl["error"]], pose[..., 3:4], ref[..., 3:6], obs[..., sl["pinned"]],
                          nb_feat.reshape(*lead, 5 * h), obs[..., sl["robots"]], obs[..., sl["obstacles"]]),
                         axis=-1)
    assert out.shape[-1] == len(scales) == rl_feature_size(layout), (out.shape, len(scales))
    return np.clip(out / scales, -clip, clip).astype(np.float32)


def feature_scales(model, cfg: RLConfig, obstacle_sensing_radius: float) -> np.ndarray:
    """The (F,) divisors of :func:`rl_features`: formation errors and neighbour offsets by ``position_scale``,
    angles by π, speeds by ``speed_scale``, ω_r and a_r by their input bounds, sensed robots by the sensing
    radius, sensed obstacles (offsets and radius) by the obstacle sensing radius, flags by 1."""
    lay = model.observation
    ps, vs = cfg.position_scale, cfg.speed_scale
    rs, ros = model.constraints.sensing_radius, obstacle_sensing_radius
    sc = [ps, ps, math.pi, vs, vs, vs, float(model.u_max[1]), float(model.u_max[0]), 1.0]
    sc += [1.0, ps, ps, math.pi, vs] * lay.max_neighbors
    sc += [1.0, rs, rs] * lay.max_robots
    sc += [1.0, ros, ros, ros] * lay.max_obstacles
    return np.array(sc)


class RLParallelEnv(ParallelEnv):
    """A :class:`formation_env.FormationEnv` with the RL view of this module (PettingZoo ``ParallelEnv``).

    Spaces per agent: observation ``Box(-obs_clip, obs_clip, (F,), float32)`` (:func:`rl_features`), action
    ``Box(-1, 1, (2,), float32)`` (scaled by ``u_max`` inside). Reward per agent: the team reward of
    :meth:`RLConfig.reward` (the same for every robot). Infos: those of FormationEnv plus ``stage_cost``
    (the robot's raw r_i). Termination: FormationEnv's (collision, if on) or, with ``terminate_on_lost``,
    some robot's slot error above ``max_formation_error``; all agents end together. Truncation: as
    FormationEnv.

    ``RLParallelEnv(scenario="paper_sim", render_mode=None, rl=RLConfig(), **overrides)``.
    Attributes: ``env`` (the wrapped FormationEnv), ``model``, ``config``.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20, "name": "formation_rl_v0",
                "is_parallelizable": True}

    def __init__(self, scenario: str | Scenario = "paper_sim", render_mode: str | None = None,
                 rl: RLConfig | None = None, **overrides) -> None:
        self.config = RLConfig() if rl is None else rl
        if not isinstance(self.config, RLConfig):
            raise ValueError(f"rl must be an RLConfig, got {type(rl).__name__}")
        self.env = FormationEnv(scenario, render_mode=render_mode, **overrides)
        self.model = self.env.model
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.env.metadata["render_fps"]}
        self.possible_agents = list(self.env.possible_agents)
        self.scales = feature_scales(self.model, self.config, self.env.scenario.safety.obstacle_sensing_radius)
        f = len(self.scales)
        clip = np.float32(self.config.obs_clip)
        self._obs_space = gymnasium.spaces.Box(-clip, clip, (f,), dtype=np.float32)
        self._act_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}
        self._u_max = self.model.u_max
        self._agents: list[str] = []

    @property
    def agents(self) -> list[str]:
        return list(self._agents)

    @property
    def scenario(self) -> Scenario:
        return self.env.scenario

    @property
    def world(self):
        return self.env.world

    def state(self) -> np.ndarray:
        return self.env.state()

    def _check_agent(self, agent: str) -> None:
        if agent not in self.observation_spaces:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents[0]} .. "
                             f"{self.possible_agents[-1]}")

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._obs_space

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._act_space

    def _features(self, obs: dict) -> dict[str, np.ndarray]:
        if not obs:
            return {}
        names = list(obs)
        f = rl_features(self.model.observation, np.stack([obs[a] for a in names]), self.scales,
                        self.config.obs_clip)
        return dict(zip(names, f))

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self._agents = list(self.env.agents)
        return self._features(obs), infos

    def step(self, actions: dict):
        if not self._agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> (2,) array in [-1, 1], got {type(actions).__name__}")
        scaled = {}
        for a, v in actions.items():
            arr = real_array(v, f"action of agent {a!r}")
            if arr.shape != (2,):
                raise ValueError(f"action of agent {a!r} must have shape (2,) = (a, omega) in [-1, 1], got {arr.shape}")
            scaled[a] = arr * self._u_max        # NaN stays NaN: FormationEnv refuses it, naming the agent
        obs, rewards, terms, truncs, infos = self.env.step(scaled)
        names = list(terms)
        cost = -np.array([rewards[a] for a in names])
        for a, c in zip(names, cost.tolist()):
            infos[a]["stage_cost"] = c
        lost = self.config.terminate_on_lost and max(infos[a]["formation_error"] for a in names) \
            > self.config.max_formation_error
        r = float(self.config.reward(cost.sum(), len(names)))
        if lost:
            terms = dict.fromkeys(names, True)
            truncs = dict.fromkeys(names, False)
        if any(terms.values()) or any(truncs.values()):
            self._agents = []
        return self._features(obs), dict.fromkeys(names, r), terms, truncs, infos

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()
