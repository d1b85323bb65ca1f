"""SL-DMPC's entries in the controller registry (entry points in ``pyproject.toml``, group
``safe_formation.controllers``): ``sldmpc`` (online learning, or a trained policy online/offline) and
``sldmpc-deployed`` (an offline-trained policy, frozen).

The controller module is imported inside the factory, so loading the registry stays cheap.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any, Mapping

from formation_env.registry import ControllerError, ControllerSpec

__all__ = ["PUBLISHED_DISTILLED", "SLDMPC_DEPLOYED", "SLDMPC_DISTILLED", "SLDMPC_NEAR", "SLDMPC_PAPER", "SLDMPC_SHIELDED", "SLDMPC_SPEC", "SLDMPC_U0"]


def _controller_module():
    try:
        return importlib.import_module("sldmpc_agents.controller")
    except ModuleNotFoundError as err:
        # Only a missing controller module is the user's problem; a broken import inside it is a bug.
        if err.name != "sldmpc_agents.controller":
            raise
        raise ControllerError("controller 'sldmpc' is not available (sldmpc_agents.controller is missing)") from None


def build_sldmpc(env, options: Mapping[str, Any]):
    """SL-DMPC from a policy file (``load``; offline: frozen, online: keeps learning) or from ``env.model``.

    Options: ``mode``, ``policy``, ``seed`` (initial-weight noise; default the controller's), ``config``
    (a dict of :class:`sldmpc_agents.SLDMPCConfig` fields, for the ablations).
    """
    mod = _controller_module()
    policy, mode = options.get("policy"), options["mode"]
    if policy is not None:
        try:
            return mod.SLDMPC.load(policy, env, mode=mode)
        except ValueError as err:               # one line that names the file and what is wrong with it
            raise ControllerError(str(err)) from None
        except OSError as err:
            raise ControllerError(f"cannot load SL-DMPC policy {str(policy)!r}: {err}") from None
    seed = {"seed": options["seed"]} if "seed" in options else {}
    return mod.SLDMPC.from_env(env, config=mod.SLDMPCConfig(**dict(options.get("config") or {})), mode=mode,
                               **seed)


PUBLISHED_DISTILLED = Path(__file__).resolve().parents[1] / "policies" / "sldmpc_distilled_mixed.npz"
"""The published distilled policy (trained on family ``mixed``; its training record beside it as ``.json``)."""


def build_distilled(env, options: Mapping[str, Any]):
    """The distilled policy, frozen: ``policy`` or the published one (:data:`PUBLISHED_DISTILLED`)."""
    policy = options.get("policy") or PUBLISHED_DISTILLED
    if not Path(policy).is_file():
        raise ControllerError(f"controller 'sldmpc-distilled' needs a policy: {str(policy)!r} does not exist "
                              "(train one with `sldmpc train --family mixed --out FILE` and pass --policy FILE)")
    return build_sldmpc(env, {**options, "policy": str(policy), "mode": "offline"})


def _own_header(policy: Path, header: Path) -> bool:
    """Whether ``header`` is the JSON header of the policy file ``policy`` (the same settings)."""
    import json

    from .policy_file import PolicyArchive
    try:
        with PolicyArchive(policy) as archive:
            return archive.raw_meta() == json.loads(header.read_text())
    except (OSError, ValueError, RecursionError):
        return False


def train_sldmpc(scenario, out: Path, *, episodes: int | None = None, seed: int = 0, force: bool = False,
                 progress: bool = True, validation_episodes: int = 6, gain_search: int = 5,
                 workers: int = 1, method: str = "dagger", family: str | None = None, iterations: int | None = None,
                 command: str | None = None) -> Path:
    """``sldmpc train``: offline SL-DMPC training, saved to ``out`` (.npz) and its ``.json`` header.

    ``method="dagger"`` (default): the distilled policy (:func:`sldmpc_agents.distill.train_distilled`) on
    ``scenario`` or ``family``, ``episodes`` labelled episodes (default 48) over ``iterations`` iterations (default 8);
    ``"descent"``: the paper's linear policy by the per-step gradient (spec §4.9,
    :func:`sldmpc_agents.controller.train_offline`, ``episodes`` default 20), on ``scenario`` only.

    Raises:
        ControllerError: ``out.json`` exists and is not the header of ``out`` (another file would be lost),
            unless ``force``; checked before training.
    """
    out = Path(out)
    header = out.with_suffix(".json")
    if header.exists() and not force and not _own_header(out, header):
        raise ControllerError(f"{str(header)!r} exists and is not the header of {str(out)!r}; the policy's JSON "
                              "header would overwrite it (pass --force, or choose another --out)")
    mod = _controller_module()
    if method == "dagger":
        from .distill import DAGGER_EPISODES, DAGGER_ITERATIONS, save_distilled, train_distilled
        iterations = DAGGER_ITERATIONS if iterations is None else iterations
        n = DAGGER_ITERATIONS * DAGGER_EPISODES if episodes is None else episodes
        ctrl = train_distilled(scenario, family=family, iterations=iterations, episodes=max(1, -(-n // iterations)),
                               seed=seed, validation_episodes=validation_episodes, gain_search=gain_search,
                               workers=workers, progress=progress)
        return save_distilled(ctrl, out, command=command)
    if method != "descent":
        raise ControllerError(f"method must be 'dagger' or 'descent', got {method!r}")
    if family is not None:
        raise ControllerError("--method descent trains on one scenario (its graph), not on a family")
    ctrl = mod.train_offline(scenario, episodes=20 if episodes is None else episodes, seed=seed,
                             config=mod.SLDMPCConfig(), progress=progress, validation_episodes=validation_episodes,
                             gain_search=gain_search, workers=workers)
    return ctrl.save(out, extra=mod.training_record(ctrl)) or out


_CONFIG_HELP = "dict of SLDMPCConfig fields (ablations), ignored with a policy"

SLDMPC_SPEC = ControllerSpec(
    "sldmpc", build_sldmpc, help="SL-DMPC (online learning, or offline-trained and deployed)",
    modes=("online", "offline", "shielded"), policy="optional", policy_hint="POLICY.npz from `sldmpc train`",
    policy_mode="offline", options={"config": _CONFIG_HELP}, learner=True, trainer=train_sldmpc)

def build_u0(env, options: Mapping[str, Any]):
    """The initial policy u⁰ (LQR/P start + barrier term) behind the same guard, never learning."""
    mod = _controller_module()
    seed = {"seed": options["seed"]} if "seed" in options else {}
    return mod.SLDMPC.from_env(env, config=mod.SLDMPCConfig(learner="none"), mode="online", **seed)


def build_everywhere(env, options: Mapping[str, Any]):
    """SL-DMPC online whose robots learn at every step, also far from constraints (``learn_near_constraints=False``)."""
    mod = _controller_module()
    seed = {"seed": options["seed"]} if "seed" in options else {}
    return mod.SLDMPC.from_env(env, config=mod.SLDMPCConfig(learn_near_constraints=False), mode="online", **seed)


def build_paper(env, options: Mapping[str, Any]):
    """SL-DMPC with the paper-literal learner (value critic, actor regressed on eq. 20's desired control)."""
    mod = _controller_module()
    seed = {"seed": options["seed"]} if "seed" in options else {}
    return mod.SLDMPC.from_env(env, config=mod.SLDMPCConfig(learner="paper"), mode="online", **seed)


SLDMPC_U0 = ControllerSpec(
    "sldmpc-u0", build_u0, help="SL-DMPC's initial policy u⁰ with the same guard and no learning (what learning "
    "adds)", modes=("online",), learner=True, label=lambda ctrl, options: "u⁰ + guard")

SLDMPC_EVERYWHERE = ControllerSpec(
    "sldmpc-everywhere", build_everywhere, help="SL-DMPC online learning at every step, also away from obstacles "
    "and robots (lower closed-loop cost on paper_sim; chains settle slowly into their slots)", modes=("online",),
    learner=True, label=lambda ctrl, options: "learns everywhere")

SLDMPC_PAPER = ControllerSpec(
    "sldmpc-paper", build_paper, help="SL-DMPC with the paper-literal actor-critic update (eqs. 14-21), for "
    "comparison with the default descent learner", modes=("online",), learner=True,
    label=lambda ctrl, options: "paper learner")

SLDMPC_SHIELDED = ControllerSpec(
    "sldmpc-shielded", build_sldmpc, help="an offline-trained SL-DMPC policy, frozen, behind a one-rollout shield "
    "(falls back to u⁰, a conflict plan or a brake)", modes=("shielded",), policy="required",
    policy_hint="POLICY.npz from `sldmpc train`", learner=True)

SLDMPC_DISTILLED = ControllerSpec(
    "sldmpc-distilled", build_distilled, help="the distilled SL-DMPC policy (DAgger on the online learner), frozen; "
    "default the published policies/sldmpc_distilled_mixed.npz (teams of 2-16 unicycles)", modes=("offline",),
    policy="optional", policy_hint="POLICY.npz from `sldmpc train`", learner=True)

SLDMPC_DEPLOYED = ControllerSpec(
    "sldmpc-deployed", build_sldmpc, help="an offline-trained SL-DMPC policy, frozen (= sldmpc --mode offline "
    "with a policy)", modes=("offline",), policy="required", policy_hint="POLICY.npz from `sldmpc train`",
    learner=True)
