"""Shaped-cost actor-critic: SL-DMPC's learner without the barrier structure (spec §5.3, the paper's [25]).

This is SL-DMPC itself — same features, LQR actor and P-critic initialisation, learning rates, horizon,
sweeps, guard and plant — configured with ``barrier_policy=False``: the policy has no ``L̂ ∇B`` term
(``L̂ ≡ 0``), the critic has no ``W² B`` feature, and the safety cost is moved into the stage cost as a
shaped penalty Φ_i (:func:`sldmpc_agents.barrier.shaped_penalty`)::

    r̃_i = r_i + Φ_i
    IPF (default): Φ_i = κ · #{constraints t : ‖π_t − c_t‖ < r_t + 0.3 m}            (piecewise constant)
    APF:           Φ_i = ½ κ Σ_t (1/(d_t − r_t) − 1/(ρ_t − r_t))²  for d_t < ρ_t      (Khatib-type)

on the same points π_t, centres and radii as the barrier. Nothing is copied: the class only fixes the
configuration and the name, so any change to SL-DMPC's learner is inherited by the ablation. The AC13
check of spec §7 compares its collisions with SL-DMPC's on the same seeds.

Divergence (spec §5.3): :meth:`ShapedACController.stats` adds ``diverged`` (a weight above
:data:`DIVERGENCE_THRESHOLD` or a non-finite weight) to SL-DMPC's ``max_abs_actor``, ``max_abs_critic``,
``max_abs_gain`` and ``nonfinite_events``; :func:`divergence` computes the same summary for any SL-DMPC
statistics dict.

Usage::

    env = formation_env.parallel_env("paper_sim")
    ctrl = ShapedACController.from_env(env, shaping="apf", kappa=1000.0)
    traj = rollout(env, ctrl, seed=0)
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Literal

from formation_env.metrics import DIVERGENCE_THRESHOLD, divergence
from sldmpc_agents.config import SLDMPCConfig
from sldmpc_agents.controller import SLDMPC
from sldmpc_agents.learner import Weights

__all__ = ["DIVERGENCE_THRESHOLD", "SHAPINGS", "ShapedACController", "divergence"]

SHAPINGS = ("ipf", "apf")
"""The penalty kinds of spec §5.3."""


class ShapedACController(SLDMPC):
    """SL-DMPC with ``barrier_policy=False`` and a shaped stage cost (see the module docstring).

    Args:
        model: the env's published :class:`formation_env.FormationModel`.
        shaping: ``"ipf"`` (impulsive potential field) or ``"apf"`` (artificial potential field).
        kappa: κ of the penalty (> 0; spec §5.3 grids {10, 100, 1000}).
        config: every other SL-DMPC setting (default :class:`SLDMPCConfig`); its ``barrier_policy``,
            ``shaping`` and ``shaping_kappa`` are overridden.
        mode: ``"online"`` (learn while running) or ``"offline"`` (frozen weights).
        weights: start from these weights instead of the safe initial policy.
        seed: seed of the initial-weight noise (the same seed gives SL-DMPC's actor and critic weights).

    Raises:
        ValueError: unknown ``shaping`` or ``kappa <= 0``.
    """

    name = "shaped-ac"

    def __init__(self, model, shaping: Literal["ipf", "apf"] = "ipf", kappa: float = 100.0,
                 config: SLDMPCConfig | None = None, mode: Literal["online", "offline"] = "online",
                 weights: Weights | None = None, seed: int | None = 0) -> None:
        if shaping not in SHAPINGS:
            raise ValueError(f"shaping must be one of {', '.join(SHAPINGS)}, got {shaping!r}")
        if not (isinstance(kappa, (int, float)) and math.isfinite(kappa) and kappa > 0):
            raise ValueError(f"kappa must be a finite number > 0, got {kappa!r}")
        cfg = replace(config or SLDMPCConfig(), learner="paper", barrier_policy=False, shaping=shaping,
                      shaping_kappa=float(kappa))
        super().__init__(model, cfg, mode, weights, seed)

    @classmethod
    def from_env(cls, env, shaping: Literal["ipf", "apf"] = "ipf", kappa: float = 100.0, *,
                 config: SLDMPCConfig | None = None, mode: Literal["online", "offline"] = "online",
                 weights: Weights | None = None, seed: int | None = 0) -> "ShapedACController":
        """Build from ``env.model`` (the env's public model)."""
        return cls(env.model, shaping, kappa, config, mode, weights, seed)

    @classmethod
    def load(cls, path: str | Path, env, mode: Literal["online", "offline"] = "offline") -> "ShapedACController":
        """A controller for ``env`` from a policy saved by :meth:`save` (it must be a shaped-cost policy)."""
        base = SLDMPC.load(path, env, mode)
        cfg = base.config
        if cfg.barrier_policy or cfg.shaping not in SHAPINGS:
            raise ValueError(f"{str(path)!r} is an SL-DMPC policy with the barrier structure, not a shaped-cost one")
        return cls(env.model, cfg.shaping, cfg.shaping_kappa, cfg, mode, weights=base.weights)

    @property
    def label(self) -> str:
        """A short description for tables, e.g. ``"ipf, κ=100"``."""
        return f"{self.config.shaping}, κ={self.config.shaping_kappa:g}"

    def stats(self) -> dict:
        """SL-DMPC's statistics plus ``diverged``, ``max_abs_weight``, ``shaping`` and ``kappa``."""
        s = super().stats()
        s.update(divergence(s))
        s["shaping"], s["kappa"] = self.config.shaping, self.config.shaping_kappa
        return s
