"""Shaped collision costs for the RL baseline (spec §5.3): the safety cost moved into the reward.

``r̃_i = r_i + Φ_i``, i.e. ``reward_i = -(stage cost) - Φ_i``, with one term per constraint t of spec §3.1:

* IPF (impulsive potential field): ``Φ_i = κ Σ_t 1[d_t < r_t + margin]``, margin 0.3 m (piecewise constant);
* APF (Khatib-type): ``Φ_i = ½ κ Σ_t (1/(d_t − r_t) − 1/(ρ_t − r_t))²`` for ``d_t < ρ_t``, else 0.

The constraints t are those of SL-DMPC's barrier (§3.1), with the same points, centres and radii:

| t | point π | centre | r_t | ρ_t |
|---|---|---|---|---|
| obstacle, position | p_i | obstacle o | r_o = radius + robot_radius + obstacle_margin | r_o + obstacle_activation |
| obstacle, look-ahead (ℓ > 0) | p_i + ℓ (cos θ_i, sin θ_i) | o | r_o + ℓ | ρ_o + ℓ |
| robot | p_i | sensed robot j | robot_constraint_radius | robot_activation_radius |

Where the distances come from [decision]: **the robot's own observation**, not the env's infos. The
observation holds the sensed obstacles (body-frame centre and physical radius) and the sensed robots
(body-frame positions, the collision set C_i of §3.1). In the body frame the look-ahead point is (ℓ, 0),
so every distance is a norm of observation entries; the radii come from the scenario's ``Safety`` (the same
numbers the env puts into ``env.model.constraints``). This matches §3.1 exactly (the infos only give the
nearest clearance, without the look-ahead point), works when obstacles move between episodes, and is
what the robot could compute on board. Only sensed obstacles and robots count: the nearest
``max_observed_obstacles`` within ``obstacle_sensing_radius`` (5 m) and ``max_observed_robots`` within
``sensing_radius`` (2 m) — far beyond every ρ_t, so nothing that matters is missed in the paper's scenarios.
With measurement noise on, the shaping sees the noisy observation, as a real robot would.

Reward scale [decision]: the shaped reward is multiplied by ``reward_scale`` (default 0.001), so
discounted returns are O(1). Stage costs reach 20-60 per robot and step at the disordered start, and κ = 100
per constraint. With a scale of 0.01 (returns of -30 to -100), PPO's value network spent its first ~60k
steps just shifting its output mean (explained variance stayed near 0 while the policy drifted; measured
on ``make_scenario(2)``). Scaling by a constant keeps the optimal policy unchanged; running
normalisation (VecNormalize) would change the objective during training.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from formation_env import apf_penalty, ipf_penalty  # re-exported: their home is formation_env

__all__ = ["ShapedReward", "Shaping", "apf_penalty", "constraint_distances", "ipf_penalty"]


@dataclass(frozen=True)
class Shaping:
    """How the collision cost is shaped into the reward."""

    kind: Literal["none", "ipf", "apf"] = "ipf"
    """``"ipf"`` (spec default), ``"apf"``, or ``"none"`` (the plain stage cost, only scaled)."""
    kappa: float = 100.0
    """κ, the penalty gain (spec grid {10, 100, 1000}) [cost units]."""
    lookahead: float = 0.3
    """ℓ of the obstacle look-ahead point [m]; 0 drops the look-ahead terms (the paper-literal ablation)."""
    ipf_margin: float = 0.3
    """IPF fires when ``d_t < r_t + ipf_margin`` [m]."""
    apf_min_gap: float = 0.05
    """APF uses ``max(d_t − r_t, apf_min_gap)``, so a violated constraint costs a large finite amount [m]."""
    reward_scale: float = 0.001
    """The shaped reward ``−(stage cost + Φ)`` is multiplied by this (see the module docstring)."""

    def __post_init__(self) -> None:
        if self.kind not in ("none", "ipf", "apf"):
            raise ValueError(f"Shaping.kind must be 'none', 'ipf' or 'apf', got {self.kind!r}")
        for name in ("kappa", "lookahead", "ipf_margin"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"Shaping.{name} must be finite and >= 0, got {v!r}")
        for name in ("apf_min_gap", "reward_scale"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"Shaping.{name} must be finite and > 0, got {v!r}")


def constraint_distances(obs: np.ndarray, layout, safety, lookahead: float = 0.3
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Distances and radii of every constraint t of every robot, from the robots' observations.

    Args:
        obs: (M, D) raw observations (``layout.size`` entries each), or (D,).
        layout: the env's :class:`formation_env.ObservationLayout` (``env.model.observation``).
        safety: the scenario's :class:`formation_env.Safety` (``env.scenario.safety``).
        lookahead: ℓ [m]; with 0 the look-ahead block is left out (T = Ko + Kr).

    Returns:
        ``d`` (M, T) distance of the point π_t from the centre [m], ``r`` (M, T) constraint radius r_t [m],
        ``rho`` (M, T) activation radius ρ_t [m] and ``valid`` (M, T) bool, with T = 2 Ko + Kr blocks in
        this order: obstacle position terms, obstacle look-ahead terms, robot terms.
    """
    b = layout.unpack(obs)
    ob_valid = b.obstacle_valid > 0.5                                   # (M, Ko)
    r_o = b.obstacle_radius + safety.robot_radius + safety.obstacle_margin
    rho_o = r_o + safety.obstacle_activation
    d_pos = np.hypot(b.obstacle_rel[..., 0], b.obstacle_rel[..., 1])
    ds, rs, rhos, vs = [d_pos], [r_o], [rho_o], [ob_valid]
    if lookahead > 0:
        # The look-ahead point is (ℓ, 0) in the body frame, where the obstacle centres are given.
        ds.append(np.hypot(b.obstacle_rel[..., 0] - lookahead, b.obstacle_rel[..., 1]))
        rs.append(r_o + lookahead)
        rhos.append(rho_o + lookahead)
        vs.append(ob_valid)
    rb_valid = b.robot_valid > 0.5
    ds.append(np.hypot(b.robot_rel[..., 0], b.robot_rel[..., 1]))
    rs.append(np.full(rb_valid.shape, safety.robot_constraint_radius))
    rhos.append(np.full(rb_valid.shape, safety.robot_activation_radius))
    vs.append(rb_valid)
    return (np.concatenate(ds, axis=1), np.concatenate(rs, axis=1), np.concatenate(rhos, axis=1),
            np.concatenate(vs, axis=1))


