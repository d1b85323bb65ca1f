"""Named, seeded generators of scenario families (issue 11): the scenarios users meet beyond the paper's two.

``generate(family, seed)`` returns a :class:`FamilyDraw` — a validated :class:`~formation_env.Scenario` and
the flat dict of the parameters drawn (for the columns of ``sldmpc sweep``'s results.csv). The same
(family, seed) always gives the same scenario (a ``numpy`` Generator seeded with both).

Families (robots M; obstacles K of radius r placed by arc length along the reference and lateral offset,
on a robot's lane or between/outside lanes; v_ref the leader speed):

============  ========================================================================================
``line``      straight reference, M 2-16, K 0-3, r 0.25-0.5 m, v_ref 0.5-1.5 m/s
``arc``       constant yaw rate |omega_r| 0.04-0.12 rad/s, otherwise as ``line``
``waypoints`` 2-4 waypoints swinging +-2..6 m sideways every 10-15 m, otherwise as ``line``
``dense``     M 8-16 in 2-3 columns on a line, 2-3 clusters of 2-3 obstacles across neighbouring lanes
``large``     M 32-128 in 4 columns on a line, K 0-2
``imperfect`` M 4-12 on a line or arc, delay fixed or uniform 0-2 steps, drops (bursts 1-5 steps) with
              probability 0-0.1, measurement noise, half with the RK4 plant
``mixed``     draws from all: M 2-16, K 1-4 (r 0.25-0.5 m, on and off the lanes), v_ref 0.5-1.5 m/s, any
              reference, imperfections in 30 % of draws
``clutter``   cluttered sites (issue 26): M 2-32 (2 columns up to 12 robots, else 2-4), straight reference,
              v_ref 0.5-1.0 m/s, one feature (two in 35 % of draws, 8-12 m apart) of the kinds of
              :mod:`formation_env.clutter` — ``wall`` (impassable gaps, pass around its ends), ``gate``
              (passable in single file only), ``pocket`` (a U open towards the team), ``field`` (dense discs);
              every layout checked solvable (:func:`formation_env.clutter.solvable`, redrawn otherwise);
              imperfections as ``imperfect`` draws them in 50 % of draws (half of those with the RK4 plant)
============  ========================================================================================

Every episode runs the path (~30-40 m of arc length) plus ``SETTLE_S`` = 20 s; obstacles sit between 10 m of path and 6 m
before its end, 5 m apart along the path, so a random start is never inside one and each one is met. A ``clutter``
path starts its first feature 10-14 m out and runs until the formation's last row is 6 m past the last obstacle and
its shape is restored after the last gate, then ``SETTLE_S`` more. At each gate the formation changes to single file
by default (:func:`gate_transforms`, ``formation.transform``; ``generate(..., transform=False)`` leaves it out).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import clutter
from .scenario import Scenario, ScenarioError, ShapeChange, column_offsets, make_scenario

__all__ = ["FAMILIES", "FamilyDraw", "generate"]

FAMILIES = ("line", "arc", "waypoints", "dense", "large", "imperfect", "mixed", "clutter")
SETTLE_S = 20.0
"""Seconds every episode runs beyond the path's end (time to settle into the slots after the last obstacle)."""


@dataclass(frozen=True)
class FamilyDraw:
    """One generated scenario and what was drawn for it."""

    scenario: Scenario
    params: dict[str, Any]
    """Flat scalars: family, seed, robots, columns, reference, v_ref, yaw_rate, waypoints, obstacles,
    obstacles_on_lane, obstacle_radius_max, delay_kind, delay_steps, drop_prob, drop_burst, noise, integrator,
    formation_reference, duration_s."""


