"""A PettingZoo ``ParallelEnv`` -> Stable-Baselines3 ``VecEnv`` adapter: one VecEnv slot per robot.

Parameter sharing: every robot of every env copy is one "environment" of the VecEnv, so one SB3 policy
is trained on all robots' own observations. With C copies of an env with A agents, ``num_envs = C * A``
and slot ``c * A + j`` is agent ``possible_agents[j]`` of copy c.

Why our own adapter: SuperSuit's SB3 bridge (``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1``)
breaks with SB3 2.9: ``PPO(..., seed=s)`` calls ``env.seed(s)``, and SuperSuit's ``ConcatVecEnv`` has no
``seed``. It also does not implement SB3's ``_seeds``/``_options``/``reset_infos`` reset contract. This
module implements the whole :class:`~stable_baselines3.common.vec_env.VecEnv` contract directly.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import numpy as np
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

__all__ = ["NativeVecEnv", "ObsFn", "ParallelVecEnv", "RewardFn"]

RewardFn = Callable[[np.ndarray, np.ndarray, list], np.ndarray]
"""``reward_fn(rewards (A,), observations (A, D), infos: list of A dicts) -> (A,)``, called once per copy
and step with the raw env observations reached by the step (before any auto-reset)."""

ObsFn = Callable[[np.ndarray], np.ndarray]
"""``obs_fn(observations (A, D)) -> (A, F)``: the policy's input computed from the raw observations."""


def _box32(space: gymnasium.spaces.Box) -> gymnasium.spaces.Box:
    return gymnasium.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), space.shape,
                                dtype=np.float32)


