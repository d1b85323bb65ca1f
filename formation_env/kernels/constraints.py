"""Kernels of the safety geometry: robot-robot and robot-obstacle distances, violations, nearest neighbours.

Positions ``p`` are (M, 2) float64 [m]. Robots within a radius are found through a grid of square cells as
wide as the radius: a counting sort by cell when the team is compact (O(M) per step), a sort of the cell keys
and binary searches when it is spread out (O(M log M)); nearest first, ties by ascending index.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import kernel

_MAX_KEYS = 4.0e18      # largest cell-key range of the grid (int64); a wider spread is searched pair by pair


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
def _cells(keys: np.ndarray, m: int, n_keys: int) -> tuple[np.ndarray, np.ndarray]:
    """Robots ordered by cell key, and where each key's run starts.

    Few cells (a compact formation): a counting sort, ``start`` (n_keys + 1,) indexed by key. Many cells (a
    spread-out team): a sort of the keys, ``start`` empty (the runs are then found by binary search).
    """
    if n_keys <= 4 * m + 1024:
        start = np.zeros(n_keys + 1, np.int64)
        for i in range(m):
            start[keys[i] + 1] += 1
        for c in range(n_keys):
            start[c + 1] += start[c]
        fill = start[:-1].copy()
        order = np.empty(m, np.int64)
        for i in range(m):
            order[fill[keys[i]]] = i
            fill[keys[i]] += 1
        return order, start
    order = np.argsort(keys, kind="mergesort")
    return order, np.zeros(0, np.int64)


@kernel(inline="always")
def _lower_bound(keys: np.ndarray, order: np.ndarray, v: int) -> int:
    """The first position t in ``order`` (robots sorted by key) with ``keys[order[t]] >= v``."""
    lo, hi = 0, order.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[order[mid]] < v:
            lo = mid + 1
        else:
            hi = mid
    return lo


@kernel(inline="always")
def _cell_range(start: np.ndarray, keys: np.ndarray, order: np.ndarray, k0: int, k1: int) -> tuple[int, int]:
    """Positions in ``order`` of the robots with cell keys in [k0, k1) (keys outside the grid hold nobody)."""
    if start.shape[0]:
        n = start.shape[0] - 1
        k0, k1 = max(k0, 0), min(k1, n)
        if k0 >= k1:
            return 0, 0
        return start[k0], start[k1]
    return _lower_bound(keys, order, k0), _lower_bound(keys, order, k1)


@kernel(inline="always")
def _ring_search(p: np.ndarray, i: int, cx: int, cy: int, rows: int, start: np.ndarray, order: np.ndarray,
                 radius: float, best: float) -> float:
    """Squared distance from robot i to its nearest robot, scanning rings of cells R = 2, 3, ... around its
    cell (cx, cy) of the counted grid until no robot farther out can be nearer: every robot in ring R is more
    than (R - 1) radius away. ``best``: the minimum over the 3 x 3 cells already searched."""
    n_cols = (start.shape[0] - 1) // rows
    r = 2
    while best > ((r - 1) * radius) ** 2 and r <= max(n_cols, rows):
        for a in range(cx - r, cx + r + 1):
            if a < 0 or a >= n_cols:
                continue
            edge = a == cx - r or a == cx + r
            # the ring's first and last columns in full, in between its top and bottom cells only
            step = 1 if edge else 2 * r
            for b in range(cy - r, cy + r + 1, step):
                if b < 0 or b >= rows:
                    continue
                key = a * rows + b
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
    nx, ny = (x1 - x0) / radius + 3.0, (y1 - y0) / radius + 3.0
    # few robots (or a spread too wide for int64 cell keys, or non-finite positions): every pair, as one cell
    grid = nx * ny < _MAX_KEYS and m > 16
    rows = np.int64(ny) if grid else np.int64(1)
    cx = np.zeros(m, np.int64)
    cy = np.zeros(m, np.int64)
    keys = np.zeros(m, np.int64)
    if grid:
        for i in range(m):
            cx[i] = np.int64(math.floor((p[i, 0] - x0) / radius))
            cy[i] = np.int64(math.floor((p[i, 1] - y0) / radius))
            keys[i] = cx[i] * rows + cy[i]
        order, start = _cells(keys, m, np.int64(nx) * rows)
        d_lo, d_hi = -1, 2
    else:                                   # one cell holding everybody
        order, start = np.arange(m), np.array([0, m])
        d_lo, d_hi = 0, 1
    for i in range(m):
        d2_i = np.inf
        nv_i = 0
        for ddx in range(d_lo, d_hi):
            base = (cx[i] + ddx) * rows + cy[i]
            lo, hi = _cell_range(start, keys, order, base - 1, base + 2)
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
    if grid:
        # robots with nobody within the radius: their nearest robot may lie beyond the 3 x 3 cells
        for i in range(m):
            if not d2_min[i] < r2:
                if start.shape[0]:
                    d2_min[i] = _ring_search(p, i, cx[i], cy[i], rows, start, order, radius, d2_min[i])
                else:                       # a spread-out team (sorted keys): every robot
                    for j in range(m):
                        if j != i:
                            dx = p[j, 0] - p[i, 0]
                            dy = p[j, 1] - p[i, 1]
                            d2_min[i] = min(d2_min[i], dx * dx + dy * dy)
    d_min = np.sqrt(d2_min)
    return d_min, n_viol, best_j, best_d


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
