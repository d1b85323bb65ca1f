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
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "Cost",
    "Formation",
    "Imperfections",
    "InitialCondition",
    "Limits",
    "Obstacle",
    "Reference",
    "Safety",
    "Scenario",
    "ScenarioError",
    "builtin_scenarios",
    "load_scenario",
    "make_scenario",
]

SCENARIO_DIR = Path(__file__).with_name("scenarios")


class ScenarioError(ValueError):
    """A scenario field has a bad value; the message names the field and the value."""


def _fail(path: str, msg: str) -> typing.NoReturn:
    raise ScenarioError(f"scenario field '{path}': {msg}")


def _finite(path: str, value: float) -> None:
    if not math.isfinite(value):
        _fail(path, f"must be finite, got {value!r}")


def _positive(path: str, value: float) -> None:
    _finite(path, value)
    if value <= 0:
        _fail(path, f"must be > 0, got {value!r}")


def _nonneg(path: str, value: float) -> None:
    _finite(path, value)
    if value < 0:
        _fail(path, f"must be >= 0, got {value!r}")


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# --------------------------------------------------------------------------------------------------
# Parts
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Obstacle:
    """A static circular obstacle."""

    center: tuple[float, float]
    """Centre (px, py) in the world frame [m]."""
    radius: float
    """Physical radius [m] (> 0)."""

    def __post_init__(self) -> None:
        if len(self.center) != 2:
            _fail("center", f"must have 2 coordinates, got {len(self.center)}")
        for c in self.center:
            _finite("center", c)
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
    """Leader pose (px, py, theta) at t = 0 [m, m, rad]."""
    speed: float = 1.0
    """Leader speed v_r [m/s] (>= 0)."""
    yaw_rate: float = 0.0
    """Constant omega_r for ``kind = "arc"`` [rad/s]."""
    waypoints: tuple[tuple[float, float], ...] = ()
    """Points (px, py) to visit in order, for ``kind = "waypoints"`` [m]."""
    max_yaw_rate: float = 0.3
    """Yaw-rate bound used to steer along waypoints [rad/s]."""
    waypoint_tolerance: float = 1.0
    """Distance at which a waypoint counts as reached [m]."""

    def __post_init__(self) -> None:
        if self.kind not in ("line", "arc", "waypoints"):
            _fail("kind", f"must be 'line', 'arc' or 'waypoints', got {self.kind!r}")
        if len(self.start) != 3:
            _fail("start", f"must be (px, py, theta), got {len(self.start)} values")
        for v in self.start:
            _finite("start", v)
        _nonneg("speed", self.speed)
        _finite("yaw_rate", self.yaw_rate)
        _positive("max_yaw_rate", self.max_yaw_rate)
        _positive("waypoint_tolerance", self.waypoint_tolerance)
        if self.kind == "waypoints" and not self.waypoints:
            _fail("waypoints", "kind 'waypoints' needs at least one waypoint")
        for w in self.waypoints:
            if len(w) != 2:
                _fail("waypoints", f"each waypoint must be (px, py), got {w!r}")
            for c in w:
                _finite("waypoints", c)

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


