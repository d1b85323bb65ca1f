"""Episode metrics shared by every controller (spec §6), computed from a recorded trajectory.

Everything here is a pure function of a :class:`formation_env.evaluation.Trajectory` (the true world, as
recorded by :func:`formation_env.evaluation.rollout`) and the scenario's published
:class:`formation_env.FormationModel`. No controller is imported, so SL-DMPC and every baseline are scored
by the same code. :func:`episode_metrics` returns one JSON-ready dict per episode (plain ``float``/``int``/
``None``, never numpy scalars); the ``*_series`` helpers give the per-step curves it is built from, all
vectorised over robots and time.

Sampling convention: the recorded poses are the K + 1 snapshots ``k = 0 .. K`` (the start and the state
after every step), so counts of "robot-steps" and time fractions are over those K + 1 samples; the
closed-loop cost pairs the error at the start of each step with the input applied in it (k = 0 .. K - 1).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .constraints import nearest_robot_distances
from .formation import slot_errors
from .kinematics import wrap_angle

__all__ = [
    "DIVERGENCE_THRESHOLD",
    "FAR_AT_END",
    "STALL_ERROR",
    "STALL_SPEED",
    "divergence",
    "closed_loop_cost",
    "episode_metrics",
    "heading_error_series",
    "jsonable",
    "nearest_robot_distance_series",
    "obstacle_distance_series",
    "obstacle_timing",
    "pairwise_min_distance_series",
    "slot_error_series",
    "slot_error_vectors",
    "speed_error_series",
    "stall_series",
    "longest_runs",
]



DIVERGENCE_THRESHOLD = 1e4
"""A weight magnitude above this declares divergence (spec §5.3)."""

def divergence(stats: dict) -> dict:
    """Divergence summary of an SL-DMPC-family ``stats()`` dict (spec §5.3).

    Args:
        stats: :meth:`sldmpc_agents.controller.SLDMPC.stats` output (``max_abs_actor``, ``max_abs_critic``,
            ``max_abs_gain``, ``weights_finite``, ``nonfinite_events``); missing keys count as absent.

    Returns:
        ``max_abs_weight`` (largest of the three maxima, None if none is present or finite) and
        ``diverged`` (True if that exceeds :data:`DIVERGENCE_THRESHOLD`, a weight is non-finite, or a
        non-finite update was rejected).
    """
    vals = [stats.get(k) for k in ("max_abs_actor", "max_abs_critic", "max_abs_gain")]
    vals = [float(v) for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)]
    finite = [v for v in vals if math.isfinite(v)]
    biggest = max(finite) if finite else None
    diverged = (len(finite) < len(vals) or stats.get("weights_finite") is False
                or int(stats.get("nonfinite_events") or 0) > 0
                or (biggest is not None and biggest > DIVERGENCE_THRESHOLD))
    return {"max_abs_weight": biggest, "diverged": bool(diverged)}


# ------------------------------------------------------------------------------------------ series
def slot_error_vectors(traj, model) -> np.ndarray:
    """World-frame slot errors ``delta_i(t) = p_i(t) - (p_r(t) + R(theta_r(t)) d_i(t))`` (spec §6), d_i(t) the
    slot in force (``model.offsets_at``: the formation's own unless ``formation.transform`` changes it).

    Returns:
        (K + 1, M, 2) [m] (:func:`formation_env.formation.slot_errors` over time).
    """
    ref = np.asarray(traj.reference, float)
    # against the slots in force at each step (formation.transform); row k of a trajectory is step k
    slots = model.offsets_table(np.arange(len(ref))) if model.shape_changes else np.asarray(model.offsets, float)
    return slot_errors(np.asarray(traj.poses, float), ref, slots)


STALL_SPEED = 0.05
"""[m/s] A robot slower than this, with its slot farther than :data:`STALL_ERROR`, is stalled."""
STALL_ERROR = 0.5
"""[m] The slot distance beyond which standing still is a stall (not a robot waiting in its slot)."""
FAR_AT_END = 1.0
"""[m] A robot that ends farther than this from its slot is left behind."""


def stall_series(traj, model) -> np.ndarray:
    """(K + 1, M) bool: robot i stalled at snapshot k — speed below :data:`STALL_SPEED` while its slot error
    ``||delta_i||`` exceeds :data:`STALL_ERROR` (a robot held in front of an obstacle it cannot pass)."""
    delta = slot_error_vectors(traj, model)
    speed = np.abs(np.asarray(traj.poses, float)[..., 3])
    return (speed < STALL_SPEED) & (np.hypot(delta[..., 0], delta[..., 1]) > STALL_ERROR)


def longest_runs(flags: np.ndarray) -> np.ndarray:
    """(M,) the longest run of consecutive True entries of each column of ``flags`` (T, M), in entries."""
    flags = np.asarray(flags, bool)
    best = np.zeros(flags.shape[1], dtype=int)
    run = np.zeros(flags.shape[1], dtype=int)
    for row in flags:
        run = np.where(row, run + 1, 0)
        np.maximum(best, run, out=best)
    return best


def slot_error_series(traj, model) -> np.ndarray:
    """RMS formation error ``eps_p(t) = sqrt(mean_i ||delta_i(t)||^2)``, shape (K + 1,) [m]."""
    delta = slot_error_vectors(traj, model)
    return np.sqrt(np.mean(np.sum(delta * delta, axis=-1), axis=-1))


def _targets(traj, model) -> np.ndarray:
    """(K + 1, M, 2) heading/speed targets: the leader's, or each slot's under ``formation.reference = "slot"``."""
    poses, ref = np.asarray(traj.poses, float), np.asarray(traj.reference, float)
    if model is None or getattr(model, "reference_mode", "leader") != "slot":
        return np.broadcast_to(ref[:, None, 2:4], poses.shape[:-1] + (2,))
    return model.target_window(0, len(ref) - 1)


def heading_error_series(traj, model=None) -> np.ndarray:
    """``eps_theta(t) = RMS_i |wrap(theta*_i - theta_i)|``, shape (K + 1,) [rad]; theta*_i = theta_r unless
    ``model`` uses slot references (then robot i's slot heading)."""
    poses = np.asarray(traj.poses, float)
    err = wrap_angle(_targets(traj, model)[..., 0] - poses[..., 2])
    return np.sqrt(np.mean(err * err, axis=-1))


def speed_error_series(traj, model=None) -> np.ndarray:
    """``eps_v(t) = RMS_i |v*_i - v_i|``, shape (K + 1,) [m/s] (v*_i = v_r unless slot references)."""
    poses = np.asarray(traj.poses, float)
    err = _targets(traj, model)[..., 1] - poses[..., 3]
    return np.sqrt(np.mean(err * err, axis=-1))


def obstacle_distance_series(traj, model) -> np.ndarray:
    """Centre distances ``||p_i(t) - o_k||``, shape (K + 1, M, K_obs) [m] (K_obs may be 0)."""
    p = np.asarray(traj.poses, float)[..., :2]
    centers = np.asarray(model.constraints.obstacle_centers, float).reshape(-1, 2)
    diff = p[:, :, None, :] - centers[None, None, :, :]
    return np.sqrt(np.sum(diff * diff, axis=-1))


def nearest_robot_distance_series(traj) -> np.ndarray:
    """Centre distance from each robot to its nearest other robot, shape (K + 1, M) [m] (inf when M = 1)
    (:func:`formation_env.constraints.nearest_robot_distances` over time)."""
    return nearest_robot_distances(np.asarray(traj.poses, float)[..., :2])


def pairwise_min_distance_series(traj) -> np.ndarray:
    """Smallest centre distance over all robot pairs at each step, shape (K + 1,) [m] (inf when M = 1)."""
    return nearest_robot_distance_series(traj).min(axis=1)


# ------------------------------------------------------------------------------------------ pieces
def closed_loop_cost(traj) -> float:
    """``J_cl = dt * sum_k sum_i (||e_i(k)||^2 + ||u_i(k)||^2)`` over k = 0 .. K - 1 (spec §5.4).

    Unweighted norms, as in the spec's fairness protocol (equal to the Q = I, R = I stage weights of the
    paper); e_i(k) is the true error at the start of step k and u_i(k) the saturated input applied in it.
    """
    e = np.asarray(traj.errors, float)[:-1]
    u = np.asarray(traj.actions, float)
    return float(traj.dt * (np.sum(e * e) + np.sum(u * u)))


def _first_time(mask: np.ndarray, times: np.ndarray, start: int = 0) -> tuple[float | None, int | None]:
    idx = np.flatnonzero(mask[start:])
    if len(idx) == 0:
        return None, None
    k = start + int(idx[0])
    return round(float(times[k]), 9), k  # k * dt without float noise such as 37.550000000000004


def obstacle_timing(traj, model, *, lookahead: float = 0.3, clear_distance: float = 1.5) -> list[dict]:
    """When the formation meets and leaves each obstacle (spec §6).

    ``t_enter(o)``: the first time any robot is within ``rho_o + lookahead`` of o (``rho_o`` =
    ``model.constraints.obstacle_activation_radii``), i.e. the activation circle of the look-ahead
    barrier, where an avoiding controller may start to react. ``t_clear(o)``: the first time at or after
    ``t_enter`` at which every robot is more than ``clear_distance`` past o. "Past" is measured along the
    reference heading, ``(p_i - o) . (cos theta_r, sin theta_r) > clear_distance``; for the straight paths
    of the paper this is exactly ``px_i > o_x + clear_distance``, for curved paths it is an approximation.

    Returns:
        One dict per obstacle (scenario order): ``index``, ``center`` [m], ``t_enter_s`` and ``t_clear_s``
        [s] (None if it never happens), and their step indices ``k_enter``, ``k_clear``.
    """
    cons = model.constraints
    times = traj.times
    ref = np.asarray(traj.reference, float)
    p = np.asarray(traj.poses, float)[..., :2]
    dist = obstacle_distance_series(traj, model)                               # (T, M, K)
    heading = np.stack((np.cos(ref[:, 2]), np.sin(ref[:, 2])), axis=-1)        # (T, 2)
    out = []
    for o in range(cons.num_obstacles):  # few obstacles; each line below is vectorised over time
        center = cons.obstacle_centers[o]
        near = (dist[:, :, o] < cons.obstacle_activation_radii[o] + lookahead).any(axis=1)
        along = np.einsum("tmc,tc->tm", p - center, heading)
        past = (along > clear_distance).all(axis=1)
        t_enter, k_enter = _first_time(near, times)
        t_clear, k_clear = _first_time(past, times, 0 if k_enter is None else k_enter)
        out.append({"index": o, "center": [float(center[0]), float(center[1])], "t_enter_s": t_enter,
                    "t_clear_s": t_clear, "k_enter": k_enter, "k_clear": k_clear})
    return out


def _window_max(series: np.ndarray, times: np.ndarray, t0: float | None, t1: float | None) -> float | None:
    """max of series over t0 <= t <= t1 (None bounds: open); None if the window holds no sample."""
    mask = np.ones(len(times), dtype=bool)
    eps = 1e-9 * max(1.0, float(times[-1]) if len(times) else 1.0)
    if t0 is not None:
        mask &= times >= t0 - eps
    if t1 is not None:
        mask &= times <= t1 + eps
    return float(series[mask].max()) if mask.any() else None


def _stats_ms(seconds: np.ndarray) -> dict[str, float | None]:
    if len(seconds) == 0:
        return {"median": None, "p95": None, "max": None}
    ms = 1e3 * np.asarray(seconds, float)
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}


def jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays, tuples and nested dicts to plain JSON types (non-finite -> None)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    if value is None or isinstance(value, str):
        return value
    return str(value)


def _opt(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


# ------------------------------------------------------------------------------------------ episode
def episode_metrics(traj, model, *, scenario: str | None = None, controller: str | None = None,
                    mode: str | None = None, seed: int | None = None, lookahead: float = 0.3,
                    clear_distance: float = 1.5, recover_after: float = 10.0, final_window: float = 5.0,
                    close_distance: float = 0.5, relaxation: float = 0.05,
                    success_tolerance: float = 0.10, early_window: float = 5.0) -> dict[str, Any]:
    """Every number spec §6 reports for one episode, as a JSON-ready dict.

    Args:
        traj: the recorded :class:`~formation_env.evaluation.Trajectory` (K steps, M robots).
        model: the scenario's :class:`~formation_env.FormationModel` (offsets and constraint radii).
        scenario, controller, mode, seed: labels copied into the result.
        lookahead: look-ahead distance l of the obstacle barrier [m]; widens the "entered" circle.
        clear_distance: how far past an obstacle every robot must be for it to count as cleared [m].
        recover_after: settling time after clearing an obstacle before formation is judged again [s].
        final_window: length of the final window of the ``final_*`` errors [s].
        close_distance: pair distance of ``time_below_<close_distance>m_fraction`` [m].
        relaxation: delta of the relaxed barrier; a constraint is in the relaxation zone when
            ``0 < s <= delta`` with ``s = (d^2 - r^2) / (rho^2 - r^2)`` (spec §3.2).
        success_tolerance: largest ``final_formation_error_m`` that counts as success [m].
        early_window: an avoidance window that opens before this time [s] is reported apart
            (``*_early_m``): the formation may not be formed yet, so what avoidance adds is not separable.

    Returns:
        A dict of plain Python values (None where a quantity does not exist, e.g. no obstacles). Keys:

        * labels: ``scenario``, ``controller``, ``mode``, ``seed``, ``num_robots``, ``steps``, ``dt``,
          ``duration_s``;
        * safety: ``collisions`` (robot-steps inside an obstacle's contact distance r_obs + r_rob plus
          robot-steps in contact with another robot, centre distance < 2 r_rob), split into
          ``obstacle_collisions`` and ``robot_collisions``; ``constraint_violations`` (robot-steps closer
          than r_o to an obstacle, plus robot-steps closer than r_c to another robot), split likewise;
          ``relaxation_zone_entries`` (robot-steps in the relaxed-barrier zone of the position
          constraints); ``min_obstacle_clearance_m`` (min surface gap ``||p - o|| - r_obs - r_rob``),
          ``min_obstacle_distance_m`` (centre distance, d_obs,min), ``min_robot_distance_m`` (d_rr,min
          over all pairs), ``time_below_0.5m_fraction``;
        * formation: ``final_formation_error_m``, ``final_heading_error_rad``, ``final_speed_error_mps``
          (means over the last ``final_window`` seconds of eps_p, eps_theta, eps_v),
          ``rms_formation_error_m`` (RMS of eps_p over the episode), ``max_formation_error_m``;
        * obstacles: ``obstacles`` (per obstacle: timing, min distance and clearance, max eps_p during
          avoidance over [t_enter, t_clear]), ``max_formation_error_during_avoidance_m``,
          ``formation_error_between_obstacles_m`` (max eps_p over [t_clear(o_a) + recover_after,
          t_enter(o_b)] for consecutive encountered obstacles a, b), ``formation_error_after_obstacles_m``
          (max eps_p for t >= t_clear(last) + recover_after; None if that is past the episode end);
          ``formation_error_added_during_avoidance_m``: what avoidance adds, the max over obstacles entered at or
          after ``early_window`` of max over [t_enter, t_clear] of eps_p(t) - eps_p(t_enter), floored at 0
          (per obstacle as ``formation_error_added_m``); ``formation_error_added_early_m``: the same over the
          obstacles entered before ``early_window`` (None if there are none);
        * stalls (robots left behind): ``stall_time_s`` (per robot, the time spent slower than
          :data:`STALL_SPEED` while farther than :data:`STALL_ERROR` from its slot), ``max_stall_s`` (the longest
          such interval of any robot), ``stalled_robots`` (robots with any stall), ``robots_far_at_end`` (robots
          ending farther than :data:`FAR_AT_END` from their slot);
        * cost and compute: ``closed_loop_cost`` (J_cl), ``total_reward``, ``total_safety_cost``,
          ``compute_ms_per_step`` (median, p95, max of the whole ``act`` call) and
          ``compute_ms_per_agent_step`` (the same divided by M: the per-agent CPU load when every agent
          runs in one process), ``guard_rejections``, ``controller_stats``;
        * ``success``: no collision and ``final_formation_error_m <= success_tolerance``.
    """
    cons = model.constraints
    times = traj.times
    m = int(np.asarray(traj.poses).shape[1])
    steps = int(traj.num_steps)
    t_end = float(times[-1])

    eps_p = slot_error_series(traj, model)
    eps_th = heading_error_series(traj, model)
    eps_v = speed_error_series(traj, model)
    final_mask = times >= t_end - final_window - 1e-9

    # Safety, per robot-step over the K + 1 snapshots.
    d_rob = nearest_robot_distance_series(traj)                          # (T, M)
    rr = cons.robot_radius
    rob_contact = int(np.sum(d_rob < 2.0 * rr))
    rob_violation = int(np.sum(d_rob < cons.robot_constraint_radius))
    s_rob = (d_rob ** 2 - cons.robot_constraint_radius ** 2) / (
        cons.robot_activation_radius ** 2 - cons.robot_constraint_radius ** 2)
    rob_relax = int(np.sum((s_rob > 0) & (s_rob <= relaxation)))
    min_pair = d_rob.min(axis=1)
    if cons.num_obstacles:
        d_obs = obstacle_distance_series(traj, model)                    # (T, M, K_obs)
        gap = d_obs - cons.obstacle_radii - rr
        obs_contact = int(np.sum((gap < 0).any(axis=-1)))
        obs_violation = int(np.sum((d_obs < cons.obstacle_constraint_radii).any(axis=-1)))
        r_o, rho_o = cons.obstacle_constraint_radii, cons.obstacle_activation_radii
        s_obs = (d_obs ** 2 - r_o ** 2) / (rho_o ** 2 - r_o ** 2)
        obs_relax = int(np.sum(((s_obs > 0) & (s_obs <= relaxation)).any(axis=-1)))
        min_clear, min_dist = _opt(gap.min()), _opt(d_obs.min())
    else:
        d_obs = gap = None
        obs_contact = obs_violation = obs_relax = 0
        min_clear = min_dist = None
    collisions = obs_contact + rob_contact

    # Obstacle phases.
    timing = obstacle_timing(traj, model, lookahead=lookahead, clear_distance=clear_distance)
    per_obstacle = []
    for info in timing:
        o = info["index"]
        during = added = None
        if info["t_enter_s"] is not None:
            during = _window_max(eps_p, times, info["t_enter_s"], info["t_clear_s"])
            # the error already there when the robots reach the obstacle is the start's, not the avoidance's
            added = max(0.0, during - float(eps_p[info["k_enter"]])) if during is not None else None
        per_obstacle.append({
            "index": o, "center": info["center"], "radius_m": float(cons.obstacle_radii[o]),
            "t_enter_s": info["t_enter_s"], "t_clear_s": info["t_clear_s"],
            "min_distance_m": _opt(d_obs[:, :, o].min()), "min_clearance_m": _opt(gap[:, :, o].min()),
            "max_formation_error_during_avoidance_m": during, "formation_error_added_m": added})
    encountered = sorted((p for p in per_obstacle if p["t_enter_s"] is not None), key=lambda p: p["t_enter_s"])
    during_all = [p["max_formation_error_during_avoidance_m"] for p in encountered
                  if p["max_formation_error_during_avoidance_m"] is not None]
    added_late = [p["formation_error_added_m"] for p in encountered
                  if p["formation_error_added_m"] is not None and p["t_enter_s"] >= early_window - 1e-9]
    added_early = [p["formation_error_added_m"] for p in encountered
                   if p["formation_error_added_m"] is not None and p["t_enter_s"] < early_window - 1e-9]
    between = []
    for a, b in zip(encountered, encountered[1:]):
        if a["t_clear_s"] is None:
            continue
        v = _window_max(eps_p, times, a["t_clear_s"] + recover_after, b["t_enter_s"])
        if v is not None and a["t_clear_s"] + recover_after <= b["t_enter_s"]:
            between.append(v)
    after = None
    if encountered and all(p["t_clear_s"] is not None for p in encountered):
        t_rec = max(p["t_clear_s"] for p in encountered) + recover_after
        if t_rec <= t_end + 1e-9:
            after = _window_max(eps_p, times, t_rec, None)

    stalled = stall_series(traj, model)                                  # (T, M)
    delta_end = slot_error_vectors(traj, model)[-1]
    stall_time = stalled.sum(axis=0) * float(traj.dt)
    longest = longest_runs(stalled) * float(traj.dt)

    compute = np.asarray(traj.compute_s, float)
    stats = dict(traj.controller_stats or {})
    final_err = float(eps_p[final_mask].mean())
    out = {
        "scenario": scenario,
        "controller": controller,
        "mode": mode,
        "seed": seed,
        "num_robots": m,
        "steps": steps,
        "dt": float(traj.dt),
        "duration_s": t_end,
        "success": bool(collisions == 0 and final_err <= success_tolerance),
        "collisions": collisions,
        "obstacle_collisions": obs_contact,
        "robot_collisions": rob_contact,
        "constraint_violations": obs_violation + rob_violation,
        "obstacle_constraint_violations": obs_violation,
        "robot_constraint_violations": rob_violation,
        "relaxation_zone_entries": obs_relax + rob_relax,
        "min_obstacle_clearance_m": min_clear,
        "min_obstacle_distance_m": min_dist,
        "min_robot_distance_m": _opt(min_pair.min()),
        f"time_below_{close_distance:g}m_fraction": float(np.mean(min_pair < close_distance)),
        "final_formation_error_m": final_err,
        "final_heading_error_rad": float(eps_th[final_mask].mean()),
        "final_speed_error_mps": float(eps_v[final_mask].mean()),
        "rms_formation_error_m": float(np.sqrt(np.mean(eps_p ** 2))),
        "max_formation_error_m": float(eps_p.max()),
        "obstacles": per_obstacle,
        "max_formation_error_during_avoidance_m": max(during_all) if during_all else None,
        "formation_error_added_during_avoidance_m": max(added_late) if added_late else None,
        "formation_error_added_early_m": max(added_early) if added_early else None,
        "formation_error_between_obstacles_m": max(between) if between else None,
        "formation_error_after_obstacles_m": after,
        "stall_time_s": [float(x) for x in stall_time],
        "max_stall_s": float(longest.max(initial=0.0)),
        "stalled_robots": int(np.count_nonzero(stall_time > 0)),
        "robots_far_at_end": int(np.count_nonzero(np.hypot(delta_end[:, 0], delta_end[:, 1]) > FAR_AT_END)),
        "closed_loop_cost": closed_loop_cost(traj),
        "total_reward": float(np.sum(traj.rewards)),
        "total_safety_cost": float(np.sum(traj.costs)),
        "compute_ms_per_step": _stats_ms(compute),
        "compute_ms_per_agent_step": _stats_ms(compute / max(m, 1)),
        "guard_rejections": jsonable(stats.get("guard_rejections", 0)),
        "controller_stats": jsonable(stats),
    }
    return jsonable(out)
