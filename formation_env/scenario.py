"""Typed, validated scenario descriptions, their TOML loader and the built-in presets.

A :class:`Scenario` is everything the environment needs to build one episode family: the formation
(offsets, graph), the obstacles, the reference (virtual leader) path, timing, limits, cost weights,
safety radii, the initial condition and the opt-in real-world imperfections. Every field is checked in
``__post_init__``; a bad value raises :class:`ScenarioError` naming the field (``formation.offsets``,
``obstacles[1].radius``, ...) and the value that came.

Geometry follows ``spec.md`` §2: the leader frame has x forward and y to the left; offsets ``d_i`` are
in the leader frame; ``adjacency[i][j] = 1`` means robot ``i+1`` receives from robot ``j+1``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import reprlib
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "Cost",
    "Delay",
    "Formation",
    "Imperfections",
    "InitialCondition",
    "Limits",
    "Obstacle",
    "Reference",
    "Safety",
    "Scenario",
    "ShapeChange",
    "ScenarioError",
    "builtin_scenarios",
    "load_scenario",
    "make_scenario",
]

SCENARIO_DIR = Path(__file__).with_name("scenarios")


class ScenarioError(ValueError):
    """A scenario field has a bad value; the message names the field and the value."""


# Sane ranges (each field's docstring repeats its own). Every number must be finite and inside its range; the
# resource-sized values are capped so that no scenario can ask for unbounded memory or time (the sizes below
# keep the env's per-step arrays well under 2 GB; the graph is stored as edges, O(M + E)). See docs/errors.md.
MAX_COORD = 1e6
"""|px|, |py| of poses, offsets, obstacle centres, waypoints; lengths such as spreads and radii [m]."""
MAX_ANGLE = 1e3
"""|theta| of a pose or heading spread [rad] (angles are wrapped; larger values only lose precision)."""
MAX_RATE = 1e3
"""|speed| [m/s], |acceleration| [m/s^2], |yaw rate| [rad/s] bounds."""
WEIGHT_RANGE = (1e-6, 1e6)
"""Cost weights q, r."""
DT_RANGE = (1e-4, 10.0)
"""Sampling interval dt [s]."""
MAX_DURATION = 1e7
"""Episode length [s] (the step count is capped by MAX_STEPS as well)."""
MAX_STEPS = 1_000_000
"""round(duration / dt): the reference plan holds (MAX_STEPS + 1) x 4 floats (32 MB)."""
MAX_HORIZON = 1_000
"""Prediction horizon N [steps] (controllers allocate O(M N) per step)."""
MAX_ROBOTS = 100_000
"""Followers M (the graph is sparse; every per-step array of the env is O(M))."""
MAX_DENSE_ROBOTS = 1_024
"""Largest M a dense ``adjacency`` may describe (M^2 entries; larger formations use ``edges`` or ``graph``)."""
MAX_EDGES = 1_000_000
"""Edges of the communication graph."""
MAX_KNN = 64
"""``k`` of the ``knn`` graph generator."""
MAX_OBSTACLES = 1_000
"""Obstacles K."""
MAX_ROBOT_OBSTACLE_PAIRS = 10_000_000
"""M x K (the env computes (M, K, 2) offsets each step: 160 MB at this cap)."""
MAX_WAYPOINTS = 10_000
"""Reference waypoints."""
MAX_OBSERVED = 128
"""max_observed_robots, max_observed_obstacles (the observation has 3 Kr + 4 Ko entries per robot)."""
MAX_DELAY = 100
"""imperfections.delay_max [steps] (the env keeps delay_max + 1 past measurements of every robot)."""
MAX_RK4_SUBSTEPS = 100
"""RK4 sub-steps per env step (time per step grows linearly)."""
MAX_TRIES = 10_000
"""Redraws per robot of the random start (time grows linearly)."""
MAX_NAME_CHARS = 200
"""Length of a scenario name."""
MAX_FILE_BYTES = 16 * 2**20
"""Largest scenario file read (16 MiB; a formation of thousands of robots uses ``graph = "paper"``)."""

_SHOW = reprlib.Repr()
_SHOW.maxlevel, _SHOW.maxstring, _SHOW.maxother, _SHOW.maxlong = 3, 60, 60, 40
_SHOW.maxlist = _SHOW.maxtuple = _SHOW.maxdict = 6


def _show(value: Any) -> str:
    """``repr`` bounded in depth and length: a message never recurses into deep nesting or prints megabytes."""
    return _SHOW.repr(value)


def _show_path(path: str | os.PathLike, limit: int = 300) -> str:
    """``repr`` of a file name, cut to about ``limit`` characters."""
    text = str(path)
    return repr(text) if len(text) <= limit else repr(text[:limit]) + f"... ({len(text):,} characters)"


def _fail(path: str, msg: str) -> typing.NoReturn:
    raise ScenarioError(f"scenario field '{path}': {msg}")


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _real(path: str, value: Any, lo: float = -math.inf, hi: float = math.inf, unit: str = "", *,
          lo_open: bool = False) -> float:
    """Check a real number: not a bool/str/complex, finite, in ``[lo, hi]`` (``(lo, hi]`` if ``lo_open``)."""
    if not _is_real(value):
        _fail(path, f"must be a number, got {type(value).__name__} {_show(value)}")
    try:
        x = float(value)
    except OverflowError:  # a Python int beyond the float range, e.g. 10**400
        _fail(path, f"must be finite, got {_show(value)}")
    if not math.isfinite(x):
        _fail(path, f"must be finite, got {_show(value)}")
    if x < lo or (lo_open and x == lo) or x > hi:
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]{' ' + unit if unit else ''}"
        if x > hi:
            cond = f"<= {hi:g}"
        else:
            cond = f"> {lo:g}" if lo_open else f">= {lo:g}"
        _fail(path, f"must be {cond}, got {_show(value)} (range {rng})")
    return x


def _finite(path: str, value: float, bound: float = MAX_COORD, unit: str = "m") -> None:
    _real(path, value, -bound, bound, unit)


def _positive(path: str, value: float, hi: float = MAX_COORD, unit: str = "m") -> None:
    _real(path, value, 0.0, hi, unit, lo_open=True)


def _nonneg(path: str, value: float, hi: float = MAX_COORD, unit: str = "m") -> None:
    _real(path, value, 0.0, hi, unit)


def _integer(path: str, value: Any, lo: int, hi: int, unit: str = "") -> int:
    """Check an integer (Python or numpy; not a bool or a float such as 1e308) in ``[lo, hi]``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        _fail(path, f"must be an integer, got {type(value).__name__} {_show(value)}")
    if not lo <= value <= hi:
        _fail(path, f"must be an integer in [{lo}, {hi}]{' ' + unit if unit else ''}, got {_show(value)}")
    return int(value)


def _items(path: str, value: Any, max_len: int) -> None:
    """Check a sequence field (tuple, list or array) of at most ``max_len`` items."""
    if not isinstance(value, (tuple, list, np.ndarray)) or (isinstance(value, np.ndarray) and value.ndim == 0):
        _fail(path, f"must be an array, got {type(value).__name__} {_show(value)}")
    if len(value) > max_len:
        _fail(path, f"at most {max_len} entries allowed, got {len(value)}")


def _point(path: str, value: Any, what: str, bounds: Sequence[tuple[float, str]]) -> None:
    """Check a fixed-length vector ``what`` (e.g. "(px, py)"): component c finite with |x| <= bounds[c][0]."""
    if not isinstance(value, (tuple, list, np.ndarray)) or len(value) != len(bounds):
        _fail(path, f"must be {what}, got {_show(value)}")
    for i, (c, (bound, unit)) in enumerate(zip(value, bounds)):
        _finite(f"{path}[{i}]", c, bound, unit)


_XY = ((MAX_COORD, "m"), (MAX_COORD, "m"))
_POSE3 = (*_XY, (MAX_ANGLE, "rad"))
_POSE4 = (*_POSE3, (MAX_RATE, "m/s"))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# --------------------------------------------------------------------------------------------------
# Parts
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Obstacle:
    """A static circular obstacle."""

    center: tuple[float, float]
    """Centre (px, py) in the world frame [m], |px|, |py| <= 1e6."""
    radius: float
    """Physical radius [m], in (0, 1e6]."""

    def __post_init__(self) -> None:
        _point("center", self.center, "(px, py)", _XY)
        _positive("radius", self.radius)


