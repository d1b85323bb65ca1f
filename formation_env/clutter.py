"""Cluttered obstacle layouts for the ``clutter`` scenario family (issue 26): walls, gates, pockets, fields.

Every layout is built in the path frame of a straight reference from (0, 0) heading +x, so ``x`` is the arc
length along the path and ``y`` the lateral offset to its left [m]. Obstacles are discs ``(x, y, r)``.

Passability uses the constraint radii of :class:`~formation_env.scenario.Safety`: a robot's centre must stay
``r_k + robot_radius + obstacle_margin`` from obstacle k's centre, so the free gap between two discs (surface to
surface) must exceed ``2 (robot_radius + obstacle_margin)`` (0.5 m with the defaults) for one robot, and
``robot_constraint_radius + 2 (robot_radius + obstacle_margin)`` (1.0 m) for two side by side.

Kinds (each built around an arc length ``s``; ``lanes`` are the lateral positions of the formation's columns):

==========  ==================================================================================================
``wall``    1.6-4.4 m of discs (r 0.25-0.6 m) across one or two lanes, every gap impassable (< 0.45 m), plus
            0-2 stragglers (r 0.25-0.35 m) 1.5-6 m behind it: robots pass around the wall's ends. The issue's
            ``wall6`` reproducer is one such wall.
``gate``    a wall across the whole corridor (past the formation's edges by 6-9 m) of discs r 0.25-0.5 m with
            impassable gaps but one gate 0.7-0.9 m wide inside the formation's width: one robot passes with
            0.1-0.2 m to spare, two side by side do not.
``pocket``  a U of discs (r 0.25-0.4 m, impassable gaps) open towards the team, inner width 1.0-2.0 m, depth
            1.0-2.0 m, on a lane: the robot of that lane must leave the lane to pass.
``field``   5-9 m deep band across the formation (1.5 m beyond its edges) of randomly placed discs (r
            0.2-0.4 m, 0.15-0.3 per m², surface gaps >= 0.2 m, some passable, some not).
==========  ==================================================================================================

:func:`solvable` checks on a grid that the free space (robot centres clear of every constraint disc by a pad)
connects the side before the obstacles to the side after them within a corridor of ``CORRIDOR_M`` beyond the
formation's edges; the family redraws a layout that fails.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .scenario import Safety

__all__ = ["KINDS", "Layout", "build", "gap_clearance", "solvable", "ONE_ROBOT_GAP_M", "TWO_ROBOT_GAP_M"]

KINDS = ("wall", "gate", "pocket", "field")
_SAFETY = Safety()
_BODY = _SAFETY.robot_radius + _SAFETY.obstacle_margin
ONE_ROBOT_GAP_M = 2 * _BODY
"""Smallest surface-to-surface gap one robot passes without entering an obstacle constraint [m] (0.5)."""
TWO_ROBOT_GAP_M = _SAFETY.robot_constraint_radius + 2 * _BODY
"""Smallest gap two robots pass side by side, r_c apart, each clear of its constraint disc [m] (1.0)."""
BLOCKED_GAP_M = 0.45
"""Largest gap drawn between neighbouring discs of a wall, gate or pocket (< ONE_ROBOT_GAP_M: impassable)."""
GATE_GAP_M = (0.7, 0.9)
"""Range of a gate's width [m]: above ONE_ROBOT_GAP_M + 2 PAD_M, below TWO_ROBOT_GAP_M."""
PAD_M = 0.05
"""Clearance beyond the constraint discs that the solvability check asks of a corridor, on each side [m]."""
CORRIDOR_M = 5.0
"""How far beyond the formation's outer lanes the solvability check lets a robot detour [m]."""
GRID_M = 0.05
"""Cell size of the solvability check [m]."""


