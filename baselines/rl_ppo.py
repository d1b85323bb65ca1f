"""PPO and PPO-Lagrangian trained on the native vector env (parameter sharing: one policy, every robot a slot).

The RL baselines of the comparison, trained on :class:`formation_env.vector_env.FormationVectorEnv` through
its SB3 view :class:`baselines.sb3_vec_env.NativeVecEnv` (``per_robot=True``): each robot's input is its own
normalised features (:func:`formation_env.rl.rl_features`), its action ``(a, ω)`` in [-1, 1] is scaled by the
input bounds inside the env, and its reward is ``1 - min(r_i / c_ref, 1)`` from its own stage cost r_i (which
includes its in-neighbours' errors). Copies start at random around the slots (``initial.kind = "random"``),
each from its own seed.

* **PPO**: stock SB3 PPO on that reward, the hyper-parameters of :data:`HYPERPARAMETERS`.
* **PPO-Lagrangian** (Ray, Achiam & Amodei 2019's baseline of Safety Gym, in its common reward-penalty form):
  the reward becomes ``(r - λ c) / (1 + λ)`` with c the robot's safety cost (``info["cost"]``: the number
  of violated obstacle / inter-robot constraints); after every rollout the multiplier takes a projected
  dual-ascent step ``λ ← max(0, λ + lr_λ (mean c - cost_limit))`` toward the cost limit (per robot-step).
  A simplification, stated: one critic on the penalised reward instead of separate reward and cost critics.

:class:`CurveCallback` records the learning curves (stage cost, violations and formation error per
robot-step against robot-steps) of every rollout; :class:`RLPolicyController` runs a trained policy in any
FormationEnv as a :class:`formation_env.evaluation.Controller`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecEnvWrapper

from formation_env.rl import RLConfig, agent_features, feature_scales

from .sb3_vec_env import NativeVecEnv

__all__ = ["FEATURES_VERSION", "HYPERPARAMETERS", "CurveCallback", "LagrangianPenalty", "RLPolicyController",
           "TrainResult", "train_rl_ppo"]

FEATURES_VERSION = "rl_features-v1"
"""Stored on trained models (``model.formation_features``): the input is :func:`formation_env.rl.rl_features`."""

HYPERPARAMETERS: dict[str, Any] = {
    "n_steps": 64,            # per slot: 64 x (16 copies x 8 robots) = 8192 robot-steps per rollout
    "batch_size": 1024,
    "n_epochs": 5,
    "learning_rate": 3e-4,
    "gamma": 0.99,            # ~100-step (5 s) horizon: the time a slot error takes to close
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "policy_kwargs": {"net_arch": {"pi": [64, 64], "vf": [64, 64]}},
}
"""PPO settings of :func:`train_rl_ppo` (SB3 defaults except the rollout size, minibatch and epochs, chosen
for a 128-slot vector env on a 2-core machine)."""


class LagrangianPenalty(VecEnvWrapper):
    """Reward ``(r - λ c) / (1 + λ)`` with c = ``info["cost"]`` of each slot; λ is set by :class:`CurveCallback`."""

    def __init__(self, venv, lam: float = 0.0) -> None:
        super().__init__(venv)
        self.lam = float(lam)

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rew, done, infos = self.venv.step_wait()
        cost = np.array([i["cost"] for i in infos], dtype=np.float32)
        return obs, ((rew - self.lam * cost) / (1.0 + self.lam)).astype(np.float32), done, infos


@dataclass
class TrainResult:
    """A trained model and its learning curve (one row per rollout)."""

    model: PPO
    curve: dict[str, list[float]] = field(default_factory=dict)
    wall_time: float = 0.0


class CurveCallback(BaseCallback):
    """Per rollout: mean stage cost, violations and formation error per robot-step; updates λ if Lagrangian.

    Args:
        penalty: the :class:`LagrangianPenalty` wrapper (None: plain PPO).
        cost_limit: the per robot-step cost the multiplier aims at. lam_lr: its step size.
    """

    def __init__(self, penalty: LagrangianPenalty | None = None, cost_limit: float = 0.005, lam_lr: float = 5.0):
        super().__init__()
        self.penalty, self.cost_limit, self.lam_lr = penalty, cost_limit, lam_lr
        self.curve: dict[str, list[float]] = {k: [] for k in ("steps", "stage_cost", "cost", "formation_error",
                                                              "episode_ends", "lam")}
        self._acc = np.zeros(4)

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        self._acc += (sum(i["stage_cost"] for i in infos), sum(i["cost"] for i in infos),
                      sum(i["formation_error"] for i in infos), len(infos))
        self._ends = getattr(self, "_ends", 0) + int(np.sum(self.locals["dones"]))
        return True

    def _on_rollout_end(self) -> None:
        sc, co, fe_, n = self._acc
        n = max(n, 1.0)
        mean_cost = co / n
        if self.penalty is not None:
            self.penalty.lam = max(0.0, self.penalty.lam + self.lam_lr * (mean_cost - self.cost_limit))
        for key, val in (("steps", self.num_timesteps), ("stage_cost", sc / n), ("cost", mean_cost),
                         ("formation_error", fe_ / n), ("episode_ends", getattr(self, "_ends", 0)),
                         ("lam", 0.0 if self.penalty is None else self.penalty.lam)):
            self.curve[key].append(float(val))
        self._acc[:] = 0.0
        self._ends = 0


def train_rl_ppo(scenario="paper_sim", timesteps: int = 1_000_000, *, seed: int = 0, lagrangian: bool = False,
                 cost_limit: float = 0.005, lam_lr: float = 5.0, n_copies: int = 16, rl: RLConfig | None = None,
                 ppo_kwargs: dict[str, Any] | None = None, progress: bool = False, verbose: int = 0) -> TrainResult:
    """Train PPO (or PPO-Lagrangian) with parameter sharing on the native vector env.

    Args:
        scenario: built-in name, TOML path or Scenario (trained with random starts; perfect sensing only).
        timesteps: robot-steps of experience, what SB3 counts (each slot step; num_envs = n_copies x M).
        seed: seeds PPO and the copies (copy c starts from ``seed + c``).
        lagrangian: PPO-Lagrangian (see the module docstring); cost_limit, lam_lr: its dual ascent.
        n_copies: K, scenario copies in the vector env.
        rl: the RL view's settings (:class:`formation_env.rl.RLConfig`).
        ppo_kwargs: overrides of :data:`HYPERPARAMETERS`.
        progress: a tqdm bar over the timesteps.

    Returns:
        :class:`TrainResult` (``model.formation_features`` and ``model.formation_rl`` are saved with it).
    """
    import time

    if isinstance(timesteps, bool) or not isinstance(timesteps, int) or timesteps < 1:
        raise ValueError(f"timesteps must be a positive integer, got {timesteps!r}")
    torch.set_num_threads(1)        # a 64x64 MLP: more threads only contend on a shared machine
    cfg = rl or RLConfig()
    venv = NativeVecEnv(per_robot=True, num_copies=n_copies, scenario=scenario, rl=cfg,
                        initial={"kind": "random"})
    penalty = LagrangianPenalty(venv) if lagrangian else None
    kw = {**HYPERPARAMETERS, **(ppo_kwargs or {})}
    model = PPO("MlpPolicy", penalty or venv, seed=seed, verbose=verbose, device="cpu", **kw)
    model.formation_features = FEATURES_VERSION
    model.formation_rl = {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}
    model.formation_lagrangian = {"cost_limit": cost_limit, "lam_lr": lam_lr} if lagrangian else None
    curve = CurveCallback(penalty, cost_limit, lam_lr)
    callbacks = [curve]
    if progress:
        from .ppo import TqdmCallback
        callbacks.append(TqdmCallback())
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps, callback=CallbackList(callbacks))
    return TrainResult(model, curve.curve, time.perf_counter() - t0)


class RLPolicyController:
    """A policy trained by :func:`train_rl_ppo` as a :class:`formation_env.evaluation.Controller`.

    Every robot's action is the deterministic policy (the Gaussian mean, clipped to [-1, 1]) of its own
    :func:`formation_env.rl.rl_features`, times the input bounds; all robots go through one forward pass.

    Args:
        policy: an SB3 ``ActorCriticPolicy`` (``model.policy``) or a model zip (loaded without unpickling by
            :func:`baselines.ppo.load_policy`).
        env: the env it acts in (only ``env.model`` and ``env.scenario`` are read).
        rl: the RLConfig it was trained with (its scales define the features).
        name: the controller name in reports.
    """

    def __init__(self, policy, env, rl: RLConfig | None = None, name: str = "ppo-vec") -> None:
        self.name = name
        self.model = env.model
        self.agents = list(env.model.agents)
        self.config = rl or RLConfig()
        self.scales = feature_scales(env.model, self.config, env.scenario.safety.obstacle_sensing_radius)
        if isinstance(policy, (str, os.PathLike)):
            from .ppo import load_policy
            policy = load_policy(policy, env.model, features_version=FEATURES_VERSION, feature_dim=len(self.scales),
                                 action_bound=np.ones(2, np.float32))
        self.policy = policy

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        agents, feats = agent_features(self.model.observation, observations, self.agents, self.scales,
                                       self.config.obs_clip)
        a, _ = self.policy.predict(feats, deterministic=True)
        u = self.model.saturate(np.clip(np.asarray(a, dtype=float), -1.0, 1.0) * self.model.u_max)
        return dict(zip(agents, u))
