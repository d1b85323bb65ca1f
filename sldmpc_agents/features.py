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

__all__ = ["NUM_FEATURES", "relative_features", "relative_terms"]

NUM_FEATURES = 10
"""F: 5 obstacle terms then 5 robot terms."""


def relative_terms(diff: np.ndarray, w: np.ndarray, radius, span: float, mask: np.ndarray | None,
                   cos: np.ndarray, sin: np.ndarray) -> np.ndarray | None:
    """Σ_t a·[1, b_x, b_y, b_x b_y, b_x²] (M, 5) of one kind of constraint, or None when none is in range.

    Args:
        diff: (M, T, 2) world-frame vectors from the centres to the robot (p − c).
        w: (M, T) their squared lengths.
        radius: constraint radius (scalar or (T,)). span: the feature range beyond it [m].
        mask: (M, T) validity of padded slots, or None.
        cos, sin: (M,) the robots' headings.
    """
    reach = (np.asarray(radius) + span) ** 2
    if not (w < reach).any():
        return None
    dist = np.sqrt(w)
    t = np.clip((dist - radius) / span, 0.0, 1.0)
    a = (1.0 - t) ** 2
    if mask is not None:
        a = a * mask
    inv = -a / np.maximum(dist, 1e-9)                          # towards the centre, scaled by a
    wx, wy = diff[..., 0] * inv, diff[..., 1] * inv
    c, s = cos[:, None], sin[:, None]
    bx = c * wx + s * wy                                       # a·b in the body frame
    by = c * wy - s * wx
    safe = np.where(a > 0, a, 1.0)
    out = np.empty((diff.shape[0], 5))
    out[:, 0] = a.sum(axis=1)
    out[:, 1] = bx.sum(axis=1)
    out[:, 2] = by.sum(axis=1)
    out[:, 3] = (bx * by / safe).sum(axis=1)
    out[:, 4] = (bx * bx / safe).sum(axis=1)
    return out


def relative_features(q: np.ndarray, obstacle_centers: np.ndarray, obstacle_radii: np.ndarray,
                      partners: np.ndarray, partner_mask: np.ndarray, obstacle_range: float,
                      robot_radius: float, robot_range: float) -> np.ndarray:
    """φ (M, F) for robots at poses q (M, 4) (see the module docstring), from scratch.

    Args:
        obstacle_centers, obstacle_radii: (K, 2), (K,) the obstacles and their constraint radii r_o.
        partners, partner_mask: (M, C, 2) received positions of the collision set and (M, C) validity.
        obstacle_range, robot_range: how far beyond the constraint radius a feature starts [m].
        robot_radius: the inter-robot constraint radius r_c.
    """
    m = q.shape[0]
    c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
    out = np.zeros((m, NUM_FEATURES))
    for col, centers, radius, span, mask in ((0, obstacle_centers[None], obstacle_radii, obstacle_range, None),
                                              (5, partners, robot_radius, robot_range, partner_mask)):
        if centers.shape[1] == 0:
            continue
        diff = q[:, None, :2] - centers
        part = relative_terms(diff, (diff * diff).sum(-1), radius, span, mask, c, s)
        if part is not None:
            out[:, col:col + 5] = part
    return out
