"""Scenarios: the built-in presets match spec §2, the generator builds valid formations of any size, and
every malformed input raises a :class:`ScenarioError` whose message names the offending field."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest

import formation_env
from formation_env import (FormationEnv, FormationModel, Obstacle, Reference, Scenario, ScenarioError,
                           builtin_scenarios, load_scenario, make_scenario)
from formation_env.scenario import from_dict, to_dict

PAPER_SIM_TOML = (Path(formation_env.__file__).parent / "scenarios" / "paper_sim.toml").read_text()


def _reachable_from_leader(adjacency: np.ndarray, pinning: np.ndarray) -> bool:
    """Independent BFS over edges j -> i (c_ij = 1) from the pinned robots."""
    m = len(pinning)
    seen = set(np.flatnonzero(pinning).tolist())
    todo = list(seen)
    while todo:
        j = todo.pop()
        for i in np.flatnonzero(adjacency[:, j]).tolist():
            if i not in seen:
                seen.add(i)
                todo.append(i)
    return len(seen) == m


# ---------------------------------------------------------------------------------------------- presets

def test_builtins_listed():
    assert {"paper_sim", "paper_real"} <= set(builtin_scenarios())


def test_paper_sim_matches_spec_2_1():
    scn = load_scenario("paper_sim")
    assert scn.name == "paper_sim"
    assert scn.num_robots == 8
    assert scn.dt == 0.05 and scn.horizon == 20
    assert scn.duration == 60.0 and scn.num_steps == 1200
    assert scn.integrator == "euler"
    assert [(o.center, o.radius) for o in scn.obstacles] == [((0.0, 2.0), 0.25), ((25.0, 0.0), 0.25)]
    assert scn.reference.kind == "line" and scn.reference.start == (-8.0, 1.0, 0.0) and scn.reference.speed == 1.0
    assert scn.formation.offsets == ((0, 1), (0, -1), (-1, 1), (-1, -1), (-2, 1), (-2, -1), (-3, 1), (-3, -1))
    assert scn.cost.q == (1.0, 1.0, 1.0, 1.0) and scn.cost.r == (1.0, 1.0)
    assert scn.safety.robot_radius == 0.2
    assert not scn.imperfections.active

    g = FormationModel.from_scenario(scn).graph
    # Spec §2.1 table, 1-based: N_i (self + in-neighbours) and N̄_i (self + agents listening to i).
    n_i = {1: {1, 2}, 2: {2, 1}, 3: {3, 1, 4}, 4: {4, 2, 3}, 5: {5, 3, 6}, 6: {6, 4, 5}, 7: {7, 5, 8}, 8: {8, 6, 7}}
    nbar_i = {1: {1, 2, 3}, 2: {2, 1, 4}, 3: {3, 4, 5}, 4: {4, 3, 6}, 5: {5, 6, 7}, 6: {6, 5, 8}, 7: {7, 8},
              8: {8, 7}}
    for i in range(8):
        nb = g.neighborhood(i)
        assert nb[0] == i and list(nb[1:]) == sorted(nb[1:])        # self first, then ascending
        assert {j + 1 for j in nb} == n_i[i + 1]
        us = g.users(i)
        assert us[0] == i
        assert {j + 1 for j in us} == nbar_i[i + 1]
    np.testing.assert_array_equal(g.pinning, [1, 1, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(g.eta, 2.0)
    np.testing.assert_array_equal(g.num_users, [3, 3, 3, 3, 3, 3, 2, 2])
    np.testing.assert_array_equal([4 * len(g.neighborhood(i)) for i in range(8)], [8, 8, 12, 12, 12, 12, 12, 12])
    assert g.num_edges == 14 and g.max_in_degree == 2


def test_paper_sim_initial_condition_numbers():
    """Spec §2.1: the disordered start has RMS slot error 2.375 m and min pairwise distance 1.49 m."""
    scn = load_scenario("paper_sim")
    assert scn.initial.kind == "fixed"
    q = np.array(scn.initial.poses)
    assert q.shape == (8, 4)
    model = FormationModel.from_scenario(scn)
    np.testing.assert_allclose(model.reference(0), [-8.0, 1.0, 0.0, 1.0])
    delta = model.slot_errors(q, model.reference(0))
    assert math.sqrt(np.mean(np.sum(delta ** 2, axis=1))) == pytest.approx(2.375, abs=1e-3)
    d = np.hypot(*(q[:, None, :2] - q[None, :, :2]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert d.min() == pytest.approx(1.49, abs=5e-3)
    assert np.all(q[:, 3] < 1.0)
    # each robot lags its slot by 1.0-3.1 m
    assert np.all((-delta[:, 0] >= 1.0 - 1e-9) & (-delta[:, 0] <= 3.1 + 1e-9))


def test_paper_real_matches_spec_2_2():
    scn = load_scenario("paper_real")
    assert scn.num_robots == 2
    assert scn.dt == 0.1 and scn.duration == 20.0 and scn.num_steps == 200
    assert scn.integrator == "rk4"
    assert scn.formation.offsets == ((0, 0), (0, -1))
    assert scn.formation.adjacency == ((0, 1), (1, 0)) and scn.formation.pinning == (1, 1)
    assert [(o.center, o.radius) for o in scn.obstacles] == [((6.0, 0.0), 0.25)]
    assert scn.reference.start == (0.0, 0.0, 0.0) and scn.reference.speed == 1.0
    imp = scn.imperfections
    assert imp.active and imp.delay_max == 2 and imp.noise_std == (0.02, 0.01, 0.02)
    g = FormationModel.from_scenario(scn).graph
    np.testing.assert_array_equal(g.eta, [2.0, 2.0])
    np.testing.assert_array_equal(g.num_users, [2, 2])
    sigma = FormationModel.from_scenario(scn).turn_preference
    np.testing.assert_array_equal(sigma, [1.0, -1.0])       # robot 1 turns left, away from robot 2


def test_load_scenario_accepts_a_scenario_and_a_path(tmp_path):
    scn = load_scenario("paper_sim")
    assert load_scenario(scn) is scn
    p = tmp_path / "mine.toml"
    p.write_text(PAPER_SIM_TOML.replace('name = "paper_sim"\n', ""))
    loaded = load_scenario(p)
    assert loaded.name == "mine"                    # defaults to the file stem
    assert loaded.replace(name="paper_sim") == scn
    assert load_scenario(str(p)).formation == scn.formation


def test_dict_round_trip_and_frozen():
    scn = load_scenario("paper_real")
    assert from_dict(to_dict(scn)) == scn
    with pytest.raises(dataclasses.FrozenInstanceError):
        scn.dt = 0.2  # type: ignore[misc]


# ---------------------------------------------------------------------------------------------- generator

@pytest.mark.parametrize("m", [1, 2, 5, 16])
@pytest.mark.parametrize("kind", ["paper", "chain", "star"])
def test_make_scenario_sizes_and_graphs(m, kind):
    scn = make_scenario(m, graph=kind)
    assert scn.num_robots == m
    assert len(scn.formation.offsets) == m and len(set(scn.formation.offsets)) == m
    assert scn.formation.adjacency is None and scn.formation.edges is not None   # generated as an edge list
    adj = FormationModel.from_scenario(scn).graph.adjacency
    pin = np.array(scn.formation.pinning)
    assert adj.shape == (m, m) and np.all(np.diag(adj) == 0)
    assert _reachable_from_leader(adj, pin)
    g = FormationModel.from_scenario(scn).graph
    assert np.linalg.matrix_rank(g.laplacian + np.diag(g.pinning)) == m
    assert np.all(g.eta >= 1)
    for i in range(m):
        row, col = divmod(i, 2)
        ahead = i - 2 if row > 0 else None
        partner = i + 1 if col == 0 else i - 1
        expected_in = set()
        if kind != "star" and ahead is not None:
            expected_in.add(ahead)
        if kind == "paper" and partner < m:
            expected_in.add(partner)
        assert set(g.in_neighbors(i)) == expected_in, (kind, i)
        assert pin[i] == (1 if kind == "star" or row == 0 else 0)
        # offsets: two files 2 m apart around the leader, rows 1 m apart
        assert scn.formation.offsets[i] == (-1.0 * row, 1.0 if col == 0 else -1.0)


def test_make_scenario_8_equals_paper_sim_geometry():
    gen = make_scenario(8, obstacles=[(0.0, 2.0, 0.25), (25.0, 0.0, 0.25)])
    sim = load_scenario("paper_sim")
    assert gen.formation == sim.formation
    assert gen.obstacles == sim.obstacles
    assert gen.dt == sim.dt and gen.horizon == sim.horizon
    assert gen.initial.kind == "random"


def test_make_scenario_overrides_and_parts():
    scn = make_scenario(4, name="s", dt=0.1, duration=5.0, reference=Reference(kind="arc", yaw_rate=0.1),
                        initial={"lag": -2.0}, imperfections={"delay_max": 1}, columns=1)
    assert scn.name == "s" and scn.dt == 0.1 and scn.num_steps == 50
    assert scn.reference.kind == "arc" and scn.initial.lag == -2.0 and scn.imperfections.delay_max == 1
    assert [o[1] for o in scn.formation.offsets] == [0.0] * 4      # one file on the path


@pytest.mark.parametrize("kwargs,field", [
    (dict(num_robots=0), "num_robots"),
    (dict(num_robots=2.5), "num_robots"),
    (dict(num_robots=3, graph="ring"), "graph"),
    (dict(num_robots=3, columns=0), "columns"),
    (dict(num_robots=3, lateral_spacing=-1.0), "lateral_spacing"),
    (dict(num_robots=3, dt=0.0), "dt"),
    (dict(num_robots=3, obstacles=[(0.0, 0.0, -1.0)]), "obstacles[0].radius"),
    (dict(num_robots=3, bogus=1), "bogus"),
])
def test_make_scenario_bad_arguments(kwargs, field):
    with pytest.raises(ScenarioError, match=re.escape(field)):
        make_scenario(**kwargs)


# ---------------------------------------------------------------------------------------------- malformed TOML

def _write(tmp_path, text, name="bad.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


DISCONNECTED = ('adjacency = [[0,1,0,0,0,0,0,0],[1,0,0,0,0,0,0,0],[0,0,0,1,0,0,0,0],[0,0,1,0,0,0,0,0],'
                '[0,0,0,0,0,1,0,0],[0,0,0,0,1,0,0,0],[0,0,0,0,0,0,0,1],[0,0,0,0,0,0,1,0]]\n'
                'pinning = [1,1,0,0,0,0,0,0]')

MALFORMED = {
    # top-level key: put it before the first table so TOML does not file it under a table
    "unknown top-level key": (lambda s: "speed_of_light = 3e8\n" + s, "'speed_of_light'"),
    "unknown nested key": (lambda s: s.replace("speed = 1.0", "sped = 1.0"), "'reference.sped'"),
    "wrong type": (lambda s: s.replace("dt = 0.05", 'dt = "x"'), "'dt'"),
    "wrong type nested": (lambda s: s.replace("accel_max = 3.0", "accel_max = [3.0]"), "'limits.accel_max'"),
    "negative radius": (lambda s: s.replace("radius = 0.25", "radius = -0.25", 1), "'obstacles[0].radius'"),
    "second obstacle": (lambda s: s.replace("center = [25.0, 0.0]", "center = [25.0]"), "'obstacles[1].center'"),
    "disconnected graph": (lambda s: s.replace('graph = "paper"', DISCONNECTED), "'formation.adjacency'"),
    "unknown graph kind": (lambda s: s.replace('graph = "paper"', 'graph = "ring"'), "'formation.graph'"),
    "starts inside obstacle": (lambda s: s.replace("[-9.5, 2.6, 0.3, 0.5]", "[0.1, 2.0, 0.3, 0.5]"),
                               "'initial.poses[0]'"),
    "robots overlap at start": (lambda s: s.replace("[-9.5, 2.6, 0.3, 0.5]", "[-10.2, -0.3, 0.3, 0.5]"),
                                "'initial.poses[0]'"),
    "too few poses": (lambda s: s.replace("  [-14.1, -0.2, -0.3, 0.7],\n", ""), "'initial.poses'"),
    "pose of 3 values": (lambda s: s.replace("[-9.5, 2.6, 0.3, 0.5]", "[-9.5, 2.6, 0.3]"), "'initial.poses[0]'"),
    "offsets vs adjacency": (lambda s: s.replace('graph = "paper"', DISCONNECTED).replace(", [-3, -1]]", "]"),
                             "'formation.adjacency'"),
    "duplicate slots": (lambda s: s.replace("[[0, 1], [0, -1]", "[[0, 1], [0, 1]"), "'formation.offsets'"),
    "drop_prob > 1": (lambda s: s + "\n[imperfections]\ndrop_prob = 1.5\n", "'imperfections.drop_prob'"),
    "activation <= constraint": (lambda s: s.replace("robot_activation_radius = 0.9", "robot_activation_radius = 0.5"),
                                 "'safety.robot_activation_radius'"),
    "bad integrator": (lambda s: s.replace('integrator = "euler"', 'integrator = "midpoint"'), "'integrator'"),
    "fractional horizon": (lambda s: s.replace("horizon = 20", "horizon = 2.5"), "'horizon'"),
    "bad reference kind": (lambda s: s.replace('kind = "line"', 'kind = "spiral"'), "'reference.kind'"),
    "nan dt": (lambda s: s.replace("dt = 0.05", "dt = nan"), "'dt'"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_toml_names_the_field(tmp_path, case):
    edit, field = MALFORMED[case]
    text = edit(PAPER_SIM_TOML)
    assert text != PAPER_SIM_TOML, "the edit did not apply"
    with pytest.raises(ScenarioError) as err:
        load_scenario(_write(tmp_path, text))
    assert f"scenario field {field}" in str(err.value), str(err.value)


def test_invalid_toml_syntax(tmp_path):
    p = _write(tmp_path, PAPER_SIM_TOML + "\n[[[ broken\n")
    with pytest.raises(ScenarioError, match="not valid TOML") as err:
        load_scenario(p)
    assert str(p) in str(err.value)


def test_unknown_name_and_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="unknown scenario 'paper_simm'") as err:
        load_scenario("paper_simm")
    assert "paper_sim" in str(err.value)            # lists the built-ins
    missing = tmp_path / "nowhere.toml"
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(missing)


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)


def test_parts_validate_directly():
    with pytest.raises(ScenarioError, match="radius"):
        Obstacle(center=(0.0, 0.0), radius=0.0)
    with pytest.raises(ScenarioError, match="waypoints"):
        Reference(kind="waypoints")
    with pytest.raises(ScenarioError, match="speed"):
        Reference(speed=-1.0)


# ---------------------------------------------------------------------------------------------- replace

def test_replace_validates_and_copies():
    scn = load_scenario("paper_sim")
    short = scn.replace(duration=1.0, imperfections={"delay_max": 2})
    assert short.num_steps == 20 and short.imperfections.delay_max == 2
    assert short.imperfections.drop_prob == 0.0         # nested dicts merge into the current values
    assert scn.duration == 60.0 and not scn.imperfections.active
    assert scn.replace(obstacles=[(1.0, 5.0, 0.3)]).obstacles == (Obstacle((1.0, 5.0), 0.3),)
    cases = [
        (dict(dt="x"), "'dt'"),
        (dict(imperfections={"drop_prob": 1.5}), "'imperfections.drop_prob'"),
        (dict(safety={"robot_activation_radius": 0.4}), "'safety.robot_activation_radius'"),
        (dict(reference={"sped": 1.0}), "'reference.sped'"),
        (dict(nonsense=1), "'nonsense'"),
        (dict(obstacles=[(-9.5, 2.6, 0.3)]), "'initial.poses[0]'"),       # robot_1 would start inside it
        (dict(horizon=0), "'horizon'"),
    ]
    for kw, field in cases:
        with pytest.raises(ScenarioError) as err:
            scn.replace(**kw)
        assert f"scenario field {field}" in str(err.value), (kw, str(err.value))


# ---------------------------------------------------------------------------------------------- random start

RANDOM = dict(obstacles=[(-10.0, 4.0, 0.25), (-12.0, -2.2, 0.25)])   # their 2 m zones cut into the start region


def _start(scn: Scenario, seed: int) -> np.ndarray:
    env = FormationEnv(scn)
    env.reset(seed=seed)
    return env.world.poses


def test_random_start_seeded():
    scn = make_scenario(8, **RANDOM)
    a, b, c = _start(scn, 3), _start(scn, 3), _start(scn, 4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    env = FormationEnv(scn)
    env.reset(seed=3)
    env.reset()                                   # no seed: continues the stream, differs from a fresh seed-3 draw
    assert not np.allclose(env.world.poses, a)


def test_random_start_respects_rejection_rules_and_ranges():
    scn = make_scenario(8, **RANDOM)
    ic = scn.initial
    model = FormationModel.from_scenario(scn)
    q_r = model.reference(0)
    obst = np.array([o.center for o in scn.obstacles])
    for seed in range(10):
        q = _start(scn, seed)
        d = np.hypot(*(q[:, None, :2] - q[None, :, :2]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        assert d.min() >= ic.min_robot_distance == 1.0
        assert np.hypot(*(q[:, None, :2] - obst[None]).transpose(2, 0, 1)).min() >= ic.min_obstacle_distance == 2.0
        # Leader heading is 0, so the slot error is the leader-frame displacement of spec §2.1.
        delta = model.slot_errors(q, q_r)
        assert np.all((delta[:, 0] >= ic.lag - ic.lag_spread) & (delta[:, 0] <= ic.lag + ic.lag_spread))
        assert np.all(np.abs(delta[:, 1]) <= ic.lateral_spread)
        assert np.all(np.abs(q[:, 2]) <= ic.heading_spread)
        assert np.all((q[:, 3] >= ic.speed_range[0]) & (q[:, 3] <= ic.speed_range[1]))


def test_impossible_rejection_setting_raises():
    scn = make_scenario(8, initial={"min_robot_distance": 10.0, "max_tries": 50})
    env = FormationEnv(scn)
    with pytest.raises(ScenarioError, match=r"'initial'.*robot_2.*min_robot_distance") as err:
        env.reset(seed=0)
    assert "50 draws" in str(err.value)
    with pytest.raises(ScenarioError, match="'initial.max_tries'"):
        make_scenario(3, initial={"max_tries": 0})
    with pytest.raises(ScenarioError, match="'initial.speed_range'"):
        make_scenario(3, initial={"speed_range": [1.0, 0.0]})
