"""The baselines' entries in the controller registry (entry points in ``pyproject.toml``, group
``safe_formation.controllers``): ``lqr``, ``dmpc``, ``dmpc-p3``, ``cbf``, ``ppo``, ``ppo-vec``, ``ppo-lag``,
``ippo``, ``mappo``, ``mappo-lag``, ``shaped-ac``.

Each factory imports its module (and its heavy dependency: CasADi, OSQP, torch) only when it is called.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any, Mapping

from formation_env.registry import ControllerError, ControllerSpec

__all__ = ["CBF", "DMPC", "DMPC_P3", "IPPO", "LQR", "MAPPO", "MAPPO_LAG", "PPO", "PPO_LAG", "PPO_VEC", "SHAPED_AC"]

DMPC_MODES = ("sqp-p1", "sqp-p3", "ipopt-p1", "ipopt-p3")


def build_lqr(env, options: Mapping[str, Any]):
    from baselines.nominal import LQRController
    return LQRController.from_env(env)


def _dmpc_settings(options: Mapping[str, Any], p_max_default: int) -> tuple[str, int]:
    """(solver, p_max): the ``solver`` / ``p_max`` options, else the mode ``"<solver>-p<p_max>"``."""
    mode_solver, _, mode_p = (options.get("mode") or "").partition("-p")
    solver = options.get("solver") or mode_solver or "sqp"
    p_max = options.get("p_max") or (int(mode_p) if mode_p else p_max_default)
    return solver, int(p_max)


def _build_dmpc(env, options: Mapping[str, Any], p_max_default: int):
    from baselines.dmpc import DMPCConfig, DMPCController
    solver, p_max = _dmpc_settings(options, p_max_default)
    return DMPCController.from_env(env, DMPCConfig(solver=solver, max_iterations=p_max))


def build_dmpc(env, options: Mapping[str, Any]):
    """Cooperative DMPC; mode ``SOLVER-pP_MAX`` (default sqp-p1), or options ``solver`` and ``p_max``."""
    return _build_dmpc(env, options, 1)


def build_dmpc_p3(env, options: Mapping[str, Any]):
    """DMPC with p_max = 3 (the iterated variant); option ``solver``."""
    return _build_dmpc(env, {**options, "p_max": 3}, 3)


def _dmpc_label(ctrl, options) -> str:
    return f"{ctrl.config.solver}-p{ctrl.config.max_iterations}"


def build_cbf(env, options: Mapping[str, Any]):
    from baselines.cbf import CBFController
    return CBFController.from_env(env)


def build_ppo(env, options: Mapping[str, Any]):
    """The trained shaped-cost PPO policy (deterministic); one torch thread (a small MLP, fair timings)."""
    import torch

    from baselines.ppo import PPOController
    torch.set_num_threads(1)
    policy = options["policy"]
    try:
        return PPOController.from_env(env, policy)
    except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile, pickle.UnpicklingError) as err:
        # a file that is not an SB3 model, or one trained on another observation layout
        raise ControllerError(f"cannot load PPO model {str(policy)!r}: {err}") from None


def _build_rl_ppo(env, options: Mapping[str, Any], name: str):
    import torch

    from baselines.rl_ppo import RLPolicyController
    torch.set_num_threads(1)
    policy = options["policy"]
    try:
        return RLPolicyController(policy, env, name=name)
    except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile, pickle.UnpicklingError) as err:
        raise ControllerError(f"cannot load {name} model {str(policy)!r}: {err}") from None


def build_ppo_vec(env, options: Mapping[str, Any]):
    """PPO trained on the native vector env (RL view features), deterministic; one torch thread."""
    return _build_rl_ppo(env, options, "ppo-vec")


def _build_marl(env, options: Mapping[str, Any], name: str):
    import torch

    from baselines.marl_policy import MARLPolicyController
    torch.set_num_threads(1)
    policy = options["policy"]
    try:
        return MARLPolicyController(policy, env, name=name)
    except (ValueError, KeyError, OSError) as err:
        raise ControllerError(f"cannot load {name} policy {str(policy)!r}: {err}") from None


def build_ppo_lag(env, options: Mapping[str, Any]):
    """PPO-Lagrangian, deterministic; one torch thread. A ``.pt`` file is :mod:`baselines.marl_ppo`'s
    (separate cost critic, ``sldmpc train-ppo --algo ppo-lag``); a ``.zip`` the previous SB3 reward-penalty
    model (``--lagrangian``)."""
    if str(options.get("policy", "")).endswith(".pt"):
        return _build_marl(env, options, "ppo-lag")
    return _build_rl_ppo(env, options, "ppo-lag")


def build_ippo(env, options: Mapping[str, Any]):
    """IPPO (parameter-shared PPO, local critic) from ``sldmpc train-ppo --algo ippo``, deterministic."""
    return _build_marl(env, options, "ippo")


def build_mappo(env, options: Mapping[str, Any]):
    """MAPPO (centralised critic) from ``sldmpc train-ppo --algo mappo``, deterministic."""
    return _build_marl(env, options, "mappo")


def build_mappo_lag(env, options: Mapping[str, Any]):
    """MAPPO-Lagrangian from ``sldmpc train-ppo --algo mappo-lag``, deterministic."""
    return _build_marl(env, options, "mappo-lag")


def build_shaped_ac(env, options: Mapping[str, Any]):
    """SL-DMPC's learner with the penalty in the cost; mode = the penalty (ipf, apf), option ``kappa``."""
    from baselines.shaped_ac import ShapedACController
    seed = {"seed": options["seed"]} if "seed" in options else {}
    return ShapedACController.from_env(env, options["mode"], float(options.get("kappa", 100.0)), **seed)