@dataclass(frozen=True)
class Formation:
    """Formation shape and the directed communication graph."""

    offsets: tuple[tuple[float, float], ...]
    """Desired offset d_i of each follower from the leader, in the leader frame (forward, left) [m]."""
    adjacency: tuple[tuple[int, ...], ...]
    """c_ij in {0, 1}: ``adjacency[i][j] = 1`` iff robot i+1 receives robot j+1's state (M x M, zero diagonal)."""
    pinning: tuple[int, ...]
    """s_i in {0, 1}: 1 iff robot i+1 receives the leader's position."""

    def __post_init__(self) -> None:
        m = len(self.offsets)
        if m < 1:
            _fail("offsets", "need at least one follower")
        for i, d in enumerate(self.offsets):
            if len(d) != 2:
                _fail(f"offsets[{i}]", f"must be (forward, left), got {d!r}")
            for c in d:
                _finite(f"offsets[{i}]", c)
        if len(self.adjacency) != m:
            _fail("adjacency", f"must have {m} rows (one per offset), got {len(self.adjacency)}")
        for i, row in enumerate(self.adjacency):
            if len(row) != m:
                _fail(f"adjacency[{i}]", f"must have {m} entries, got {len(row)}")
            for j, c in enumerate(row):
                if c not in (0, 1):
                    _fail(f"adjacency[{i}][{j}]", f"must be 0 or 1, got {c!r}")
            if row[i] != 0:
                _fail(f"adjacency[{i}][{i}]", "a robot cannot listen to itself (diagonal must be 0)")
        if len(self.pinning) != m:
            _fail("pinning", f"must have {m} entries (one per offset), got {len(self.pinning)}")
        for i, s in enumerate(self.pinning):
            if s not in (0, 1):
                _fail(f"pinning[{i}]", f"must be 0 or 1, got {s!r}")
        # Every follower must be reachable from the leader, or L + D_s is singular and e = 0 does not
        # imply formation (spec §1.4).
        adj = np.asarray(self.adjacency, dtype=bool)
        reached = np.asarray(self.pinning, dtype=bool)
        while True:  # breadth-first over "i listens to j", vectorised: O(M^2 / 64) per level
            grown = reached | adj[:, reached].any(axis=1)
            if grown.sum() == reached.sum():
                break
            reached = grown
        missing = np.flatnonzero(~reached)
        if len(missing):
            names = ", ".join(f"robot_{i + 1}" for i in missing[:10]) + (" ..." if len(missing) > 10 else "")
            _fail("adjacency", f"graph is disconnected: {names} cannot be reached from the leader "
                               "(pin one of them or add an edge towards it)")
        ds = np.round(np.asarray(self.offsets, dtype=float), 9)
        _, first, counts = np.unique(ds, axis=0, return_index=True, return_counts=True)
        if np.any(counts > 1):
            slot = ds[first[np.argmax(counts > 1)]]
            dup = np.flatnonzero(np.all(ds == slot, axis=1))
            _fail("offsets", f"robot_{dup[0] + 1} and robot_{dup[1] + 1} have the same slot {tuple(slot.tolist())}")

    @property
    def num_robots(self) -> int:
        return len(self.offsets)


@dataclass(frozen=True)
class InitialCondition:
    """Starting state of the followers.

    ``kind = "fixed"`` uses ``poses``. ``kind = "random"`` draws, from the reset seed,
    ``p_i = p_r + R_r (d_i + (lag + U(-lag_spread, lag_spread), U(-lateral_spread, lateral_spread)))``,
    ``theta_i = theta_r + U(-heading_spread, heading_spread)``, ``v_i = U(speed_range)``; a robot is redrawn
    while it is closer than ``min_robot_distance`` to one already placed or closer than
    ``min_obstacle_distance`` to an obstacle centre (spec §2.1).
    """

    kind: Literal["fixed", "random"] = "random"
    """Initial-condition type."""
    poses: tuple[tuple[float, float, float, float], ...] = ()
    """Fixed start (px, py, theta, v) per follower, for ``kind = "fixed"``."""
    lag: float = -1.5
    """Mean longitudinal displacement from the slot in the leader frame [m]."""
    lag_spread: float = 1.5
    """Half-width of the longitudinal perturbation [m]."""
    lateral_spread: float = 1.0
    """Half-width of the lateral perturbation [m]."""
    heading_spread: float = 0.5
    """Half-width of the heading perturbation [rad]."""
    speed_range: tuple[float, float] = (0.0, 1.0)
    """Initial speeds are uniform in this range [m/s]."""
    min_robot_distance: float = 1.0
    """Rejection threshold between robots [m]."""
    min_obstacle_distance: float = 2.0
    """Rejection threshold to obstacle centres [m]."""
    max_tries: int = 1000
    """Redraws allowed per robot before giving up with an error."""

    def __post_init__(self) -> None:
        if self.kind not in ("fixed", "random"):
            _fail("kind", f"must be 'fixed' or 'random', got {self.kind!r}")
        if self.kind == "fixed" and not self.poses:
            _fail("poses", "kind 'fixed' needs one pose per robot")
        for i, p in enumerate(self.poses):
            if len(p) != 4:
                _fail(f"poses[{i}]", f"must be (px, py, theta, v), got {len(p)} values")
            for c in p:
                _finite(f"poses[{i}]", c)
        _finite("lag", self.lag)
        for name in ("lag_spread", "lateral_spread", "heading_spread", "min_robot_distance",
                     "min_obstacle_distance"):
            _nonneg(name, getattr(self, name))
        if len(self.speed_range) != 2 or self.speed_range[0] > self.speed_range[1]:
            _fail("speed_range", f"must be (low, high) with low <= high, got {self.speed_range!r}")
        if self.max_tries < 1:
            _fail("max_tries", f"must be >= 1, got {self.max_tries!r}")


