"""formation_env.metrics on synthetic trajectories whose answers are known by construction."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.distance import cdist

import formation_env
from formation_env import constraints, metrics
from formation_env.evaluation import Trajectory

DT = 0.05


@pytest.fixture(scope="module")
def model():
    return formation_env.parallel_env("paper_sim").model


@pytest.fixture(scope="module")
def free_model():
    """paper_sim without obstacles."""
    return formation_env.parallel_env("paper_sim", obstacles=[]).model


def make_traj(model, poses, reference, errors=None, actions=None, compute_s=None, stats=None) -> Trajectory:
    poses = np.asarray(poses, float)
    t, m = poses.shape[:2]
    if errors is None:
        errors = np.array([model.formation_error(poses[k], reference[k]) for k in range(t)])
    return Trajectory(
        dt=DT, poses=poses, reference=np.asarray(reference, float),
        actions=np.zeros((t - 1, m, 2)) if actions is None else np.asarray(actions, float),
        errors=np.asarray(errors, float), rewards=np.zeros((t - 1, m)), costs=np.zeros((t, m)),
        compute_s=np.full(t - 1, 1e-4) if compute_s is None else np.asarray(compute_s, float),
        controller_stats=stats or {})


def in_formation(model, steps: int, shift_y=None) -> Trajectory:
    """Robots exactly on their slots along the leader's plan (theta = theta_r = 0, v = v_r), optionally
    all shifted sideways by ``shift_y[k]`` (then eps_p(k) = |shift_y[k]| exactly)."""
    ref = model.reference_states[:steps + 1].copy()
    assert np.allclose(ref[:, 2], 0.0)                   # straight reference along +x
    poses = np.zeros((steps + 1, model.num_robots, 4))
    poses[..., :2] = ref[:, None, :2] + model.offsets[None]
    poses[..., 3] = ref[:, None, 3]
    if shift_y is not None:
        poses[..., 1] += np.asarray(shift_y)[:, None]
    return make_traj(model, poses, ref)


def far_apart(m: int, steps: int) -> np.ndarray:
    """Poses (steps + 1, m, 4) of robots parked 3 m apart on y = -20, far from everything."""
    poses = np.zeros((steps + 1, m, 4))
    poses[..., 0] = 3.0 * np.arange(m)
    poses[..., 1] = -20.0
    return poses


def test_exact_formation_gives_zero_errors_and_success(free_model):
    traj = in_formation(free_model, 400)
    res = metrics.episode_metrics(traj, free_model, scenario="s", controller="c", mode="online", seed=3)
    assert np.allclose(traj.errors, 0.0, atol=1e-9)
    for key in ("final_formation_error_m", "final_heading_error_rad", "final_speed_error_mps",
                "rms_formation_error_m", "max_formation_error_m", "closed_loop_cost"):
        assert res[key] == pytest.approx(0.0, abs=1e-9), key
    assert res["success"] is True
    assert res["collisions"] == 0 and res["constraint_violations"] == 0
    assert res["min_robot_distance_m"] == pytest.approx(1.0)      # rows are 1 m apart
    assert res["time_below_0.5m_fraction"] == 0.0
    assert res["min_obstacle_distance_m"] is None and res["obstacles"] == []
    assert res["max_formation_error_during_avoidance_m"] is None
    assert (res["scenario"], res["controller"], res["mode"], res["seed"]) == ("s", "c", "online", 3)
    assert res["steps"] == 400 and res["dt"] == DT and res["num_robots"] == 8


def test_constant_offset_gives_that_error_and_no_success(free_model):
    steps = 300
    traj = in_formation(free_model, steps, shift_y=np.full(steps + 1, 0.3))
    res = metrics.episode_metrics(traj, free_model)
    assert metrics.slot_error_series(traj, free_model) == pytest.approx(np.full(steps + 1, 0.3))
    assert res["final_formation_error_m"] == pytest.approx(0.3)
    assert res["rms_formation_error_m"] == pytest.approx(0.3)
    assert res["success"] is False


def test_final_window_is_the_last_five_seconds(free_model):
    steps = 400                                          # 20 s; the last 5 s are k >= 300
    shift = np.where(np.arange(steps + 1) < 300, 1.0, 0.0)
    traj = in_formation(free_model, steps, shift_y=shift)
    res = metrics.episode_metrics(traj, free_model)
    assert res["final_formation_error_m"] == pytest.approx(0.0, abs=1e-12)
    assert res["max_formation_error_m"] == pytest.approx(1.0)
    assert res["rms_formation_error_m"] == pytest.approx(np.sqrt(300 / 401))
    assert res["success"] is True


def test_heading_and_speed_errors_wrap(free_model):
    traj = in_formation(free_model, 10)
    traj.reference[:, 2] = -np.pi + 0.05
    traj.poses[..., 2] = np.pi - 0.05                   # 0.1 rad apart across the wrap
    traj.poses[..., 3] = traj.reference[:, None, 3] - 0.2
    assert metrics.heading_error_series(traj) == pytest.approx(np.full(11, 0.1))
    assert metrics.speed_error_series(traj) == pytest.approx(np.full(11, 0.2))


def test_passing_through_an_obstacle_counts_collisions_and_violations(model):
    # Robot 1 drives along y = 2 straight through obstacle 1 at (0, 2); x avoids the 0.45/0.5 boundaries.
    steps = 80
    poses = far_apart(model.num_robots, steps)
    poses[:, 0, 0] = -2.025 + DT * np.arange(steps + 1)
    poses[:, 0, 1] = 2.0
    poses[:, 0, 3] = 1.0
    traj = make_traj(model, poses, model.reference_states[:steps + 1])
    res = metrics.episode_metrics(traj, model)
    # |x| < 0.45 holds for x = ±0.025 .. ±0.425 (9 per side); |x| < 0.5 adds ±0.475.
    assert res["obstacle_collisions"] == 18 and res["robot_collisions"] == 0 and res["collisions"] == 18
    assert res["obstacle_constraint_violations"] == 20 and res["constraint_violations"] == 20
    assert res["min_obstacle_distance_m"] == pytest.approx(0.025)
    assert res["min_obstacle_clearance_m"] == pytest.approx(0.025 - 0.45)
    assert res["obstacles"][0]["min_distance_m"] == pytest.approx(0.025)
    assert res["success"] is False


def test_point_cases_of_every_safety_count(model):
    poses = far_apart(model.num_robots, 2)
    poses[1, 0, :2] = (0.3, 2.0)           # k=1: robot 1 inside obstacle contact (0.3 < 0.45)
    poses[2, 0, :2] = (0.0, 2.48)          # k=2: only inside the constraint radius (0.48 < 0.5)
    poses[2, 1, :2] = (10.0, 10.0)         # k=2: robots 2 and 3 in contact (0.35 < 0.4)
    poses[2, 2, :2] = (10.35, 10.0)
    poses[1, 3, :2] = (-10.0, 10.0)        # k=1: robots 4 and 5 closer than r_c only (0.45)
    poses[1, 4, :2] = (-10.0, 10.45)
    res = metrics.episode_metrics(make_traj(model, poses, model.reference_states[:3]), model)
    assert res["obstacle_collisions"] == 1
    assert res["robot_collisions"] == 2                       # two robot-steps for one touching pair
    assert res["collisions"] == 3
    assert res["obstacle_constraint_violations"] == 2
    assert res["robot_constraint_violations"] == 4
    assert res["constraint_violations"] == 6
    assert res["min_obstacle_distance_m"] == pytest.approx(0.3)
    assert res["min_robot_distance_m"] == pytest.approx(0.35)
    assert res["time_below_0.5m_fraction"] == pytest.approx(2 / 3)
    series = metrics.pairwise_min_distance_series(make_traj(model, poses, model.reference_states[:3]))
    assert series[1:] == pytest.approx([0.45, 0.35])


def test_closed_loop_cost_matches_hand_computation(model):
    poses = far_apart(model.num_robots, 2)
    errors = np.zeros((3, model.num_robots, 4))
    errors[0] = 1.0                         # 8 robots x 4 states x 1^2 = 32
    errors[1, 0, 0] = 0.5                   # 0.25
    errors[2] = 100.0                       # the final error has no input: not in J_cl
    actions = np.zeros((2, model.num_robots, 2))
    actions[0, 1] = (1.0, 2.0)              # 1 + 4 = 5
    traj = make_traj(model, poses, model.reference_states[:3], errors=errors, actions=actions)
    assert metrics.closed_loop_cost(traj) == pytest.approx(DT * (32 + 0.25 + 5))
    assert metrics.episode_metrics(traj, model)["closed_loop_cost"] == pytest.approx(1.8625)


def test_obstacle_phases_and_formation_windows(model):
    steps = model.num_steps                 # 60 s
    t = DT * np.arange(steps + 1)
    shift = np.zeros(steps + 1)
    shift[(t >= 8.0) & (t <= 10.0)] = 0.7   # during avoidance of obstacle 1
    shift[(t >= 25.0) & (t <= 26.0)] = 0.2  # between the obstacles
    shift[t >= 55.0] = 0.05                 # after both
    traj = in_formation(model, steps, shift_y=shift)
    res = metrics.episode_metrics(traj, model)
    o1, o2 = res["obstacles"]
    # Front row reaches 1.8 m (activation 1.5 m + look-ahead 0.3 m) of (0, 2) when the leader is at
    # x = -1.8 (t = 6.2 s); the last row (3 m behind) is 1.5 m past it at leader x = 4.5 (t = 12.5 s).
    assert 6.2 <= o1["t_enter_s"] <= 6.25 + 1e-9 and 12.5 <= o1["t_clear_s"] <= 12.55 + 1e-9
    assert 31.2 <= o2["t_enter_s"] <= 31.25 + 1e-9 and 37.5 <= o2["t_clear_s"] <= 37.55 + 1e-9
    assert o1["max_formation_error_during_avoidance_m"] == pytest.approx(0.7)
    assert o2["max_formation_error_during_avoidance_m"] == pytest.approx(0.0, abs=1e-9)
    assert res["max_formation_error_during_avoidance_m"] == pytest.approx(0.7)
    assert res["formation_error_between_obstacles_m"] == pytest.approx(0.2)
    assert res["formation_error_after_obstacles_m"] == pytest.approx(0.05)
    assert res["final_formation_error_m"] == pytest.approx(0.05)
    # The exact slots lie on the obstacles' lanes, so this formation drives through them.
    assert res["obstacle_collisions"] > 0 and res["success"] is False


def test_after_obstacles_is_none_when_the_episode_ends_too_early(model):
    traj = in_formation(model, 800)         # 40 s < t_clear(o2) + 10 s
    res = metrics.episode_metrics(traj, model)
    assert res["obstacles"][1]["t_clear_s"] is not None
    assert res["formation_error_after_obstacles_m"] is None


def test_compute_stats_guard_and_json(model):
    poses = far_apart(model.num_robots, 4)
    stats = {"guard_rejections": np.int64(3), "weights": np.array([1.0, np.inf]), "ok": np.bool_(True),
             "nested": {"x": np.float32(0.5)}}
    traj = make_traj(model, poses, model.reference_states[:5], compute_s=[1e-3, 2e-3, 3e-3, 10e-3], stats=stats)
    res = metrics.episode_metrics(traj, model)
    c = res["compute_ms_per_step"]
    assert c["median"] == pytest.approx(2.5) and c["max"] == pytest.approx(10.0)
    assert c["p95"] == pytest.approx(np.percentile([1, 2, 3, 10], 95))
    assert res["compute_ms_per_agent_step"]["max"] == pytest.approx(10.0 / 8)
    assert res["guard_rejections"] == 3 and type(res["guard_rejections"]) is int
    assert res["controller_stats"] == {"guard_rejections": 3, "weights": [1.0, None], "ok": True,
                                       "nested": {"x": 0.5}}
    text = json.dumps(res, allow_nan=False)              # strict JSON: no NaN/inf, no numpy types
    assert json.loads(text) == res

    def check(v):
        assert v is None or type(v) in (bool, int, float, str, list, dict), type(v)
        if isinstance(v, dict):
            [check(x) for x in v.values()]
        elif isinstance(v, list):
            [check(x) for x in v]
    check(res)


@pytest.mark.parametrize("m", [8, 70])
def test_nearest_robot_distances_dense_chunked_and_kdtree(m, monkeypatch):
    rng = np.random.default_rng(0)
    poses = rng.uniform(-10, 10, size=(13, m, 4))
    monkeypatch.setattr(constraints, "_BLOCK_ENTRIES", 3 * m * m)      # force several time chunks
    got = metrics.nearest_robot_distance_series(SimpleNamespace(poses=poses))
    want = np.empty((13, m))
    for k in range(13):
        d = cdist(poses[k, :, :2], poses[k, :, :2])
        np.fill_diagonal(d, np.inf)
        want[k] = d.min(axis=1)
    assert got == pytest.approx(want)
    assert metrics.pairwise_min_distance_series(SimpleNamespace(poses=poses)) == pytest.approx(want.min(axis=1))


def test_rollout_metrics_agree_with_env_infos():
    """On a real short rollout, per-step safety numbers match what the env reports."""
    from baselines.nominal import LQRController
    from formation_env.evaluation import rollout

    env = formation_env.parallel_env("paper_sim")
    traj = rollout(env, LQRController.from_env(env), seed=0, max_steps=40)
    res = metrics.episode_metrics(traj, env.model)
    assert res["steps"] == 40
    assert res["total_safety_cost"] == pytest.approx(res["constraint_violations"])
    slot = metrics.slot_error_vectors(traj, env.model)
    _, infos = env.reset(seed=0)
    assert np.hypot(*slot[0].T) == pytest.approx([infos[a]["formation_error"] for a in env.possible_agents])


def test_stall_metrics_count_a_robot_standing_far_from_its_slot(free_model, tmp_path):
    """Robot 3 stops 2 m beside its slot for steps 10-29 and again for 31-35 (it creeps at 0.5 m/s in between),
    robot 5 stands in its slot from step 20 (waiting in its slot is no stall), robot 7 ends 1.5 m off its slot
    while moving: the stall time, the longest stall, the stalled robots and the robots far at the end follow."""
    steps = 50
    traj = in_formation(free_model, steps)
    poses = traj.poses.copy()
    poses[10:30, 2, 1] += 2.0
    poses[10:30, 2, 3] = 0.01
    poses[30, 2, 1] += 2.0
    poses[30, 2, 3] = 0.5
    poses[31:36, 2, 1] += 2.0
    poses[31:36, 2, 3] = 0.0
    poses[20:, 4, 3] = 0.0
    poses[-1, 6, 0] -= 1.5
    traj = make_traj(free_model, poses, traj.reference)
    met = metrics.episode_metrics(traj, free_model)
    assert met["stall_time_s"][2] == pytest.approx(25 * DT)
    assert met["max_stall_s"] == pytest.approx(20 * DT)
    assert met["stalled_robots"] == 1
    assert sum(met["stall_time_s"]) == pytest.approx(25 * DT)
    assert met["robots_far_at_end"] == 1
    np.testing.assert_array_equal(metrics.longest_runs(np.array([[1, 0], [1, 1], [0, 1], [1, 1]], bool)), [2, 3])
    # the trajectory plot marks the stall (one mark per second of it)
    from formation_env.plotting import plot_trajectories

    out = plot_trajectories(traj, free_model, tmp_path / "stall.png")
    assert out.exists() and out.stat().st_size > 0


def test_what_avoidance_adds_starts_from_the_error_at_t_enter(model):
    """AC6's measure: a formation still 0.6 m off when it reaches the first obstacle (t_enter ≈ 6.2 s) and 0.9 m off
    during its avoidance has 0.3 m added by the avoidance; an obstacle entered in the first ``early_window`` seconds
    is reported apart."""
    steps = model.num_steps
    t = DT * np.arange(steps + 1)
    shift = np.zeros(steps + 1)
    shift[t < 8.0] = 0.6
    shift[(t >= 8.0) & (t <= 10.0)] = 0.9
    shift[(t >= 33.0) & (t <= 34.0)] = 0.4          # during obstacle 2, from 0 at its t_enter
    traj = in_formation(model, steps, shift_y=shift)
    res = metrics.episode_metrics(traj, model)
    o1, o2 = res["obstacles"]
    assert o1["max_formation_error_during_avoidance_m"] == pytest.approx(0.9)
    assert o1["formation_error_added_m"] == pytest.approx(0.3)
    assert o2["formation_error_added_m"] == pytest.approx(0.4)
    assert res["formation_error_added_during_avoidance_m"] == pytest.approx(0.4)
    assert res["formation_error_added_early_m"] is None
    late = metrics.episode_metrics(traj, model, early_window=7.0)       # obstacle 1 (6.2 s) now counts as early
    assert late["formation_error_added_early_m"] == pytest.approx(0.3)
    assert late["formation_error_added_during_avoidance_m"] == pytest.approx(0.4)
    # a falling error is not added error
    falling = metrics.episode_metrics(in_formation(model, steps, shift_y=np.where(t < 9.0, 1.0, 0.0)), model)
    assert falling["obstacles"][0]["formation_error_added_m"] == pytest.approx(0.0)