class ParallelVecEnv(VecEnv):
    """SB3 ``VecEnv`` over copies of a PettingZoo ``ParallelEnv``, one slot per agent (parameter sharing).

    Observations are float32 of shape (num_envs, D) (``obs_fn`` may map the raw (A, D_raw) observations of a
    copy to (A, D) policy features); rewards are float32 (num_envs,); dones are bool (num_envs,).

    Episodes. A copy's episode ends when all its agents are done (``env.agents`` is empty). Then every slot
    of the copy reports ``done = True`` with ``infos[slot]["terminal_observation"]`` (the last observation, in
    the policy's feature space) and ``infos[slot]["TimeLimit.truncated"] = truncated and not terminated``,
    and the copy is reset at once (without a seed: it continues its own seeded generator); the slot's
    observation is then the first one of the next episode, and ``reset_infos`` holds its reset info. An
    agent that finishes while others of its copy go on reports ``done`` once and then gets zero
    observations and zero rewards until its copy resets (SuperSuit's "black death"); our FormationEnv
    always ends all agents together, so this never happens there.

    Seeding. :meth:`seed` ``(s)`` makes copy c reset with seed ``s + c`` at the next :meth:`reset` (seeds are
    used once, as in SB3's ``DummyVecEnv``); the slot list ``_seeds`` holds that seed for every slot of the
    copy, and a copy reads the entry of its first slot. :meth:`set_options` works the same way.

    Attribute access. :meth:`get_attr` returns one value per requested slot (the slot's copy's attribute);
    :meth:`set_attr` and :meth:`env_method` act once per distinct copy among the requested slots (calling a
    method once per *agent* would e.g. reset a copy A times) and return one result per requested slot.

    Args:
        env_fns: callables, each returning a new ParallelEnv (all with the same agents and the same
            observation and action spaces for every agent).
        reward_fn: optional hook ``(rewards (A,), observations (A, D_raw), infos) -> (A,)``, e.g. the cost
            shaping of :mod:`baselines.shaping`.
        obs_fn: optional map from raw observations (A, D_raw) to policy inputs (A, D).
    """

    def __init__(self, env_fns: Sequence[Callable[[], Any]], reward_fn: RewardFn | None = None,
                 obs_fn: ObsFn | None = None) -> None:
        if len(env_fns) < 1:
            raise ValueError("env_fns must hold at least one callable returning a ParallelEnv, got none")
        self.envs = [fn() for fn in env_fns]
        if len({id(e) for e in self.envs}) != len(self.envs):
            raise ValueError("env_fns returned the same env instance twice; each callable must build a new env")
        self.agents: list[str] = list(self.envs[0].possible_agents)
        if not self.agents:
            raise ValueError("the env has no possible_agents")
        obs_space = self.envs[0].observation_space(self.agents[0])
        act_space = self.envs[0].action_space(self.agents[0])
        for c, env in enumerate(self.envs):
            if list(env.possible_agents) != self.agents:
                raise ValueError(f"env copy {c} has agents {list(env.possible_agents)}, copy 0 has {self.agents}")
            for a in self.agents:
                if env.observation_space(a) != obs_space or env.action_space(a) != act_space:
                    raise ValueError(f"agent {a!r} of env copy {c} has other spaces than {self.agents[0]!r} of "
                                     "copy 0; parameter sharing needs homogeneous spaces")
        if not isinstance(obs_space, gymnasium.spaces.Box) or not isinstance(act_space, gymnasium.spaces.Box):
            raise ValueError(f"observation and action spaces must be Box, got {obs_space} and {act_space}")
        self.n_copies = len(self.envs)
        self.n_agents = len(self.agents)
        self.reward_fn = reward_fn
        self.obs_fn = obs_fn
        self._raw_dim = obs_space.shape[0]
        if obs_fn is None:
            policy_space = _box32(obs_space)
        else:
            dim = np.asarray(obs_fn(np.zeros((self.n_agents, self._raw_dim)))).shape[-1]
            policy_space = gymnasium.spaces.Box(-np.inf, np.inf, (dim,), dtype=np.float32)
        super().__init__(self.n_copies * self.n_agents, policy_space, _box32(act_space))
        self._obs = np.zeros((self.num_envs, policy_space.shape[0]), dtype=np.float32)
        self._raw = np.zeros((self.n_copies, self.n_agents, self._raw_dim))
        self._alive = np.zeros(self.num_envs, dtype=bool)
        self._actions: np.ndarray | None = None

    # ------------------------------------------------------------------ helpers
    def _features(self, raw: np.ndarray) -> np.ndarray:
        return (raw if self.obs_fn is None else np.asarray(self.obs_fn(raw))).astype(np.float32)

    def _stack(self, obs: dict, prev: np.ndarray | None = None) -> np.ndarray:
        """Raw observations (A, D_raw) in agent order; agents without one keep ``prev`` (or zeros)."""
        out = np.zeros((self.n_agents, self._raw_dim)) if prev is None else prev.copy()
        for j, a in enumerate(self.agents):
            if a in obs:
                out[j] = obs[a]
        return out

    def _slots(self, c: int) -> slice:
        return slice(c * self.n_agents, (c + 1) * self.n_agents)

    def _reset_copy(self, c: int, seed: int | None, options: dict | None) -> None:
        kw = {"options": options} if options else {}
        obs, infos = self.envs[c].reset(seed=seed, **kw)
        raw = self._stack(obs)
        self._raw[c] = raw
        self._obs[self._slots(c)] = self._features(raw)
        self._alive[self._slots(c)] = True
        for j, a in enumerate(self.agents):
            self.reset_infos[c * self.n_agents + j] = dict(infos.get(a, {}))

    # ------------------------------------------------------------------ VecEnv API
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Copy c uses ``seed + c`` at the next reset (a random base seed when None). Returns per-slot seeds."""
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        self._seeds = [int(seed) + c for c in range(self.n_copies) for _ in range(self.n_agents)]
        return self._seeds

    def reset(self) -> np.ndarray:
        """Reset every copy with its pending seed and options; returns (num_envs, D) float32."""
        for c in range(self.n_copies):
            first = c * self.n_agents
            self._reset_copy(c, self._seeds[first], self._options[first])
        self._reset_seeds()
        self._reset_options()
        self._actions = None
        return self._obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, *self.action_space.shape):
            raise ValueError(f"actions must have shape {(self.num_envs, *self.action_space.shape)} "
                             f"(one row per slot), got {actions.shape}")
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async(); call reset() then step()")
        actions, self._actions = self._actions, None
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for c, env in enumerate(self.envs):
            sl = self._slots(c)
            live = list(env.agents)
            acts = {a: actions[c * self.n_agents + j].astype(np.float64) for j, a in enumerate(self.agents)
                    if a in live}
            obs, rew, term, trunc, info = env.step(acts)
            raw = self._stack(obs, self._raw[c])
            r = np.array([float(rew.get(a, 0.0)) for a in self.agents])
            ag_infos = [info.get(a, {}) for a in self.agents]
            if self.reward_fn is not None:
                r = np.asarray(self.reward_fn(r, raw, ag_infos), dtype=float)
            was_alive = self._alive[sl].copy()
            r = np.where(was_alive, r, 0.0)     # finished agents of a running copy are padding
            feats = self._features(raw)
            copy_done = not env.agents
            for j, a in enumerate(self.agents):
                k = c * self.n_agents + j
                infos[k] = dict(ag_infos[j])
                ended = bool(term.get(a, False) or trunc.get(a, False)) or (copy_done and was_alive[j])
                if was_alive[j] and ended:
                    dones[k] = True
                    infos[k]["terminal_observation"] = feats[j]
                    infos[k]["TimeLimit.truncated"] = bool(trunc.get(a, False)) and not bool(term.get(a, False))
                    self._alive[k] = False
            rewards[sl] = r
            if copy_done:
                self._reset_copy(c, None, None)
            else:
                raw = np.where(self._alive[sl, None], raw, 0.0)
                self._raw[c] = raw
                self._obs[sl] = np.where(self._alive[sl, None], feats, 0.0)
        return self._obs.copy(), rewards, dones, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    # ------------------------------------------------------------------ attributes and methods
    def _copies(self, indices: VecEnvIndices) -> list[int]:
        return [int(i) // self.n_agents for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of each requested slot's env copy."""
        return [getattr(self.envs[c], attr_name) for c in self._copies(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set the attribute once on every env copy that owns a requested slot."""
        for c in dict.fromkeys(self._copies(indices)):
            setattr(self.envs[c], attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs
                   ) -> list[Any]:
        """Call the method once per distinct env copy; return its result for each requested slot."""
        copies = self._copies(indices)
        results = {c: getattr(self.envs[c], method_name)(*method_args, **method_kwargs)
                   for c in dict.fromkeys(copies)}
        return [results[c] for c in copies]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """Whether each requested slot's copy is (or wraps, through ``.env``) an instance of ``wrapper_class``."""
        out = []
        for c in self._copies(indices):
            env, found = self.envs[c], False
            while env is not None and not found:
                found = isinstance(env, wrapper_class)
                env = getattr(env, "env", None)
            out.append(found)
        return out

    # ------------------------------------------------------------------ rendering
    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame per slot (each copy rendered once, its frame repeated for its agents)."""
        if self.render_mode != "rgb_array":
            warnings.warn(f"the render mode is {self.render_mode!r}; get_images() needs 'rgb_array'")
            return [None] * self.num_envs
        frames = [env.render() for env in self.envs]
        return [frames[c] for c in range(self.n_copies) for _ in range(self.n_agents)]

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """Render copy 0 (it shows all its robots; tiling one frame per robot would repeat it A times)."""
        if mode is not None and mode != self.render_mode:
            warnings.warn(f"render mode is fixed at construction ({self.render_mode!r}); got {mode!r}")
            return None
        if self.render_mode is None:
            warnings.warn("render() called but the envs were built without a render_mode")
            return None
        return self.envs[0].render()


class NativeVecEnv(VecEnv):
    """SB3 ``VecEnv`` view of :class:`formation_env.vector_env.FormationVectorEnv` (all copies as arrays).

    Two views of the same K copies (created with SAME_STEP autoreset, SB3's convention):

    * centralised (``per_robot=False``): ``num_envs = K``, slot c is copy c; observation (M F,), action
      (2 M,) in [-1, 1], reward the copy's team reward (:meth:`formation_env.rl.RLConfig.reward`).
    * parameter sharing (``per_robot=True``): ``num_envs = K M``, slot ``c M + i`` is robot i of copy c;
      observation (F,) (the robot's own :func:`formation_env.rl.rl_features`), action (2,) in [-1, 1],
      reward ``1 - min(r_i / c_ref, 1)`` from the robot's own stage cost r_i.

    Infos per slot: ``stage_cost`` and ``cost`` (the copy's sums centralised, the robot's own per robot),
    ``formation_error`` (the copy's largest slot error), ``collision``; at an episode end
    ``terminal_observation`` and ``TimeLimit.truncated``. Seeding: :meth:`seed` ``(s)`` makes the next
    :meth:`reset` reset copy c with ``s + c``.

    Args:
        vec: a FormationVectorEnv created with ``autoreset_mode="SameStep"``, or None to build one from
            ``num_copies`` and ``env_kwargs``.
    """

    def __init__(self, vec=None, *, per_robot: bool = False, num_copies: int = 16, **env_kwargs) -> None:
        from gymnasium.vector import AutoresetMode

        from formation_env.vector_env import FormationVectorEnv

        if vec is None:
            vec = FormationVectorEnv(num_copies, autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
        if vec.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ValueError("NativeVecEnv needs a FormationVectorEnv with autoreset_mode='SameStep'")
        self.vec = vec
        self.per_robot = bool(per_robot)
        self.n_copies, self.n_robots = vec.num_envs, vec.model.num_robots
        if self.per_robot:
            f = vec.single_observation_space.shape[0] // self.n_robots
            clip = vec.single_observation_space.high.flat[0]
            obs_space = gymnasium.spaces.Box(-clip, clip, (f,), dtype=np.float32)
            act_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
            n = self.n_copies * self.n_robots
        else:
            obs_space, act_space, n = vec.single_observation_space, vec.single_action_space, self.n_copies
        self.render_mode = None
        super().__init__(n, obs_space, act_space)
        self._actions: np.ndarray | None = None
        self._cfg = vec.config

    def _slot_obs(self, obs: np.ndarray) -> np.ndarray:
        return obs.reshape(self.num_envs, -1)

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        self._pending_seed = int(seed)
        return [int(seed) + i // (self.n_robots if self.per_robot else 1) for i in range(self.num_envs)]

    def reset(self) -> np.ndarray:
        seed = getattr(self, "_pending_seed", None)
        self._pending_seed = None
        obs, _ = self.vec.reset(seed=seed)
        self._actions = None
        return self._slot_obs(obs)

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, *self.action_space.shape):
            raise ValueError(f"actions must have shape {(self.num_envs, *self.action_space.shape)}, "
                             f"got {actions.shape}")
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async(); call reset() then step()")
        acts, self._actions = self._actions, None
        obs, reward, term, trunc, info = self.vec.step(acts.reshape(self.n_copies, -1))
        done = term | trunc
        self.last_info = info
        rep = self.n_robots if self.per_robot else 1
        if self.per_robot:
            rewards = 1.0 - np.minimum(info["robot_stage_cost"] / self._cfg.cost_scale, 1.0)
            stage, cost = info["robot_stage_cost"].ravel(), info["robot_cost"].ravel()
        else:
            rewards, stage, cost = reward, info["stage_cost"], info["cost"]
        dones = np.repeat(done, rep)
        ferr, coll = np.repeat(info["formation_error"], rep), np.repeat(info["collision"], rep)
        infos = [{"stage_cost": float(stage[i]), "cost": float(cost[i]), "formation_error": float(ferr[i]),
                  "collision": bool(coll[i])} for i in range(self.num_envs)]
        for c in np.flatnonzero(done):
            final = info["final_obs"][c].reshape(rep, -1) if self.per_robot else [info["final_obs"][c]]
            for j in range(rep):
                slot = infos[c * rep + j]
                slot["terminal_observation"] = final[j]
                slot["TimeLimit.truncated"] = bool(trunc[c]) and not bool(term[c])
        return self._slot_obs(obs), np.asarray(rewards, dtype=np.float32).ravel(), dones, infos

    def close(self) -> None:
        self.vec.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The vector env's attribute, once per requested slot (all slots share one env)."""
        return [getattr(self.vec, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self.vec, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs
                   ) -> list[Any]:
        result = getattr(self.vec, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [isinstance(self.vec, wrapper_class) for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        warnings.warn("NativeVecEnv does not render; render a FormationEnv copy instead")
        return [None] * self.num_envs
