"""Kernels of the safety geometry: robot-robot and robot-obstacle distances, violations, nearest neighbours.

Positions ``p`` are (M, 2) float64 [m]. Robots within a radius are found through a grid of square cells at
least as wide as the radius (a counting sort by cell, O(M) per step for a formation); nearest first, ties by
ascending index.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import kernel

@kernel(inline="always")
def _insert(best_d: np.ndarray, best_j: np.ndarray, i: int, d: float, j: int) -> None:
    """Insert candidate (d, j) into row i of the sorted top-k buffers (ascending d, then j; j = -1: empty)."""
    k = best_d.shape[1]
    if k == 0:
        return
    last = k - 1
    if best_j[i, last] >= 0 and (d > best_d[i, last] or (d == best_d[i, last] and j > best_j[i, last])):
        return
    t = last
    while t > 0 and (best_j[i, t - 1] < 0 or d < best_d[i, t - 1] or (d == best_d[i, t - 1] and j < best_j[i, t - 1])):
        best_d[i, t] = best_d[i, t - 1]
        best_j[i, t] = best_j[i, t - 1]
        t -= 1
    best_d[i, t] = d
    best_j[i, t] = j


@kernel
def _cells(cx: np.ndarray, cy: np.ndarray, n_cols: int, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Robots ordered by cell (counting sort) and where each cell's run starts.

    Args:
        cx, cy: (M,) int64 column and row of each robot's cell. n_cols, n_rows: the grid's size.

    Returns:
        order (M,) int64 robot indices by cell key ``cx * n_rows + cy`` (ascending index within a cell), start
        (n_cols n_rows + 1,) int64: cell key c holds ``order[start[c]:start[c + 1]]``.
    """
    m = cx.shape[0]
    start = np.zeros(n_cols * n_rows + 1, np.int64)
    for i in range(m):
        start[cx[i] * n_rows + cy[i] + 1] += 1
    for c in range(n_cols * n_rows):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(m, np.int64)
    for i in range(m):
        key = cx[i] * n_rows + cy[i]
        order[fill[key]] = i
        fill[key] += 1
    return order, start


@kernel
def _ring_search(p: np.ndarray, i: int, cx: int, cy: int, n_cols: int, n_rows: int, start: np.ndarray,
                 order: np.ndarray, cell: float, best: float) -> float:
    """Squared distance from robot i to its nearest robot, scanning rings of cells R = 2, 3, ... around its
    cell (cx, cy) until no robot farther out can be nearer: every robot in ring R is more than (R - 1) cell
    widths away. ``best``: the minimum over the 3 x 3 cells already searched."""
    r = 2
    while best > ((r - 1) * cell) ** 2 and r <= max(n_cols, n_rows):
        for a in range(max(cx - r, 0), min(cx + r, n_cols - 1) + 1):
            # the ring's first and last columns in full, in between its top and bottom cells only
            step = 1 if a == cx - r or a == cx + r else 2 * r
            for b in range(cy - r, cy + r + 1, step):
                if b < 0 or b >= n_rows:
                    continue
                key = a * n_rows + b
                for t in range(start[key], start[key + 1]):
                    j = order[t]
                    dx = p[j, 0] - p[i, 0]
                    dy = p[j, 1] - p[i, 1]
                    best = min(best, dx * dx + dy * dy)
        r += 1
    return best