@dataclass(frozen=True)
class Limits:
    """Input bounds, and optional speed bounds applied by the plant."""

    accel_max: float = 3.0
    """|a| bound [m/s^2]."""
    yaw_rate_max: float = 3.0
    """|omega| bound [rad/s]."""
    speed_min: float | None = None
    """Plant clips v below this [m/s] (None: off, the spec default)."""
    speed_max: float | None = None
    """Plant clips v above this [m/s] (None: off)."""

    def __post_init__(self) -> None:
        _positive("accel_max", self.accel_max)
        _positive("yaw_rate_max", self.yaw_rate_max)
        if self.speed_min is not None:
            _finite("speed_min", self.speed_min)
        if self.speed_max is not None:
            _finite("speed_max", self.speed_max)
        if self.speed_min is not None and self.speed_max is not None and self.speed_min > self.speed_max:
            _fail("speed_min", f"must be <= speed_max, got {self.speed_min} > {self.speed_max}")


@dataclass(frozen=True)
class Cost:
    """Quadratic stage-cost weights: ``Q_i = blkdiag_{j in N_i}(diag(q))``, ``R_i = diag(r)`` (eq. 5)."""

    q: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Weights on (e_x, e_y, e_theta, e_v) of every state in x_Ni."""
    r: tuple[float, float] = (1.0, 1.0)
    """Weights on (a, omega)."""

    def __post_init__(self) -> None:
        if len(self.q) != 4:
            _fail("q", f"must have 4 weights, got {len(self.q)}")
        if len(self.r) != 2:
            _fail("r", f"must have 2 weights, got {len(self.r)}")
        for v in self.q:
            _positive("q", v)
        for v in self.r:
            _positive("r", v)


@dataclass(frozen=True)
class Safety:
    """Collision geometry and the constraint/activation radii of spec §3.1."""

    robot_radius: float = 0.20
    """Physical robot radius [m]."""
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
class Imperfections:
    """Opt-in real-world effects (spec §2.2). All off by default."""

    delay_max: int = 0
    """Each received neighbour/leader message is ``U{0..delay_max}`` steps old."""
    drop_prob: float = 0.0
    """Probability that a neighbour message is lost in a step (the receiver keeps the last one it got)."""
    noise_std: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Gaussian measurement noise (sigma_p [m], sigma_theta [rad], sigma_v [m/s]) on every measured pose."""

    def __post_init__(self) -> None:
        if self.delay_max < 0:
            _fail("delay_max", f"must be >= 0, got {self.delay_max}")
        _finite("drop_prob", self.drop_prob)
        if not 0.0 <= self.drop_prob < 1.0:
            _fail("drop_prob", f"must be in [0, 1), got {self.drop_prob}")
        if len(self.noise_std) != 3:
            _fail("noise_std", f"must be (sigma_p, sigma_theta, sigma_v), got {len(self.noise_std)} values")
        for v in self.noise_std:
            _nonneg("noise_std", v)

    @property
    def active(self) -> bool:
        return self.delay_max > 0 or self.drop_prob > 0 or any(v > 0 for v in self.noise_std)


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario. Build with :func:`load_scenario`, :func:`make_scenario` or directly."""

    name: str
    """Identifier, shown in renders and metrics."""
    formation: Formation
    """Offsets and communication graph."""
    reference: Reference = field(default_factory=Reference)
    """Virtual leader path."""
    obstacles: tuple[Obstacle, ...] = ()
    """Static circular obstacles."""
    initial: InitialCondition = field(default_factory=InitialCondition)
    """Starting state of the followers."""
    dt: float = 0.05
    """Sampling interval Δt [s]."""
    horizon: int = 20
    """Prediction horizon N [steps] published to model-based controllers."""
    duration: float = 60.0
    """Episode length [s]; the episode truncates after ``round(duration / dt)`` steps."""
    integrator: Literal["euler", "semi_implicit", "rk4"] = "euler"
    """Plant integrator (spec §1.2); ``rk4`` uses ``rk4_substeps`` sub-steps."""
    rk4_substeps: int = 10
    """Sub-steps of the RK4 plant."""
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
    """Obstacle slots in each observation (nearest first, padded)."""
    max_observed_robots: int = 4
    """Nearby-robot slots in each observation (nearest first, padded)."""

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            _fail("name", f"must be a non-empty string, got {self.name!r}")
        _positive("dt", self.dt)
        if self.horizon < 1:
            _fail("horizon", f"must be >= 1, got {self.horizon}")
        _positive("duration", self.duration)
        if self.num_steps < 1:
            _fail("duration", f"must be at least one step of dt = {self.dt}, got {self.duration}")
        if self.integrator not in ("euler", "semi_implicit", "rk4"):
            _fail("integrator", f"must be 'euler', 'semi_implicit' or 'rk4', got {self.integrator!r}")
        if self.rk4_substeps < 1:
            _fail("rk4_substeps", f"must be >= 1, got {self.rk4_substeps}")
        if self.max_observed_obstacles < 0:
            _fail("max_observed_obstacles", f"must be >= 0, got {self.max_observed_obstacles}")
        if self.max_observed_robots < 0:
            _fail("max_observed_robots", f"must be >= 0, got {self.max_observed_robots}")
        m = self.formation.num_robots
        if self.initial.kind == "fixed":
            if len(self.initial.poses) != m:
                _fail("initial.poses", f"must have one pose per robot ({m}), got {len(self.initial.poses)}")
            self._check_start(np.asarray(self.initial.poses, dtype=float))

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

    @property
    def num_robots(self) -> int:
        """Number of followers M."""
        return self.formation.num_robots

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
                data[key] = [to_dict(o) if dataclasses.is_dataclass(o) else _obstacle_dict(o) for o in val]
            else:
                data[key] = val
        return from_dict(data)


def _obstacle_dict(o: Any) -> dict:
    if isinstance(o, dict):
        return o
    if len(o) == 3:
        return {"center": [o[0], o[1]], "radius": o[2]}
    raise ScenarioError(f"scenario field 'obstacles': expected (x, y, radius) or a table, got {o!r}")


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
            _fail(path, f"must be a table, got {type(value).__name__} {value!r}")
        return _build(tp, value, path)
    if origin is typing.Union or (sys.version_info >= (3, 10) and origin is getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, path)
    if origin is Literal:
        if value not in args:
            _fail(path, f"must be one of {', '.join(repr(a) for a in args)}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            _fail(path, f"must be an array, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            _fail(path, f"must have {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            _fail(path, f"must be a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            _fail(path, f"must be an integer, got {type(value).__name__} {value!r}")
        return int(value)
    if tp is bool:
        if not isinstance(value, bool):
            _fail(path, f"must be true or false, got {type(value).__name__} {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            _fail(path, f"must be a string, got {type(value).__name__} {value!r}")
        return value
    raise TypeError(f"unsupported field type {tp!r} at {path}")  # internal: a new field type was added


def _build(cls: type, data: dict, path: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    prefix = f"{path}." if path else ""
    for key in data:
        if key not in names:
            _fail(f"{prefix}{key}", f"unknown key (expected one of: {', '.join(sorted(names))})")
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
    """Build and validate a :class:`Scenario` from a plain dict (as read from TOML)."""
    data = dict(data)
    if "formation" in data and isinstance(data["formation"], dict):
        data["formation"] = _expand_formation(data["formation"])
    if "obstacles" in data and isinstance(data["obstacles"], list):
        data["obstacles"] = [_obstacle_dict(o) if not isinstance(o, dict) else o for o in data["obstacles"]]
    return _build(Scenario, data, "")


def _expand_formation(f: dict) -> dict:
    """Allow ``graph = "paper" | "chain" | "star"`` instead of explicit adjacency/pinning."""
    f = dict(f)
    graph = f.pop("graph", None)
    if graph is not None:
        if "adjacency" in f or "pinning" in f:
            _fail("formation.graph", "give either 'graph' or 'adjacency'/'pinning', not both")
        offsets = f.get("offsets")
        if not isinstance(offsets, list):
            _fail("formation.offsets", "missing (required to build a named graph)")
        adj, pin = column_graph(len(offsets), graph, path="formation.graph")
        f["adjacency"], f["pinning"] = adj, pin
    return f


def column_graph(m: int, kind: str = "paper", columns: int = 2, path: str = "graph"
                 ) -> tuple[list[list[int]], list[int]]:
    """Adjacency and pinning for robots numbered row by row in ``columns`` columns (spec §2.1).

    ``paper``: front row pinned, row partners listen to each other, each robot listens to the one ahead
    in its column. ``chain``: front row pinned, each robot listens only to the one ahead in its column.
    ``star``: every robot pinned, no edges.
    """
    if kind not in ("paper", "chain", "star"):
        _fail(path, f"must be 'paper', 'chain' or 'star', got {kind!r}")
    adj = [[0] * m for _ in range(m)]
    pin = [0] * m
    for i in range(m):
        row, col = divmod(i, columns)
        if kind == "star" or row == 0:
            pin[i] = 1
        if kind == "star":
            continue
        if row > 0:
            adj[i][i - columns] = 1
        if kind == "paper":
            for c in range(columns):
                j = row * columns + c
                if j != i and j < m:
                    adj[i][j] = 1
    return adj, pin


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


def make_scenario(
    num_robots: int = 8,
    *,
    name: str | None = None,
    graph: str = "paper",
    columns: int = 2,
    lateral_spacing: float = 2.0,
    longitudinal_spacing: float = 1.0,
    obstacles: Sequence[tuple[float, float, float]] = (),
    reference: Reference | dict | None = None,
    initial: InitialCondition | dict | None = None,
    **overrides: Any,
) -> Scenario:
    """A formation of any size: ``columns`` files x ceil(M / columns) rows (spec §2.3).

    Args:
        num_robots: M, the number of followers (>= 1).
        graph: ``"paper"``, ``"chain"`` or ``"star"`` (see :func:`column_graph`).
        columns: files in the formation.
        lateral_spacing, longitudinal_spacing: slot spacing [m].
        obstacles: (x, y, radius) triples [m].
        reference: a :class:`Reference` or a dict of its fields (default: straight line from (-8, 1)).
        initial: an :class:`InitialCondition` or dict (default: seeded random start).
        **overrides: any other :class:`Scenario` field (``dt``, ``duration``, ``imperfections``...).
    """
    if isinstance(num_robots, bool) or not isinstance(num_robots, int) or num_robots < 1:
        raise ScenarioError(f"scenario field 'num_robots': must be an integer >= 1, got {num_robots!r}")
    if isinstance(columns, bool) or not isinstance(columns, int) or columns < 1:
        raise ScenarioError(f"scenario field 'columns': must be an integer >= 1, got {columns!r}")
    _positive("lateral_spacing", lateral_spacing)
    _positive("longitudinal_spacing", longitudinal_spacing)
    offsets = column_offsets(num_robots, lateral_spacing, longitudinal_spacing, columns)
    adj, pin = column_graph(num_robots, graph, columns)
    data: dict[str, Any] = {
        "name": name or f"formation_{num_robots}",
        "formation": {"offsets": [list(o) for o in offsets], "adjacency": adj, "pinning": pin},
        "obstacles": [_obstacle_dict(o) for o in obstacles],
    }
    if reference is not None:
        data["reference"] = to_dict(reference) if dataclasses.is_dataclass(reference) else dict(reference)
    if initial is not None:
        data["initial"] = to_dict(initial) if dataclasses.is_dataclass(initial) else dict(initial)
    for k, v in overrides.items():
        data[k] = to_dict(v) if dataclasses.is_dataclass(v) else v
    return from_dict(data)


def builtin_scenarios() -> list[str]:
    """Names accepted by :func:`load_scenario` besides file paths."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(path_or_name: str | Path | Scenario) -> Scenario:
    """Load a scenario by built-in name (``"paper_sim"``, ``"paper_real"``, ...) or from a TOML file.

    Raises:
        ScenarioError: unknown name, unreadable or malformed file, or any invalid field (the message
            names the field and the value).
    """
    if isinstance(path_or_name, Scenario):
        return path_or_name
    text_path = Path(path_or_name)
    if text_path.suffix != ".toml" and not text_path.exists():
        builtin = SCENARIO_DIR / f"{path_or_name}.toml"
        if not builtin.exists():
            raise ScenarioError(
                f"unknown scenario {str(path_or_name)!r}: not a built-in ({', '.join(builtin_scenarios())}) "
                "and not an existing .toml file")
        text_path = builtin
    if not text_path.exists():
        raise ScenarioError(f"scenario file {str(text_path)!r} does not exist")
    try:
        data = tomllib.loads(text_path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"scenario file {str(text_path)!r} is not valid TOML: {err}") from None
    if "name" not in data:
        data["name"] = text_path.stem
    return from_dict(data)
