"""Routes round obstacle clusters (sldmpc_agents/route.py): which gaps are passable, the route past a blocked
wall's end, no route through a passable gap, a committed side that never flips, and the issue 26 reproducer."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import formation_env
from formation_env.runner import run_episode
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig
from sldmpc_agents.kernels.route import sensed_clusters
from sldmpc_agents.route import RoutePlanner

ROBOT = 0.20 + 0.05          # robot radius + obstacle margin: constraint radius = obstacle radius + this


def _clusters(obstacles, pos=(0.0, 0.0), sense=5.0, gap=0.1):
    oc = np.array([o[:2] for o in obstacles], float)
    r_c = np.array([o[2] + ROBOT for o in obstacles], float)
    sig = np.full(1, -1, dtype=np.int64)
    label = np.full((1, len(oc)), -1, dtype=np.int64)
    n = sensed_clusters(np.array([pos], float), oc, r_c, sense, gap, sig, label)
    return label[0], n, (oc, r_c, sig, label)


def test_discs_whose_gap_is_below_a_robot_plus_both_margins_form_one_cluster():
    # the issue's wall: discs 0.43 m apart (a robot needs 0.4 m + 2 x 0.05 m + route_gap) close the gap
    label, n, _ = _clusters([(2.0, 0.7, 0.6), (1.79, -0.82, 0.5)])
    assert n == 1 and label[0] == label[1] == 0
    # 1.0 m apart: passable, two clusters
    label, _, _ = _clusters([(2.0, 0.8, 0.3), (2.0, -0.8, 0.3)])
    assert label.tolist() == [0, 1]
    # exactly at the threshold: 2 r_c + gap apart is passable, a millimetre less is not
    r_c = 0.3 + ROBOT
    assert _clusters([(2.0, 0.0, 0.3), (2.0, 2 * r_c + 0.1 + 1e-3, 0.3)])[0].tolist() == [0, 1]
    assert _clusters([(2.0, 0.0, 0.3), (2.0, 2 * r_c + 0.1 - 1e-3, 0.3)])[0].tolist() == [0, 0]


def test_clusters_are_unions_over_chains_and_only_of_sensed_discs():
    # a chain 0-1-2 closed pairwise (0 and 2 are far apart) is one cluster; disc 3 is out of range
    label, _, _ = _clusters([(2.0, 0.0, 0.3), (2.0, 1.0, 0.3), (2.0, 2.0, 0.3), (40.0, 0.0, 0.3)])
    assert label.tolist() == [0, 0, 0, -1]


def test_clusters_are_recomputed_only_when_the_sensed_set_changes():
    obstacles = [(2.0, 0.0, 0.3), (2.0, 1.0, 0.3), (9.0, 0.0, 0.3)]
    _, n, (oc, r_c, sig, label) = _clusters(obstacles)
    assert n == 1
    assert sensed_clusters(np.array([[0.5, 0.0]]), oc, r_c, 5.0, 0.1, sig, label) == 0     # same set
    assert sensed_clusters(np.array([[4.0, 0.0]]), oc, r_c, 5.0, 0.1, sig, label) == 1     # disc 2 sensed
    assert label[0].tolist() == [0, 0, 2]


def _planner(obstacles, num_robots=1):
    scn = formation_env.make_scenario(num_robots=num_robots, columns=1, obstacles=obstacles)
    model = formation_env.parallel_env(scn).model
    return RoutePlanner(model, SLDMPCConfig().resolved("online")), model


def _inflated_gap(point, model, clearance):
    cons = model.constraints
    return np.hypot(*(cons.obstacle_centers - point).T) - cons.obstacle_constraint_radii - clearance


WALL = [(6.0, -1.0, 0.4), (6.0, 0.0, 0.4), (6.0, 1.0, 0.4)]


def test_a_blocked_wall_is_routed_round_its_nearer_end_and_a_robot_stalled_there_is_sent_to_its_corner():
    rp, model = _planner(WALL)
    clr = rp.cfg.route_clearance
    top = 1.0 + 0.4 + ROBOT + clr                         # the hull's top edge, inflated
    pose = np.array([[3.0, 0.3, 0.0, 0.7]])
    slot = np.array([[4.0, 0.3]])
    out = rp.shifts(pose, slot, np.zeros(1), None)
    assert out is not None and rp.active[0] and rp.stats["routes"] == 1
    assert rp.side[0] == 1.0                              # the robot's lane is above the wall's middle
    # the lane is shifted towards the hull's top edge, ramped in before the wall (the lane preview's ramp)
    assert rp.phase[0] == 0 and 0.0 < out[0, 0, 1] < top - 0.3
    assert out[0, 0, 0] == 0.0
    # a robot that stands on its route anyway (its slot past the wall, the policy held at the barrier) is sent
    # to the hull's corner in front of the wall first: its slot is drawn back to that point
    pose = np.array([[4.4, 0.3, 0.0, 0.0]])
    slot = np.array([[8.0, 0.3]])
    for _ in range(rp._stall_steps):
        out = rp.shifts(pose, slot, np.zeros(1), None)
    assert rp.stats["route_stalls"] == 1 and rp.phase[0] == 1 and rp.side[0] == 1.0
    target = slot[0] + out[0, 0]
    assert target == pytest.approx([6.0 - (0.4 + ROBOT + clr) - clr, top])
    assert (_inflated_gap(target, model, 0.0) > 0).all()
    # beside the corner the robot follows the lane shifted to the hull's edge, held while beside the wall
    pose = np.array([[5.0, top, 0.0, 0.7]])
    slot = np.array([[6.0, 0.3]])
    out = rp.shifts(pose, slot, np.zeros(1), None)
    assert rp.phase[0] == 0 and rp.side[0] == 1.0
    lane = slot[0, 1] + out[0, 0, 1]
    assert lane == pytest.approx(top)
    assert out[0, 0, 0] == pytest.approx(0.0)
    # past the wall the route is dropped
    pose = np.array([[8.0, 0.3, 0.0, 0.7]])
    assert rp.shifts(pose, np.array([[9.0, 0.3]]), np.zeros(1), None) is None
    assert rp.commit[0] == -1


def test_the_routed_lane_is_extended_past_a_cluster_beside_the_wall():
    # a disc just above and behind the wall's end (not in the wall's cluster, but beside the shifted lane and
    # leaving no passable gap in the lateral hull): the lane goes above both, or below the wall if that is shorter
    rp, _ = _planner(WALL + [(7.3, 2.0, 0.3)])
    pose = np.array([[2.5, 0.3, 0.0, 0.7]])                          # (all four discs sensed)
    out = rp.shifts(pose, np.array([[6.0, 0.3]]), np.zeros(1), None)  # (its slot beside the wall: the full shift)
    assert out is not None
    target_y = 0.3 + out[0, 0, 1]
    below = -(1.0 + 0.4 + ROBOT + rp.cfg.route_clearance)
    assert rp.side[0] == -1.0 and target_y == pytest.approx(below)


def test_no_route_is_committed_round_an_end_the_robot_does_not_see():
    # from 5 m away the wall's ends lie at the edge of the sensing range (the wall may go on beyond them): no
    # route is committed yet; from 2.5 m, with both ends in view, the robot commits to the nearer end
    wall = [(6.0, y, 0.4) for y in (1.0, 0.0, -1.0, -2.0, -3.0)]
    rp, _ = _planner(wall)
    slot = np.array([[4.0, -0.5]])
    assert rp.shifts(np.array([[1.0, -0.5, 0.0, 0.7]]), slot, np.zeros(1), None) is None
    assert rp.commit[0] == -1
    assert rp.shifts(np.array([[3.5, -0.5, 0.0, 0.7]]), slot, np.zeros(1), None) is not None
    assert rp.side[0] == 1.0                              # the upper end is the nearer one (1.0 against 3.0)


def test_a_lane_beside_a_passable_gate_is_routed_through_the_gate_not_round_the_wall():
    # two halves of a wall with a 0.7 m gap between their constraint circles; the lane clips the upper half
    rp, model = _planner([(6.0, 1.0, 0.4), (6.0, 2.0, 0.4), (6.0, -1.0, 0.4), (6.0, -2.0, 0.4)])
    pose = np.array([[5.0, 0.9, 0.0, 0.7]])
    slot = np.array([[5.5, 0.9]])
    out = rp.shifts(pose, slot, np.zeros(1), None)
    assert out is not None and rp.side[0] == -1.0
    lane = slot[0, 1] + out[0, 0, 1]
    assert lane == pytest.approx(1.0 - (0.4 + ROBOT) - rp.cfg.route_clearance)     # 0.3 m inside the gate
    assert (_inflated_gap(np.array([6.0, lane]), model, rp.cfg.route_clearance - 1e-9) > 0).all()


def test_a_single_file_gate_takes_only_the_lane_already_in_it():
    # a gate 0.3 m wide between constraint circles (narrower than twice the clearance): the lane 0.1 m off its
    # centre line goes through its centre; a lane 1 m off it is not drawn into it (the route goes round a wall end)
    wall = [(6.0, 0.8, 0.4), (6.0, 1.8, 0.4), (6.0, -0.8, 0.4), (6.0, -1.8, 0.4)]
    r_c = 0.4 + ROBOT
    half = 0.8 - r_c                                       # the gate: |y| < 0.15 between constraint circles
    rp, _ = _planner(wall)
    out = rp.shifts(np.array([[5.0, 0.1, 0.0, 0.7]]), np.array([[5.5, 0.1]]), np.zeros(1), None)
    assert out is not None and half < 0.3
    assert 0.1 + out[0, 0, 1] == pytest.approx(0.0)
    rp, _ = _planner(wall)
    out = rp.shifts(np.array([[5.0, 1.1, 0.0, 0.7]]), np.array([[5.5, 1.1]]), np.zeros(1), None)
    lane = 1.1 + out[0, 0, 1]
    assert abs(lane) > 1.8 + r_c                           # past an end of the wall, not in the gate


def test_a_passable_gap_and_a_lone_obstacle_get_no_route():
    rp, _ = _planner([(6.0, 1.0, 0.3), (6.0, -1.0, 0.3)])           # a 1.4 m gap on the lane
    pose = np.array([[1.5, 0.0, 0.0, 0.7]])
    assert rp.shifts(pose, np.array([[3.0, 0.0]]), np.zeros(1), None) is None
    rp, _ = _planner([(6.0, 0.0, 0.5)])                              # one disc: the lane preview's case
    assert rp.shifts(pose, np.array([[3.0, 0.0]]), np.zeros(1), None) is None
    assert not rp.active.any()


POCKET = [(6.0, -1.0, 0.35), (6.6, -1.0, 0.35), (7.2, -1.0, 0.35), (7.2, -0.3, 0.35), (7.2, 0.4, 0.35),
          (7.2, 1.1, 0.35), (6.6, 1.1, 0.35), (6.0, 1.1, 0.35)]
"""A U of eight discs open towards −x: a dead end a robot driving along +x at y = 0 enters."""


def test_a_robot_in_a_pocket_backs_out_rounds_the_corner_and_never_changes_side():
    rp, model = _planner(POCKET)
    pose = np.array([[6.3, 0.05, 0.0, 0.0]])                          # inside the pocket, standing
    for _ in range(rp._stall_steps):                                  # it stalls there: the release starts
        rp.shifts(pose, pose[:, :2] + np.array([[6.0, 0.0]]), np.zeros(1), None)
    assert rp.stats["route_stalls"] == 1
    phases, sides = [], []
    for _ in range(400):
        slot = pose[:, :2] + np.array([[6.0, 0.0]])
        out = rp.shifts(pose, slot, np.zeros(1), None)
        if out is None:
            break
        phases.append(int(rp.phase[0]))
        sides.append(float(rp.side[0]))
        # the robot moves 5 cm per step towards its shifted slot (a scripted, obstacle-blind stand-in for the
        # policy), so only the route decides where it goes
        d = slot[0] + out[0, 0] - pose[0, :2]
        step = d / max(np.linalg.norm(d), 1e-9) * min(0.05, np.linalg.norm(d))
        pose[0, :2] += step
        pose[0, 3] = 1.0
        assert (_inflated_gap(pose[0, :2], model, 0.0) > 0).all(), "the route led into a disc"
    assert phases[0] == 2 and 1 in phases and phases[-1] == 0
    assert all(b <= a for a, b in zip(phases, phases[1:])), "a phase increased"
    assert len(set(sides)) == 1 and rp.stats["route_side_changes"] == 0
    assert pose[0, 0] > 7.2, "the robot did not get past the pocket"


def test_route_settings_are_checked():
    for name, value in (("route_range", 0.0), ("route_clearance", -1.0), ("route_max_shift", "a"),
                        ("route_gap", -0.1)):
        with pytest.raises(ValueError, match=name):
            SLDMPCConfig(**{name: value})


def test_routes_run_online_only():
    scn = formation_env.make_scenario(num_robots=2, columns=2, obstacles=WALL)
    env = formation_env.parallel_env(scn)
    assert SLDMPC.from_env(env, mode="online").detour.route.enabled
    assert not SLDMPC.from_env(env, mode="offline").detour.route.enabled
    assert not SLDMPC.from_env(env, SLDMPCConfig(route=False), mode="online").detour.route.enabled


def test_the_issue_26_wall_is_passed_in_formation():
    sys.path.insert(0, str(Path(__file__).parents[2] / "benchmarks"))
    from wall6 import wall6_scenario

    m = run_episode(wall6_scenario(), "sldmpc", seed=1).metrics
    assert m["collisions"] == 0
    assert m["final_formation_error_m"] <= 0.10
    assert m["max_stall_s"] <= 3.0
    assert m["controller_stats"]["routes"] >= 1
    assert m["controller_stats"]["route_side_changes"] == 0


def _gate(width: float, y0: float, x: float = 8.0) -> list[tuple[float, float, float]]:
    """Two short walls of discs (r 0.3, closed gaps) either side of a gap ``width`` wide (surface to surface)."""
    return [(x, y0 + s * (width / 2 + 0.3 + j * 0.62), 0.3) for s in (1, -1) for j in range(4)]


@pytest.mark.parametrize("width, y0", [(0.7, 0.0), (0.72, 0.05)])
def test_a_file_passes_a_gate_with_a_tenth_of_a_metre_to_spare_each_side(width, y0):
    # the gap leaves 0.2 m of lateral room for a robot's centre; with the look-ahead circles widened by the full
    # 0.3 m the look-ahead point saw the gap closed, and the first robot stood in front of it for good
    scn = formation_env.make_scenario(2, name="gate", columns=1, obstacles=_gate(width, y0),
                                      reference={"kind": "line", "start": [0.0, y0, 0.0], "speed": 0.6},
                                      duration=30.0)
    m = run_episode(scn, "sldmpc", seed=0).metrics
    assert m["collisions"] == 0 and m["constraint_violations"] == 0
    assert m["final_formation_error_m"] <= 0.10
    assert m["max_stall_s"] <= 1.0
