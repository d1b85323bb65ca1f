"""Detours (sldmpc_agents/detour.py): a robot stalled behind an obstacle shifts its own slot sideways, passes,
and drops the shift; moving robots and robots with nothing in the way are left alone."""

from __future__ import annotations

import numpy as np
import pytest

import formation_env
from formation_env import families
from formation_env.runner import run_episode
from sldmpc_agents.controller import SLDMPCConfig
from sldmpc_agents.detour import Detour


def _model(obstacles):
    env = formation_env.parallel_env(formation_env.make_scenario(num_robots=2, columns=2, obstacles=obstacles))
    env.reset(seed=0)
    return env.model


def _error(model, pose, slot):
    """The error e_i a robot at ``pose`` with its slot at ``slot`` (neighbours in theirs) observes."""
    d = model.graph.eta[:, None] * (slot - pose[:, :2])
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    e = np.zeros((len(pose), 4))
    e[:, 0] = c * d[:, 0] + s * d[:, 1]
    e[:, 1] = c * d[:, 1] - s * d[:, 0]
    return e


def test_a_robot_standing_behind_an_obstacle_shifts_its_lane_past_it_and_drops_the_shift_once_past():
    model = _model([(3.0, 1.1, 0.4)])
    cfg = SLDMPCConfig()
    det = Detour(model, cfg)
    pose = np.array([[2.0, 1.0, 0.0, 0.0], [2.0, -1.0, 0.0, 0.0]])    # robot 2: nothing in its way
    slot = np.array([[20.0, 1.0], [20.0, -1.0]])
    heading = np.zeros(2)
    steps = int(round(cfg.stall_time / model.dt))
    for _ in range(steps - 1):
        assert det.shifts(pose, _error(model, pose, slot), heading) is None
    shift = det.shifts(pose, _error(model, pose, slot), heading)
    assert shift is not None and det.stats["detours"] == 1
    assert not shift[1].any()                                          # only the stalled robot moves its slot
    # its lane passes the obstacle on the side its slot lies (right of the centre: slot y 1.0 < 1.1), between
    # the constraint and activation circles, and purely sideways
    cons = model.constraints
    lane = slot[0, 1] + shift[0, 1]
    gap = 1.1 - lane
    assert shift[0, 0] == 0.0 and gap > 0
    assert cons.obstacle_constraint_radii[0] < gap < cons.obstacle_activation_radii[0]
    # the robot moves on: the shift stays while the obstacle is ahead ...
    pose[0, 3] = 1.0
    assert det.shifts(pose, _error(model, pose, slot), heading) is not None
    # ... and is dropped once it is behind
    pose[0, 0] = 4.0
    assert det.shifts(pose, _error(model, pose, slot), heading) is None
    assert det.stats == {"detours": 1, "detour_flips": 0}


def test_moving_robots_near_slots_and_free_space_never_detour():
    model = _model([(3.0, 1.1, 0.4)])
    cfg = SLDMPCConfig()
    det = Detour(model, cfg)
    heading = np.zeros(2)
    cases = [
        (np.array([[2.0, 1.0, 0.0, 0.8], [2.0, -1.0, 0.0, 0.8]]), np.array([[20.0, 1.0], [20.0, -1.0]])),  # moving
        (np.array([[2.0, 1.0, 0.0, 0.0], [2.0, -1.0, 0.0, 0.0]]), np.array([[2.1, 1.0], [2.1, -1.0]])),    # in slot
        (np.array([[4.0, 1.0, 0.0, 0.0], [4.0, -1.0, 0.0, 0.0]]), np.array([[20.0, 1.0], [20.0, -1.0]])),  # passed
    ]
    for pose, slot in cases:
        det.reset()
        for _ in range(3 * int(round(cfg.stall_time / model.dt))):
            assert det.shifts(pose, _error(model, pose, slot), heading) is None
    assert det.stats["detours"] == 0
    assert Detour(model, SLDMPCConfig(detour=False)).shifts(pose, _error(model, pose, slot), heading) is None


def test_a_robot_that_stalls_again_on_its_detour_tries_the_other_side():
    model = _model([(3.0, 1.1, 0.4)])
    cfg = SLDMPCConfig()
    det = Detour(model, cfg)
    pose = np.array([[2.0, 1.0, 0.0, 0.0], [2.0, -1.0, 0.0, 0.0]])
    slot = np.array([[20.0, 1.0], [20.0, -1.0]])
    steps = int(round(cfg.stall_time / model.dt))
    first = [det.shifts(pose, _error(model, pose, slot), np.zeros(2)) for _ in range(steps)][-1]
    again = [det.shifts(pose, _error(model, pose, slot), np.zeros(2)) for _ in range(steps)][-1]
    assert det.stats == {"detours": 1, "detour_flips": 1}
    assert first[0, 1] < 0 < again[0, 1]            # right of the obstacle first, then left
    assert slot[0, 1] + again[0, 1] - 1.1 > model.constraints.obstacle_constraint_radii[0]


def _need(model, k):
    cons, cfg = model.constraints, SLDMPCConfig()
    return cons.obstacle_constraint_radii[k] + cfg.detour_clearance * (
        cons.obstacle_activation_radii[k] - cons.obstacle_constraint_radii[k])