class Layout(NamedTuple):
    """A drawn layout: obstacles, what was drawn, and where it ends."""

    obstacles: list[tuple[float, float, float]]
    """Discs (x, y, r) in the path frame [m]."""
    kinds: list[str]
    """The kind of each feature, in path order."""
    end: float
    """Arc length of the last obstacle's far edge [m]."""
    gates: list[tuple[float, float, float]]
    """Each gate as (x, y_centre, width) [m]: where a single file must pass."""


def _chain(points: np.ndarray, rng: np.random.Generator, r_range: tuple[float, float],
           gap_range: tuple[float, float] = (-0.15, 0.4), r_first: float | None = None
           ) -> list[tuple[float, float, float]]:
    """Discs along a polyline (P, 2), the first centred on its first point (radius ``r_first`` if given),
    consecutive surfaces ``gap_range`` apart along it (a chord is never longer than its arc, so the gap in the
    plane is no larger)."""
    seg = np.diff(points, axis=0)
    cum = np.concatenate(([0.0], np.cumsum(np.hypot(*seg.T))))
    out, t, r_prev = [], 0.0, None
    while True:
        r = float(rng.uniform(*r_range)) if r_first is None or out else r_first
        t = 0.0 if r_prev is None else t + r_prev + float(rng.uniform(*gap_range)) + r
        if t > cum[-1] + r and out:
            break
        tt = min(t, cum[-1])
        k = min(int(np.searchsorted(cum, tt, side="right")) - 1, len(seg) - 1)
        p = points[k] + (tt - cum[k]) / max(cum[k + 1] - cum[k], 1e-12) * seg[k]
        out.append((float(p[0]), float(p[1]), r))
        r_prev = r
        if tt >= cum[-1]:
            break
    return out


def _wall(rng, s: float, lanes: np.ndarray):
    c = float(rng.choice(lanes)) + float(rng.uniform(-0.5, 0.5))
    h = float(rng.uniform(0.8, 2.2))
    discs = _chain(np.array([[s, c - h], [s, c + h]]), rng, (0.25, 0.6), (-0.2, BLOCKED_GAP_M - 0.05))
    discs = [(x + float(rng.uniform(-0.15, 0.15)), y, r) for x, y, r in discs]     # jitter adds < 0.03 m of gap
    for _ in range(int(rng.integers(0, 3))):
        discs.append((s + float(rng.uniform(1.5, 6.0)), c + float(rng.uniform(-h, h)), float(rng.uniform(0.25, 0.35))))
    return discs, []


def _gate(rng, s: float, lanes: np.ndarray):
    hw = float(np.max(np.abs(lanes)))
    g = float(rng.uniform(-hw, hw)) if hw > 0 else 0.0
    width = float(rng.uniform(*GATE_GAP_M))
    ends = (-hw - float(rng.uniform(6.0, 9.0)), hw + float(rng.uniform(6.0, 9.0)))
    discs = []
    for edge, end in ((g - width / 2, ends[0]), (g + width / 2, ends[1])):
        # the chain starts tangent to the gate's edge: the first disc's surface is exactly at the edge
        r0 = float(rng.uniform(0.25, 0.5))
        sign = math.copysign(1.0, end - edge)
        discs += _chain(np.array([[s, edge + sign * r0], [s, end]]), rng, (0.25, 0.5),
                        (-0.15, BLOCKED_GAP_M - 0.05), r_first=r0)
    return discs, [(s, g, width)]


def _pocket(rng, s: float, lanes: np.ndarray):
    c = float(rng.choice(lanes)) + float(rng.uniform(-0.3, 0.3))
    wi, di = float(rng.uniform(1.0, 2.0)), float(rng.uniform(1.0, 2.0))
    r_hi = float(rng.uniform(0.25, 0.4))
    a = wi / 2 + r_hi                     # arms' centre line, so the inner width is at least wi
    pts = np.array([[s, c - a], [s + di, c - a], [s + di, c + a], [s, c + a]])
    return _chain(pts, rng, (0.25, r_hi), (-0.15, BLOCKED_GAP_M - 0.05)), []


