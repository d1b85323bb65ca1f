"""A native vector env: K copies of a formation scenario stepped as (K, M, ...) arrays in one process.

``gymnasium.make_vec("formation_env/Formation-v0", num_envs=K, vectorization_mode="vector_entry_point")``
returns :class:`FormationVectorEnv`; ``baselines.sb3_vec_env.NativeVecEnv`` gives Stable-Baselines3
``VecEnv`` views of it (centralised: one slot per copy; parameter sharing: one slot per robot of every copy).

One step of all K copies is a fixed number of numpy calls, whatever K, where ``SyncVectorEnv`` makes K
Python-level ``step`` calls. The physics, sensing, costs and episode ends are those of
:class:`formation_env.FormationEnv` with the RL view of :mod:`formation_env.rl` (checked against K
independent env instances in ``tests/env/test_vector_env.py``). Resets are rare (one per episode) and go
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
from .kinematics import integrate, wrap_angle
from .rl import RLConfig, feature_scales, rl_feature_size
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
        mdl, scn = self.model, self.scenario
        g = mdl.graph
        m = mdl.num_robots
        self._adj = np.asarray(g.adjacency, float)
        self._pin = np.asarray(g.pinning, float)
        self._eta = self._adj.sum(axis=1) + self._pin
        lay = mdl.observation
        self._h, self._kr, self._ko = lay.max_neighbors, lay.max_robots, lay.max_obstacles
        # in-neighbour slot h of robot i: sender index (0 where invalid) and valid mask, ascending sender
        src = np.zeros((m, max(self._h, 1)), dtype=int)
        valid = np.zeros((m, max(self._h, 1)))
        for i in range(m):   # once per env, at construction
            nb = np.flatnonzero(self._adj[i])
            src[i, :len(nb)], valid[i, :len(nb)] = nb, 1.0
        self._nb_src, self._nb_valid = src[:, :self._h], valid[:, :self._h]
        self._offsets = mdl.offsets
        self._offsets_perp = np.stack((-mdl.offsets[:, 1], mdl.offsets[:, 0]), -1)
        ref = mdl.reference_states
        self._ref = ref
        self._ref_cos, self._ref_sin = np.cos(ref[:, 2]), np.sin(ref[:, 2])
        self._ref_u = mdl.reference_inputs
        self._inf_diag = np.where(np.eye(m, dtype=bool), np.inf, 0.0)
        cons = mdl.constraints
        self._cons = cons
        self._ros = scn.safety.obstacle_sensing_radius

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
        # stage cost of eq. 5 with the errors at the start of the step: own + in-neighbours' own, + input
        own = (self._e * self._e) @ mdl.q_weights
        stage = own + own @ self._adj.T + (u * u) @ mdl.r_weights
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
        """Features, termination, truncation and info of the current state of every copy."""
        mdl = self.model
        cons = self._cons
        q = self._q
        kk = np.minimum(self._k, len(self._ref) - 1)
        qr = self._ref[kk]                                            # (K, 4)
        dr = self._ref_cos[kk, None, None] * self._offsets + self._ref_sin[kk, None, None] * self._offsets_perp
        th = q[..., 2]
        c, s = np.cos(th), np.sin(th)                                 # (K, M)
        # formation error (corrected eq. 23), batched: sum_j c_ij (p_j - dr_j) - eta_i (p_i - dr_i) + s_i p_r
        y = q[..., :2] - dr
        eps = self._adj @ y - self._eta[:, None] * y + self._pin[:, None] * qr[:, None, :2]
        e = np.empty(q.shape)
        e[..., 0] = c * eps[..., 0] + s * eps[..., 1]
        e[..., 1] = c * eps[..., 1] - s * eps[..., 0]
        e[..., 2] = wrap_angle(qr[:, None, 2] - th)
        e[..., 3] = qr[:, None, 3] - q[..., 3]
        self._e = e
        kn, m = q.shape[:2]
        ui = self._ref_u[np.minimum(self._k, len(self._ref_u) - 1)]  # (K, 2) = (a_r, omega_r)
        # in-neighbours: received = true poses (perfect sensing), relative in the body frame
        nq = q[:, self._nb_src]                                       # (K, M, H, 4)
        vh = self._nb_valid
        rx, ry = nq[..., 0] - q[..., None, 0], nq[..., 1] - q[..., None, 1]
        cc, ss = c[..., None], s[..., None]
        nb = np.stack((np.broadcast_to(vh, rx.shape), vh * (cc * rx + ss * ry), vh * (cc * ry - ss * rx),
                       vh * wrap_angle(nq[..., 2] - th[..., None]), vh * (nq[..., 3] - q[..., None, 3])), -1)
        # robots: dense (K, M, M) distances; nearest first, ties by index, beyond the sensing radius invalid
        px, py = q[..., 0], q[..., 1]
        dx, dy = px[:, None, :] - px[:, :, None], py[:, None, :] - py[:, :, None]
        d2 = dx * dx + dy * dy + self._inf_diag
        rb = np.zeros((kn, m, self._kr, 3))
        if self._kr and m > 1:
            kr = min(self._kr, m - 1)
            order = np.argsort(d2, axis=-1, kind="stable")[..., :kr]
            rs = cons.sensing_radius
            valid = np.take_along_axis(d2, order, -1) < rs * rs
            rxx, ryy = np.take_along_axis(dx, order, -1), np.take_along_axis(dy, order, -1)
            rb[..., :kr, 0] = valid
            rb[..., :kr, 1] = np.where(valid, cc * rxx + ss * ryy, 0.0)
            rb[..., :kr, 2] = np.where(valid, cc * ryy - ss * rxx, 0.0)
        d_rob = np.sqrt(d2.min(axis=-1)) if m > 1 else np.full((kn, m), np.inf)
        n_viol = (d2 < cons.robot_constraint_radius ** 2).sum(axis=-1).astype(float)
        ob = np.zeros((kn, m, self._ko, 4))
        collision = d_rob < 2 * cons.robot_radius
        if cons.num_obstacles:
            rel = cons.obstacle_centers - q[..., None, :2]            # (K, M, No, 2)
            dist = np.hypot(rel[..., 0], rel[..., 1])
            d_obs = np.sqrt(np.einsum("...c,...c->...", rel, rel))   # as ConstraintSet
            clear = (d_obs - cons.obstacle_radii - cons.robot_radius).min(axis=-1)
            n_viol = n_viol + (d_obs < cons.obstacle_constraint_radii).sum(axis=-1)
            collision |= clear < 0
            if self._ko:
                ko = min(self._ko, cons.num_obstacles)
                order = np.argsort(dist, axis=-1)[..., :ko]
                valid = np.take_along_axis(dist, order, -1) < self._ros
                ox = np.take_along_axis(rel[..., 0], order, -1)
                oy = np.take_along_axis(rel[..., 1], order, -1)
                ob[..., :ko, 0] = valid
                ob[..., :ko, 1] = valid * (cc * ox + ss * oy)
                ob[..., :ko, 2] = valid * (cc * oy - ss * ox)
                ob[..., :ko, 3] = valid * cons.obstacle_radii[order]
        slot = q[..., :2] - (qr[:, None, :2] + dr)
        slot_err = np.hypot(slot[..., 0], slot[..., 1])
        feats = np.concatenate((
            e, q[..., 3:4], np.broadcast_to(qr[:, None, 3:4], (kn, m, 1)),
            np.broadcast_to(ui[:, None, ::-1], (kn, m, 2)), np.broadcast_to(self._pin[:, None], (kn, m, 1)),
            nb.reshape(kn, m, -1), rb.reshape(kn, m, -1), ob.reshape(kn, m, -1)), axis=-1)
        obs = np.clip(feats / self.scales, -self.config.obs_clip, self.config.obs_clip).astype(np.float32)
        obs = obs.reshape(kn, -1)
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