class ShapedReward:
    """The reward hook of :class:`baselines.sb3_vec_env.ParallelVecEnv`: ``scale · (reward − Φ(obs))``.

    Args:
        layout: ``env.model.observation``.
        safety: ``env.scenario.safety`` (constraint and activation radii).
        shaping: the :class:`Shaping` settings.
    """

    def __init__(self, layout, safety, shaping: Shaping = Shaping()) -> None:
        self.layout = layout
        self.safety = safety
        self.shaping = shaping

    @classmethod
    def from_env(cls, env, shaping: Shaping = Shaping()) -> "ShapedReward":
        return cls(env.model.observation, env.scenario.safety, shaping)

    def penalty(self, obs: np.ndarray) -> np.ndarray:
        """Φ_i for observations (M, D) -> (M,) [cost units, unscaled]."""
        sh = self.shaping
        obs = np.atleast_2d(obs)
        if sh.kind == "none":
            return np.zeros(len(obs))
        d, r, rho, valid = constraint_distances(obs, self.layout, self.safety, sh.lookahead)
        if sh.kind == "ipf":
            return ipf_penalty(d, r, valid, sh.kappa, sh.ipf_margin)
        return apf_penalty(d, r, rho, valid, sh.kappa, sh.apf_min_gap)

    def __call__(self, rewards: np.ndarray, observations: np.ndarray, infos: list | None = None) -> np.ndarray:
        """Shaped, scaled rewards (A,) from env rewards (A,) and the observations (A, D) the step reached."""
        return self.shaping.reward_scale * (np.asarray(rewards, float) - self.penalty(observations))