def _field(rng, s: float, lanes: np.ndarray):
    hw = float(np.max(np.abs(lanes)))
    depth = float(rng.uniform(5.0, 9.0))
    y0, y1 = -hw - 1.5, hw + 1.5
    n = int(round(depth * (y1 - y0) * float(rng.uniform(0.15, 0.3))))
    discs: list[tuple[float, float, float]] = []
    for _ in range(40 * n):
        if len(discs) >= n:
            break
        x, y, r = float(rng.uniform(s, s + depth)), float(rng.uniform(y0, y1)), float(rng.uniform(0.2, 0.4))
        if all(math.hypot(x - a, y - b) - r - rb >= 0.2 for a, b, rb in discs):
            discs.append((x, y, r))
    return discs, []


_BUILDERS = {"wall": _wall, "gate": _gate, "pocket": _pocket, "field": _field}


def build(rng: np.random.Generator, kinds: list[str], s0: float, lanes: np.ndarray,
          spacing: tuple[float, float] = (8.0, 12.0)) -> Layout:
    """The features ``kinds`` in path order, the first at arc length ``s0``, each next one ``spacing`` m after
    the previous one's far edge.

    Args:
        rng: the family's generator. kinds: feature kinds (from :data:`KINDS`). s0: first feature [m].
        lanes: (C,) lateral positions of the formation's columns [m].
    """
    obst: list[tuple[float, float, float]] = []
    gates: list[tuple[float, float, float]] = []
    s = s0
    for kind in kinds:
        discs, g = _BUILDERS[kind](rng, s, lanes)
        obst += discs
        gates += g
        s = max(x + r for x, _, r in discs) + float(rng.uniform(*spacing))
    return Layout(obst, list(kinds), max(x + r for x, _, r in obst), gates)


def gap_clearance(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    """Surface-to-surface distance of two discs (x, y, r) [m] (negative if they overlap)."""
    return math.hypot(a[0] - b[0], a[1] - b[1]) - a[2] - b[2]


def solvable(obstacles: list[tuple[float, float, float]], lanes: np.ndarray, safety: Safety = _SAFETY,
             pad: float = PAD_M, corridor: float = CORRIDOR_M) -> bool:
    """Whether a robot can drive from before the obstacles to after them, clear of every constraint disc by
    ``pad``, within ``corridor`` m beyond the outer lanes (a 4-connected grid of ``GRID_M`` cells).

    Args:
        obstacles: discs (x, y, r) in the path frame [m]. lanes: (C,) lateral lane positions [m].
    """
    import scipy.ndimage

    if not obstacles:
        return True
    ob = np.asarray(obstacles, dtype=float)
    body = safety.robot_radius + safety.obstacle_margin + pad
    hw = float(np.max(np.abs(lanes)))
    x = np.arange(ob[:, 0].min() - ob[:, 2].max() - body - 1.0, ob[:, 0].max() + ob[:, 2].max() + body + 1.0, GRID_M)
    y = np.arange(-hw - corridor, hw + corridor + GRID_M / 2, GRID_M)
    free = np.ones((len(x), len(y)), dtype=bool)
    for cx, cy, r in ob:           # one disc at a time: (X, Y) memory whatever K
        rr = r + body
        ix = slice(max(int(np.searchsorted(x, cx - rr)), 0), int(np.searchsorted(x, cx + rr)) + 1)
        iy = slice(max(int(np.searchsorted(y, cy - rr)), 0), int(np.searchsorted(y, cy + rr)) + 1)
        free[ix, iy] &= np.hypot(x[ix, None] - cx, y[None, iy] - cy) > rr
    labels, _ = scipy.ndimage.label(free)
    before = set(np.unique(labels[0][free[0]]).tolist())
    after = set(np.unique(labels[-1][free[-1]]).tolist())
    return bool(before & after)
