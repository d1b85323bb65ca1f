"""The ``clutter`` family (issue 26): seeded layouts of walls, gates, pockets and fields, all solvable."""

from __future__ import annotations

import math

import numpy as np
import pytest

import formation_env
from formation_env import clutter, families
from formation_env.families import _lanes

# the wall6 reproducer, in its path frame (reference from (-8, 1) heading +x)
WALL6 = [(15.82, 0.7, 0.6), (17.59, 1.21, 0.25), (15.87, 1.04, 0.35), (21.55, 0.9, 0.35), (15.61, -0.82, 0.5)]
WALL6_PATH = [(x + 8.0, y - 1.0, r) for x, y, r in WALL6]


@pytest.fixture(scope="module")
def draws():
    return [families.generate("clutter", s) for s in range(100)]


def test_clutter_is_a_family_of_the_sweep():
    assert "clutter" in families.FAMILIES
    from baselines.cli import build_parser
    args = build_parser().parse_args(["sweep", "--family", "clutter", "--seeds", "0-99", "--out", "x"])
    assert args.family == "clutter"


def test_same_seed_same_layout_and_seeds_differ():
    a, b = families.generate("clutter", 7), families.generate("clutter", 7)
    assert a.scenario == b.scenario and a.params == b.params
    assert families.generate("clutter", 8).scenario.obstacles != a.scenario.obstacles


def test_every_kind_and_team_size_range_appears(draws):
    kinds = {k for d in draws for k in d.params["layout"].split("+")}
    assert kinds == set(clutter.KINDS)
    robots = [d.params["robots"] for d in draws]
    assert min(robots) >= 2 and max(robots) <= 32 and min(robots) <= 4 and max(robots) >= 28
    assert any(d.params["delay_kind"] != "none" for d in draws)
    assert any(d.params["drop_prob"] > 0 for d in draws) and any(d.params["noise"] for d in draws)
    assert any(d.params["delay_kind"] == "none" for d in draws)


def test_every_layout_is_solvable_and_every_gate_is_single_file(draws):
    for d in draws:
        scn, p = d.scenario, d.params
        obst = [(o.center[0], o.center[1], o.radius) for o in scn.obstacles]
        lanes = _lanes(p["robots"], p["columns"], 2.0)
        assert clutter.solvable(obst, lanes), p
        if "gate" in p["layout"]:
            assert clutter.ONE_ROBOT_GAP_M + 2 * clutter.PAD_M <= p["gate_width_m"] < clutter.TWO_ROBOT_GAP_M


def test_gate_is_the_only_way_and_walls_block():
    rng = np.random.default_rng(3)
    lanes = _lanes(8, 2, 2.0)
    for _ in range(10):
        lay = clutter.build(rng, ["gate"], 12.0, lanes)
        (x, g, width), = lay.gates
        # the two discs beside the gate are exactly ``width`` apart; every other neighbour gap is impassable
        ob = sorted(lay.obstacles, key=lambda o: o[1])
        gaps = [clutter.gap_clearance(a, b) for a, b in zip(ob, ob[1:])]
        assert max(gaps) == pytest.approx(width)
        assert sorted(gaps)[-2] < clutter.ONE_ROBOT_GAP_M
        # close the gate with one more disc: no corridor is left within the checked corridor
        assert clutter.solvable(lay.obstacles, lanes)
        assert not clutter.solvable(lay.obstacles + [(x, g, width / 2)], lanes)
    for kind in ("wall", "pocket"):
        lay = clutter.build(rng, [kind], 12.0, lanes)
        # consecutive discs of the chain (built in order; a wall's stragglers, >= 1.5 m behind it, excepted)
        chain = lay.obstacles if kind == "pocket" else [o for o in lay.obstacles if abs(o[0] - 12.0) <= 0.16]
        assert len(chain) >= 3
        assert all(clutter.gap_clearance(a, b) < clutter.ONE_ROBOT_GAP_M for a, b in zip(chain, chain[1:]))


