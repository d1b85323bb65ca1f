"""The bad inputs of issue 9 (scenario fields and files, env actions, reset arguments), one case each."""

from __future__ import annotations

import datetime
import importlib.util
from pathlib import Path

import numpy as np
import pytest

import formation_env
from formation_env import FormationEnv, ScenarioError, load_scenario
from formation_env.gym_adapter import CentralizedFormationEnv
from formation_env.scenario import MAX_FILE_BYTES, SCENARIO_DIR

NAN = float("nan")


@pytest.mark.parametrize("overrides, field, says", [
    (dict(dt=1e-320), "'dt'", "range [0.0001, 10] s"),
    (dict(duration=1e308), "'duration'", "<= 1e+07"),
    (dict(duration=1e9), "'duration'", "<= 1e+07"),
    (dict(duration=1e6, dt=0.05), "'duration'", "1 to 1,000,000 steps"),
    (dict(imperfections={"delay_max": 10**9}), "'imperfections.delay_max'", "[0, 100]"),
    (dict(max_observed_robots=10**9), "'max_observed_robots'", "[0, 128]"),
    (dict(max_observed_obstacles=129), "'max_observed_obstacles'", "[0, 128]"),
    (dict(rk4_substeps=10**9), "'rk4_substeps'", "[1, 100]"),
    (dict(initial={"max_tries": 10**9}), "'initial.max_tries'", "[1, 10000]"),
    (dict(horizon=1e308), "'horizon'", "must be an integer, got float"),
    (dict(horizon=20.0), "'horizon'", "must be an integer, got float"),
    (dict(horizon=True), "'horizon'", "must be an integer, got bool"),
    (dict(horizon=1001), "'horizon'", "[1, 1000]"),
    (dict(initial={"kind": "random", "poses": [], "speed_range": [NAN, 1.0]}), "'initial.speed_range[0]'",
     "finite"),
    (dict(initial={"kind": "random", "poses": [], "speed_range": [0.0, NAN]}), "'initial.speed_range[1]'",
     "finite"),
    (dict(obstacles=[1, 2]), "'obstacles[0]'", "expected (x, y, radius)"),
    (dict(obstacles=[(0.0, 1e308, 1.0)]), "'obstacles[0].center[1]'", "<= 1e+06"),
    (dict(obstacles=[(0.0, 5.0, 10**400)]), "'obstacles[0].radius'", "finite"),
    (dict(obstacles=[(0.0, 5.0, 1.0)] * 1001), "'obstacles'", "at most 1000"),
    (dict(reference={"start": [10**400, 0, 0]}), "'reference.start[0]'", "finite"),
    (dict(reference={"speed": 1e308}), "'reference.speed'", "range [0, 1000] m/s"),
    (dict(cost={"q": [1e308, 1, 1, 1]}), "'cost.q'", "range [1e-06, 1e+06]"),
    (dict(cost={"r": [0.0, 1]}), "'cost.r'", ">= 1e-06"),
    (dict(limits={"accel_max": 1e308}), "'limits.accel_max'", "<= 1000"),
    (dict(safety={"sensing_radius": float("inf")}), "'safety.sensing_radius'", "finite"),
    (dict(imperfections={"noise_std": [NAN, 0, 0]}), "'imperfections.noise_std", "finite"),
    (dict(initial={"kind": "fixed", "poses": [[1e308, 0, 0, 0]] * 8}), "'initial.poses[0]", "<= 1e+06"),
    (dict(name="x" * 201), "'name'", "1 to 200 characters"),
    (dict(terminate_on_collision=1), "'terminate_on_collision'", "true or false"),
    (dict(integrator=["rk4"]), "'integrator'", "must be one of"),
    (dict(reference={"kind": "waypoints", "waypoints": [[0.0, 0.0]] * 10001}), "'reference.waypoints'",
     "at most"),
])
def test_bad_scenario_fields_name_the_field_and_the_range(overrides, field, says):
    with pytest.raises(ScenarioError) as err:
        load_scenario("paper_sim").replace(**overrides)
    msg = str(err.value)
    assert msg.startswith(f"scenario field {field}") and says in msg, msg


def test_caps_on_sizes_and_robot_count():
    cap = formation_env.scenario.MAX_ROBOTS
    with pytest.raises(ScenarioError, match=f"'num_robots'.*{cap}"):
        formation_env.make_scenario(cap + 1)
    with pytest.raises(ScenarioError, match=f"'formation.offsets': at most {cap}"):
        formation_env.scenario.from_dict({"name": "x", "formation": {"offsets": [[0, i] for i in range(cap + 1)],
                                                                     "graph": "star"}})
    with pytest.raises(ScenarioError, match="'num_robots'.*got bool"):
        formation_env.make_scenario(True)


def test_direct_construction_is_checked_too():
    from formation_env import Obstacle
    from formation_env.scenario import InitialCondition
    with pytest.raises(ScenarioError, match="'center'"):
        Obstacle(center=5, radius=1.0)
    with pytest.raises(ScenarioError, match="'radius': must be a number, got str"):
        Obstacle(center=(0.0, 0.0), radius="1")
    with pytest.raises(ScenarioError, match="'speed_range"):
        InitialCondition(speed_range=(NAN, NAN))
    with pytest.raises(ScenarioError, match="'max_tries': must be an integer, got float"):
        InitialCondition(max_tries=1e308)


def test_deep_values_give_a_short_message():
    deep = 1.0
    for _ in range(5000):
        deep = [deep]
    with pytest.raises(ScenarioError) as err:
        load_scenario("paper_sim").replace(dt=deep)
    assert len(str(err.value)) < 300 and "'dt'" in str(err.value)


