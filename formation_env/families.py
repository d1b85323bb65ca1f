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
path starts its first feature 10-14 m out (a layout with a gate further, :func:`gate_room`: far enough for the
formation to form the file) and runs until the formation's last row is 6 m past the last obstacle and its shape is
restored after the last gate, then ``SETTLE_S`` more. At each gate the formation changes to single file by default
(:func:`gate_transforms`, ``formation.transform``; ``generate(..., transform=False)`` leaves it out).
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
    if layout.gates:       # room before the first gate to form the file (the same layout for either transform)
        shift = max(gate_room(offsets, layout.gates[0][1]) - layout.gates[0][0], 0.0)
        if shift > 0:
            layout = clutter.Layout([(x + shift, y, r) for x, y, r in layout.obstacles], layout.kinds,
                                    layout.end + shift, [(x + shift, y, w) for x, y, w in layout.gates])
    changes = gate_transforms(layout.gates, offsets) if transform else []
    # the last row 6 m past the last obstacle, and the formation's shape back (its blend out over)
    length = max([layout.end + 6.0 + depth] + [ch["to_s"] + ch["blend_out"] for ch in changes])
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
STAGGER_HOLD_M = 5.0
"""How long [m of path] the stagger before a file is held, so that every robot is in its place along the file
before the columns close sideways (:func:`gate_transforms`)."""


def _file_blends(offsets: np.ndarray, y: float) -> tuple[np.ndarray, float, float]:
    """The single file at lateral ``y`` for slots ``offsets`` (M, 2), and the blends [m] of its two steps
    (along the path, then sideways; :func:`gate_transforms`)."""
    file = ShapeChange(from_s=0.0, to_s=0.0, shape="single_file", lateral=y, spacing=GATE_SPACING_M
                       ).target_offsets(offsets)
    b_fwd = round(max(3.0, 1.5 * float(np.max(np.abs(file[:, 0] - offsets[:, 0])))), 6)
    b_lat = round(max(3.0, 1.5 * float(np.max(np.abs(file[:, 1] - offsets[:, 1])))), 6)
    return file, b_fwd, b_lat


def gate_room(offsets: np.ndarray, y: float) -> float:
    """How far along the path [m] a gate at lateral ``y`` must be for a formation with slots ``offsets``
    (M, 2), starting in its own shape, to have formed the file in full by the time the file's front robot is
    ``GATE_LEAD_M`` before it. A ``clutter`` draw whose first gate is nearer has its layout moved out to here:
    a 32-robot file is 31 m long, and a layout 10-14 m out left it 3 m of travel to form."""
    file, b_fwd, b_lat = _file_blends(offsets, y)
    return float(file[:, 0].max()) + GATE_LEAD_M + b_fwd + STAGGER_HOLD_M + b_lat


def gate_transforms(gates: list[tuple[float, float, float]], offsets: np.ndarray) -> list[dict]:
    """The default changes of shape of a clutter draw: single file through each gate, restored after.

    Robots that merge into a file straight from their columns converge diagonally, and two robots of adjacent
    ranks come within a metre of each other on the way, side by side: the one ahead is pushed off the file's line
    and meets the gate's edge. So each robot first takes its place along the file in its own column (the
    *stagger*: the file's forward offsets, the columns' lateral ones), held for ``STAGGER_HOLD_M``, then the
    columns close onto the gate's line sideways, every pair of robots already its file spacing apart along the
    path; after the gate the same two steps in reverse. Each step is a direct change from the previous shape
    (:attr:`formation_env.scenario.Formation.transform`); the stagger blends over max(3, 1.5 max |Δd_forward|) m
    and the sideways steps over max(3, 1.5 max |Δd_lateral|) m (slots then move at most v_r relative to the
    leader).

    Args:
        gates: (x, y, width) of each gate in the path frame of a straight reference from (0, 0) heading +x [m].
        offsets: (M, 2) the formation's slots [m].

    Returns:
        ``formation.transform`` entries: the file (at the gate's lateral position, ``GATE_SPACING_M`` apart) in
        force from when its front robot is ``GATE_LEAD_M`` before the gate until its rear one is
        ``GATE_CLEAR_M`` past it, the stagger before and after it. Where the path before the gate is shorter
        than :func:`gate_room` (a layout built by hand), the stagger begins before the start (the episode starts
        with it partly in force), its hold shortens and the sideways step shortens to no less than 3 m. A gate
        met while the previous one's changes are in force gets none.
    """
    out: list[dict] = []
    for x, y, _ in gates:
        file, b_fwd, b_lat = _file_blends(offsets, y)
        stagger = np.stack((file[:, 0], offsets[:, 1]), axis=1)
        # (every arc length a sum of rounded ones, so that a direct change meets the previous one exactly)
        start = out[-1]["to_s"] + out[-1]["blend_out"] if out else 0.0       # the previous shape restored
        file_from = max(round(x - float(file[:, 0].max()) - GATE_LEAD_M, 6), start)
        side = round(min(b_lat, max(file_from - start, 3.0)), 6)
        hold = max(round(file_from - side, 6), start)
        held = max(round(hold - STAGGER_HOLD_M, 6), start)
        file_from = hold + side
        file_to = round(x - float(file[:, 0].min()) + GATE_CLEAR_M, 6)
        if (out and held - b_fwd < start) or file_from > file_to:
            continue
        stag = [[round(float(a), 6), round(float(b), 6)] for a, b in stagger]
        after = file_to + b_lat
        out += [{"offsets": stag, "from_s": held, "to_s": hold, "blend": b_fwd, "blend_out": side},
                {"shape": "single_file", "lateral": round(y, 6), "spacing": GATE_SPACING_M, "from_s": file_from,
                 "to_s": file_to, "blend": side, "blend_out": b_lat},
                {"offsets": stag, "from_s": after, "to_s": after, "blend": b_lat, "blend_out": b_fwd}]
    return out