@dataclass(frozen=True)
class Reference:
    """The virtual leader's path, integrated with the unicycle model at constant speed.

    ``kind`` selects how the yaw rate ``omega_r`` is chosen each step:
    ``"line"`` (0), ``"arc"`` (constant ``yaw_rate``), ``"waypoints"`` (turn towards the next waypoint,
    saturated at ``max_yaw_rate``; the leader switches to the next waypoint within ``waypoint_tolerance``).
    """

    kind: Literal["line", "arc", "waypoints"] = "line"
    """Path type."""
    start: tuple[float, float, float] = (-8.0, 1.0, 0.0)
    """Leader pose (px, py, theta) at t = 0 [m, m, rad]; |px|, |py| <= 1e6, |theta| <= 1e3."""
    speed: float = 1.0
    """Leader speed v_r [m/s], in [0, 1e3]."""
    yaw_rate: float = 0.0
    """Constant omega_r for ``kind = "arc"`` [rad/s], |omega_r| <= 1e3."""
    waypoints: tuple[tuple[float, float], ...] = ()
    """Points (px, py) to visit in order, for ``kind = "waypoints"`` [m]; at most 10,000, |px|, |py| <= 1e6."""
    max_yaw_rate: float = 0.3
    """Yaw-rate bound used to steer along waypoints [rad/s], in (0, 1e3]."""
    waypoint_tolerance: float = 1.0
    """Distance at which a waypoint counts as reached [m], in (0, 1e6]."""

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or self.kind not in ("line", "arc", "waypoints"):
            _fail("kind", f"must be 'line', 'arc' or 'waypoints', got {_show(self.kind)}")
        _point("start", self.start, "(px, py, theta)", _POSE3)
        _nonneg("speed", self.speed, MAX_RATE, "m/s")
        _finite("yaw_rate", self.yaw_rate, MAX_RATE, "rad/s")
        _positive("max_yaw_rate", self.max_yaw_rate, MAX_RATE, "rad/s")
        _positive("waypoint_tolerance", self.waypoint_tolerance)
        _items("waypoints", self.waypoints, MAX_WAYPOINTS)
        if self.kind == "waypoints" and not len(self.waypoints):
            _fail("waypoints", "kind 'waypoints' needs at least one waypoint")
        for i, w in enumerate(self.waypoints):
            _point(f"waypoints[{i}]", w, "(px, py)", _XY)

    def plan(self, dt: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Leader states and inputs over ``steps`` intervals.

        Returns:
            ``q_r`` of shape (steps + 1, 4) = (px, py, theta, v) and ``u_r`` of shape (steps, 2) = (a_r, omega_r).
        """
        q = np.empty((steps + 1, 4))
        u = np.zeros((steps, 2))
        q[0] = (*self.start, self.speed)
        wp = 0
        finished = False  # set once the last waypoint is reached; the leader then never turns back to it
        for k in range(steps):
            px, py, th, v = q[k]
            if self.kind == "arc":
                om = self.yaw_rate
            elif self.kind == "waypoints":
                while wp < len(self.waypoints) - 1 and math.hypot(
                    self.waypoints[wp][0] - px, self.waypoints[wp][1] - py
                ) < self.waypoint_tolerance:
                    wp += 1
                tx, ty = self.waypoints[wp]
                finished = finished or math.hypot(tx - px, ty - py) < self.waypoint_tolerance
                if finished:
                    om = 0.0  # last waypoint reached: keep going straight
                else:
                    err = _wrap(math.atan2(ty - py, tx - px) - th)
                    om = float(np.clip(err / max(dt, 1e-9) * 0.1, -self.max_yaw_rate, self.max_yaw_rate))
            else:
                om = 0.0
            u[k, 1] = om
            # Exact integration of a constant-(v, omega) unicycle, so the plan has no discretisation drift.
            if abs(om) < 1e-12:
                q[k + 1] = (px + dt * v * math.cos(th), py + dt * v * math.sin(th), th, v)
            else:
                th2 = th + om * dt
                q[k + 1] = (
                    px + v / om * (math.sin(th2) - math.sin(th)),
                    py - v / om * (math.cos(th2) - math.cos(th)),
                    _wrap(th2),
                    v,
                )
        return q, u


class EdgeList(tuple):
    """Directed edges ``((j, i), ...)``, i receives j (0-based robot indices), as a tuple of pairs.

    Built from a list, tuple or (E, 2) integer array in one vectorised pass (:meth:`parse`); ``array`` is the
    (E, 2) int64 form, kept so that the graph code never walks the tuples.
    """

    @classmethod
    def parse(cls, value: Any, path: str) -> "EdgeList":
        if isinstance(value, EdgeList):
            return value
        if not isinstance(value, (list, tuple, np.ndarray)):
            _fail(path, f"must be an array of [j, i] pairs, got {type(value).__name__} {_show(value)}")
        if len(value) > MAX_EDGES:
            _fail(path, f"at most {MAX_EDGES:,} edges allowed, got {len(value):,}")
        if isinstance(value, np.ndarray):
            arr = value
        elif any(type(x) is not int and (type(x) is bool or not isinstance(x, (int, np.integer)))
                 for pair in value if isinstance(pair, (list, tuple)) for x in pair):
            arr = np.empty(0, dtype=object)             # a bool, float or other entry: named below
        else:
            try:
                arr = np.asarray(value)
            except (ValueError, TypeError):          # ragged
                arr = np.empty(0, dtype=object)
        if len(value) == 0:
            arr = np.zeros((0, 2), dtype=np.int64)
        if arr.dtype.kind not in "iu" or arr.ndim != 2 or arr.shape[1] != 2:
            # name the first bad pair: not a pair, or an entry that is not a plain integer (bools refused)
            for e, pair in enumerate(value):
                if not isinstance(pair, (list, tuple, np.ndarray)) or len(pair) != 2:
                    _fail(f"{path}[{e}]", f"must be a pair [j, i] (robot i receives robot j), got {_show(pair)}")
                for c, x in enumerate(pair):
                    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)):
                        _fail(f"{path}[{e}][{c}]", f"must be an integer robot index, got {type(x).__name__} "
                                                   f"{_show(x)}")
            _fail(path, f"must be an array of [j, i] integer pairs, got {_show(value)}")
        arr = np.array(arr, dtype=np.int64)
        out = cls(map(tuple, arr.tolist()))
        arr.setflags(write=False)
        out.array = arr
        return out


SHAPES = ("single_file",)
"""Named shapes of :class:`ShapeChange` (besides explicit ``offsets``)."""
MAX_SHAPE_CHANGES = 100
"""Entries of ``formation.transform``."""


@dataclass(frozen=True)
class ShapeChange:
    """A change of the formation's shape along the reference, restored after (``formation.transform``).

    The shape is given by name (``shape = "single_file"``) or as explicit ``offsets``; it is fully in force
    while the leader's arc length s (metres travelled along its planned path from its start) is in
    [``from_s``, ``to_s``] and blends smoothly from and back to the formation's own offsets over ``blend`` metres
    of arc length before ``from_s`` and after ``to_s``: d_i(s) = d_i + w(s) (d'_i - d_i) with w the cubic
    smoothstep 3x^2 - 2x^3 (w and its slope continuous, so the error has no step). Arc length rather than time,
    so a change is tied to where the obstacle is, whatever the reference speed. A blend may begin before the
    leader's start (from_s < blend): the episode then starts with the change partly in force.

    ``single_file``: every robot on one file at ``lateral`` (leader frame, left positive), ``spacing`` apart, in
    the order of the formation's ranks (forward offset descending, then lateral descending, then index), the
    file centred on the formation's mean forward offset (so no robot moves much more than half the file's
    length).
    """

    from_s: float
    """Arc length of the leader where the shape is fully in force [m], in [0, 1e6]."""
    to_s: float
    """Arc length of the leader after which the formation's own shape is restored [m], >= from_s."""
    shape: str | None = None
    """A named shape: ``"single_file"``. Exactly one of ``shape`` and ``offsets``."""
    offsets: tuple[tuple[float, float], ...] | None = None
    """Explicit slots d'_i (forward, left) [m], one per robot, no two alike. Exactly one of ``shape`` and
    ``offsets``."""
    blend: float = 5.0
    """Arc length over which the shape blends in before ``from_s`` and out after ``to_s`` [m], in (0, 1e6]."""
    blend_out: float | None = None
    """Arc length of the blend out after ``to_s`` [m], in (0, 1e6], when it differs from ``blend`` (None: the
    same). A change that blends in over exactly this one's blend out, with ``blend`` equal to it, goes from this
    shape straight to the next."""
    lateral: float = 0.0
    """``single_file``: the file's lateral offset in the leader frame [m]."""
    spacing: float = 1.0
    """``single_file``: distance between consecutive robots of the file [m], at least the scenario's
    ``safety.robot_constraint_radius``."""

    def __post_init__(self) -> None:
        _nonneg("from_s", self.from_s)
        _nonneg("to_s", self.to_s)
        if self.to_s < self.from_s:
            _fail("to_s", f"must be >= from_s = {self.from_s:g}, got {self.to_s:g}")
        _positive("blend", self.blend)
        if self.blend_out is not None:
            _positive("blend_out", self.blend_out)
        _finite("lateral", self.lateral)
        _positive("spacing", self.spacing)
        if (self.shape is None) == (self.offsets is None):
            _fail("shape", "give exactly one of 'shape' (" + ", ".join(map(repr, SHAPES)) + ") and 'offsets'")
        if self.shape is not None and (not isinstance(self.shape, str) or self.shape not in SHAPES):
            _fail("shape", f"must be one of {', '.join(map(repr, SHAPES))}, got {_show(self.shape)}")
        if self.offsets is not None:
            _items("offsets", self.offsets, MAX_ROBOTS)
            for i, d in enumerate(self.offsets):
                _point(f"offsets[{i}]", d, "(forward, left)", _XY)

    @property
    def start_s(self) -> float:
        """Arc length where the blend in begins [m]."""
        return self.from_s - self.blend

    @property
    def out_blend(self) -> float:
        """The blend out's arc length [m] (``blend_out``, else ``blend``)."""
        return self.blend if self.blend_out is None else self.blend_out

    @property
    def end_s(self) -> float:
        """Arc length where the blend out ends [m]."""
        return self.to_s + self.out_blend

    def target_offsets(self, base: np.ndarray) -> np.ndarray:
        """The slots d'_i (M, 2) of this shape for a formation whose own slots are ``base`` (M, 2) [m]."""
        if self.offsets is not None:
            return np.asarray(self.offsets, dtype=float)
        m = len(base)
        rank = np.empty(m, dtype=np.int64)
        rank[np.lexsort((np.arange(m), -base[:, 1], -base[:, 0]))] = np.arange(m)
        out = np.empty((m, 2))
        out[:, 0] = float(np.mean(base[:, 0])) + self.spacing * ((m - 1) / 2 - rank)
        out[:, 1] = self.lateral
        return out + 0.0

    def weight(self, s: np.ndarray) -> np.ndarray:
        """w(s) in [0, 1] of the blend at arc lengths ``s`` (any shape)."""
        s = np.asarray(s, dtype=float)
        x = np.clip(np.minimum((s - self.start_s) / self.blend, (self.end_s - s) / self.out_blend), 0.0, 1.0)
        return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class Formation:
    """Formation shape and the directed communication graph.

    The graph is given either densely (``adjacency``, for small files) or as an edge list (``edges``, for any
    size); TOML files may also name a generator (``graph = "paper" | "chain" | "star" | "knn"``, see
    :func:`column_edges` and :func:`knn_edges`) and list the pinned robots (``pinned = [i, ...]``) instead of
    ``pinning``. Validation is O(M + E) for the edge form.
    """

    offsets: tuple[tuple[float, float], ...]
    """Desired offset d_i of each follower from the leader, in the leader frame (forward, left) [m];
    1 to 100,000 followers, |d| <= 1e6 per coordinate."""
    adjacency: tuple[tuple[int, ...], ...] | None = None
    """c_ij in {0, 1}: ``adjacency[i][j] = 1`` iff robot i+1 receives robot j+1's state (M x M, zero diagonal);
    at most 1,024 robots (use ``edges`` above). Exactly one of ``adjacency`` and ``edges``."""
    pinning: tuple[int, ...] = ()
    """s_i in {0, 1}: 1 iff robot i+1 receives the leader's position."""
    edges: EdgeList | None = None
    """Edges ``[j, i]``: robot i+1 receives robot j+1's state (0-based indices, no self-loops, no duplicates,
    at most 1,000,000). Exactly one of ``adjacency`` and ``edges``."""
    reference: Literal["slot", "leader"] | None = None
    """Whose heading and speed each robot's error e_theta, e_v asks it to track: ``"leader"`` (eq. 23 of the
    paper: theta_r, v_r for every robot) or ``"slot"`` (those of robot i's own slot path p_r + R(theta_r) d_i,
    which on a curve differ from the leader's: a rigid formation can only turn with slot targets). None (the
    default) resolves to ``"slot"`` on curved references (``arc`` with yaw_rate != 0, ``waypoints``) and to
    ``"leader"`` on straight ones; see :attr:`Scenario.reference_mode`."""
    transform: tuple[ShapeChange, ...] = ()
    """Changes of shape along the reference (:class:`ShapeChange`), at most 100, in arc-length order: each
    blends in no earlier than the previous one's ``to_s`` and is in force no earlier than the previous one's
    blend out ends (blends may overlap: over the same interval, with the same ``blend``, the weights sum to 1,
    a direct change from one shape to the next). Errors, rewards, costs and metrics are measured against the
    shape in force (``env.model.offsets_at(k)``)."""

    def __post_init__(self) -> None:
        if self.reference is not None and (not isinstance(self.reference, str)
                                           or self.reference not in ("slot", "leader")):
            _fail("reference", f"must be 'slot' or 'leader', got {_show(self.reference)}")
        _items("offsets", self.offsets, MAX_ROBOTS)
        m = len(self.offsets)
        if m < 1:
            _fail("offsets", "need at least one follower")
        for i, d in enumerate(self.offsets):
            _point(f"offsets[{i}]", d, "(forward, left)", _XY)
        if (self.adjacency is None) == (self.edges is None):
            _fail("adjacency", "give exactly one of 'adjacency' (dense) and 'edges' (edge list)")
        if self.adjacency is not None:
            src, dst = self._check_adjacency(m)
        else:
            if not isinstance(self.edges, EdgeList):
                object.__setattr__(self, "edges", EdgeList.parse(self.edges, "edges"))
            src, dst = self._check_edges(m)
        _items("pinning", self.pinning, MAX_ROBOTS)
        if len(self.pinning) != m:
            _fail("pinning", f"must have {m} entries (one per offset), got {len(self.pinning)}")
        for i, s in enumerate(self.pinning):
            if not _is_real(s) or s not in (0, 1):
                _fail(f"pinning[{i}]", f"must be 0 or 1, got {_show(s)}")
        pin = np.array(self.pinning, dtype=float)
        for arr in (src, dst, pin):
            arr.setflags(write=False)
        # the validated graph arrays, for FormationModel (not fields: equality and TOML use the given form)
        object.__setattr__(self, "_graph_arrays", (src, dst, pin))
        # Every follower must be reachable from the leader, or L + D_s is singular and e = 0 does not
        # imply formation (spec §1.4).
        missing = np.flatnonzero(~reachable_from_leader(m, src, dst, pin))
        if len(missing):
            names = ", ".join(f"robot_{i + 1}" for i in missing[:10]) + (" ..." if len(missing) > 10 else "")
            _fail("adjacency" if self.adjacency is not None else "edges",
                  f"graph is disconnected: {names} cannot be reached from the leader "
                  "(pin one of them or add an edge towards it)")
        ds = np.round(np.asarray(self.offsets, dtype=float), 9)
        _, first, counts = np.unique(ds, axis=0, return_index=True, return_counts=True)
        if np.any(counts > 1):
            slot = ds[first[np.argmax(counts > 1)]]
            dup = np.flatnonzero(np.all(ds == slot, axis=1))
            _fail("offsets", f"robot_{dup[0] + 1} and robot_{dup[1] + 1} have the same slot {tuple(slot.tolist())}")
        self._check_transform(m)

    def _check_transform(self, m: int) -> None:
        _items("transform", self.transform, MAX_SHAPE_CHANGES)
        if isinstance(self.transform, list):
            object.__setattr__(self, "transform", tuple(self.transform))
        for n, ch in enumerate(self.transform):
            if not isinstance(ch, ShapeChange):
                _fail(f"transform[{n}]", f"must be a table {{shape or offsets, from_s, to_s, ...}}, got "
                                         f"{type(ch).__name__} {_show(ch)}")
            if ch.offsets is not None:
                if len(ch.offsets) != m:
                    _fail(f"transform[{n}].offsets", f"must have {m} entries (one per robot), got {len(ch.offsets)}")
                d = np.round(np.asarray(ch.offsets, dtype=float), 9)
                if len(np.unique(d, axis=0)) < m:
                    _fail(f"transform[{n}].offsets", "two robots have the same slot")
            prev = self.transform[n - 1] if n else None
            # (to a nanometre: a direct change written as sums of its arc lengths must not fail on rounding)
            if prev is not None and (ch.start_s < prev.to_s - 1e-9 or ch.from_s < prev.end_s - 1e-9):
                _fail(f"transform[{n}].from_s",
                      f"{ch.from_s:g} m with blend {ch.blend:g} m overlaps transform[{n - 1}] (to_s {prev.to_s:g} m, "
                      f"blend out {prev.out_blend:g} m): a change may blend in only after the previous one's to_s and be in "
                      "force only after its blend out")

    def start_offsets(self) -> np.ndarray:
        """The slots in force at the leader's start (arc length 0), (M, 2) [m]: ``offsets`` unless a change of
        shape of ``transform`` has begun before it (the random start is drawn around these)."""
        base = np.asarray(self.offsets, dtype=float)
        out = base.copy()
        for ch in self.transform:
            w = float(ch.weight(0.0))
            if w > 0:
                out += w * (ch.target_offsets(base) - base)
        return out

    def _check_adjacency(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        _items("adjacency", self.adjacency, MAX_DENSE_ROBOTS)
        for i, row in enumerate(self.adjacency):
            _items(f"adjacency[{i}]", row, MAX_DENSE_ROBOTS)
        if len(self.adjacency) != m:
            _fail("adjacency", f"must have {m} rows (one per offset), got {len(self.adjacency)}")
        for i, row in enumerate(self.adjacency):
            if len(row) != m:
                _fail(f"adjacency[{i}]", f"must have {m} entries, got {len(row)}")
            for j, c in enumerate(row):
                if c not in (0, 1):  # (the loaders already rejected bools and non-integers; M^2 entries)
                    _fail(f"adjacency[{i}][{j}]", f"must be 0 or 1, got {_show(c)}")
            if row[i] != 0:
                _fail(f"adjacency[{i}][{i}]", "a robot cannot listen to itself (diagonal must be 0)")
        dst, src = np.nonzero(np.asarray(self.adjacency, dtype=float))
        return src.astype(np.int64), dst.astype(np.int64)

    def _check_edges(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        arr = self.edges.array
        src, dst = arr[:, 0], arr[:, 1]
        bad = np.flatnonzero((arr < 0).any(axis=1) | (arr >= m).any(axis=1))
        if len(bad):
            e = int(bad[0])
            _fail(f"edges[{e}]", f"robot indices must be in [0, {m - 1}] (0-based), got {list(arr[e])}")
        loops = np.flatnonzero(src == dst)
        if len(loops):
            e = int(loops[0])
            _fail(f"edges[{e}]", f"a robot cannot listen to itself, got {list(arr[e])}")
        key = dst * m + src
        order = np.argsort(key, kind="stable")
        dup = np.flatnonzero(key[order][1:] == key[order][:-1])
        if len(dup):
            a, b = sorted((int(order[dup[0]]), int(order[dup[0] + 1])))
            _fail(f"edges[{b}]", f"duplicate of edges[{a}] {list(arr[a])}")
        return src[order], dst[order]

    def graph_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The validated graph: ``edge_src`` (E,), ``edge_dst`` (E,) sorted by (dst, src), pinning (M,)."""
        return self._graph_arrays

    @property
    def num_robots(self) -> int:
        return len(self.offsets)


def reachable_from_leader(m: int, src: np.ndarray, dst: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """(M,) bool: which robots the leader's information reaches (pinned robots, then along j -> i). O(M + E)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import breadth_first_order

    pinned = np.flatnonzero(np.asarray(pinning) > 0)
    # node m is the leader, linked to every pinned robot
    rows = np.concatenate((np.asarray(src, dtype=np.int64), np.full(len(pinned), m)))
    cols = np.concatenate((np.asarray(dst, dtype=np.int64), pinned))
    g = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(m + 1, m + 1))
    order = breadth_first_order(g, m, directed=True, return_predecessors=False)
    reached = np.zeros(m + 1, dtype=bool)
    reached[order] = True
    return reached[:m]


@dataclass(frozen=True)
class InitialCondition:
    """Starting state of the followers.

    ``kind = "fixed"`` uses ``poses``. ``kind = "random"`` draws, from the reset seed,
    ``p_i = p_r + R_r (d_i + (lag + U(-lag_spread, lag_spread), U(-lateral_spread, lateral_spread)))`` (d_i the
    slot in force at the start: :meth:`Formation.start_offsets`),
    ``theta_i = theta_r + U(-heading_spread, heading_spread)``, ``v_i = U(speed_range)``; a robot is redrawn
    while it is closer than ``min_robot_distance`` to one already placed or closer than
    ``min_obstacle_distance`` to an obstacle centre (spec §2.1).
    """

    kind: Literal["fixed", "random"] = "random"
    """Initial-condition type."""
    poses: tuple[tuple[float, float, float, float], ...] = ()
    """Fixed start (px, py, theta, v) per follower, for ``kind = "fixed"``; |px|, |py| <= 1e6 m,
    |theta| <= 1e3 rad, |v| <= 1e3 m/s."""
    lag: float = -1.5
    """Mean longitudinal displacement from the slot in the leader frame [m], |lag| <= 1e6."""
    lag_spread: float = 1.5
    """Half-width of the longitudinal perturbation [m], in [0, 1e6]."""
    lateral_spread: float = 1.0
    """Half-width of the lateral perturbation [m], in [0, 1e6]."""
    heading_spread: float = 0.5
    """Half-width of the heading perturbation [rad], in [0, 1e3]."""
    speed_range: tuple[float, float] = (0.0, 1.0)
    """Initial speeds are uniform in this range [m/s]; low <= high, both in [-1e3, 1e3]."""
    min_robot_distance: float = 1.0
    """Rejection threshold between robots [m], in [0, 1e6]."""
    min_obstacle_distance: float = 2.0
    """Rejection threshold to obstacle centres [m], in [0, 1e6]."""
    max_tries: int = 1000
    """Redraws allowed per robot before giving up with an error, in [1, 10,000]."""

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or self.kind not in ("fixed", "random"):
            _fail("kind", f"must be 'fixed' or 'random', got {_show(self.kind)}")
        _items("poses", self.poses, MAX_ROBOTS)
        if self.kind == "fixed" and not len(self.poses):
            _fail("poses", "kind 'fixed' needs one pose per robot")
        for i, p in enumerate(self.poses):
            _point(f"poses[{i}]", p, "(px, py, theta, v)", _POSE4)
        _finite("lag", self.lag)
        for name in ("lag_spread", "lateral_spread", "min_robot_distance", "min_obstacle_distance"):
            _nonneg(name, getattr(self, name))
        _nonneg("heading_spread", self.heading_spread, MAX_ANGLE, "rad")
        _point("speed_range", self.speed_range, "(low, high)", ((MAX_RATE, "m/s"),) * 2)
        if self.speed_range[0] > self.speed_range[1]:
            _fail("speed_range", f"must be (low, high) with low <= high, got {_show(self.speed_range)}")
        _integer("max_tries", self.max_tries, 1, MAX_TRIES)


@dataclass(frozen=True)
class Limits:
    """Input bounds, and optional speed bounds applied by the plant."""

    accel_max: float = 3.0
    """|a| bound [m/s^2], in (0, 1e3]."""
    yaw_rate_max: float = 3.0
    """|omega| bound [rad/s], in (0, 1e3]."""
    speed_min: float | None = None
    """Plant clips v below this [m/s] (None: off, the spec default); in [-1e3, 1e3]."""
    speed_max: float | None = None
    """Plant clips v above this [m/s] (None: off); in [-1e3, 1e3]."""

    def __post_init__(self) -> None:
        _positive("accel_max", self.accel_max, MAX_RATE, "m/s^2")
        _positive("yaw_rate_max", self.yaw_rate_max, MAX_RATE, "rad/s")
        if self.speed_min is not None:
            _finite("speed_min", self.speed_min, MAX_RATE, "m/s")
        if self.speed_max is not None:
            _finite("speed_max", self.speed_max, MAX_RATE, "m/s")
        if self.speed_min is not None and self.speed_max is not None and self.speed_min > self.speed_max:
            _fail("speed_min", f"must be <= speed_max, got {self.speed_min} > {self.speed_max}")


@dataclass(frozen=True)
class Cost:
    """Quadratic stage-cost weights: ``Q_i = blkdiag_{j in N_i}(diag(q))``, ``R_i = diag(r)`` (eq. 5)."""

    q: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Weights on (e_x, e_y, e_theta, e_v) of every state in x_Ni, each in [1e-6, 1e6]."""
    r: tuple[float, float] = (1.0, 1.0)
    """Weights on (a, omega), each in [1e-6, 1e6]."""

    def __post_init__(self) -> None:
        for name, n in (("q", 4), ("r", 2)):
            w = getattr(self, name)
            if not isinstance(w, (tuple, list, np.ndarray)) or len(w) != n:
                _fail(name, f"must have {n} weights, got {_show(w)}")
            for v in w:
                _real(name, v, *WEIGHT_RANGE)


@dataclass(frozen=True)
class Safety:
    """Collision geometry and the constraint/activation radii of spec §3.1."""

    robot_radius: float = 0.20
    """Physical robot radius [m]. All radii and margins of this class are > 0 (margin >= 0) and <= 1e6 m."""
    obstacle_margin: float = 0.05
    """Constraint radius around an obstacle is ``obstacle.radius + robot_radius + obstacle_margin`` [m]."""
    obstacle_activation: float = 1.0
    """Activation radius is the constraint radius plus this [m]."""
    robot_constraint_radius: float = 0.50
    """Inter-robot constraint radius r_c [m] (>= 2 robot radii)."""
    robot_activation_radius: float = 0.90
    """Inter-robot activation radius rho_c [m] (> r_c)."""
    sensing_radius: float = 2.0
    """Robots within this distance form the collision set C_i and are observed [m]."""
    obstacle_sensing_radius: float = 5.0
    """Obstacles within this distance of a robot appear in its observation [m]."""

    def __post_init__(self) -> None:
        _positive("robot_radius", self.robot_radius)
        _nonneg("obstacle_margin", self.obstacle_margin)
        _positive("obstacle_activation", self.obstacle_activation)
        _positive("robot_constraint_radius", self.robot_constraint_radius)
        _positive("robot_activation_radius", self.robot_activation_radius)
        _positive("sensing_radius", self.sensing_radius)
        _positive("obstacle_sensing_radius", self.obstacle_sensing_radius)
        if self.robot_constraint_radius < 2 * self.robot_radius:
            _fail("robot_constraint_radius",
                  f"must be >= 2 * robot_radius = {2 * self.robot_radius}, got {self.robot_constraint_radius}")
        if self.robot_activation_radius <= self.robot_constraint_radius:
            _fail("robot_activation_radius",
                  f"must be > robot_constraint_radius = {self.robot_constraint_radius}, "
                  f"got {self.robot_activation_radius}")
        if self.sensing_radius < self.robot_activation_radius:
            _fail("sensing_radius",
                  f"must be >= robot_activation_radius = {self.robot_activation_radius}, got {self.sensing_radius}")


@dataclass(frozen=True)
class Delay:
    """How old each received neighbour/leader message is, in steps (drawn per message and step).

    ``kind = "fixed"``: exactly ``steps`` (a radio with a constant latency); ``"uniform"``: ``U{0..steps}``;
    ``"none"``: 0. Early in an episode a message cannot be older than the episode (the age is min(d, k)).
    """

    kind: Literal["none", "fixed", "uniform"] = "uniform"
    """Delay distribution."""
    steps: int = 0
    """The fixed delay, or the largest uniform one [steps], in [0, 100]."""

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or self.kind not in ("none", "fixed", "uniform"):
            _fail("kind", f"must be 'none', 'fixed' or 'uniform', got {_show(self.kind)}")
        _integer("steps", self.steps, 0, MAX_DELAY, "steps")

    @property
    def max_steps(self) -> int:
        return 0 if self.kind == "none" else self.steps


@dataclass(frozen=True)
class Imperfections:
    """Opt-in real-world effects (spec §2.2). All off by default."""

    delay_max: int = 0
    """Shorthand for ``delay = {kind = "uniform", steps = delay_max}``: each received neighbour/leader message is
    ``U{0..delay_max}`` steps old; in [0, 100]. Give either this or ``delay``."""
    delay: Delay | None = None
    """Message delay (fixed, uniform or none); see :class:`Delay`. None: ``delay_max`` decides."""
    drop_prob: float = 0.0
    """Probability per step that a link which is up starts losing messages (the receiver keeps the last one
    it got); in [0, 1)."""
    drop_burst: int = 1
    """Consecutive steps a link stays down once it starts losing messages (1: independent drops; a burst of
    b steps models an occlusion or interference), in [1, 1000]."""
    noise_std: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Gaussian measurement noise (sigma_p [m], sigma_theta [rad], sigma_v [m/s]) on every measured pose;
    each in [0, 1e3]."""

    def __post_init__(self) -> None:
        _integer("delay_max", self.delay_max, 0, MAX_DELAY, "steps")
        if self.delay is not None:
            if not isinstance(self.delay, Delay):
                _fail("delay", f"must be a table {{kind, steps}}, got {type(self.delay).__name__} {_show(self.delay)}")
            if self.delay_max:
                _fail("delay", "give either 'delay' or 'delay_max', not both")
        _real("drop_prob", self.drop_prob, 0.0, 1.0)
        if not self.drop_prob < 1.0:
            _fail("drop_prob", f"must be in [0, 1), got {self.drop_prob}")
        _integer("drop_burst", self.drop_burst, 1, 1000, "steps")
        _point("noise_std", self.noise_std, "(sigma_p, sigma_theta, sigma_v)", ((MAX_RATE, ""),) * 3)
        for v in self.noise_std:
            _nonneg("noise_std", v, MAX_RATE, "")

    @property
    def delay_model(self) -> Delay:
        """The effective :class:`Delay` (``delay``, or the uniform one of ``delay_max``)."""
        return self.delay if self.delay is not None else Delay("uniform", self.delay_max)

    @property
    def max_delay(self) -> int:
        """Largest message age a delay can produce [steps] (the env keeps this many past measurements)."""
        return self.delay_model.max_steps

    @property
    def active(self) -> bool:
        return self.max_delay > 0 or self.drop_prob > 0 or any(v > 0 for v in self.noise_std)


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario. Build with :func:`load_scenario`, :func:`make_scenario` or directly."""

    name: str
    """Identifier, shown in renders and metrics (1 to 200 characters)."""
    formation: Formation
    """Offsets and communication graph."""
    reference: Reference = field(default_factory=Reference)
    """Virtual leader path."""
    obstacles: tuple[Obstacle, ...] = ()
    """Static circular obstacles (at most 1,000)."""
    initial: InitialCondition = field(default_factory=InitialCondition)
    """Starting state of the followers."""
    dt: float = 0.05
    """Sampling interval Δt [s], in [1e-4, 10]."""
    horizon: int = 20
    """Prediction horizon N [steps] published to model-based controllers, in [1, 1000]."""
    duration: float = 60.0
    """Episode length [s], in (0, 1e7]; the episode truncates after ``round(duration / dt)`` steps, which must
    be in [1, 1,000,000]."""
    integrator: Literal["euler", "semi_implicit", "rk4"] = "euler"
    """Plant integrator (spec §1.2); ``rk4`` uses ``rk4_substeps`` sub-steps."""
    rk4_substeps: int = 10
    """Sub-steps of the RK4 plant, in [1, 100]."""
    limits: Limits = field(default_factory=Limits)
    """Input and speed limits."""
    cost: Cost = field(default_factory=Cost)
    """Stage-cost weights."""
    safety: Safety = field(default_factory=Safety)
    """Collision geometry and constraint radii."""
    imperfections: Imperfections = field(default_factory=Imperfections)
    """Message delay, drops and measurement noise."""
    terminate_on_collision: bool = False
    """End the episode (all agents terminated) at the first physical collision."""
    max_observed_obstacles: int = 4
    """Obstacle slots in each observation (nearest first, padded), in [0, 128]."""
    max_observed_robots: int = 4
    """Nearby-robot slots in each observation (nearest first, padded), in [0, 128]."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not 1 <= len(self.name) <= MAX_NAME_CHARS:
            _fail("name", f"must be a string of 1 to {MAX_NAME_CHARS} characters, got {_show(self.name)}")
        for name, cls in (("formation", Formation), ("reference", Reference), ("initial", InitialCondition),
                          ("limits", Limits), ("cost", Cost), ("safety", Safety),
                          ("imperfections", Imperfections)):
            if not isinstance(getattr(self, name), cls):
                _fail(name, f"must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")
        _items("obstacles", self.obstacles, MAX_OBSTACLES)
        if self.formation.num_robots * len(self.obstacles) > MAX_ROBOT_OBSTACLE_PAIRS:
            _fail("obstacles", f"{len(self.obstacles)} obstacles x {self.formation.num_robots} robots exceeds "
                               f"{MAX_ROBOT_OBSTACLE_PAIRS:,} robot-obstacle pairs (the env's per-step arrays)")
        for i, ob in enumerate(self.obstacles):
            if not isinstance(ob, Obstacle):
                _fail(f"obstacles[{i}]", f"must be an Obstacle, got {type(ob).__name__} {_show(ob)}")
        _real("dt", self.dt, *DT_RANGE, "s")
        _integer("horizon", self.horizon, 1, MAX_HORIZON, "steps")
        _positive("duration", self.duration, MAX_DURATION, "s")
        if not 1 <= self.num_steps <= MAX_STEPS:
            _fail("duration", f"duration / dt must give 1 to {MAX_STEPS:,} steps, got {self.duration} / {self.dt} "
                              f"= {self.num_steps:,}")
        if not isinstance(self.integrator, str) or self.integrator not in ("euler", "semi_implicit", "rk4"):
            _fail("integrator", f"must be 'euler', 'semi_implicit' or 'rk4', got {_show(self.integrator)}")
        _integer("rk4_substeps", self.rk4_substeps, 1, MAX_RK4_SUBSTEPS)
        if not isinstance(self.terminate_on_collision, (bool, np.bool_)):
            _fail("terminate_on_collision", f"must be true or false, got {_show(self.terminate_on_collision)}")
        _integer("max_observed_obstacles", self.max_observed_obstacles, 0, MAX_OBSERVED)
        _integer("max_observed_robots", self.max_observed_robots, 0, MAX_OBSERVED)
        m = self.formation.num_robots
        for n, ch in enumerate(self.formation.transform):
            if ch.shape == "single_file" and ch.spacing < self.safety.robot_constraint_radius:
                _fail(f"formation.transform[{n}].spacing", f"must be >= safety.robot_constraint_radius = "
                      f"{self.safety.robot_constraint_radius:g} m (robots of the file would violate it), "
                      f"got {ch.spacing:g}")
        if self.initial.kind == "fixed":
            if len(self.initial.poses) != m:
                _fail("initial.poses", f"must have one pose per robot ({m}), got {len(self.initial.poses)}")
            self._check_start(np.asarray(self.initial.poses, dtype=float))
        elif self.obstacles:
            self._check_random_start_area()

    def _check_start(self, poses: np.ndarray) -> None:
        """Reject a start inside an obstacle or with overlapping robots."""
        r = self.safety.robot_radius
        p = poses[:, :2]
        if self.obstacles:
            centers = np.array([o.center for o in self.obstacles], dtype=float)
            limit = np.array([o.radius for o in self.obstacles]) + r
            d = np.hypot(*(p[:, None, :] - centers[None]).transpose(2, 0, 1))           # (M, K)
            bad = np.argwhere(d < limit)
            if len(bad):
                i, k = bad[0]
                _fail(f"initial.poses[{i}]", f"robot_{i + 1} starts inside obstacles[{k}] "
                                             f"(distance {d[i, k]:.3f} m < {limit[k]:.3f} m)")
        # the nearest pair only (a KD-tree, so a 1000-robot start is checked in milliseconds)
        if len(p) > 1:
            from scipy.spatial import cKDTree
            dist, idx = cKDTree(p).query(p, k=2)
            i = int(np.argmin(dist[:, 1]))
            if dist[i, 1] < 2 * r:
                a, b = sorted((i, int(idx[i, 1])))
                _fail(f"initial.poses[{a}]", f"robot_{a + 1} overlaps robot_{b + 1} at start "
                                             f"(distance {dist[i, 1]:.3f} m < {2 * r:.3f} m)")

    def _check_random_start_area(self, grid: int = 7) -> None:
        """Reject a random start whose area (``initial``'s rectangle around a robot's slot) lies entirely within
        ``min_obstacle_distance`` of obstacle centres: the draws at reset could never place that robot.

        Checked on a ``grid`` x ``grid`` lattice of the rectangle, and only for robots whose rectangle comes
        within reach of an obstacle (a KD-tree query), so a 100,000-robot scenario is checked in milliseconds.
        A rectangle blocked but for slivers between lattice points passes here; reset then says which obstacle
        rejected the draws.
        """
        from scipy.spatial import cKDTree

        ic, ref = self.initial, self.reference
        reach = ic.min_obstacle_distance
        if reach <= 0:
            return
        centers = np.array([o.center for o in self.obstacles], dtype=float)
        c, s = math.cos(ref.start[2]), math.sin(ref.start[2])
        rot = np.array([[c, -s], [s, c]])
        slots = self.formation.start_offsets() + (ic.lag, 0.0)      # rectangle centres, leader frame
        mid = np.asarray(ref.start[:2]) + slots @ rot.T
        half = math.hypot(ic.lag_spread, ic.lateral_spread)
        tree = cKDTree(centers)
        near = np.flatnonzero(tree.query(mid, distance_upper_bound=half + reach)[0] <= half + reach)
        if not len(near):
            return
        u = np.linspace(-1.0, 1.0, grid)
        lattice = np.stack(np.meshgrid(u * ic.lag_spread, u * ic.lateral_spread), -1).reshape(-1, 2)   # (G², 2)
        for start in range(0, len(near), 4096):                    # bounded memory for any M
            rows = near[start:start + 4096]
            pts = (slots[rows, None, :] + lattice[None]) @ rot.T + np.asarray(ref.start[:2])   # (n, G², 2)
            dist, which = tree.query(pts.reshape(-1, 2))
            blocked = (dist < reach).reshape(len(rows), -1).all(axis=1)
            if blocked.any():
                i = int(rows[np.argmax(blocked)])
                ks = sorted(set(which.reshape(len(rows), -1)[np.argmax(blocked)].tolist()))
                names = ", ".join(f"obstacles[{k}] at {tuple(round(float(x), 3) for x in centers[k])}" for k in ks[:3])
                _fail("obstacles" if len(ks) > 1 else f"obstacles[{ks[0]}]",
                      f"blocks the random start area of robot_{i + 1}: every start there is closer than "
                      f"initial.min_obstacle_distance = {reach:g} m to {names}; move the obstacle, or shrink "
                      "initial.min_obstacle_distance or move the start (initial.lag, reference.start)")

    @property
    def num_robots(self) -> int:
        """Number of followers M."""
        return self.formation.num_robots

    @property
    def reference_mode(self) -> str:
        """``formation.reference`` resolved: as given, else ``"slot"`` on a curved reference (``arc`` with a
        non-zero yaw rate, ``waypoints``) and ``"leader"`` on a straight one."""
        if self.formation.reference is not None:
            return self.formation.reference
        ref = self.reference
        curved = ref.kind == "waypoints" or (ref.kind == "arc" and ref.yaw_rate != 0.0)
        return "slot" if curved else "leader"

    @property
    def num_steps(self) -> int:
        """Episode length in steps."""
        return int(round(self.duration / self.dt))

    def replace(self, **overrides: Any) -> "Scenario":
        """A copy with some fields changed, validated like a loaded file.

        Nested parts take dicts that are merged into the current values, e.g.
        ``scn.replace(dt=0.1, imperfections={"delay_max": 2})``.
        """
        data = to_dict(self)
        for key, val in overrides.items():
            if isinstance(val, dict) and isinstance(data.get(key), dict):
                data[key] = {**data[key], **val}
            elif dataclasses.is_dataclass(val):
                data[key] = to_dict(val)
            elif key == "obstacles" and val is not None:
                _items("obstacles", val, MAX_OBSTACLES)
                data[key] = [to_dict(o) if dataclasses.is_dataclass(o) else _obstacle_dict(o, f"obstacles[{i}]")
                             for i, o in enumerate(val)]
            else:
                data[key] = val
        return from_dict(data)


def _obstacle_dict(o: Any, path: str = "obstacles") -> dict:
    if isinstance(o, dict):
        return o
    if isinstance(o, (tuple, list, np.ndarray)) and not (isinstance(o, np.ndarray) and o.ndim == 0) \
            and len(o) == 3:
        return {"center": [o[0], o[1]], "radius": o[2]}
    _fail(path, f"expected (x, y, radius) or a table, got {type(o).__name__} {_show(o)}")


# --------------------------------------------------------------------------------------------------
# dict <-> dataclass
# --------------------------------------------------------------------------------------------------


def to_dict(obj: Any) -> Any:
    """Plain dict/list form of a scenario (TOML/JSON serialisable; None values dropped)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if getattr(obj, f.name) is not None}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            _fail(path, f"must be a table, got {type(value).__name__} {_show(value)}")
        return _build(tp, value, path)
    if tp is EdgeList:
        return EdgeList.parse(value, path)
    if origin is typing.Union or (sys.version_info >= (3, 10) and origin is getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, path)
    if origin is Literal:
        if not isinstance(value, str) or value not in args:
            _fail(path, f"must be one of {', '.join(repr(a) for a in args)}, got {_show(value)}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            _fail(path, f"must be an array, got {type(value).__name__} {_show(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            # the generic cap; each field's own (robots, obstacles, waypoints) is checked by its class
            _items(path, value, max(MAX_ROBOTS, MAX_OBSTACLES, MAX_WAYPOINTS))
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            _fail(path, f"must have {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            _fail(path, f"must be a number, got {type(value).__name__} {_show(value)}")
        try:
            return float(value)
        except OverflowError:  # an integer beyond the float range, e.g. 10**400
            _fail(path, f"must be finite, got {_show(value)}")
    if tp is int:
        # a float is refused even when integral: 1e308 or 2.0 in an integer field is a mistake in the file
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(path, f"must be an integer, got {type(value).__name__} {_show(value)}")
        return int(value)
    if tp is bool:
        if not isinstance(value, bool):
            _fail(path, f"must be true or false, got {type(value).__name__} {_show(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            _fail(path, f"must be a string, got {type(value).__name__} {_show(value)}")
        return value
    raise TypeError(f"unsupported field type {tp!r} at {path}")  # internal: a new field type was added


def _build(cls: type, data: dict, path: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    prefix = f"{path}." if path else ""
    for key in data:
        if key not in names:
            shown = key if isinstance(key, str) and key.isprintable() and len(key) <= 60 else _show(key)
            _fail(f"{prefix}{shown}", f"unknown key (expected one of: {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _convert(hints[f.name], data[f.name], f"{prefix}{f.name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            _fail(f"{prefix}{f.name}", "missing (required)")
    try:
        return cls(**kwargs)
    except ScenarioError as err:
        msg = str(err)
        if path and msg.startswith("scenario field '"):
            msg = f"scenario field '{path}." + msg[len("scenario field '"):]
        raise ScenarioError(msg) from None


def from_dict(data: dict) -> Scenario:
    """Build and validate a :class:`Scenario` from a plain dict (as read from TOML).

    Raises:
        ScenarioError: a missing, unknown, wrongly typed or out-of-range field (named in the message).
    """
    if not isinstance(data, dict):
        raise ScenarioError(f"a scenario must be a table (dict), got {type(data).__name__} {_show(data)}")
    data = dict(data)
    if "formation" in data and isinstance(data["formation"], dict):
        data["formation"] = _expand_formation(data["formation"])
    if "obstacles" in data and isinstance(data["obstacles"], list):
        _items("obstacles", data["obstacles"], MAX_OBSTACLES)
        data["obstacles"] = [_obstacle_dict(o, f"obstacles[{i}]") for i, o in enumerate(data["obstacles"])]
        if any(isinstance(o, dict) and "along" in o for o in data["obstacles"]):
            data["obstacles"] = _place_on_path(data)
    return _build(Scenario, data, "")


GRAPH_KINDS = ("paper", "chain", "star", "knn")


MAX_ALONG_STEPS = 2_000_000
"""Plan steps integrated to place a path-relative obstacle (arc length / (v_r dt)); larger needs a coarser dt."""


def _place_on_path(data: dict) -> list:
    """Resolve ``{along, lateral, radius}`` obstacles into centres on the scenario's reference path.

    ``along`` is the arc length [m] travelled by the leader from its start, ``lateral`` the offset [m] to
    the left of the path's heading there (negative: right). The path is the scenario's own plan (its dt, so
    a waypoint path is the one the env follows), interpolated linearly between steps.
    """
    ref = data.get("reference", {})
    ref = _convert(Reference, to_dict(ref) if dataclasses.is_dataclass(ref) else ref, "reference")
    dt = _real("dt", data.get("dt", 0.05), *DT_RANGE, "s")
    out, wanted = [], []
    for i, o in enumerate(data["obstacles"]):
        if not (isinstance(o, dict) and "along" in o):
            out.append(o)
            continue
        path = f"obstacles[{i}]"
        extra = set(o) - {"along", "lateral", "radius"}
        if extra:
            _fail(f"{path}.{sorted(extra)[0]}", "unknown key of a path-relative obstacle "
                                                "(expected along, lateral, radius; 'center' is the alternative)")
        along = _real(f"{path}.along", o["along"], 0.0, MAX_COORD, "m")
        lateral = _real(f"{path}.lateral", o.get("lateral", 0.0), -MAX_COORD, MAX_COORD, "m")
        if "radius" not in o:
            _fail(f"{path}.radius", "missing (required)")
        wanted.append((len(out), along, lateral))
        out.append({"center": None, "radius": o["radius"]})
    if ref.speed <= 0:
        _fail("reference.speed", "must be > 0 to place obstacles by arc length ('along')")
    s_max = max(a for _, a, _ in wanted)
    steps = int(math.ceil(s_max / (ref.speed * dt))) + 1
    if steps > MAX_ALONG_STEPS:
        _fail("obstacles", f"'along' = {s_max:g} m needs {steps:,} plan steps of dt = {dt:g} s "
                           f"(at most {MAX_ALONG_STEPS:,}); use a larger dt or a shorter distance")
    q, _ = ref.plan(dt, steps)
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(q[:, :2], axis=0).T))))
    for idx, along, lateral in wanted:
        k = min(int(np.searchsorted(arc, along, side="right")) - 1, len(arc) - 2)
        seg = arc[k + 1] - arc[k]
        t = 0.0 if seg <= 0 else (along - arc[k]) / seg
        p = q[k, :2] + t * (q[k + 1, :2] - q[k, :2])
        th = q[k, 2] + t * _wrap(q[k + 1, 2] - q[k, 2])
        out[idx]["center"] = [float(p[0] - lateral * math.sin(th)), float(p[1] + lateral * math.cos(th))]
    return out


def _expand_formation(f: dict) -> dict:
    """Expand the file forms of the graph into the :class:`Formation` fields.

    ``graph = "paper" | "chain" | "star"`` (with ``columns``, default 2) or ``graph = "knn"`` (with ``k``,
    default 3) replaces ``adjacency``/``edges``/``pinning``; ``pinned = [i, ...]`` (0-based) replaces
    ``pinning``. Everything is built as arrays: O(M + E).
    """
    f = dict(f)
    if not any(key in f for key in ("graph", "adjacency", "edges")):
        _fail("formation.graph", "missing: give 'graph' (a named graph: " + ", ".join(map(repr, GRAPH_KINDS))
              + "), 'adjacency' (dense) or 'edges' (edge list)")
    graph = f.pop("graph", None)
    columns = f.pop("columns", None)
    k = f.pop("k", None)
    if graph is None and (columns is not None or k is not None):
        _fail("formation.columns" if columns is not None else "formation.k", "only used with 'graph'")
    offsets = f.get("offsets")
    if "pinned" in f:
        if "pinning" in f or graph is not None:
            _fail("formation.pinned", "give one of 'pinned' (indices), 'pinning' (0/1 per robot) or 'graph'")
        if not isinstance(offsets, (list, tuple, np.ndarray)):
            _fail("formation.offsets", "missing (required with 'pinned')")
        f["pinning"] = _pinned_to_pinning(f.pop("pinned"), len(offsets), "formation.pinned")
    if graph is not None:
        if "adjacency" in f or "pinning" in f or "edges" in f:
            _fail("formation.graph", "give either 'graph' or 'adjacency'/'edges' and 'pinning', not both")
        if not isinstance(offsets, (list, tuple, np.ndarray)):
            _fail("formation.offsets", "missing (required to build a named graph)")
        _items("formation.offsets", offsets, MAX_ROBOTS)
        if not isinstance(graph, str) or graph not in GRAPH_KINDS:
            _fail("formation.graph", f"must be one of {', '.join(map(repr, GRAPH_KINDS))}, got {_show(graph)}")
        if graph == "knn":
            if columns is not None:
                _fail("formation.columns", "not used by graph 'knn' (give 'k')")
            k = _integer("formation.k", 3 if k is None else k, 1, MAX_KNN)
            pts = np.asarray(offsets, dtype=float) if _numeric_pairs(offsets) else None
            if pts is None:
                return f                      # let Formation name the bad offset
            edges, pin = knn_edges(pts, k)
        else:
            if k is not None:
                _fail("formation.k", f"not used by graph {graph!r} (give 'columns')")
            columns = _integer("formation.columns", 2 if columns is None else columns, 1, MAX_ROBOTS)
            edges, pin = column_edges(len(offsets), graph, columns)
        f["edges"], f["pinning"] = edges, tuple(pin.tolist())
    return f


def _numeric_pairs(offsets: Any) -> bool:
    try:
        arr = np.asarray(offsets)
    except (ValueError, TypeError):
        return False
    return arr.dtype.kind in "iuf" and arr.ndim == 2 and arr.shape[1] == 2 and bool(np.isfinite(arr).all())


def _pinned_to_pinning(pinned: Any, m: int, path: str) -> tuple[int, ...]:
    _items(path, pinned, MAX_ROBOTS)
    for n, i in enumerate(pinned):
        _integer(f"{path}[{n}]", i, 0, max(m - 1, 0), "(0-based robot index)")
    pin = np.zeros(m, dtype=int)
    idx = np.asarray(pinned, dtype=np.int64)
    if len(np.unique(idx)) != len(idx):
        _fail(path, f"lists a robot twice: {_show(list(pinned))}")
    pin[idx] = 1
    return tuple(pin.tolist())


def column_edges(m: int, kind: str = "paper", columns: int = 2, path: str = "graph"
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Edges and pinning for robots numbered row by row in ``columns`` columns (spec §2.1), as arrays.

    ``paper``: front row pinned, row partners listen to each other, each robot listens to the one ahead
    in its column. ``chain``: front row pinned, each robot listens only to the one ahead in its column.
    ``star``: every robot pinned, no edges.

    Returns:
        edges (E, 2) int64 of ``[j, i]`` (i receives j), sorted by (i, j); pinning (M,) int64 of s_i.
    """
    if not isinstance(kind, str) or kind not in ("paper", "chain", "star"):
        _fail(path, f"must be 'paper', 'chain' or 'star', got {_show(kind)}")
    i = np.arange(m, dtype=np.int64)
    row, col = np.divmod(i, columns)
    if kind == "star":
        return np.zeros((0, 2), dtype=np.int64), np.ones(m, dtype=np.int64)
    pin = (row == 0).astype(np.int64)
    dst = [i[row > 0]]
    src = [i[row > 0] - columns]
    if kind == "paper":
        for c in range(columns):         # the row partner in column c (short loop: columns << M)
            j = row * columns + c
            ok = (j != i) & (j < m)
            dst.append(i[ok])
            src.append(j[ok])
    dst_a, src_a = np.concatenate(dst), np.concatenate(src)
    order = np.lexsort((src_a, dst_a))
    return np.stack((src_a[order], dst_a[order]), axis=1), pin


def knn_edges(offsets: np.ndarray, k: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A nearest-neighbour graph over the slots: robot i listens to the ``k`` slots nearest its own (ties by
    index). The robots of the front rank (largest forward offset) are pinned, and so is the front-most robot
    of any group the leader's information would not otherwise reach. O(M log M) (one KD-tree).

    Returns:
        edges (E, 2) int64 of ``[j, i]``, sorted by (i, j); pinning (M,) int64.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(offsets, dtype=float)
    m = len(pts)
    kk = min(k, m - 1)
    pin = (pts[:, 0] == pts[:, 0].max()).astype(np.int64)
    if kk < 1:
        return np.zeros((0, 2), dtype=np.int64), pin
    _, idx = cKDTree(pts).query(pts, k=kk + 1)
    idx = np.asarray(idx).reshape(m, kk + 1)
    dst = np.repeat(np.arange(m, dtype=np.int64), kk + 1)
    src = idx.reshape(-1).astype(np.int64)
    keep = src != dst                       # the query returns each point itself (or a twin slot) first
    src, dst = src[keep], dst[keep]
    # exactly k per robot: a robot whose own index was not among the first kk + 1 results loses the farthest
    first = np.ones(len(dst), dtype=bool)
    first[1:] = dst[1:] != dst[:-1]
    rank = np.arange(len(dst)) - np.maximum.accumulate(np.where(first, np.arange(len(dst)), 0))
    src, dst = src[rank < kk], dst[rank < kk]
    order = np.lexsort((src, dst))
    src, dst = src[order], dst[order]
    front = np.argsort(-pts[:, 0], kind="stable")       # front-most first
    while True:
        reached = reachable_from_leader(m, src, dst, pin)
        if reached.all():
            break
        pin[front[~reached[front]][0]] = 1
    return np.stack((src, dst), axis=1), pin


def column_graph(m: int, kind: str = "paper", columns: int = 2, path: str = "graph"
                 ) -> tuple[list[list[int]], list[int]]:
    """Dense adjacency and pinning lists of :func:`column_edges` (small teams: M <= 1,024)."""
    _integer("num_robots", m, 1, MAX_DENSE_ROBOTS)
    edges, pin = column_edges(m, kind, columns, path)
    adj = np.zeros((m, m), dtype=int)
    adj[edges[:, 1], edges[:, 0]] = 1
    return adj.tolist(), pin.tolist()


# --------------------------------------------------------------------------------------------------
# Presets and loading
# --------------------------------------------------------------------------------------------------


def column_offsets(m: int, lateral: float = 2.0, longitudinal: float = 1.0, columns: int = 2
                   ) -> list[tuple[float, float]]:
    """Offsets of ``columns`` files ``lateral`` m apart and rows ``longitudinal`` m apart, leader at the
    centre of the front row (spec §2.1 interpretation A). Robot i (0-based) is in row i // columns."""
    out = []
    for i in range(m):
        row, col = divmod(i, columns)
        y = (columns - 1) / 2 * lateral - col * lateral
        out.append((-longitudinal * row + 0.0, y + 0.0))  # + 0.0: no '-0.0' in saved files
    return out


_PART_TYPES = {"reference": Reference, "initial": InitialCondition, "limits": Limits, "cost": Cost,
               "safety": Safety, "imperfections": Imperfections}
"""The nested parts of a :class:`Scenario`, each given to :func:`make_scenario` as an instance or a dict."""


def make_scenario(
    num_robots: int = 8,
    *,
    name: str | None = None,
    graph: str = "paper",
    columns: int = 2,
    k: int = 3,
    lateral_spacing: float = 2.0,
    longitudinal_spacing: float = 1.0,
    obstacles: Sequence[tuple[float, float, float]] = (),
    path_obstacles: Sequence[tuple[float, float, float]] = (),
    reference: Reference | dict | None = None,
    initial: InitialCondition | dict | None = None,
    formation_reference: str | None = None,
    transform: Sequence[ShapeChange | dict] = (),
    **overrides: Any,
) -> Scenario:
    """A formation of any size: ``columns`` files x ceil(M / columns) rows (spec §2.3).

    Args:
        num_robots: M, the number of followers (>= 1).
        graph: ``"paper"``, ``"chain"``, ``"star"`` (see :func:`column_edges`) or ``"knn"`` (see
            :func:`knn_edges`, with ``k``). The graph is built as an edge list: O(M + E).
        columns: files in the formation.
        lateral_spacing, longitudinal_spacing: slot spacing [m].
        obstacles: (x, y, radius) triples [m].
        path_obstacles: (along, lateral, radius) triples [m], placed relative to the reference path: ``along``
            its arc length from the leader's start, ``lateral`` to the left of it (any reference kind).
        formation_reference: ``formation.reference`` (``"slot"``, ``"leader"``; None: by curvature).
        transform: ``formation.transform``: changes of shape along the reference (:class:`ShapeChange` or dicts
            of its fields).
        reference: a :class:`Reference` or a dict of its fields (default: straight line from (-8, 1)).
        initial: an :class:`InitialCondition` or dict (default: seeded random start).
        **overrides: any other :class:`Scenario` field (``dt``, ``duration``, ``imperfections``...).
    """
    num_robots = _integer("num_robots", num_robots, 1, MAX_ROBOTS)
    columns = _integer("columns", columns, 1, MAX_ROBOTS)
    if not isinstance(graph, str) or graph not in GRAPH_KINDS:
        _fail("graph", f"must be one of {', '.join(map(repr, GRAPH_KINDS))}, got {_show(graph)}")
    k = _integer("k", k, 1, MAX_KNN)
    _positive("lateral_spacing", lateral_spacing)
    _positive("longitudinal_spacing", longitudinal_spacing)
    _items("obstacles", obstacles, MAX_OBSTACLES)
    _items("path_obstacles", path_obstacles, MAX_OBSTACLES)
    offsets = column_offsets(num_robots, lateral_spacing, longitudinal_spacing, columns)
    if graph == "knn":
        edges, pin = knn_edges(np.asarray(offsets, dtype=float), k)
    else:
        edges, pin = column_edges(num_robots, graph, columns, path="graph")
    obst = [_obstacle_dict(o, f"obstacles[{i}]") for i, o in enumerate(obstacles)]
    for i, o in enumerate(path_obstacles):
        if not isinstance(o, (tuple, list, np.ndarray)) or (isinstance(o, np.ndarray) and o.ndim != 1) \
                or len(o) != 3:
            _fail(f"path_obstacles[{i}]", f"expected (along, lateral, radius), got {_show(o)}")
        obst.append({"along": o[0], "lateral": o[1], "radius": o[2]})
    data: dict[str, Any] = {
        "name": name or f"formation_{num_robots}",
        "formation": {"offsets": offsets, "edges": EdgeList.parse(edges, "formation.edges"),
                      "pinning": tuple(pin.tolist())},
        "obstacles": obst,
    }
    if formation_reference is not None:
        data["formation"]["reference"] = formation_reference
    if transform:
        _items("transform", transform, MAX_SHAPE_CHANGES)
        data["formation"]["transform"] = [_part(f"transform[{n}]", ch, ShapeChange) for n, ch in enumerate(transform)]
    if reference is not None:
        data["reference"] = _part("reference", reference, Reference)
    if initial is not None:
        data["initial"] = _part("initial", initial, InitialCondition)
    for key, v in overrides.items():
        if key == "formation":
            _fail("formation", "is built by make_scenario (from num_robots, graph, columns, spacings); "
                               "use Scenario.replace(formation=...) on its result")
        cls = _PART_TYPES.get(key)
        data[key] = _part(key, v, cls) if cls is not None else to_dict(v) if dataclasses.is_dataclass(v) else v
    return from_dict(data)


def _part(path: str, value: Any, cls: type) -> dict:
    """A nested part given to :func:`make_scenario`: an instance of ``cls`` or a dict of its fields."""
    if isinstance(value, cls):
        return to_dict(value)
    if isinstance(value, Mapping):
        return dict(value)
    _fail(path, f"must be {cls.__name__}(...) or a dict of its fields, got {type(value).__name__} {_show(value)}")


def builtin_scenarios() -> list[str]:
    """Names accepted by :func:`load_scenario` besides file paths."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(path_or_name: str | Path | Scenario) -> Scenario:
    """Load a scenario by built-in name (``"paper_sim"``, ``"paper_real"``, ...) or from a TOML file.

    Raises:
        ScenarioError: unknown name, unreadable, oversized (> 16 MiB), non-UTF-8, too deeply nested or malformed
            file, or any invalid field (the message names the field and the value).
    """
    if isinstance(path_or_name, Scenario):
        return path_or_name
    if not isinstance(path_or_name, (str, os.PathLike)):
        raise ScenarioError(f"a scenario is a built-in name, a .toml path or a Scenario, got "
                            f"{type(path_or_name).__name__} {_show(path_or_name)}")
    if "\0" in str(path_or_name):
        raise ScenarioError(f"unknown scenario {_show(str(path_or_name))}: the name contains a NUL character")
    text_path = Path(path_or_name)
    shown = _show_path(path_or_name)
    try:
        exists = text_path.exists()
        if text_path.suffix != ".toml" and not exists:
            builtin = SCENARIO_DIR / f"{path_or_name}.toml"
            if "/" in str(path_or_name) or not builtin.exists():
                raise ScenarioError(
                    f"unknown scenario {shown}: not a built-in ({', '.join(builtin_scenarios())}) "
                    "and not an existing .toml file")
            text_path, exists = builtin, True
        is_file = exists and text_path.is_file()
    except OSError as err:            # e.g. a name longer than the file system allows
        raise ScenarioError(f"scenario file {shown} cannot be read: {err.strerror or err}") from None
    if not exists:
        raise ScenarioError(f"scenario file {shown} does not exist")
    if not is_file:
        raise ScenarioError(f"scenario file {shown} is not a regular file")
    shown = _show_path(text_path)
    try:
        with open(text_path, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as err:
        raise ScenarioError(f"scenario file {shown} cannot be read: {err.strerror or err}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ScenarioError(f"scenario file {shown} is larger than {MAX_FILE_BYTES // 2**20} MiB")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ScenarioError(f"scenario file {shown} is not UTF-8 text (byte {err.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"scenario file {shown} is not valid TOML: {err}") from None
    except RecursionError:
        raise ScenarioError(f"scenario file {shown} is nested too deeply") from None
    if "name" not in data:
        data["name"] = text_path.stem
    return from_dict(data)
