"""``sldmpc reproduce``'s acceptance checks (spec §7 AC1-AC9), on synthetic per-run metrics, and its partial
results."""

from __future__ import annotations

import json

import pytest

from sldmpc_agents import experiments
from sldmpc_agents.experiments import acceptance_s1


def _run(**over):
    run = {"obstacle_collisions": 0, "robot_collisions": 0, "collisions": 0, "obstacle_constraint_violations": 0,
           "constraint_violations": 0, "min_robot_distance_m": 0.6, "time_below_0.5m_fraction": 0.0,
           "controller_stats": {"predicted_violations_accepted": 0, "max_abs_actor": 10.0, "max_abs_critic": 20.0,
                                "max_abs_gain": 1.0, "weights_finite": True, "nonfinite_events": 0},
           "formation_error_between_obstacles_m": 0.05, "max_formation_error_during_avoidance_m": 0.5,
           "formation_error_added_during_avoidance_m": 0.3, "formation_error_added_early_m": None,
           "formation_error_after_obstacles_m": 0.05, "final_formation_error_m": 0.01,
           "final_heading_error_rad": 0.01, "final_speed_error_mps": 0.0}
    run.update(over)
    return run


def _checks(runs):
    return {ac[0]: ac for ac in acceptance_s1(runs)}


def test_all_pass_on_good_runs():
    rows = _checks([_run() for _ in range(11)])
    assert list(rows) == [f"AC{i}" for i in range(1, 10)]
    assert all(r[3] for r in rows.values())


def test_ac1_counts_obstacle_collisions_only():
    # robot-robot contact is AC3's business (min inter-robot distance), not AC1's
    robots = _checks([_run(robot_collisions=4, collisions=4, min_robot_distance_m=0.3)] + [_run()] * 10)
    assert robots["AC1"][3] and robots["AC1"][2] == "0 robot-steps"
    assert not robots["AC3"][3]
    obst = _checks([_run(obstacle_collisions=2, collisions=2)] + [_run()] * 10)
    assert not obst["AC1"][3] and obst["AC1"][2] == "2 robot-steps"


def test_thresholds_of_the_formation_checks():
    one_bad = _checks([_run(formation_error_between_obstacles_m=0.2, formation_error_after_obstacles_m=0.2)]
                      + [_run()] * 10)
    assert one_bad["AC5"][3] and one_bad["AC7"][3]            # at least 10 of 11
    two_bad = _checks([_run(formation_error_between_obstacles_m=0.2)] * 2 + [_run()] * 9)
    assert not two_bad["AC5"][3]
    # AC6 counts what avoidance adds, not the error a random start brings to the first obstacle
    assert not _checks([_run(formation_error_added_during_avoidance_m=1.2)])["AC6"][3]
    late_start = _checks([_run(max_formation_error_during_avoidance_m=3.0, formation_error_added_during_avoidance_m=0.4)])
    assert late_start["AC6"][3] and "max ε_p during avoidance 3.000 m" in late_start["AC6"][2]
    # a window opening in the first 5 s is reported beside, not counted
    early = _checks([_run(formation_error_added_during_avoidance_m=None, formation_error_added_early_m=2.5)])
    assert early["AC6"][3] and "not counted: 2.500 m" in early["AC6"][2]
    # the reference (DMPC on the same starts) is shown beside the measurement, it does not change the verdict
    ref = {ac[0]: ac for ac in acceptance_s1([_run(formation_error_added_during_avoidance_m=1.2)],
                                             [_run(formation_error_added_during_avoidance_m=1.3), _run()])}
    assert not ref["AC6"][3] and ref["AC6"][2].startswith("worst 1.200 m") and "DMPC, same starts: 1.300 m" in ref["AC6"][2]
    assert not _checks([_run(final_heading_error_rad=0.06)])["AC8"][3]
    big = _run()
    big["controller_stats"] = {**big["controller_stats"], "max_abs_critic": 2e3}
    assert not _checks([big])["AC9"][3]


def _cost(j, **over):
    return _run(closed_loop_cost=j, **over)


def test_learning_targets_compare_with_u0_and_dmpc_on_the_same_starts():
    from sldmpc_agents.experiments import learning_targets
    good = {r[0]: r for r in learning_targets([_cost(80.0)] * 3, [_cost(100.0)] * 3, [_cost(75.0)] * 3)}
    assert all(r[3] for r in good.values()) and "ratio 0.800" in good["L3"][2]
    assert not learning_targets([_cost(90.0)] * 3, [_cost(100.0)] * 3, [_cost(75.0)] * 3)[2][3]     # 0.90 > 0.85
    assert not learning_targets([_cost(90.0)] * 3, [_cost(200.0)] * 3, [_cost(75.0)] * 3)[3][3]     # 1.2 > 1.15
    crash = learning_targets([_cost(80.0, collisions=3)] + [_cost(80.0)] * 2, [_cost(100.0)] * 3, [_cost(75.0)] * 3)
    assert not crash[0][3] and crash[0][2] == "3 robot-steps"
    assert not learning_targets([_cost(80.0, final_formation_error_m=0.2)], [_cost(100.0)], [_cost(90.0)])[1][3]