def test_a_lane_between_two_obstacles_closer_than_their_clearances_goes_round_both():
    """Obstacle 1 is 1.2 m beside obstacle 0, less than the two lanes' clearances: the lane that passes obstacle 0
    on that side is pushed out past obstacle 1; on the free side it stays next to obstacle 0. An obstacle far
    ahead along the reference does not count."""
    model = _model([(3.0, 1.0, 0.4), (3.2, -0.2, 0.4), (12.0, 2.2, 0.4)])
    det = Detour(model, SLDMPCConfig())
    k, heading = np.array([0, 0]), np.zeros(2)
    below, above = det._lane(k, np.array([-1.0, 1.0]), heading)
    assert below == pytest.approx(-1.2 - _need(model, 1))
    assert above == pytest.approx(_need(model, 0))
    centers = model.constraints.obstacle_centers
    for lane in (1.0 + below, 1.0 + above):                     # world y of the lanes: clear of both obstacles
        assert all(abs(lane - centers[j, 1]) >= _need(model, j) - 1e-9 for j in (0, 1))
    # the same geometry turned with a reference heading +y: obstacle 1 lies on its right (+x)
    rot = Detour(_model([(0.0, 3.0, 0.4), (1.2, 3.2, 0.4)]), SLDMPCConfig())
    right, left = rot._lane(np.array([0, 0]), np.array([-1.0, 1.0]), np.full(2, np.pi / 2))
    assert right == pytest.approx(-1.2 - _need(model, 1)) and left == pytest.approx(_need(model, 0))


def test_a_stalled_robot_goes_round_on_the_side_with_the_shorter_way():
    """Its slot lies just left of the obstacle, but a second obstacle beside it on the left makes the way round
    on that side 2 m longer than on the right: it shifts its slot to the right."""
    model = _model([(3.0, 1.0, 0.4), (3.2, 2.0, 0.4)])
    cfg = SLDMPCConfig()
    det = Detour(model, cfg)
    pose = np.array([[2.0, 1.0, 0.0, 0.0], [-5.0, -1.0, 0.0, 1.0]])
    slot = np.array([[20.0, 1.1], [20.0, -1.0]])
    shift = [det.shifts(pose, _error(model, pose, slot), np.zeros(2))
             for _ in range(int(round(cfg.stall_time / model.dt)))][-1]
    assert det.stats["detours"] == 1 and det.side[0] == -1
    assert slot[0, 1] + shift[0, 1] == pytest.approx(1.0 - _need(model, 0))


def test_a_robot_moving_sideways_towards_its_detour_lane_has_not_stalled():
    """The way round starts sideways: a robot steering 80° off the reference towards its shifted slot (2 m ahead)
    makes almost no progress along the reference, but is on its way and keeps its side; standing still again,
    it flips."""
    model = _model([(3.0, 1.1, 0.4)])
    cfg = SLDMPCConfig()
    det = Detour(model, cfg)
    pose = np.array([[2.0, 1.0, 0.0, 0.0], [-5.0, -1.0, 0.0, 1.0]])
    slot = np.array([[4.0, 1.0], [20.0, -1.0]])
    steps = int(round(cfg.stall_time / model.dt))
    for _ in range(steps):
        det.shifts(pose, _error(model, pose, slot), np.zeros(2))
    assert det.stats["detours"] == 1 and det.side[0] == -1
    pose[0, 2], pose[0, 3] = -np.radians(80.0), 0.5
    assert pose[0, 3] * np.cos(pose[0, 2]) < cfg.stall_speed             # too slow along the reference
    for _ in range(3 * steps):
        det.shifts(pose, _error(model, pose, slot), np.zeros(2))
    assert det.stats == {"detours": 1, "detour_flips": 0}
    pose[0, 3] = 0.0
    for _ in range(steps):
        det.shifts(pose, _error(model, pose, slot), np.zeros(2))
    assert det.stats == {"detours": 1, "detour_flips": 1}


@pytest.mark.parametrize("name, value", [("stall_time", 0.0), ("stall_speed", -1.0), ("detour_clearance", 1.5)])
def test_detour_settings_are_checked(name, value):
    with pytest.raises(ValueError, match=name):
        SLDMPCConfig(**{name: value})


def test_the_robot_that_halted_the_dense_formation_now_goes_round():
    """`mixed` seed 178 (11 robots in two columns, an obstacle pair across both lanes at x ≈ 17 and another at
    x ≈ 22): without detours robot_4 stops for good behind the lower obstacle of the first pair and the robots
    that follow it through the graph stop too (final ε_p 16 m); detours that only went round the blocking
    obstacle sent it into the gap of the pair, where it turned back and forth (10 side flips, 15.8 m). Going
    round the pair as a whole, the formation finishes in its slots."""
    d = families.generate("mixed", 178)
    stuck = run_episode(d.scenario, "sldmpc", {"seed": 178, "config": {"detour": False}}, seed=178,
                        random_start=True, steps=700)
    pose = np.asarray(stuck.trajectory.poses)
    # behind the obstacle at x = 17.3, and in the last 10 s it has not got on (it turns back and forth)
    assert pose[-1, 3, 0] < 17.3 and np.ptp(pose[-200:, 3, 0]) < 1.0
    ep = run_episode(d.scenario, "sldmpc", {"seed": 178}, seed=178, random_start=True)
    met = ep.metrics
    assert met["collisions"] == 0 and met["success"], met["final_formation_error_m"]
    assert np.asarray(ep.trajectory.poses)[-1, 3, 0] > 40.0
    assert met["controller_stats"]["detours"] >= 1
