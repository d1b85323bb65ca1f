"""Random obstacle placement on the formation's lanes, for training on varied scenarios (spec §4.9).

The one home of lane-obstacle randomisation; both draws put each obstacle on the path some robot's slot
will follow, so it is met whatever the reference:

* :func:`random_lane_obstacles` (SL-DMPC offline training, ``sldmpc reproduce``): 1-2 new obstacles of a
  given radius on a random robot's slot at a random time, with lateral jitter; from the published model.
* :func:`lane_obstacles` (PPO training): the scenario's own obstacles (count and radii kept) moved to random
  lane points, kept apart; from the scenario.
"""

from __future__ import annotations

import math

import numpy as np

from .scenario import Obstacle, Scenario

__all__ = ["lane_obstacles", "random_lane_obstacles"]


def random_lane_obstacles(model, rng: np.random.Generator, count: tuple[int, int] = (1, 2),
                          radius: float = 0.25, ahead: tuple[float, float] = (0.25, 0.75)) -> list[tuple]:
    """Obstacles on random formation lanes along the leader's plan (spec §4.9 randomisation).

    Each obstacle sits on the slot of a random robot at a random time in the fraction ``ahead`` of the episode,
    with a small lateral jitter, so it is on somebody's path whatever the reference and formation.
    """
    n = int(rng.integers(count[0], count[1] + 1))
    out = []
    ks = model.num_steps
    for _ in range(n):
        k = int(rng.uniform(*ahead) * ks)
        qr = model.reference(k)
        i = int(rng.integers(model.num_robots))
        d = model.offsets[i] + (0.0, rng.uniform(-0.2, 0.2))
        c, s = np.cos(qr[2]), np.sin(qr[2])
        out.append((qr[0] + c * d[0] - s * d[1], qr[1] + s * d[0] + c * d[1], radius))
    return out


def lane_obstacles(scenario: Scenario, rng: np.random.Generator, *, min_ahead: float = 4.0,
                   end_margin: float = 3.0, min_separation: float = 3.0) -> tuple[Obstacle, ...]:
    """The scenario's obstacles (same count and radii) moved to random points on the formation lanes.

    A lane is the path of a slot column: ``p_r(k) + R(θ_r(k)) (0, d_y)`` for a lateral offset d_y of the
    formation. Each obstacle sits on a random lane at a random plan step k whose leader position is at
    least ``min_ahead`` m of path ahead of the start (so random starts are not rejected) and which the
    leader reaches ``end_margin`` s before the episode ends (so it is met). Obstacles are redrawn (up to
    100 times) to keep ``min_separation`` m between centres.

    Returns:
        The new obstacles (empty if the scenario has none).
    """
    if not scenario.obstacles:
        return ()
    q_ref, _ = scenario.reference.plan(scenario.dt, scenario.num_steps)
    step_len = np.hypot(*np.diff(q_ref[:, :2], axis=0).T)
    path = np.concatenate(([0.0], np.cumsum(step_len)))
    k_lo = int(np.searchsorted(path, min_ahead))
    k_hi = scenario.num_steps - int(round(end_margin / scenario.dt))
    k_lo = min(k_lo, scenario.num_steps)
    k_hi = min(max(k_hi, k_lo), scenario.num_steps)
    lanes = np.unique(np.asarray(scenario.formation.offsets, float)[:, 1])
    placed: list[np.ndarray] = []
    out = []
    for ob in scenario.obstacles:
        for _ in range(100):
            k = int(rng.integers(k_lo, k_hi + 1))
            y = float(rng.choice(lanes))
            th = q_ref[k, 2]
            centre = q_ref[k, :2] + y * np.array([-math.sin(th), math.cos(th)])
            if all(np.hypot(*(centre - p)) >= min_separation for p in placed):
                break
        placed.append(centre)
        out.append(Obstacle(center=(float(centre[0]), float(centre[1])), radius=ob.radius))
    return tuple(out)