def _reference(rng: np.random.Generator, kind: str, v: float, length: float) -> tuple[dict, float, int]:
    if kind == "line":
        return {"kind": "line", "start": (0.0, 0.0, 0.0), "speed": v}, 0.0, 0
    if kind == "arc":
        om = float(rng.uniform(0.04, 0.12) * rng.choice((-1.0, 1.0)))
        om = float(np.sign(om) * min(abs(om), 0.9 * np.pi / (length / v)))      # less than a half turn
        return {"kind": "arc", "start": (0.0, 0.0, 0.0), "speed": v, "yaw_rate": om}, om, 0
    n = int(rng.integers(2, 5))
    x, pts = 0.0, []
    for _ in range(n):
        x += float(rng.uniform(10.0, 15.0))
        pts.append((x, float(rng.uniform(2.0, 6.0) * rng.choice((-1.0, 1.0)))))
    return {"kind": "waypoints", "start": (0.0, 0.0, 0.0), "speed": v, "waypoints": pts, "max_yaw_rate": 0.3,
            "waypoint_tolerance": 1.5}, 0.0, n


def _lanes(m: int, columns: int, lateral: float) -> np.ndarray:
    return np.array([(columns - 1) / 2 * lateral - c * lateral for c in range(min(columns, m))])


def _obstacles(rng, count: int, lanes: np.ndarray, length: float, r_range=(0.25, 0.5), on_lane_prob=0.7,
               cluster: int = 1) -> tuple[list, int]:
    """(along, lateral, radius) triples and how many sit on a lane; ``cluster`` > 1 puts that many at about
    the same arc length on neighbouring lanes."""
    out, on = [], 0
    lo, hi = 10.0, max(length - 6.0, 11.0)
    alongs = []
    for _ in range(count):
        for _ in range(100):                             # keep 5 m between obstacles (clusters) along the path
            s = float(rng.uniform(lo, hi))
            if all(abs(s - a) >= 5.0 for a in alongs):
                break
        alongs.append(s)
        start = int(rng.integers(0, max(len(lanes) - cluster + 1, 1)))
        for c in range(cluster):
            lane = float(lanes[min(start + c, len(lanes) - 1)])
            r = float(rng.uniform(*r_range))
            if cluster > 1 or rng.random() < on_lane_prob:
                lat = lane + float(rng.uniform(-0.2, 0.2))
                on += 1
            else:                                        # between two lanes or just outside the formation
                lat = lane + float(rng.choice((-1.0, 1.0)) * rng.uniform(0.9, 1.3))
            out.append((s + float(rng.uniform(-0.5, 0.5)) * (cluster > 1), lat, r))
    return out, on


def _imperfections(rng) -> dict:
    kind = str(rng.choice(("fixed", "uniform")))
    return {"delay": {"kind": kind, "steps": int(rng.integers(0, 3))},
            "drop_prob": float(rng.choice((0.0, rng.uniform(0.01, 0.1)))),
            "drop_burst": int(rng.integers(1, 6)),
            "noise_std": [float(rng.uniform(0, 0.02)), float(rng.uniform(0, 0.01)), float(rng.uniform(0, 0.02))]}


