"""The bounds of :mod:`baselines.limits` as the library applies them: counted before anything is built, and a
comparison's memory independent of its number of runs."""

from __future__ import annotations

import time
import tracemalloc

import pytest

import formation_env
from baselines import compare, limits
from baselines.compare import check_comparison, parse_seeds, run_comparison
from baselines.sweep import check_sweep


def test_seed_ranges_are_counted_not_built():
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="at most 10,000 seeds"):
        parse_seeds("0-1000000000")
    with pytest.raises(ValueError, match="at most 10,000 seeds"):
        parse_seeds(",".join(f"{i * 10**6}-{i * 10**6 + 999}" for i in range(11)))
    with pytest.raises(ValueError, match="at most 4294967295"):
        parse_seeds("0-99999999999999999999")
    assert time.perf_counter() - t0 < 1.0


def test_the_largest_accepted_seed_list_is_small():
    tracemalloc.start()
    seeds = parse_seeds(f"0-{limits.MAX_SEEDS - 1}")
    names, runs = check_comparison("lqr", seeds)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert len(runs) == limits.MAX_SEEDS and names == ["lqr"]
    assert peak < 20 * 2**20                              # measured about 3 MB


def test_runs_are_bounded():
    with pytest.raises(ValueError, match="at most 20,000 allowed in one comparison"):
        check_comparison("lqr,cbf,dmpc", list(range(limits.MAX_SEEDS)))
    with pytest.raises(ValueError, match="at most 20,000 allowed in one sweep"):
        check_sweep("mixed", list(range(limits.MAX_SEEDS)), ["lqr", "cbf", "dmpc"])


def test_large_comparisons_keep_trajectories_on_disk_only(tmp_path, monkeypatch):
    """Beyond the robot-step budget the result holds no trajectory; the plot reads the first run back (thinned)."""
    scn = formation_env.make_scenario(2, duration=1.0)
    monkeypatch.setattr(compare, "MAX_RECORDED_ROBOT_STEPS", 30)          # 2 robots x 11 steps = 22 per run
    res = run_comparison(scn, "lqr,cbf", [0, 1], tmp_path / "a", steps=10, progress=False)
    assert res.trajectories == {}
    assert (tmp_path / "a" / "compare_trajectories.png").stat().st_size > 1000
    assert (tmp_path / "a" / "lqr" / "seed_0" / "trajectory.npz").is_file()
    monkeypatch.setattr(compare, "MAX_RECORDED_ROBOT_STEPS", 50)          # the first run of both fits, not all
    res = run_comparison(scn, "lqr,cbf", [0, 1], tmp_path / "b", steps=10, progress=False)
    assert {n: sorted(t) for n, t in res.trajectories.items()} == {"lqr": ["0"], "cbf": ["0"]}
    monkeypatch.setattr(compare, "MAX_RECORDED_ROBOT_STEPS", limits.MAX_RECORDED_ROBOT_STEPS)
    res = run_comparison(scn, "lqr,cbf", [0, 1], tmp_path / "c", steps=10, progress=False)
    assert {n: sorted(t) for n, t in res.trajectories.items()} == {"lqr": ["0", "1"], "cbf": ["0", "1"]}


def test_steps_bound_is_the_scenario_s():
    from formation_env.scenario import MAX_STEPS

    assert limits.MAX_STEPS == MAX_STEPS


def test_workers_bound_is_the_machine_s():
    assert 4 <= limits.max_workers() <= limits.MAX_WORKERS
