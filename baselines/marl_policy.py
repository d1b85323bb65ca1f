"""A policy trained by :mod:`baselines.marl_ppo`: its file format and its controller.

The file (``.pt``) holds only tensors and one JSON string, so it loads with ``torch.load(weights_only=True)``
(no unpickling of arbitrary objects): the actor's weights, the observation normaliser's mean and variance, and
``meta`` (algorithm, scenario, features version, the RL view's scales, the layer width, the training config).
The training record (budget, wall time, machine, curve) goes beside it as ``.json``.

:class:`MARLPolicyController` runs it in any :class:`formation_env.FormationEnv` as a
:class:`formation_env.evaluation.Controller`: every robot's action is the Gaussian mean of its own normalised
:func:`formation_env.rl.rl_features`, clipped to [-1, 1], times the input bounds; one forward pass for all robots.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from formation_env.rl import RLConfig, agent_features, feature_scales, rl_feature_size

__all__ = ["FEATURES_VERSION", "MARLPolicyController", "load_policy", "save_policy"]

FEATURES_VERSION = "rl_features-v1"
"""The input is :func:`formation_env.rl.rl_features` (the same as :mod:`baselines.rl_ppo`'s)."""


def save_policy(path: str | Path, actor, obs_rms, config, num_robots: int, n_feat: int) -> Path:
    """Write the deterministic policy of a trained actor (atomically) to ``path`` (.pt)."""
    path = Path(path)
    meta = {"format": "marl-ppo-policy-v1", "algo": config.algo, "scenario": config.scenario,
            "features": FEATURES_VERSION, "rl": {k: getattr(RLConfig(), k) for k in RLConfig.__dataclass_fields__},
            "hidden": config.hidden, "num_robots": num_robots, "n_feat": n_feat, "config": config.to_dict()}
    state = {"actor": {k: v.detach().clone() for k, v in actor.state_dict().items()},
             "obs_mean": torch.as_tensor(obs_rms.mean, dtype=torch.float64),
             "obs_var": torch.as_tensor(obs_rms.var, dtype=torch.float64), "meta": json.dumps(meta)}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    return path


def load_policy(path: str | os.PathLike) -> tuple[Any, np.ndarray, np.ndarray, dict[str, Any]]:
    """Read a policy file: (actor, obs_mean (F,), obs_var (F,), meta). A bad file raises ValueError naming it."""
    from .marl_ppo import Actor

    try:
        st = torch.load(path, weights_only=True)
        meta = json.loads(st["meta"])
    except FileNotFoundError:
        raise
    except Exception as err:   # noqa: BLE001 - torch raises many types for a file that is not ours
        raise ValueError(f"{str(path)!r} is not a policy file of baselines.marl_ppo: {err}") from None
    if meta.get("format") != "marl-ppo-policy-v1" or meta.get("features") != FEATURES_VERSION:
        raise ValueError(f"{str(path)!r} has format {meta.get('format')!r} / features {meta.get('features')!r}; "
                         f"expected marl-ppo-policy-v1 / {FEATURES_VERSION}")
    actor = Actor(int(meta["n_feat"]), int(meta["hidden"]), 0.0, meta["config"].get("activation", "relu"))
    actor.load_state_dict(st["actor"])
    actor.eval()
    return actor, st["obs_mean"].numpy(), st["obs_var"].numpy(), meta


class MARLPolicyController:
    """A :mod:`baselines.marl_ppo` policy as a :class:`formation_env.evaluation.Controller`.

    Args:
        policy: a ``.pt`` file written by :func:`save_policy`.
        env: the env it acts in (only ``env.model`` and ``env.scenario`` are read).
        name: the controller name in reports.
    """

    def __init__(self, policy: str | os.PathLike, env, name: str = "ippo") -> None:
        self.name = name
        self.model = env.model
        self.agents = list(env.model.agents)
        self.actor, self.mean, self.var, self.meta = load_policy(policy)
        self.config = RLConfig(**self.meta["rl"])
        self.scales = feature_scales(env.model, self.config, env.scenario.safety.obstacle_sensing_radius)
        f = rl_feature_size(env.model.observation)
        if f != int(self.meta["n_feat"]):
            raise ValueError(f"policy {str(policy)!r} takes {self.meta['n_feat']} features per robot (trained on "
                             f"{self.meta['scenario']!r}); this scenario's robots have {f}")

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        agents, feats = agent_features(self.model.observation, observations, self.agents, self.scales,
                                       self.config.obs_clip)
        x = np.clip((feats - self.mean) / np.sqrt(self.var + 1e-8), -10.0, 10.0)
        with torch.no_grad():
            a = self.actor.mean(torch.as_tensor(x, dtype=torch.float32)).numpy()
        u = self.model.saturate(np.clip(a.astype(float), -1.0, 1.0) * self.model.u_max)
        return dict(zip(agents, u))