def train_ppo_model(scenario, out: Path, *, timesteps: int = 200_000, seed: int = 0, shaping: str = "ipf",
                    kappa: float = 100.0, tensorboard: str | None = None, progress: bool = True) -> Path:
    """``sldmpc train-ppo``: shared-parameter shaped-cost PPO (spec §5.3), saved atomically to ``out`` (.zip)."""
    from formation_env.report import atomic_write

    from baselines.ppo import train_ppo
    model = train_ppo(scenario, timesteps, seed=seed, shaping=shaping, kappa=kappa, tensorboard_log=tensorboard,
                      progress=progress, torch_threads=1)
    return atomic_write(out, model.save)


def train_rl_ppo_model(scenario, out: Path, *, timesteps: int = 1_000_000, seed: int = 0, lagrangian: bool = False,
                       progress: bool = True, **_: Any) -> Path:
    """``sldmpc train-ppo --vector`` / ``--lagrangian``: PPO / PPO-Lagrangian on the native vector env."""
    from formation_env.report import atomic_write

    from baselines.rl_ppo import train_rl_ppo
    res = train_rl_ppo(scenario, timesteps, seed=seed, lagrangian=lagrangian, progress=progress)
    return atomic_write(out, res.model.save)


_SOLVER = "NLP solver: sqp (default) or ipopt"
LQR = ControllerSpec("lqr", build_lqr, help="nominal local LQR on the formation error (no avoidance)")
DMPC = ControllerSpec("dmpc", build_dmpc, modes=DMPC_MODES, label=_dmpc_label,
                      options={"solver": _SOLVER, "p_max": "Jacobi iterations (default 1)"},
                      help="cooperative DMPC (CasADi NLP per robot; --mode SOLVER-pP_MAX, default sqp-p1, the "
                           "real-time variant)")
DMPC_P3 = ControllerSpec("dmpc-p3", build_dmpc_p3, modes=("sqp-p3", "ipopt-p3"), label=_dmpc_label,
                         options={"solver": _SOLVER}, help="DMPC with p_max = 3 (= dmpc --mode sqp-p3)")
CBF = ControllerSpec("cbf", build_cbf, help="CBF-QP safety filter around the local LQR")
PPO = ControllerSpec("ppo", build_ppo, policy="required", label=lambda ctrl, options: "deterministic",
                     policy_hint="MODEL.zip, a trained SB3 model from `sldmpc train-ppo`",
                     help="shaped-cost PPO; needs --policy MODEL.zip from `sldmpc train-ppo`",
                     trainer=train_ppo_model)
PPO_VEC = ControllerSpec("ppo-vec", build_ppo_vec, policy="required", label=lambda ctrl, options: "deterministic",
                         policy_hint="MODEL.zip from `sldmpc train-ppo --vector`",
                         help="PPO trained on the native vector env (parameter sharing); needs --policy MODEL.zip "
                              "from `sldmpc train-ppo --vector`", trainer=train_rl_ppo_model)
PPO_LAG = ControllerSpec("ppo-lag", build_ppo_lag, policy="required", label=lambda ctrl, options: "deterministic",
                         policy_hint="POLICY.pt from `sldmpc train-ppo --algo ppo-lag` (or MODEL.zip from "
                                     "`--lagrangian`)",
                         help="PPO-Lagrangian (cost critic, λ toward a cost limit); needs --policy POLICY.pt from "
                              "`sldmpc train-ppo --algo ppo-lag` (or the previous MODEL.zip of `--lagrangian`)",
                         trainer=lambda *a, **k: train_rl_ppo_model(*a, lagrangian=True, **k))
SHAPED_AC = ControllerSpec("shaped-ac", build_shaped_ac, modes=("ipf", "apf"), learner=True,
                           options={"kappa": "penalty weight κ (default 100)"},
                           label=lambda ctrl, options: ctrl.label,
                           help="SL-DMPC's learner without the barrier structure, penalty in the cost "
                                "(--mode ipf or apf, κ = 100)")
_MARL = "a .pt policy from `sldmpc train-ppo --algo {0}` (OUT/seed<s>/policy.pt)"
IPPO = ControllerSpec("ippo", build_ippo, policy="required", label=lambda ctrl, options: "deterministic",
                      policy_hint=_MARL.format("ippo"),
                      help="IPPO: parameter-shared PPO on each robot's local observation; needs --policy POLICY.pt")
MAPPO = ControllerSpec("mappo", build_mappo, policy="required", label=lambda ctrl, options: "deterministic",
                       policy_hint=_MARL.format("mappo"),
                       help="MAPPO: IPPO's actor trained with a centralised critic; needs --policy POLICY.pt")
MAPPO_LAG = ControllerSpec("mappo-lag", build_mappo_lag, policy="required",
                           label=lambda ctrl, options: "deterministic", policy_hint=_MARL.format("mappo-lag"),
                           help="MAPPO-Lagrangian: centralised reward and cost critics, λ toward a cost limit; "
                                "needs --policy POLICY.pt")
