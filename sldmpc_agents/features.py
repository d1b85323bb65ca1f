"""Obstacle- and neighbour-relative actor features: what makes a learned avoidance transfer to the next encounter.

The paper's actor features are functions of the formation errors x_Ni only, so a correction learned while
passing one obstacle is a correction for that *error*, wherever the obstacle is; it does not transfer. These
features describe the robot's surroundings in its own body frame, the way its sensors see them: for every
obstacle (and every robot of its collision set) at centre distance d, with body-frame unit direction
(b_x, b_y) towards it and clearance ratio t = (d − r) / range beyond the constraint radius r,

    a = (1 − clip(t, 0, 1))²                    (0 beyond ``range``, 1 at the constraint)
    φ = Σ a · [1, b_x, b_y, b_x b_y, b_x²]

summed per kind (obstacles, robots): F = 10 features, zero when nothing is near, so the initial policy u⁰ is
unchanged and the formation behaviour away from obstacles is untouched. They enter the actor linearly,
``u = sat(W_aᵀ σ_a + L̂ ∇B + W_oᵀ φ)``, with W_o learned like the other actor weights. The barrier evaluation
computes them from the distances it already has (:func:`sldmpc_agents.barrier.evaluate_barrier`).
"""

from __future__ import annotations

import numpy as np

from .kernels.barrier import NUM_FEATURES

__all__ = ["NUM_FEATURES", "relative_features"]


def relative_features(q: np.ndarray, obstacle_centers: np.ndarray, obstacle_radii: np.ndarray,
                      partners: np.ndarray, partner_mask: np.ndarray, obstacle_range: float,
                      robot_radius: float, robot_range: float) -> np.ndarray:
    """φ (M, F) for robots at poses q (M, 4) (see the module docstring), from scratch (the compiled barrier
    kernel computes them with the barrier's distances; this is its face for given data).

    Args:
        obstacle_centers, obstacle_radii: (K, 2), (K,) the obstacles and their constraint radii r_o.
        partners, partner_mask: (M, C, 2) received positions of the collision set and (M, C) validity.
        obstacle_range, robot_range: how far beyond the constraint radius a feature starts [m].
        robot_radius: the inter-robot constraint radius r_c.
    """
    from .barrier import received_rows, stage_buffers
    from .kernels.barrier import stage_barrier

    q = np.ascontiguousarray(q, dtype=float)
    m = q.shape[0]
    rows, index = received_rows(q, np.asarray(partners, dtype=float), partner_mask)
    out = stage_buffers(m, index.shape[1])
    radii = np.ascontiguousarray(obstacle_radii, dtype=float).reshape(-1)
    # activation radii do not enter the features: any value beyond the constraint radius
    stage_barrier(rows, np.zeros((m, 4)), np.ones(m), index, np.ascontiguousarray(obstacle_centers, dtype=float)
                  .reshape(-1, 2), radii, radii + 1.0, np.zeros_like(radii), float(robot_radius), float(robot_radius) + 1.0, 0.0, 0.05,
                  True, float(obstacle_range), float(robot_range), 0.0, 0.0, True, *out)
    return out[-1]
