"""Obstacle and inter-robot constraints with one sign convention: ``h <= 0`` is safe.

Each constraint is ``h = r^2 - ||pi - c||^2`` (spec §3.1): squared constraint radius minus the squared
distance of a point pi attached to the robot from a centre c. For obstacles the point is the robot
position or its look-ahead point ``p + l (cos theta, sin theta)``; for robot pairs it is the position and
the centre is the other robot. Values and gradients are vectorised over robots and constraints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["ConstraintSet", "apf_penalty", "ipf_penalty", "nearest_robot_distances"]

# Below this many robots a dense distance matrix beats building a KD-tree (the one value, used package-wide).
_DENSE_MAX = 64
# Cap on the entries of one dense (T, M, M) block, to bound memory for long episodes.
_BLOCK_ENTRIES = 2_000_000


def nearest_robot_distances(p: np.ndarray) -> np.ndarray:
    """Centre distance from each robot to its nearest other robot: the one home of this quantity.

    Args:
        p: (M, 2) positions, or (T, M, 2) over time.

    Returns:
        (M,) or (T, M) [m] (inf when M = 1). Dense (T, M, M) blocks, chunked over time, for M <= 64; one
        KD-tree per step above that.
    """
    p = np.asarray(p, float)
    if p.ndim == 2:
        return nearest_robot_distances(p[None])[0]
    t, m = p.shape[:2]
    out = np.full((t, m), np.inf)
    if m < 2:
        return out
    if m <= _DENSE_MAX:
        chunk = max(1, _BLOCK_ENTRIES // (m * m))
        eye = np.eye(m, dtype=bool)
        for a in range(0, t, chunk):  # time chunks only bound memory; each chunk is one vector op
            blk = p[a:a + chunk]
            diff = blk[:, :, None, :] - blk[:, None, :, :]
            d2 = np.sum(diff * diff, axis=-1)
            d2[:, eye] = np.inf
            out[a:a + chunk] = np.sqrt(d2.min(axis=-1))
        return out
    for k in range(t):  # large formations: O(M log M) per step instead of O(M^2)
        dist, _ = cKDTree(p[k]).query(p[k], k=2)
        out[k] = dist[:, 1]
    return out


@dataclass(frozen=True, eq=False)
class ConstraintSet:
    """The constraints of a scenario, as published to controllers.

    Attributes:
        obstacle_centers: (K, 2) [m].
        obstacle_radii: (K,) physical radii [m].
        robot_radius: physical robot radius [m].
        obstacle_constraint_radii: (K,) r_o = radius + robot_radius + margin [m] (violation: closer).
        obstacle_activation_radii: (K,) rho_o [m]: a barrier is inactive beyond.
        robot_constraint_radius: r_c [m].
        robot_activation_radius: rho_c [m].
        sensing_radius: robots closer than this form the collision set C_i [m].
    """

    obstacle_centers: np.ndarray
    obstacle_radii: np.ndarray
    robot_radius: float
    obstacle_constraint_radii: np.ndarray
    obstacle_activation_radii: np.ndarray
    robot_constraint_radius: float
    robot_activation_radius: float
    sensing_radius: float

    def __post_init__(self) -> None:
        for name in ("obstacle_centers", "obstacle_radii", "obstacle_constraint_radii",
                     "obstacle_activation_radii"):
            arr = np.array(getattr(self, name), dtype=float)
            if name == "obstacle_centers":
                arr = arr.reshape(-1, 2)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def num_obstacles(self) -> int:
        return len(self.obstacle_radii)

    # ---------------------------------------------------------------- obstacles
    @staticmethod
    def lookahead_points(q: np.ndarray, lookahead: float) -> np.ndarray:
        """pi = p + l (cos theta, sin theta), shape (M, 2)."""
        if lookahead == 0.0:
            return q[:, :2]
        return q[:, :2] + lookahead * np.stack((np.cos(q[:, 2]), np.sin(q[:, 2])), -1)

    def obstacle_constraints(self, q: np.ndarray, lookahead: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Obstacle constraints of every robot.

        Args:
            q: (M, 4) poses.
            lookahead: l >= 0; the constraint radius grows by l for the look-ahead point (spec §3.1).

        Returns:
            h (M, K) = (r_o + l)^2 - ||pi - o||^2 and dh/dq (M, K, 4).
        """
        pts = self.lookahead_points(q, lookahead)
        diff = pts[:, None, :] - self.obstacle_centers[None, :, :]         # (M, K, 2)
        r = self.obstacle_constraint_radii + lookahead
        h = r[None, :] ** 2 - np.einsum("mkc,mkc->mk", diff, diff)
        grad = np.zeros(h.shape + (4,))
        grad[..., :2] = -2.0 * diff
        if lookahead != 0.0:
            dpt = lookahead * np.stack((-np.sin(q[:, 2]), np.cos(q[:, 2])), -1)   # d pi / d theta
            grad[..., 2] = -2.0 * np.einsum("mkc,mc->mk", diff, dpt)
        return h, grad

    def obstacle_distances(self, p: np.ndarray) -> np.ndarray:
        """Centre distances ||p_i - o_k||, shape (M, K)."""
        diff = p[:, None, :] - self.obstacle_centers[None, :, :]
        return np.sqrt(np.einsum("mkc,mkc->mk", diff, diff))

    # ---------------------------------------------------------------- robots
    def collision_pairs(self, p: np.ndarray, radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Ordered pairs (i, j), i != j, with ||p_i - p_j|| < radius (default: the sensing radius).

        The collision set of robot i is ``j[i_idx == i]``. O(M log M) for large M (KD-tree).

        Returns:
            i_idx (P,), j_idx (P,) sorted by i then j.
        """
        r = self.sensing_radius if radius is None else radius
        m = p.shape[0]
        if m < 2:
            empty = np.zeros(0, dtype=int)
            return empty, empty
        if m <= _DENSE_MAX:
            d2 = np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=-1)
            np.fill_diagonal(d2, np.inf)
            ii, jj = np.nonzero(d2 < r * r)
            return ii, jj
        pairs = cKDTree(p).query_pairs(r, output_type="ndarray")
        if len(pairs) == 0:
            empty = np.zeros(0, dtype=int)
            return empty, empty
        ii = np.concatenate((pairs[:, 0], pairs[:, 1]))
        jj = np.concatenate((pairs[:, 1], pairs[:, 0]))
        order = np.lexsort((jj, ii))
        return ii[order], jj[order]

    def robot_constraints(self, p_i: np.ndarray, p_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inter-robot constraints for pairs: h (P,) = r_c^2 - ||p_i - p_j||^2 and dh/dp_i (P, 2).

        ``p_j`` is a parameter (the other robot's sensed or predicted position): it is not differentiated.
        """
        diff = p_i - p_j
        return self.robot_constraint_radius ** 2 - np.sum(diff * diff, axis=-1), -2.0 * diff

    def nearest_robot_distance(self, p: np.ndarray) -> np.ndarray:
        """Distance from each robot to its nearest other robot (inf when alone), shape (M,)."""
        return nearest_robot_distances(p)


def ipf_penalty(d: np.ndarray, r: np.ndarray, valid: np.ndarray, kappa: float, margin: float = 0.3
                ) -> np.ndarray:
    """IPF ``κ Σ_t 1[d_t < r_t + margin]`` over valid constraints; arrays (M, T) -> (M,) (spec §5.3).

    The one home of the shaped penalties: the PPO reward (:mod:`baselines.shaping`, from observations) and
    the shaped-cost actor-critic (:func:`sldmpc_agents.barrier.shaped_penalty`, from states) both call it.
    """
    return kappa * np.sum(valid & (d < r + margin), axis=-1).astype(float)


def apf_penalty(d: np.ndarray, r: np.ndarray, rho: np.ndarray, valid: np.ndarray, kappa: float,
                min_gap: float = 0.05) -> np.ndarray:
    """APF ``½ κ Σ_t (1/(d_t − r_t) − 1/(ρ_t − r_t))²`` over valid constraints with ``d_t < ρ_t``.

    The gap ``d_t − r_t`` is floored at ``min_gap`` so the penalty stays finite inside the constraint.
    Arrays (M, T) -> (M,).
    """
    gap = np.maximum(d - r, min_gap)
    term = 0.5 * kappa * (1.0 / gap - 1.0 / (rho - r)) ** 2
    return np.sum(np.where(valid & (d < rho), term, 0.0), axis=-1)
