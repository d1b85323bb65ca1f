"""A centralised single-agent Gymnasium view of the formation ParallelEnv.

``gymnasium.make`` can only build a :class:`gymnasium.Env`, so the Gymnasium id ``formation_env/Formation-v0``
points here: one agent observes every robot and commands all of them. Use it with single-agent RL libraries
(e.g. Stable-Baselines3) as a centralised baseline; the decentralised API is :class:`FormationEnv`.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium
import numpy as np

from .env import FormationEnv, check_reset_args, real_array
from .rl import RLConfig, RLParallelEnv
from .scenario import Scenario

__all__ = ["CentralizedFormationEnv"]

_DEFAULT_RL = RLConfig()


class CentralizedFormationEnv(gymnasium.Env):
    """All robots of a :class:`FormationEnv` as one agent (Gymnasium ``Env``), by default in the RL view.

    ## Description

    The leader-follower formation task of :class:`FormationEnv` (M unicycle robots holding their slots
    around a virtual leader while avoiding obstacles and each other), seen by a single centralised
    controller: it receives every robot's local observation and sends every robot's input. Dynamics and
    costs are those of the wrapped ParallelEnv (``self.parallel_env``); robot i is
    ``parallel_env.possible_agents[i]`` (``robot_{i+1}``) and occupies block i of the joint vectors. With the
    default ``rl=RLConfig()`` (the registered id's default) spaces and reward are those of
    :mod:`formation_env.rl`, ready for stock RL libraries; ``rl=None`` gives the ParallelEnv's physical ones.

    ## Action Space

    RL view: ``Box(-1, 1, (2 M,), float32)``, ``[a_1, ω_1, a_2, ω_2, ...]`` as fractions of the input bounds
    (the env applies ``u = a * u_max``). Physical (``rl=None``): ``Box(-u_max, u_max, (2 M,), float64)``:

    | index | action | unit | default bound (physical) |
    |---|---|---|---|
    | 2i | longitudinal acceleration a of robot i+1 | m/s² | ±3 |
    | 2i + 1 | yaw rate ω of robot i+1 | rad/s | ±3 |

    Out-of-range values are clipped. A NaN/inf entry raises ``ValueError`` naming the robot; an action of
    any shape but ``(2 M,)`` (also ``(M, 2)`` or ``(2, M)``: never reshaped), or one that is not real numbers
    (bool, complex, str, datetime, object, beyond the float range), raises ``ValueError`` naming ``action``
    and the expected shape; the state is unchanged.

    ## Observation Space

    RL view: ``Box(-obs_clip, obs_clip, (M F,), float32)`` (``obs_clip = 5``): block i, entries
    ``[i F, (i + 1) F)``, is robot i+1's :func:`formation_env.rl.rl_features` (F = ``rl_feature_size``): its
    formation error, speed, the leader's speed and inputs, pinning, in-neighbour poses relative to its own
    (body frame), sensed robots and obstacles (body frame), each divided by a documented scale and clipped.
    Physical: ``Box(low, high, (M D,), float64)``, the concatenated raw observations (D =
    ``model.observation.size``; ``model.observation.unpack(obs.reshape(M, D))`` gives named arrays).

    ## Rewards

    RL view: ``1 - min(sum_i r_i / (M c_ref), 1)`` in [0, 1] (``c_ref = RLConfig.cost_scale``), with
    ``r_i = ||x_Ni||²_Q + ||u_i||²_R`` the stage cost of eq. (5) (each robot's cost includes its in-neighbours'
    errors). Physical: ``-sum_i r_i``.

    ## Costs and info

    ``info["cost"]``: the summed safety cost (> 0 iff some robot violates an obstacle or an inter-robot
    constraint; the count of violations over all robots). ``info["stage_cost"]`` (RL view, after a step):
    ``sum_i r_i``, the raw stage cost. ``info["collision"]``: any robot in physical contact.
    ``info["formation_error"]``: the largest slot error ``||δ_i||`` [m]. ``info["agents"]``: the per-robot
    info dicts of :class:`FormationEnv` (``cost``, ``collision``, ``obstacle_clearance``, ``robot_distance``,
    ``formation_error``, ``error``, ``step``, and ``stage_cost`` in the RL view), keyed by agent name.

    ## Starting State

    The scenario's initial condition, as :class:`FormationEnv`. ``reset(seed=s)`` resets the ParallelEnv with
    the same seed, so the adapter and ``FormationEnv.reset(seed=s)`` start identically; ``reset()`` without a
    seed continues the random stream (the first unseeded reset draws a seed from ``self.np_random``). ``seed``
    and ``options`` are checked as :class:`FormationEnv` checks them (``TypeError`` / ``ValueError`` naming
    ``seed``; ``options`` None or a dict, unused).

    ## Episode End

    * Termination: with ``terminate_on_collision = true``, at the first physical collision of any robot;
      in the RL view with ``terminate_on_lost`` (default), when some slot error exceeds
      ``RLConfig.max_formation_error`` (10 m): the formation is lost.
    * Truncation: after ``round(duration / dt)`` steps (the ParallelEnv truncates itself, so the registered
      id has no ``max_episode_steps`` and ``gymnasium.make`` adds no ``TimeLimit``).

    ## Arguments

    ``CentralizedFormationEnv(scenario="paper_sim", render_mode=None, rl=RLConfig(), **overrides)``, or
    ``gymnasium.make("formation_env/Formation-v0", scenario=..., render_mode=..., rl=..., **overrides)``: the
    arguments of :class:`FormationEnv` (a built-in scenario name, a TOML path or a :class:`Scenario`; field
    overrides such as ``dt=0.1``); ``rl``: an :class:`formation_env.rl.RLConfig` or None (physical view).
    ``render_mode``: ``"rgb_array"`` or ``"human"``, forwarded.

    ## Attributes

    ``parallel_env``: the wrapped :class:`FormationEnv`. ``model``: its published :class:`FormationModel`.
    ``agents``: the robot names in block order. ``config``: the RLConfig (None in the physical view).

    ## Version History

    * v0: initial release; the RL view became the default (float32 [-1, 1] actions, bounded float32
      observations, rewards in [0, 1], termination on lost formation); ``rl=None`` keeps the physical view.
    """

    metadata = {"render_modes": list(FormationEnv.metadata["render_modes"]),
                "render_fps": FormationEnv.metadata["render_fps"]}

    def __init__(self, scenario: str | os.PathLike | Scenario = "paper_sim", render_mode: str | None = None,
                 rl: RLConfig | None = _DEFAULT_RL, **overrides: Any) -> None:
        if rl is not None and not isinstance(rl, RLConfig):
            raise ValueError(f"rl must be an RLConfig or None (physical spaces), got {type(rl).__name__}")
        self.config = rl
        if rl is None:
            self.parallel_env = FormationEnv(scenario, render_mode=render_mode, **overrides)
            self._inner = self.parallel_env
        else:
            self._inner = RLParallelEnv(scenario, render_mode=render_mode, rl=rl, **overrides)
            self.parallel_env = self._inner.env
        self.model = self.parallel_env.model
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.parallel_env.metadata["render_fps"]}
        self.agents: tuple[str, ...] = tuple(self.parallel_env.possible_agents)
        m = len(self.agents)
        obs_space = self._inner.observation_space(self.agents[0])
        act_space = self._inner.action_space(self.agents[0])
        dt = obs_space.dtype
        self.observation_space = gymnasium.spaces.Box(np.tile(obs_space.low, m), np.tile(obs_space.high, m), dtype=dt)
        self.action_space = gymnasium.spaces.Box(np.tile(act_space.low, m), np.tile(act_space.high, m), dtype=dt)
        self._act_shape = (m, 2)
        self._seeded = False

    def _joint(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([obs[a] for a in self.agents])

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: joint observation (M D,) and info (see the class docstring)."""
        seed = check_reset_args(seed, options)      # numpy integers become ints, which Gymnasium requires
        super().reset(seed=seed)
        if seed is None and not self._seeded:
            # never seeded: derive the ParallelEnv's seed from Gymnasium's (entropy-seeded) generator
            seed = int(self.np_random.integers(2**63))
        self._seeded = True
        obs, infos = self._inner.reset(seed=seed, options=options)
        return self._joint(obs), self._info(infos)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply the joint action (2 M,): joint observation, summed reward, terminated, truncated, info."""
        u = real_array(action, "action")
        if u.shape != self.action_space.shape:
            # only the documented shape: a (2, M) or (M, 2) array would be reinterpreted by a reshape
            raise ValueError(f"action must have shape {self.action_space.shape} = (a, omega) per robot, "
                             f"[a_1, omega_1, a_2, omega_2, ...], got {u.shape}")
        u = u.reshape(self._act_shape)
        obs, rewards, terms, truncs, infos = self._inner.step(dict(zip(self.agents, u)))
        # the RL view gives every robot the team reward; the physical view sums the robots' rewards
        reward = rewards[self.agents[0]] if self.config is not None else sum(rewards.values())
        return (self._joint(obs), float(reward), any(terms.values()), any(truncs.values()), self._info(infos))

    @staticmethod
    def _info(infos: dict[str, dict]) -> dict[str, Any]:
        out = {"cost": float(sum(i["cost"] for i in infos.values())),
               "collision": any(i["collision"] for i in infos.values()),
               "formation_error": max(i["formation_error"] for i in infos.values()), "agents": infos}
        if "stage_cost" in next(iter(infos.values()), {}):
            out["stage_cost"] = float(sum(i["stage_cost"] for i in infos.values()))
        return out

    def render(self):
        """The ParallelEnv's frame: (H, W, 3) uint8 for ``"rgb_array"``, None for ``"human"``."""
        return self.parallel_env.render()

    def close(self) -> None:
        self.parallel_env.close()