@pytest.mark.parametrize("content, says", [
    (b"name = 'x'\n\xff\xfe\x00", "not UTF-8"),
    (b"dt = " + b"[" * 5000 + b"]" * 5000, "nested too deeply"),
    (b"x" * (MAX_FILE_BYTES + 1), "larger than 16 MiB"),
    ((SCENARIO_DIR / "paper_sim.toml").read_bytes().replace(b"dt = 0.05", b"dt = 1e-320"), "'dt'"),
    ((SCENARIO_DIR / "paper_sim.toml").read_bytes() + b"\nbogus = 1\n", ".bogus': unknown key"),
    (b"name = 'o'\nobstacles = [1, 2]\n[formation]\noffsets = [[0, 1]]\ngraph = 'star'\n", "'obstacles[0]'"),
])
def test_bad_scenario_files(tmp_path, content, says):
    path = tmp_path / "s.toml"
    path.write_bytes(content)
    with pytest.raises(ScenarioError, match=None) as err:
        load_scenario(path)
    assert says in str(err.value), str(err.value)
    with pytest.raises(ScenarioError, match="not a regular file"):
        (tmp_path / "d.toml").mkdir()
        load_scenario(tmp_path / "d.toml")


def test_load_scenario_refuses_other_types():
    with pytest.raises(ScenarioError, match="built-in name"):
        load_scenario(3)
    with pytest.raises(ScenarioError, match="a scenario must be a table"):
        formation_env.scenario.from_dict([1, 2])


# ---------------------------------------------------------------------------------------------- env inputs
@pytest.fixture(scope="module")
def env():
    return FormationEnv(formation_env.make_scenario(2, imperfections={"noise_std": [0.01, 0.01, 0.01]}))


@pytest.mark.parametrize("bad", [
    [10**400, 0], np.array([1 + 2j, 0]), [1j, 0.0], np.array([True, False]), [True, 0.5], "ab", ["1", "2"],
    np.array(["1", "2"]), [datetime.datetime(2020, 1, 1), 0.0], np.array(["2020-01-01", "2020-01-02"],
                                                                          dtype="datetime64[D]"),
    np.array([1.0, 2.0], dtype=object), [None, 1.0], np.array([np.inf, 0.0]), [NAN, 0.0], 1.0, [[1.0, 2.0]],
    np.array([1e5000, 0.0], dtype=np.longdouble),
])
def test_bad_actions_name_the_agent_and_change_nothing(env, bad):
    env.reset(seed=0)
    state, rng = env.state(), env._rng.bit_generator.state
    with pytest.raises(ValueError, match="agent 'robot_2'"):
        env.step({"robot_1": np.zeros(2), "robot_2": bad})
    np.testing.assert_array_equal(env.state(), state)
    assert env._rng.bit_generator.state == rng


@pytest.mark.parametrize("good", [[1, 2], (0.5, -0.5), np.array([1, 2], dtype=np.int8), np.float32([1, 2]),
                                  np.array([7.0, -9.0])])
def test_real_actions_of_any_numeric_type_are_taken(env, good):
    env.reset(seed=0)
    env.step({"robot_1": np.zeros(2), "robot_2": good})
    assert np.all(np.abs(env.world.actions[1]) <= env.model.u_max)


@pytest.mark.parametrize("seed, exc", [(1.5, TypeError), ("3", TypeError), (np.array(3), TypeError),
                                       (True, TypeError), ([1], TypeError), (-1, ValueError),
                                       (np.int64(-2), ValueError)])
def test_bad_seeds_name_the_seed(env, seed, exc):
    for e in (env, CentralizedFormationEnv(env.scenario)):
        with pytest.raises(exc, match="seed"):
            e.reset(seed=seed)


def test_numpy_integer_seeds_and_options(env):
    a, _ = env.reset(seed=np.int64(5))
    b, _ = env.reset(seed=5, options={})
    assert all(np.array_equal(a[k], b[k]) for k in a)
    adapter = CentralizedFormationEnv(env.scenario)
    np.testing.assert_array_equal(adapter.reset(seed=np.uint32(5))[0], adapter.reset(seed=5)[0])
    for bad in ("x", [1], 3, ()):
        with pytest.raises(TypeError, match="options must be None or a dict"):
            env.reset(seed=0, options=bad)
        with pytest.raises(TypeError, match="options"):
            adapter.reset(seed=0, options=bad)


def test_adapter_refuses_non_real_actions(env):
    adapter = CentralizedFormationEnv(env.scenario)
    adapter.reset(seed=0)
    for bad in (np.zeros(4, dtype=complex), np.zeros(4, dtype=bool), ["a"] * 4, [10**400, 0, 0, 0]):
        with pytest.raises(ValueError, match="action"):
            adapter.step(bad)


# ---------------------------------------------------------------------------------------------- soak script
def test_soak_script_runs(capsys):
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "soak.py"
    spec = importlib.util.spec_from_file_location("soak", path)
    soak = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(soak)
    assert soak.main(["--steps", "1300", "--every", "400"]) == 0
    out = capsys.readouterr().out
    assert "non-finite steps (observation, reward or cost): 0" in out and "PASS" in out


def test_an_unknown_key_with_a_newline_stays_on_one_line():
    """Found by the fuzz suite: the key was printed raw."""
    with pytest.raises(ScenarioError) as err:
        load_scenario("paper_sim").replace(imperfections={"\n": None})
    assert "\n" not in str(err.value) and "'imperfections.'\\n''" in str(err.value)
