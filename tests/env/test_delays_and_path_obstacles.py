"""Issue 11: fixed/uniform message delays, bursts of dropped messages, obstacles placed along the path."""

from __future__ import annotations

import math

import numpy as np
import pytest

import formation_env
from formation_env import ScenarioError, load_scenario, make_scenario


def _ages(scn, steps=120, seed=0):
    env = formation_env.parallel_env(scn)
    obs, _ = env.reset(seed=seed)
    lay = env.model.observation
    out = []
    zero = {a: np.zeros(2) for a in env.possible_agents}
    for _ in range(steps):
        b = lay.unpack(np.stack([obs[a] for a in env.possible_agents]))
        out.append((b.neighbor_age.copy(), b.neighbor_valid.copy(), b.neighbor_pose.copy(), env.world.poses.copy()))
        obs, *_ = env.step(zero)
    return env, out


def test_fixed_delay_is_exactly_d_steps():
    scn = make_scenario(6, duration=10.0, imperfections={"delay": {"kind": "fixed", "steps": 2}})
    assert scn.imperfections.max_delay == 2 and scn.imperfections.active
    env, rec = _ages(scn, 30)
    g = env.model.graph
    for k, (age, valid, nb, _) in enumerate(rec):
        assert np.all(age[valid > 0] == min(k, 2))
        if k >= 2:   # the received pose of every in-neighbour (slots: ascending index) is its pose of 2 steps ago
            true_then = rec[k - 2][3]
            for i in range(env.model.num_robots):
                src = np.sort(g.edge_src[g.edge_dst == i])
                np.testing.assert_array_equal(nb[i, :len(src)], true_then[src])


def test_uniform_delay_spans_zero_to_d_and_delay_max_is_its_shorthand():
    a = make_scenario(4, imperfections={"delay": {"kind": "uniform", "steps": 2}})
    b = make_scenario(4, imperfections={"delay_max": 2})
    assert a.imperfections.delay_model == b.imperfections.delay_model
    _, rec = _ages(a, 60)
    seen = set(np.unique(np.concatenate([r[0][r[1] > 0] for r in rec[5:]])).tolist())
    assert seen == {0.0, 1.0, 2.0}


def test_drop_bursts_last_a_multiple_of_their_length():
    scn = make_scenario(6, duration=20.0, imperfections={"drop_prob": 0.1, "drop_burst": 3})
    _, rec = _ages(scn, 300, seed=3)
    ages = np.array([r[0] for r in rec])               # (K, M, H)
    valid = rec[0][1] > 0
    runs = []
    for i, h in zip(*np.nonzero(valid)):
        a = ages[:, i, h]
        ends = np.flatnonzero((a[:-1] > 0) & (a[1:] == 0))   # a burst ends where the age drops back to 0
        runs += a[ends].astype(int).tolist()
    assert len(runs) > 10 and all(r % 3 == 0 for r in runs)
    # burst length 1 is the old independent-drop model: same draws, same ages
    one = make_scenario(6, duration=5.0, imperfections={"drop_prob": 0.2, "drop_burst": 1})
    assert _ages(one, 50, seed=1)[1][-1][0].max() >= 1


@pytest.mark.parametrize("imp, field", [
    ({"delay": {"kind": "fixed", "steps": 1}, "delay_max": 1}, "imperfections.delay"),
    ({"delay": {"kind": "sometimes", "steps": 1}}, "imperfections.delay.kind"),
    ({"delay": {"kind": "fixed", "steps": 101}}, "imperfections.delay.steps"),
    ({"drop_burst": 0}, "imperfections.drop_burst"),
])
def test_bad_delay_fields_are_named(imp, field):
    with pytest.raises(ScenarioError, match=f"'{field}'"):
        make_scenario(4, imperfections=imp)


def test_path_obstacles_on_a_line_and_an_arc(tmp_path):
    line = make_scenario(4, reference={"kind": "line", "start": (1.0, 2.0, 0.5), "speed": 1.0},
                         path_obstacles=[(10.0, -1.0, 0.3)])
    c = np.array(line.obstacles[0].center)
    expect = np.array([1.0, 2.0]) + 10.0 * np.array([math.cos(0.5), math.sin(0.5)]) \
        - 1.0 * np.array([-math.sin(0.5), math.cos(0.5)])
    np.testing.assert_allclose(c, expect, atol=1e-9)
    rng = np.random.default_rng(0)
    for _ in range(5):
        v, om, s, lat = rng.uniform(0.5, 1.5), rng.uniform(0.05, 0.3), rng.uniform(2, 15), rng.uniform(-2, 2)
        arc = make_scenario(4, reference={"kind": "arc", "start": (0.0, 0.0, 0.0), "speed": v, "yaw_rate": om},
                            path_obstacles=[(s, lat, 0.3)])
        r = v / om
        centre = np.array([0.0, r])                    # the circle a left-turning leader drives around
        p = np.array(arc.obstacles[0].center)
        assert abs(np.hypot(*(p - centre)) - (r - lat)) < 2e-3 * r       # chords of one step at dt = 0.05
        ang = math.atan2(p[0] - centre[0], -(p[1] - centre[1]))
        assert abs((ang - s / r + math.pi) % (2 * math.pi) - math.pi) < 2e-3
    toml = tmp_path / "s.toml"
    toml.write_text('name = "p"\n[formation]\noffsets = [[0.0, 1.0], [0.0, -1.0]]\ngraph = "paper"\n'
                    '[reference]\nkind = "waypoints"\nwaypoints = [[20.0, 5.0]]\n'
                    '[[obstacles]]\nalong = 8.0\nlateral = 0.5\nradius = 0.4\n'
                    '[[obstacles]]\ncenter = [3.0, 9.0]\nradius = 0.2\n')
    scn = load_scenario(toml)
    assert len(scn.obstacles) == 2 and scn.obstacles[1].center == (3.0, 9.0)
    q, _ = scn.reference.plan(scn.dt, 400)
    d = np.hypot(*(q[:, :2] - scn.obstacles[0].center).T).min()
    assert abs(d - 0.5) < 0.05                        # 0.5 m beside the waypoint path


@pytest.mark.parametrize("obst, field", [
    ({"along": -1.0, "radius": 0.3}, "obstacles[0].along"),
    ({"along": 3.0, "lateral": float("nan"), "radius": 0.3}, "obstacles[0].lateral"),
    ({"along": 3.0}, "obstacles[0].radius"),
    ({"along": 3.0, "radius": 0.3, "centre": [0, 0]}, "obstacles[0].centre"),
])
def test_bad_path_obstacles_are_named(obst, field):
    with pytest.raises(ScenarioError, match=field.replace("[", r"\[").replace("]", r"\]")):
        make_scenario(4, obstacles=[obst])