def test_deployment_targets_need_no_collision_and_no_worse_than_u0():
    from sldmpc_agents.experiments import deployment_targets
    ok = deployment_targets({"trained, frozen": [_cost(90.0)] * 2, "u0, frozen": [_cost(100.0, collisions=5)] * 2})
    assert [r[3] for r in ok] == [True, True, True, True] and "u⁰ frozen: 10" in ok[0][2]
    worse = deployment_targets({"trained, frozen": [_cost(110.0)], "u0, frozen": [_cost(100.0)]})
    assert not worse[2][3]
    touched = deployment_targets({"trained, frozen": [_cost(90.0, constraint_violations=3)],
                                  "u0, frozen": [_cost(100.0)]})
    assert touched[3][0] == "D4" and not touched[3][3] and touched[3][2].startswith("3 robot-steps")
    # D5: J_cl against DMPC's on the same layouts, with the scenario's bound
    ref = {"trained, frozen": [_cost(90.0)], "u0, frozen": [_cost(100.0)],
           experiments.DMPC_REFERENCE: [_cost(70.0), _cost(90.0)]}
    d5 = deployment_targets(ref)[4]
    assert d5[0] == "D5" and d5[3] and d5[2] == "90.0 vs 80.0: ratio 1.125"
    assert not deployment_targets(ref, dmpc_ratio=1.1)[4][3]


def test_ac12_bound_follows_dmpc_and_counts_violations():
    from sldmpc_agents.experiments import acceptance_ac12
    run = _run(max_formation_error_during_avoidance_m=0.6)
    # alone the bound is 0.5 m; DMPC at 0.56 m on the same layouts lifts it to 0.7 m
    assert not acceptance_ac12([run])[3]
    lifted = acceptance_ac12([run], [_run(max_formation_error_during_avoidance_m=0.56, constraint_violations=2)])
    assert lifted[3] and "bound 0.700 m" in lifted[2] and "violations 2)" in lifted[2]
    assert not acceptance_ac12([_run(constraint_violations=1)])[3]
    assert not acceptance_ac12([_run(formation_error_after_obstacles_m=0.2)])[3]
    assert acceptance_ac12([_run()])[3]


def test_learning_curve_figure_is_written(tmp_path):
    from sldmpc_agents.experiments import plot_learning
    results = {"offline_sim_training_history": [200.0, 150.0, 120.0], "S2_training_history": [60.0, 50.0],
               "descent_log": [[k, 10.0 + k, 9.5 + k if k % 2 else 10.0 + k] for k in range(40)]}
    path = plot_learning(results, tmp_path / "lc.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_reproduce_keeps_the_finished_runs_when_a_stage_fails(tmp_path):
    """A backend that delivers two runs out of order and then loses its worker: results.partial.json holds the
    finished stage and both finished runs of the failing one, in task order."""
    class Backend:
        def describe(self):
            return "fake"

        def map(self, fn, jobs):
            yield 1, {"seed": 1}
            yield 0, {"seed": 0}
            raise RuntimeError("worker lost")

    save = experiments._partial_writer(tmp_path, {"S1": [{"seed": "done"}]})
    with pytest.raises(RuntimeError, match="worker lost"):
        experiments._pool_map(Backend(), [None] * 3, "S2", lambda rows: save("S2 (running)", rows))
    data = json.loads((tmp_path / experiments.PARTIAL).read_text())
    assert data == {"S1": [{"seed": "done"}], "S2 (running)": [{"seed": 0}, {"seed": 1}]}


def _benchmark(name):
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[2] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_heldout_deploy_reports_frozen_runs_and_refuses_bad_counts(capsys):
    """benchmarks/heldout_deploy.py: one frozen u⁰ run on a held-out paper_real layout, a table row with its
    collisions and cost; --runs 0 is a one-line usage error."""
    mod = _benchmark("heldout_deploy")
    mod.main(["--scenario", "paper_real", "--runs", "1", "--workers", "1"])
    out = capsys.readouterr().out
    row = [line for line in out.splitlines() if line.startswith("| u0, frozen |")]
    assert len(row) == 1 and "layouts of generator seed 7, random starts 100-100" in out
    cells = [c.strip() for c in row[0].strip("|").split("|")]
    assert int(cells[1]) >= 0 and float(cells[-1]) > 0
    with pytest.raises(SystemExit) as err:
        mod.main(["--runs", "0"])
    assert err.value.code == 2 and "--runs must be >= 1" in capsys.readouterr().err
    mod.main(["--scenario", "paper_real", "--runs", "1", "--workers", "1", "--radius", "0.15"])
    assert "(every obstacle of radius 0.15 m)" in capsys.readouterr().out
    with pytest.raises(SystemExit) as err:
        mod.main(["--radius", "0"])
    assert err.value.code == 2 and "--radius must be in (0, 5] m" in capsys.readouterr().err
