"""A native vector env: K copies of a formation scenario stepped as (K, M, ...) arrays in one process.

``gymnasium.make_vec("formation_env/Formation-v0", num_envs=K, vectorization_mode="vector_entry_point")``
returns :class:`FormationVectorEnv`; ``baselines.sb3_vec_env.NativeVecEnv`` gives Stable-Baselines3
``VecEnv`` views of it (centralised: one slot per copy; parameter sharing: one slot per robot of every copy).

One step of all K copies is a fixed number of calls (the sensing of every copy one compiled call,
:func:`formation_env.kernels.sensing.sense_copies`), whatever K, where ``SyncVectorEnv`` makes K Python-level
``step`` calls. The physics, sensing, costs and episode ends are those of :class:`formation_env.FormationEnv`
(the same kernels) with the RL view of :mod:`formation_env.rl` (checked against K independent env instances
in ``tests/env/test_vector_env.py``). Resets are rare (one per episode) and go
through one FormationEnv per copy, so starts are drawn exactly as FormationEnv draws them.

Scope: perfect sensing (``imperfections`` off: no noise, delays or drops) and at most 64 robots (the dense
(K, M, M) pair distances); other scenarios raise ``ScenarioError`` naming the field, use FormationEnv there.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from .constraints import _DENSE_MAX
from .env import FormationEnv, check_reset_args, real_array
from .kernels import formation as _kf
from .kernels import sensing as _ks
from .kinematics import integrate
from .rl import RLConfig, feature_scales, rl_feature_size, rl_features
from .scenario import Scenario, ScenarioError

__all__ = ["FormationVectorEnv"]


class FormationVectorEnv(VectorEnv):
    """K copies of the centralised RL view of the formation env (Gymnasium ``VectorEnv``).

    ## Spaces

    ``single_action_space``: ``Box(-1, 1, (2 M,), float32)``, ``[a_1, ω_1, a_2, ω_2, ...]`` as fractions of
    the input bounds (``u = a * u_max``, then clipped). ``single_observation_space``:
    ``Box(-obs_clip, obs_clip, (M F,), float32)``, the robots' :func:`formation_env.rl.rl_features` in robot
    order. ``action_space`` / ``observation_space`` are their K-fold batches, (K, 2 M) and (K, M F).

    ## Rewards and info

    ``rewards`` (K,) float64: the team reward of :meth:`RLConfig.reward`, in [0, 1]. ``infos`` holds (K,)
    arrays (each with its ``_name`` mask, Gymnasium's vector convention): ``stage_cost`` (raw Σ_i r_i of
    eq. 5), ``cost`` (safety violations counted as FormationEnv's ``info["cost"]``, summed over robots),
    ``collision`` (any robot in contact), ``formation_error`` (largest slot error ``||δ_i||`` [m]),
    ``step``; and ``robot_cost`` (K, M), ``robot_stage_cost`` (K, M) and ``robot_slot_error`` (K, M, each
    robot's ``||δ_i||`` [m], the per-robot reward of :mod:`baselines.marl_ppo`) per robot.

    ## Episode end and autoreset

    Termination: a collision when the scenario has ``terminate_on_collision``; a lost formation (some
    ``||δ_i||`` above ``max_formation_error``) when ``rl.terminate_on_lost``. Truncation: after
    ``round(duration / dt)`` steps. Autoreset is Gymnasium's default ``NEXT_STEP`` mode: the step after a
    copy ends resets that copy (its action is ignored, its reward is 0) and returns its first observation.
    ``autoreset_mode="SameStep"`` resets an ended copy within the step that ends it, with the last observation
    and info in ``info["final_obs"]`` / ``info["final_info"]`` (object arrays, masks ``_final_obs``...);
    the SB3 view uses it.

    ## Seeding

    ``reset(seed=s)`` resets copy c with seed ``s + c`` (an int) or ``s[c]`` (a list of K ints); copy c
    then starts exactly as ``FormationEnv.reset(seed=s + c)`` (for the scenario's random ``initial``, every
    copy a different start; paper_sim's start is fixed: pass ``initial={"kind": "random"}`` for varied
    ones). Autoresets continue each copy's own generator, as ``FormationEnv.reset()`` does.

    ## Arguments

    ``FormationVectorEnv(num_envs, scenario="paper_sim", rl=RLConfig(), autoreset_mode="NextStep",
    **overrides)`` (``overrides`` replace scenario fields, as for FormationEnv).
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, scenario: str | os.PathLike | Scenario = "paper_sim",
                 rl: RLConfig | None = None, render_mode: str | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, **overrides: Any) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(f"autoreset_mode must be {AutoresetMode.NEXT_STEP.value!r} or "
                             f"{AutoresetMode.SAME_STEP.value!r}, got {autoreset_mode!r}") from None
        if mode == AutoresetMode.DISABLED:
            raise ValueError("autoreset_mode 'Disabled' is not supported; use NextStep or SameStep")
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self._same_step = mode == AutoresetMode.SAME_STEP
        if render_mode is not None:
            raise ValueError(f"FormationVectorEnv does not render (render_mode={render_mode!r}); render a "
                             "FormationEnv copy instead")
        self.config = RLConfig() if rl is None else rl
        if not isinstance(self.config, RLConfig):
            raise ValueError(f"rl must be an RLConfig, got {type(rl).__name__}")
        self.num_envs = k = int(num_envs)
        self._envs = [FormationEnv(scenario, **overrides) for _ in range(k)]   # for resets only
        scn = self._envs[0].scenario
        self.scenario, self.model = scn, self._envs[0].model
        m = self.model.num_robots
        if scn.imperfections.active:
            raise ScenarioError("scenario field 'imperfections': FormationVectorEnv simulates perfect sensing "
                                "only; turn imperfections off or use FormationEnv")
        if self.model.reference_mode != "leader":
            # the batched error below is eq. 23's (every robot tracks theta_r, v_r); the slot targets of a curved
            # reference are not batched yet, and a silent leader-mode error would train on wrong targets
            raise ScenarioError("scenario field 'formation.reference': FormationVectorEnv implements the "
                                f"'leader' reference only, this scenario resolves to {self.model.reference_mode!r}; "
                                "set formation.reference = 'leader' or use FormationEnv")
        if self.model.shape_changes:
            raise ScenarioError("scenario field 'formation.transform': FormationVectorEnv batches a fixed shape "
                                "only; remove the changes of shape or use FormationEnv")
        if m > _DENSE_MAX:
            raise ScenarioError(f"scenario field 'formation.offsets': FormationVectorEnv handles at most "
                                f"{_DENSE_MAX} robots, got {m}; use FormationEnv")
        self.render_mode = None
        self.scales = feature_scales(self.model, self.config, scn.safety.obstacle_sensing_radius)
        f = rl_feature_size(self.model.observation)
        clip = np.float32(self.config.obs_clip)
        self.single_observation_space = gymnasium.spaces.Box(-clip, clip, (m * f,), dtype=np.float32)
        self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (2 * m,), dtype=np.float32)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, k)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, k)
        self._setup_constants()
        self._q = np.zeros((k, m, 4))
        self._k = np.zeros(k, dtype=int)
        self._e = np.zeros((k, m, 4))
        self._done = np.zeros(k, dtype=bool)        # ended last step: reset at the next step (NEXT_STEP)
        self._started = False

    # ------------------------------------------------------------------ constants
    def _setup_constants(self) -> None:
        mdl = self.model
        g = mdl.graph
        single = self._envs[0]           # the arrays its kernels read: the same for every copy
        self._kernel_graph = (single._in_ptr, single._edge_src, single._edge_dst, single._edge_slot, single._eta,
                              single._pinning)
        self._kernel_world = (*single._layout, *single._radius_args, single._centers, single._radii,
                              single._constraint_radii, single._obstacle_sensing)
        self._leader_plan = single._leader_plan
        # the K copies' graphs as one block-diagonal graph (robot c M + i), for the stage cost kernel
        k, m, ne = self.num_envs, mdl.num_robots, g.num_edges
        ptr = (g._in_ptr[None, 1:] + ne * np.arange(k)[:, None]).ravel()
        self._copies_graph = (np.concatenate(([0], ptr)).astype(np.int64),
                              (g.edge_src[None, :] + m * np.arange(k)[:, None]).ravel().astype(np.int64))
        self._offsets = mdl.offsets
        self._offsets_perp = np.stack((-mdl.offsets[:, 1], mdl.offsets[:, 0]), -1)
        ref = mdl.reference_states
        self._ref = ref
        self._ref_cos, self._ref_sin = np.cos(ref[:, 2]), np.sin(ref[:, 2])

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset all copies (see Seeding): observations (K, M F) float32 and an info dict of (K,) arrays."""
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(f"seed must be None, an int or a list of {self.num_envs} ints, got a list of "
                                 f"{len(seed)}")
            seeds = [check_reset_args(s, options) for s in seed]
        else:
            base = check_reset_args(seed, options)
            seeds = [None if base is None else base + c for c in range(self.num_envs)]
        if seed is not None:
            super().reset(seed=seeds[0])
        for c, s in enumerate(seeds):
            self._reset_copy(c, s)
        self._done[:] = False
        self._started = True
        obs, _, _, info = self._observe()
        return obs, info

    def reset_copies(self, copies) -> np.ndarray:
        """Reset the given copies now, mid-episode (each continues its own generator, as an autoreset does).

        Used by trainers to spread the copies' episodes over the episode's phases. Returns the observations
        (K, M F) float32 of all copies (the others unchanged).
        """
        if not self._started:
            raise RuntimeError("reset_copies() called before reset()")
        idx = np.asarray(copies, dtype=int).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_envs):
            raise ValueError(f"copies must lie in [0, {self.num_envs}), got {idx.tolist()}")
        for c in idx:
            self._reset_copy(int(c), None)
        self._done[idx] = False
        obs, _, _, _ = self._observe()
        return obs

    def _reset_copy(self, c: int, seed: int | None) -> None:
        env = self._envs[c]
        env.reset(seed=seed)
        self._q[c] = env.world.poses
        self._k[c] = 0

    # ------------------------------------------------------------------ step
    def step(self, actions: np.ndarray):
        """Step every copy (NEXT_STEP autoreset): obs (K, M F), rewards (K,), terminated, truncated, info."""
        if not self._started:
            raise RuntimeError("step() called before reset()")
        a = real_array(actions, "actions")
        k, m = self.num_envs, self.model.num_robots
        if a.shape != (k, 2 * m):
            raise ValueError(f"actions must have shape ({k}, {2 * m}) = K copies x (a, omega) per robot, got "
                             f"{a.shape}")
        if not np.isfinite(a).all():
            c = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
            raise ValueError(f"actions of copy {c} are not finite: {a[c][:6]}...")
        u = self.model.saturate(a.reshape(k, m, 2) * self.model.u_max)
        mdl, scn = self.model, self.scenario
        # stage cost of eq. 5 with the errors at the start of the step, all copies as one graph of K M robots
        stage = _kf.stage_cost(self._e.reshape(-1, 4), np.ascontiguousarray(u.reshape(-1, 2)), mdl.q_weights,
                               mdl.r_weights, *self._copies_graph).reshape(k, m)
        self._q = integrate(self._q, u, scn.dt, scn.integrator, scn.rk4_substeps, mdl.speed_limits)
        self._k += 1
        was_done = self._done.copy()
        if was_done.any():
            for c in np.flatnonzero(was_done):   # only copies that ended last step
                self._reset_copy(int(c), None)
        obs, term, trunc, info = self._observe()
        if self._same_step:
            return self._step_same(obs, stage, term, trunc, info)
        stage = np.where(was_done[:, None], 0.0, stage)
        reward = np.where(was_done, 0.0, self.config.reward(stage.sum(axis=1), m))
        term &= ~was_done
        trunc &= ~was_done
        self._done = term | trunc
        info["stage_cost"] = stage.sum(axis=1)
        info["_stage_cost"] = self._mask
        info["robot_stage_cost"] = stage
        info["_robot_stage_cost"] = self._mask
        return obs, reward, term, trunc, info

    def _step_same(self, obs, stage, term, trunc, info):
        """SAME_STEP autoreset: ended copies reset at once; ``info["final_obs"]`` / ``final_info`` keep the end."""
        m = self.model.num_robots
        reward = self.config.reward(stage.sum(axis=1), m)
        info["stage_cost"], info["_stage_cost"] = stage.sum(axis=1), self._mask
        info["robot_stage_cost"], info["_robot_stage_cost"] = stage, self._mask
        ended = term | trunc
        if ended.any():
            final_obs = np.array([None] * self.num_envs, dtype=object)
            final_info = np.array([None] * self.num_envs, dtype=object)
            for c in np.flatnonzero(ended):
                final_obs[c] = obs[c].copy()
                final_info[c] = {key: val[c] for key, val in info.items() if not key.startswith("_")}
                self._reset_copy(int(c), None)
            fresh, _, _, _ = self._observe()          # recomputes every copy; unchanged ones give the same
            obs = np.where(ended[:, None], fresh, obs)
            info["final_obs"], info["_final_obs"] = final_obs, ended
            info["final_info"], info["_final_info"] = final_info, ended
        return obs, reward, term, trunc, info

    def _observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Features, termination, truncation and info of the current state of every copy.

        The raw observations, errors and safety quantities are FormationEnv's, from the same compiled kernel
        (:func:`formation_env.kernels.sensing.sense_copies`); the features are :func:`formation_env.rl.rl_features`
        of them, as in the centralised adapter.
        """
        mdl = self.model
        q = self._q
        kk = np.minimum(self._k, len(self._ref) - 1)
        qr = self._ref[kk]                                            # (K, 4)
        # R(theta_r) d_i of each copy, bitwise as kernels.formation.rotate_offsets: (c d0 + s (-d1), c d1 + s d0)
        dr = self._ref_cos[kk, None, None] * self._offsets + self._ref_sin[kk, None, None] * self._offsets_perp
        raw, e, _, _, n_viol, collision, slot_err = _ks.sense_copies(
            q, np.ascontiguousarray(qr[:, :2]), self._leader_plan[kk], dr, *self._kernel_graph, *self._kernel_world)
        self._e = e
        kn = q.shape[0]
        obs = rl_features(mdl.observation, raw, self.scales, self.config.obs_clip).reshape(kn, -1)
        lost = slot_err.max(axis=1) > self.config.max_formation_error
        term = np.zeros(kn, dtype=bool)
        if self.scenario.terminate_on_collision:
            term |= collision.any(axis=1)
        if self.config.terminate_on_lost:
            term |= lost
        trunc = (self._k >= mdl.num_steps) & ~term
        self._mask = np.ones(kn, dtype=bool)
        info = {"cost": n_viol.sum(axis=1), "collision": collision.any(axis=1),
                "formation_error": slot_err.max(axis=1), "step": self._k.copy(), "robot_cost": n_viol,
                "robot_slot_error": slot_err}
        for key in list(info):
            info["_" + key] = self._mask
        return obs, term, trunc, info

    def close(self, **kwargs: Any) -> None:
        for env in self._envs:
            env.close()