def generate(family: str, seed: int, *, transform: bool = True) -> FamilyDraw:
    """The scenario of ``family`` number ``seed`` (see the module docstring).

    ``transform``: ``clutter`` only: False leaves out the default change to single file at gates (the same
    layouts; the family as it was before formation transformation).

    Raises:
        ValueError: unknown family or a negative / non-integer seed.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; families are {', '.join(FAMILIES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([FAMILIES.index(family), int(seed)])
    if family == "clutter":
        return _clutter(rng, int(seed), transform)
    fam = family
    if family == "mixed":
        fam = str(rng.choice(("line", "arc", "waypoints", "dense", "imperfect")))
    columns, lateral, cluster, imp, integrator = 2, 2.0, 1, None, "euler"
    if fam == "large":
        m, columns = int(rng.integers(32, 129)), 4
    elif fam == "dense":
        m, columns = int(rng.integers(8, 17)), int(rng.integers(2, 4))
    elif fam == "imperfect":
        m = int(rng.integers(4, 13))
    else:
        m = int(rng.integers(2, 17))
    if family == "mixed":
        m = min(m, 16)
    v = float(rng.uniform(0.5, 1.5))
    length = float(rng.uniform(30.0, 40.0))
    kind = {"line": "line", "arc": "arc", "waypoints": "waypoints", "dense": "line", "large": "line",
            "imperfect": str(rng.choice(("line", "arc")))}[fam]
    ref, yaw, n_wp = _reference(rng, kind, v, length)
    lanes = _lanes(m, columns, lateral)
    if fam == "dense":
        cluster = min(int(rng.integers(2, 4)), len(lanes))
        count = int(rng.integers(2, 4))
        if family == "mixed":                          # at most 4 obstacles in a mixed draw
            cluster, count = min(2, len(lanes)), int(rng.integers(1, 3))
        obst, on = _obstacles(rng, count, lanes, length, (0.25, 0.4), cluster=cluster)
    else:
        k_range = {"large": (0, 2), "imperfect": (0, 2)}.get(fam, (0, 3))
        if family == "mixed":
            k_range = (1, 4)
        obst, on = _obstacles(rng, int(rng.integers(k_range[0], k_range[1] + 1)), lanes, length)
    if fam == "imperfect" or (family == "mixed" and rng.random() < 0.3):
        imp = _imperfections(rng)
        integrator = "rk4" if rng.random() < 0.5 else "euler"
    duration = round(length / v + SETTLE_S, 1)
    extra: dict[str, Any] = {"imperfections": imp} if imp else {}
    name = f"{family}_{seed}"
    try:
        scn = make_scenario(m, name=name, columns=columns, lateral_spacing=lateral, path_obstacles=obst,
                            reference=ref, duration=duration, integrator=integrator, **extra)
    except ScenarioError as err:  # a generator bug, never a user's mistake: say which draw
        raise RuntimeError(f"family {family!r} seed {seed}: generated an invalid scenario: {err}") from err
    params = {
        "family": family, "seed": int(seed), "draw": fam, "robots": m, "columns": columns, "reference": kind,
        "v_ref": round(v, 4), "yaw_rate": round(yaw, 4), "waypoints": n_wp, "obstacles": len(obst),
        "obstacles_on_lane": on, "obstacle_radius_max": round(max((o[2] for o in obst), default=0.0), 4),
        "delay_kind": imp["delay"]["kind"] if imp else "none", "delay_steps": imp["delay"]["steps"] if imp else 0,
        "drop_prob": round(imp["drop_prob"], 4) if imp else 0.0, "drop_burst": imp["drop_burst"] if imp else 1,
        "noise": bool(imp and any(imp["noise_std"])), "integrator": integrator,
        "formation_reference": scn.reference_mode, "duration_s": duration,
    }
    return FamilyDraw(scn, params)


MAX_LAYOUT_DRAWS = 50
"""Layouts drawn per clutter scenario before giving up (a generator bug: almost every draw is solvable)."""


def _clutter(rng: np.random.Generator, seed: int, transform: bool) -> FamilyDraw:
    """A ``clutter`` draw (see the module docstring and :mod:`formation_env.clutter`)."""
    m = int(rng.integers(2, 33))
    columns = 2 if m <= 12 else int(rng.integers(2, 5))
    lateral, longitudinal = 2.0, 1.0
    v = float(rng.uniform(0.5, 1.0))
    lanes = _lanes(m, columns, lateral)
    kinds = [str(rng.choice(clutter.KINDS))]
    if rng.random() < 0.35:
        kinds.append(str(rng.choice(clutter.KINDS)))
    s0 = float(rng.uniform(10.0, 14.0))
    for _ in range(MAX_LAYOUT_DRAWS):
        layout = clutter.build(rng, kinds, s0, lanes)
        if clutter.solvable(layout.obstacles, lanes):
            break
    else:
        raise RuntimeError(f"family 'clutter' seed {seed}: no solvable {'+'.join(kinds)} layout in "
                           f"{MAX_LAYOUT_DRAWS} draws")
    imp, integrator = None, "euler"
    if rng.random() < 0.5:
        imp = _imperfections(rng)
        integrator = "rk4" if rng.random() < 0.5 else "euler"
    depth = longitudinal * ((m - 1) // columns)           # the last row's distance behind the leader [m]
    offsets = np.array(column_offsets(m, lateral, longitudinal, columns))
    changes = gate_transforms(layout.gates, offsets) if transform else []
    # the last row 6 m past the last obstacle, and the formation's shape back (its blend out over)
    length = max([layout.end + 6.0 + depth] + [ch["to_s"] + ch["blend"] for ch in changes])
    duration = math.ceil((length / v + SETTLE_S) * 10.0) / 10.0        # never less than the path needs
    extra: dict[str, Any] = {"imperfections": imp} if imp else {}
    try:
        scn = make_scenario(m, name=f"clutter_{seed}", columns=columns, lateral_spacing=lateral,
                            longitudinal_spacing=longitudinal, obstacles=layout.obstacles, transform=changes,
                            reference={"kind": "line", "start": (0.0, 0.0, 0.0), "speed": v}, duration=duration,
                            integrator=integrator, **extra)
    except ScenarioError as err:  # a generator bug, never a user's mistake: say which draw
        raise RuntimeError(f"family 'clutter' seed {seed}: generated an invalid scenario: {err}") from err
    obst = layout.obstacles
    on = sum(1 for _, y, r in obst if np.min(np.abs(lanes - y)) < r + clutter.ONE_ROBOT_GAP_M / 2)
    params = {
        "family": "clutter", "seed": seed, "draw": "clutter", "robots": m, "columns": columns, "reference": "line",
        "v_ref": round(v, 4), "yaw_rate": 0.0, "waypoints": 0, "obstacles": len(obst), "obstacles_on_lane": on,
        "obstacle_radius_max": round(max(o[2] for o in obst), 4),
        "delay_kind": imp["delay"]["kind"] if imp else "none", "delay_steps": imp["delay"]["steps"] if imp else 0,
        "drop_prob": round(imp["drop_prob"], 4) if imp else 0.0, "drop_burst": imp["drop_burst"] if imp else 1,
        "noise": bool(imp and any(imp["noise_std"])), "integrator": integrator,
        "formation_reference": scn.reference_mode, "duration_s": duration,
        "layout": "+".join(kinds), "gate_width_m": round(min((g[2] for g in layout.gates), default=0.0), 4),
        "shape_changes": len(changes),
    }
    return FamilyDraw(scn, params)


GATE_LEAD_M = 2.5
"""The single file is fully formed when its front robot is this far before a gate's line [m]."""
GATE_CLEAR_M = 2.0
"""... and the formation's shape comes back once its last robot is this far past it [m]."""
GATE_SPACING_M = 1.0
"""Distance between consecutive robots of the single file [m]."""


