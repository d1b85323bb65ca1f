"""The comparison runner (baselines.compare), its command line, and the shaped-cost actor-critic ablation."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import formation_env
from formation_env import registry
from baselines.compare import (CompareOptions, build_controller, make_runs, parse_controllers, parse_seeds,
                               run_comparison)
from baselines.shaped_ac import DIVERGENCE_THRESHOLD, ShapedACController, divergence
from formation_env.evaluation import Trajectory, rollout
from baselines import cli
from sldmpc_agents.controller import SLDMPC

CONTROLLERS = ["lqr", "cbf", "shaped-ac", "sldmpc"]
STEPS = 20

# Two robots 2 m apart on a line, an obstacle on robot 1's lane 3 m ahead of the leader's start.
TOML = """
name = "tiny"
dt = 0.05
horizon = 10
duration = 3.0

[formation]
offsets = [[0, 1], [0, -1]]
graph = "paper"

[reference]
kind = "line"
start = [-8.0, 1.0, 0.0]
speed = 1.0

[[obstacles]]
center = [-5.0, 2.0]
radius = 0.25

[initial]
kind = "fixed"
poses = [[-9.0, 2.3, 0.1, 0.5], [-9.2, -0.2, -0.1, 0.8]]
"""


def tiny_scenario():
    return formation_env.make_scenario(2, obstacles=[(-5.0, 2.0, 0.25)], duration=3.0, horizon=10)


def assert_png(path):
    import matplotlib.image

    assert path.is_file() and path.stat().st_size > 1000
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) > 100 and img[..., :3].std() > 0.01


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp")
    res = run_comparison(tiny_scenario(), ",".join(CONTROLLERS), [0, 1], out, steps=STEPS, progress=False)
    return res, out


# ------------------------------------------------------------------------------------------ parsing
@pytest.mark.parametrize("text, seeds", [("0-9", list(range(10))), ("0,3,5", [0, 3, 5]), ("7", [7]),
                                         ("0-2,7", [0, 1, 2, 7]), (" 4 - 5 ", [4, 5])])
def test_parse_seeds(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text, needle", [("", "like"), ("a-b", "like"), ("3-1", "reversed"), ("1,1", "more than once"),
                                          ("-1", "like"), ("0-2,2", "more than once"), ("1.5", "like")])
def test_parse_seeds_rejects(text, needle):
    with pytest.raises(ValueError, match=needle):
        parse_seeds(text)


def test_parse_controllers_and_runs():
    assert parse_controllers("lqr, cbf") == ["lqr", "cbf"]
    with pytest.raises(ValueError, match="unknown controller 'mpc'"):
        parse_controllers("lqr,mpc")
    with pytest.raises(ValueError, match="more than once"):
        parse_controllers(["lqr", "lqr"])
    assert [r.label for r in make_runs([2, 3], "both")] == ["fixed", "2", "3"]
    assert [(r.label, r.seed, r.random_start) for r in make_runs([2, 3], "fixed")] == [("fixed", 0, False)]
    with pytest.raises(ValueError, match="needs a trained model"):
        build_controller("ppo", formation_env.parallel_env(tiny_scenario()), options=CompareOptions())


# ------------------------------------------------------------------------------------------ the runner
def test_comparison_writes_every_file(comparison):
    res, out = comparison
    for name in ("results.csv", "results.md", "compare_trajectories.png", "compare_bars.png"):
        assert (out / name).is_file(), name
    assert_png(out / "compare_trajectories.png")
    assert_png(out / "compare_bars.png")
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["controller"], r["seed"]) for r in rows] == [(c, s) for c in CONTROLLERS for s in ("0", "1")]
    for col in ("success", "collisions", "constraint_violations", "min_obstacle_clearance_m",
                "min_robot_distance_m", "final_formation_error_m", "rms_formation_error_m", "closed_loop_cost",
                "compute_ms_per_step_median", "compute_ms_per_step_p95", "diverged"):
        assert col in rows[0], col
    for r in rows:
        met = json.loads((out / r["controller"] / f"seed_{r['seed']}" / "metrics.json").read_text())
        assert met["controller"] == r["controller"] and met["seed"] == int(r["seed"]) and met["steps"] == STEPS
        assert float(r["closed_loop_cost"]) == pytest.approx(met["closed_loop_cost"], rel=1e-12)
        assert int(r["collisions"]) == met["collisions"]
        # the CSV's closed-loop cost is the formula of spec §5.4 on the saved trajectory
        tr = Trajectory.load(out / r["controller"] / f"seed_{r['seed']}" / "trajectory.npz")
        j = tr.dt * (np.sum(tr.errors[:-1] ** 2) + np.sum(tr.actions ** 2))
        assert float(r["closed_loop_cost"]) == pytest.approx(j, rel=1e-9)
    # learners only have divergence columns
    assert {r["controller"] for r in rows if r["diverged"] != ""} == {"shaped-ac", "sldmpc"}


def test_summary_and_markdown_agree_with_the_rows(comparison):
    res, out = comparison
    assert list(res.summary) == CONTROLLERS
    for name in CONTROLLERS:
        runs = [m for m in res.metrics if m["controller"] == name]
        s = res.summary[name]
        assert s["runs"] == 2
        j = [m["closed_loop_cost"] for m in runs]
        assert s["closed_loop_cost"]["mean"] == pytest.approx(np.mean(j))
        assert s["closed_loop_cost"]["std"] == pytest.approx(np.std(j))
        assert s["min_robot_distance_m"]["worst"] == pytest.approx(min(m["min_robot_distance_m"] for m in runs))
        assert s["collisions_total"] == sum(m["collisions"] for m in runs)
    md = (out / "results.md").read_text()
    assert md == res.markdown + "\n"
    for name in CONTROLLERS:
        assert f"| {name} |" in md
    assert "serial, single-threaded" in md and "AC10" in md and "no DMPC run" in md
    ok = res.summary["sldmpc"]["collisions_total"] <= res.summary["shaped-ac"]["collisions_total"]
    assert f"→ {'PASS' if ok else 'FAIL'} (collisions_SL" in md


def test_same_seed_same_start_for_every_controller(comparison):
    res, _ = comparison
    scn = tiny_scenario()
    for label in ("0", "1"):
        env = formation_env.parallel_env(scn, initial={"kind": "random", "poses": []})
        env.reset(seed=int(label))
        oracle = env.world.poses
        for name in CONTROLLERS:
            np.testing.assert_array_equal(res.trajectories[name][label].poses[0], oracle)
            np.testing.assert_array_equal(res.trajectories[name][label].reference[0], env.world.reference)
    assert not np.allclose(res.trajectories["lqr"]["0"].poses[0], res.trajectories["lqr"]["1"].poses[0])


def test_run_comparison_rejects_bad_input_before_running(tmp_path):
    with pytest.raises(ValueError, match="unknown controller"):
        run_comparison(tiny_scenario(), "lqr,nope", [0], tmp_path / "a", progress=False)
    with pytest.raises(ValueError, match="does not exist"):
        run_comparison(tiny_scenario(), "ppo", [0], tmp_path / "b", progress=False,
                       options=CompareOptions(ppo_model=str(tmp_path / "missing.zip")))
    with pytest.raises(ValueError, match="steps"):
        run_comparison(tiny_scenario(), "lqr", [0], tmp_path / "c", steps=0, progress=False)
    assert not any(tmp_path.iterdir())


# ------------------------------------------------------------------------------------------ command line
def test_cli_compare_with_fixed_start(tmp_path, capsys):
    scn = tmp_path / "tiny.toml"
    scn.write_text(TOML)
    out = tmp_path / "cmp"
    code = cli.main(["compare", "--scenario", str(scn), "--controllers", "lqr,cbf", "--seeds", "3-4",
                     "--start", "both", "--steps", "8", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["controller"], r["seed"]) for r in rows] == [(c, s) for c in ("lqr", "cbf")
                                                           for s in ("fixed", "3", "4")]
    fixed = Trajectory.load(out / "cbf" / "seed_fixed" / "trajectory.npz")
    np.testing.assert_allclose(fixed.poses[0], [[-9.0, 2.3, 0.1, 0.5], [-9.2, -0.2, -0.1, 0.8]])
    assert json.loads((out / "lqr" / "seed_4" / "metrics.json").read_text())["steps"] == 8
    assert "results.md" in captured.out


@pytest.mark.parametrize("extra, needle", [
    (["--controllers", "lqr,warp"], "unknown controller 'warp'"),
    (["--controllers", ""], "no controllers"),
    (["--seeds", "x"], "--seeds"),
    (["--seeds", "5-2"], "reversed"),
    (["--seeds", "1,1"], "more than once"),
    (["--controllers", "ppo", "--ppo-model", "no_such_model.zip"], "does not exist"),
    (["--controllers", "sldmpc-deployed"], "--sldmpc-policy"),
    (["--workers", "0"], "--workers"),
    (["--start", "sideways"], "invalid choice"),
    (["--kappa", "-3"], "--kappa"),
])
def test_cli_compare_mistakes(extra, needle, tmp_path, capsys):
    args = ["compare", "--scenario", "paper_sim", "--controllers", "lqr", "--out", str(tmp_path / "out")]
    code = cli.main(args + extra)
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sldmpc: error: ") and needle in lines[0], captured.err
    assert not (tmp_path / "out").exists()


def test_cli_train_ppo_mistakes(tmp_path, capsys):
    assert cli.main(["train-ppo", "--scenario", "paper_sim", "--out", str(tmp_path / "m.txt")]) == 2
    assert ".zip" in capsys.readouterr().err
    assert cli.main(["train-ppo", "--scenario", "nowhere", "--out", str(tmp_path / "m.zip")]) == 2
    assert "unknown scenario" in capsys.readouterr().err
    assert cli.main(["train-ppo", "--scenario", "paper_sim", "--timesteps", "0", "--out", "m.zip"]) == 2
    assert "--timesteps" in capsys.readouterr().err


def test_cli_registry_has_the_baselines():
    specs = registry.controllers()
    assert {"sldmpc", "lqr", "dmpc", "cbf", "ppo", "shaped-ac"} <= set(specs)
    assert specs["dmpc"].modes[0] == "sqp-p1" and specs["ppo"].policy == "required"


# ------------------------------------------------------------------------------------------ shaped-cost AC
def near_obstacle_env():
    """Both robots in their slots; robot_1 1 m behind an obstacle on its lane, robot_2 far from everything."""
    scn = formation_env.make_scenario(2, obstacles=[(-7.0, 2.0, 0.25)], duration=1.0,
                                      initial={"kind": "fixed", "poses": [(-8.0, 2.0, 0.0, 1.0),
                                                                          (-8.0, 0.0, 0.0, 1.0)]})
    return formation_env.parallel_env(scn)


def test_shaped_ac_has_no_barrier_structure():
    env = near_obstacle_env()
    sh = ShapedACController.from_env(env, shaping="apf", kappa=10.0, seed=3)
    cfg = sh.config
    assert sh.name == "shaped-ac" and sh.label == "apf, κ=10"
    assert (cfg.barrier_policy, cfg.shaping, cfg.shaping_kappa) == (False, "apf", 10.0)
    assert np.all(sh.weights.gain == 0) and np.all(sh.weights.barrier_weight == 0)
    sl = SLDMPC.from_env(env, seed=3)
    assert np.any(sl.weights.gain != 0) and np.all(sl.weights.barrier_weight > 0)
    # the rest of the learner is SL-DMPC's: same initial actor and critic for the same seed
    np.testing.assert_array_equal(sh.weights.actor, sl.weights.actor)
    np.testing.assert_array_equal(sh.weights.omega0, sl.weights.omega0)
    # learning near the obstacle never brings the barrier terms back
    traj = rollout(env, sh, seed=0, max_steps=10)
    assert traj.num_steps == 10
    assert np.all(sh.weights.gain == 0) and np.all(sh.weights.barrier_weight == 0)
    st = sh.stats()
    assert st["max_abs_gain"] == 0.0 and st["diverged"] is False and st["nonfinite_events"] == 0
    assert st["shaping"] == "apf" and st["kappa"] == 10.0


def test_shaped_ac_acts_like_sldmpc_only_away_from_obstacles():
    env = near_obstacle_env()
    obs, _ = env.reset(seed=0)
    sl = SLDMPC.from_env(env, mode="offline", seed=0).act(obs)
    sh = ShapedACController.from_env(env, mode="offline", seed=0).act(obs)
    # robot_2 sees no constraint: ∇B = 0, and both policies reduce to the same actor
    np.testing.assert_array_equal(sl["robot_2"], sh["robot_2"])
    # robot_1 is in formation (e = 0) but 1 m from the obstacle: only the barrier term L̂∇B reacts
    np.testing.assert_allclose(sh["robot_1"], 0.0, atol=1e-12)
    assert np.linalg.norm(sl["robot_1"] - sh["robot_1"]) > 1.0
    assert sl["robot_1"][0] < 0          # SL-DMPC brakes ahead of the obstacle


def test_shaped_ac_rejects_bad_settings():
    env = near_obstacle_env()
    with pytest.raises(ValueError, match="shaping"):
        ShapedACController.from_env(env, shaping="none")
    with pytest.raises(ValueError, match="kappa"):
        ShapedACController.from_env(env, kappa=0.0)


def test_divergence_summary():
    ok = {"max_abs_actor": 3.0, "max_abs_critic": 250.0, "max_abs_gain": 1.0, "weights_finite": True,
          "nonfinite_events": 0}
    assert divergence(ok) == {"max_abs_weight": 250.0, "diverged": False}
    assert divergence({**ok, "max_abs_critic": 2 * DIVERGENCE_THRESHOLD})["diverged"] is True
    assert divergence({**ok, "max_abs_actor": float("nan")})["diverged"] is True
    assert divergence({**ok, "nonfinite_events": 2})["diverged"] is True
    assert divergence({}) == {"max_abs_weight": None, "diverged": False}


def test_parallel_workers_give_the_serial_trajectories(comparison, tmp_path):
    serial, _ = comparison
    par = run_comparison(tiny_scenario(), "lqr,cbf", [0, 1], tmp_path / "par", steps=STEPS, workers=2,
                         progress=False)
    for name in ("lqr", "cbf"):
        for label in ("0", "1"):
            np.testing.assert_array_equal(par.trajectories[name][label].poses, serial.trajectories[name][label].poses)
    assert "PARALLEL: 2 worker processes" in par.markdown


def test_a_stopped_comparison_keeps_the_runs_it_finished(tmp_path, monkeypatch):
    """results.csv is rewritten as runs finish: when the third run fails, the first two are on disk."""
    import baselines.compare as cmp
    real, calls = cmp._run_task, []

    def failing(task):
        calls.append(task)
        if len(calls) == 3:
            raise RuntimeError("worker lost")
        return real(task)

    monkeypatch.setattr(cmp, "_run_task", failing)
    with pytest.raises(RuntimeError, match="worker lost"):
        run_comparison(tiny_scenario(), "lqr", [0, 1, 2], tmp_path, steps=5, progress=False)
    with open(tmp_path / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["controller"], r["seed"]) for r in rows] == [("lqr", "0"), ("lqr", "1")]
