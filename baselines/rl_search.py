"""Hyper-parameter search for :mod:`baselines.marl_ppo` with Optuna, the RL Zoo's way.

A named search space (:data:`SEARCH_SPACES`), a trial budget (robot-steps per trial, number of trials), a TPE
sampler and a median pruner on the learning curve, a resumable study (SQLite in ``OUT/study.db``), and the
best configuration written into the repository's tuned file (:data:`baselines.marl_ppo.TUNED_CONFIG`), which
``sldmpc train-ppo --algo A`` reads by default.

Objective (lower is better), from the training curve so that a trial costs only its training: the mean over
the last 20% of the trial's rollouts of the rollout-mean formation error ε_p [m]; for the Lagrangian
algorithms plus ``max(0, J_c - d) / d`` (the episode cost's excess over the limit, relative), so a tuned
configuration must also meet the constraint. ``sldmpc tune-ppo --algo A --trials N --trial-steps T``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .marl_ppo import TUNED_CONFIG, PPOConfig, Trainer, load_config

__all__ = ["SEARCH_SPACES", "objective_value", "run_search"]


def _ppo_v1(trial) -> dict[str, Any]:
    """``ppo-v1``: the PPO parameters the RL Zoo's ``sample_ppo_params`` searches, ranges sized for K M slots."""
    return {
        "lr": trial.suggest_float("lr", 5e-5, 2e-3, log=True),
        "n_steps": trial.suggest_categorical("n_steps", [32, 64, 128]),
        "epochs": trial.suggest_categorical("epochs", [3, 5, 10]),
        "minibatch_size": trial.suggest_categorical("minibatch_size", [512, 1024, 2048, 4096]),
        "gamma": trial.suggest_categorical("gamma", [0.98, 0.99, 0.995]),
        "gae_lambda": trial.suggest_categorical("gae_lambda", [0.9, 0.95, 0.98]),
        "clip": trial.suggest_categorical("clip", [0.1, 0.2, 0.3]),
        "ent_coef": trial.suggest_float("ent_coef", 1e-6, 1e-2, log=True),
        "max_grad_norm": trial.suggest_categorical("max_grad_norm", [0.3, 0.5, 1.0, 5.0]),
        "target_kl": trial.suggest_categorical("target_kl", [0.01, 0.02, 0.05]),
        "hidden": trial.suggest_categorical("hidden", [64, 128]),
        "init_log_std": trial.suggest_float("init_log_std", -2.0, 0.0),
        "slot_scale": trial.suggest_categorical("slot_scale", [0.02, 0.05, 0.1]),
    }


SEARCH_SPACES: dict[str, Callable] = {"ppo-v1": _ppo_v1}
"""Named search spaces: name -> ``f(optuna.Trial) -> {PPOConfig field: value}``."""


def objective_value(curve: list[dict[str, Any]], cfg: PPOConfig) -> float:
    """The search objective of a training curve (module docstring)."""
    tail = curve[-max(1, len(curve) // 5):]
    value = float(np.mean([r["eps_p_mean"] for r in tail]))
    if cfg.lagrangian:
        costs = [r["ep_cost"] for r in tail if r.get("ep_cost") is not None]
        jc = float(np.mean(costs)) if costs else float(np.mean([r["cost_per_robot_step"] for r in tail])) * 1200
        value += max(0.0, jc - cfg.cost_limit) / max(cfg.cost_limit, 1e-9)
    return value


def run_search(algo: str, out: str | Path, *, trials: int = 50, trial_steps: int = 2_000_000,
               space: str = "ppo-v1", seed: int = 0, scenario: str = "paper_sim",
               write_config: str | Path | None = TUNED_CONFIG, progress: bool = True,
               fixed: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run (or continue) the study ``<algo>-<space>`` in ``out/study.db``; write the best into ``write_config``.

    Args:
        algo: one of :data:`baselines.marl_ppo.ALGOS`.
        trials: trials to run in this call (on top of the study's earlier ones).
        trial_steps: robot-steps per trial (the curriculum is scaled to it).
        space: a key of :data:`SEARCH_SPACES`.
        write_config: the JSON file to update with the best configuration (None: do not write).
        fixed: :class:`~baselines.marl_ppo.PPOConfig` fields held fixed in every trial (e.g. ``num_envs``).

    Returns:
        ``{"best_value", "best_params", "trials", ...}``.
    """
    import optuna

    if space not in SEARCH_SPACES:
        raise ValueError(f"search space must be one of {sorted(SEARCH_SPACES)}, got {space!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    study = optuna.create_study(study_name=f"{algo}-{space}", storage=f"sqlite:///{out / 'study.db'}",
                                direction="minimize", load_if_exists=True,
                                sampler=optuna.samplers.TPESampler(seed=seed),
                                pruner=optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=5))

    def objective(trial) -> float:
        params = SEARCH_SPACES[space](trial)
        cfg = load_config(algo, None, **{**(fixed or {}), "scenario": scenario, "seed": seed,
                                         "total_robot_steps": trial_steps, "checkpoint_every": 10**9, **params})
        tr = Trainer(cfg, out / f"trial{trial.number}", tensorboard=False)

        def report(row: dict[str, Any]) -> None:
            trial.report(row["eps_p_mean"], tr.updates)
            if trial.should_prune():
                raise optuna.TrialPruned()

        rec = tr.run(callback=report, save=False)
        return objective_value(rec["curve"], cfg)

    t0 = time.perf_counter()
    study.optimize(objective, n_trials=trials, show_progress_bar=progress)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    result = {"best_value": study.best_value, "best_params": study.best_params, "trials": len(study.trials),
              "completed": len(done), "space": space, "trial_robot_steps": trial_steps, "seed": seed,
              "wall_time_s": time.perf_counter() - t0}
    if write_config is not None:
        path = Path(write_config)
        data = json.loads(path.read_text()) if path.is_file() else {}
        data[algo] = {**study.best_params,
                      "_search": {k: v for k, v in result.items() if k != "best_params"}}
        path.write_text(json.dumps(data, indent=1) + "\n")
    (out / "best.json").write_text(json.dumps(result, indent=1))
    return result