def gate_transforms(gates: list[tuple[float, float, float]], offsets: np.ndarray) -> list[dict]:
    """The default changes of shape of a clutter draw: single file through each gate, restored after.

    Args:
        gates: (x, y, width) of each gate in the path frame of a straight reference from (0, 0) heading +x [m].
        offsets: (M, 2) the formation's slots [m].

    Returns:
        ``formation.transform`` entries: the file at the gate's lateral position, 1 m spacing, in force from
        when its (or the formation's) front robot is ``GATE_LEAD_M`` before the gate until the rear one is
        ``GATE_CLEAR_M`` past it, blended over max(3, 1.5 max |d' - d|) m (slots then move at most v_r relative
        to the leader). A gate met while the file of the previous one is still passing gets no change of its own.
    """
    out: list[dict] = []
    for x, y, _ in gates:
        ch = ShapeChange(from_s=0.0, to_s=0.0, shape="single_file", lateral=y, spacing=GATE_SPACING_M)
        file = ch.target_offsets(offsets)
        fwd = np.concatenate((offsets[:, 0], file[:, 0]))
        blend = max(3.0, 1.5 * float(np.max(np.hypot(*(file - offsets).T))))
        from_s = max(x - float(fwd.max()) - GATE_LEAD_M, 0.0)
        to_s = x - float(fwd.min()) + GATE_CLEAR_M
        if out and (from_s - blend < out[-1]["to_s"] or from_s < out[-1]["to_s"] + out[-1]["blend"]):
            continue
        out.append({"shape": "single_file", "lateral": round(y, 6), "spacing": GATE_SPACING_M,
                    "from_s": round(from_s, 6), "to_s": round(to_s, 6), "blend": round(blend, 6)})
    return out