def test_the_wall6_reproducer_is_a_wall_of_the_family():
    lanes = _lanes(6, 2, 2.0)
    a, b = WALL6_PATH[4], WALL6_PATH[0]               # the gap robot 2 stalls in: 0.43 m, under the 0.5 m needed
    assert clutter.gap_clearance(a, b) == pytest.approx(0.434, abs=1e-3)
    assert clutter.gap_clearance(a, b) < clutter.ONE_ROBOT_GAP_M
    assert clutter.solvable(WALL6_PATH, lanes)       # around the wall's ends
    # inside the ranges of the wall kind: radii 0.25-0.6 m, a wall 1.6-4.4 m long, stragglers 1.5-6 m behind
    assert all(0.25 <= r <= 0.6 for *_, r in WALL6_PATH)
    wall = [WALL6_PATH[i] for i in (0, 2, 4)]
    span = max(y + r for _, y, r in wall) - min(y - r for _, y, r in wall)
    assert 1.6 <= span <= 4.4 + 2 * 0.6
    assert all(1.5 <= x - 23.7 <= 6.0 for x, *_ in (WALL6_PATH[1], WALL6_PATH[3]))


def test_starts_are_clear_and_episodes_long_enough(draws):
    for d in draws:
        scn, p = d.scenario, d.params
        env = formation_env.FormationEnv(scn)
        env.reset_arrays(seed=d.params["seed"])
        q = env.world.poses
        cons = env.model.constraints
        dist = np.hypot(*(q[:, None, :2] - cons.obstacle_centers[None]).transpose(2, 0, 1))
        assert (dist > cons.obstacle_constraint_radii[None] + 1.0).all(), p
        # the last row passes the last obstacle by 6 m before the settling time starts
        last = max(o.center[0] + o.radius for o in scn.obstacles)
        rear = min(x for x, _ in scn.formation.offsets)
        assert p["v_ref"] * (scn.duration - families.SETTLE_S) + rear >= last + 6.0 - 0.05     # (v_ref is rounded)
        assert scn.duration <= 200.0


def test_solvable_sees_a_closed_wall():
    lanes = _lanes(4, 2, 2.0)
    closed = [(12.0, y, 0.3) for y in np.arange(-8.0, 8.01, 0.6)]         # discs touching: no way through
    assert not clutter.solvable(closed, lanes)
    opened = [o for o in closed if not math.isclose(o[1], 0.4, abs_tol=0.61)]
    assert clutter.solvable(opened, lanes)


def test_a_gate_is_met_in_single_file_formed_in_two_steps(draws):
    # each robot first moves along the path in its own column (the stagger), then the columns close sideways onto
    # the gate's line, so that no two slots come nearer than the file's spacing on the way; the first gate is far
    # enough out for both steps to finish before the file's front robot is GATE_LEAD_M from it
    checked = first = 0
    for d in draws:
        if "gate" not in d.params["layout"] or not d.params["shape_changes"]:
            continue
        scn = d.scenario
        base = np.asarray(scn.formation.offsets, float)
        stagger, file, back = scn.formation.transform[:3]
        assert stagger.offsets is not None and file.shape == "single_file" and back.offsets == stagger.offsets
        st = np.asarray(stagger.offsets)
        target = file.target_offsets(base)
        assert np.allclose(st[:, 1], base[:, 1]) and np.allclose(st[:, 0], target[:, 0])
        assert file.start_s == pytest.approx(stagger.to_s) and file.blend == stagger.out_blend
        assert back.start_s == pytest.approx(file.to_s) and back.blend == file.out_blend
        assert stagger.start_s >= -stagger.blend - 1e-9          # fully in force only after the start
        model = formation_env.FormationEnv(scn).model
        k = np.flatnonzero((model.arc_length >= stagger.to_s) & (model.arc_length <= file.from_s))
        d_k = model.offsets_table(k)                                        # (n, M, 2) the sideways step
        gaps = np.linalg.norm(d_k[:, :, None] - d_k[:, None], axis=-1) + 1e9 * np.eye(len(base))
        assert gaps.min() >= families.GATE_SPACING_M - 1e-9
        if d.params["layout"].startswith("gate"):      # its discs stand in a line across the path, the first met
            gate_x = min(o.center[0] for o in scn.obstacles)
            assert gate_x >= families.gate_room(base, file.lateral) - 1e-6
            assert file.from_s == pytest.approx(gate_x - target[:, 0].max() - families.GATE_LEAD_M)
            assert stagger.from_s == pytest.approx(stagger.to_s - families.STAGGER_HOLD_M)
            first += 1
        checked += 1
    assert checked >= 20 and first >= 10