@kernel
def robot_neighbors(p: np.ndarray, radius: float, constraint_radius: float, k: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest-robot distance, constraint violations and the k nearest robots within ``radius`` of each robot.

    Robots are sorted into square cells at least ``radius`` wide (wider when the team is spread out, so that
    there are at most 4 M + 1024 cells), so a robot's neighbours within the radius lie in its 3 x 3 cells.

    Args:
        p: (M, 2) float64 positions [m]. radius: sensing radius r_s [m] (> 0).
        constraint_radius: r_c [m], < ``radius``: robots closer than it violate the pair constraint.
        k: how many nearest robots to return (>= 0).

    Returns:
        d_min (M,) float64 distance to the nearest other robot [m] (inf when alone), n_viol (M,) int64 robots
        closer than r_c, nearest (M, k) int64 indices of the nearest robots within ``radius`` (nearest first,
        ties by index; -1 where fewer), nearest_d2 (M, k) float64 their squared distances [m^2].
    """
    m = p.shape[0]
    r2, rc2 = radius * radius, constraint_radius * constraint_radius
    d2_min = np.full(m, np.inf)
    n_viol = np.zeros(m, np.int64)
    best_d = np.full((m, k), np.inf)
    best_j = np.full((m, k), -1, np.int64)
    if m < 2:
        return d2_min, n_viol, best_j, best_d
    x0, x1, y0, y1 = np.inf, -np.inf, np.inf, -np.inf
    for i in range(m):
        x0, x1 = min(x0, p[i, 0]), max(x1, p[i, 0])
        y0, y1 = min(y0, p[i, 1]), max(y1, p[i, 1])
    cell = radius
    grid = m > 16 and math.isfinite(x1 - x0) and math.isfinite(y1 - y0)
    if grid:
        while (math.floor((x1 - x0) / cell) + 1.0) * (math.floor((y1 - y0) / cell) + 1.0) > 4.0 * m + 1024.0:
            cell *= 2.0
    # few robots (or non-finite positions): every pair, as one cell holding everybody
    n_cols = np.int64(math.floor((x1 - x0) / cell)) + 1 if grid else np.int64(1)
    n_rows = np.int64(math.floor((y1 - y0) / cell)) + 1 if grid else np.int64(1)
    cx = np.zeros(m, np.int64)
    cy = np.zeros(m, np.int64)
    if grid:
        for i in range(m):
            cx[i] = min(np.int64(math.floor((p[i, 0] - x0) / cell)), n_cols - 1)
            cy[i] = min(np.int64(math.floor((p[i, 1] - y0) / cell)), n_rows - 1)
    order, start = _cells(cx, cy, n_cols, n_rows)
    for i in range(m):
        d2_i = np.inf
        nv_i = 0
        for a in range(max(cx[i] - 1, 0), min(cx[i] + 1, n_cols - 1) + 1):
            lo = start[a * n_rows + max(cy[i] - 1, 0)]
            hi = start[a * n_rows + min(cy[i] + 1, n_rows - 1) + 1]
            for t in range(lo, hi):
                j = order[t]
                if j == i:
                    continue
                dx = p[j, 0] - p[i, 0]
                dy = p[j, 1] - p[i, 1]
                d2 = dx * dx + dy * dy
                d2_i = min(d2_i, d2)
                if d2 < r2:
                    if d2 < rc2:
                        nv_i += 1
                    if k:
                        _insert(best_d, best_j, i, d2, j)
        d2_min[i] = d2_i
        n_viol[i] = nv_i
    for i in range(m):
        if not d2_min[i] < r2:
            # nobody within the radius: the nearest robot may lie beyond the 3 x 3 cells
            d2_min[i] = _ring_search(p, i, cx[i], cy[i], n_cols, n_rows, start, order, cell, d2_min[i])
    return np.sqrt(d2_min), n_viol, best_j, best_d


@kernel
def obstacle_safety(p: np.ndarray, centers: np.ndarray, radii: np.ndarray, robot_radius: float,
                    constraint_radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clearance to the nearest obstacle and the number of violated obstacle constraints of each robot.

    Args:
        p: (M, 2) float64 positions [m]. centers: (K, 2) float64, K >= 1. radii: (K,) float64 physical radii [m].
        robot_radius: [m]. constraint_radii: (K,) float64 r_o [m] (violation: centre distance below it).

    Returns:
        clearance (M,) float64 min_k ||p - o_k|| - radius_k - robot_radius [m] (< 0: contact), n_viol (M,) int64.
    """
    m, kn = p.shape[0], centers.shape[0]
    clear = np.full(m, np.inf)
    n_viol = np.zeros(m, np.int64)
    for i in range(m):
        for k in range(kn):
            rx = centers[k, 0] - p[i, 0]
            ry = centers[k, 1] - p[i, 1]
            d = math.sqrt(rx * rx + ry * ry)
            clear[i] = min(clear[i], d - radii[k] - robot_radius)
            if d < constraint_radii[k]:
                n_viol[i] += 1
    return clear, n_viol


@kernel
def nearest_obstacles(p: np.ndarray, centers: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest obstacle centres of each robot: indices (M, k) int64 (-1 where fewer than k obstacles;
    nearest first, ties by index) and centre distances (M, k) float64 [m] (``hypot``)."""
    m, kn = p.shape[0], centers.shape[0]
    best_d = np.full((m, k), np.inf)
    best_j = np.full((m, k), -1, np.int64)
    for i in range(m):
        for o in range(kn):
            _insert(best_d, best_j, i, math.hypot(centers[o, 0] - p[i, 0], centers[o, 1] - p[i, 1]), o)
    return best_j, best_d
