"""Detours (sldmpc_agents/detour.py): a robot stalled behind an obstacle shifts its own slot sideways, passes,
and drops the shift; moving robots and robots with nothing in the way are left alone."""

from __future__ import annotations

import numpy as np
import pytest

import formation_env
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
    # the constraint and activation circles; its slot, 18 m ahead, is drawn back to detour_reach activation
    # radii ahead of the robot, so the shifted slot is a point past the obstacle to steer to
    cons = model.constraints
    lane = slot[0, 1] + shift[0, 1]
    gap = 1.1 - lane
    assert gap > 0
    assert cons.obstacle_constraint_radii[0] < gap < cons.obstacle_activation_radii[0]
    r_a = cons.obstacle_activation_radii[0]
    assert slot[0, 0] + shift[0, 0] == pytest.approx(pose[0, 0] + max(3.0 - pose[0, 0] + r_a, cfg.detour_reach * r_a))
    assert slot[0, 0] + shift[0, 0] > 3.0 + r_a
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


@pytest.mark.parametrize("name, value", [("stall_time", 0.0), ("stall_speed", -1.0), ("detour_clearance", 1.5),
                                         ("detour_reach", 0.0)])
def test_detour_settings_are_checked(name, value):
    with pytest.raises(ValueError, match=name):
        SLDMPCConfig(**{name: value})


@pytest.mark.parametrize("route", [False, True])
def test_detours_in_closed_loop_keep_every_constraint(route):
    """A wall of three obstacles across both lanes of a 4-robot formation: without routes robots stall behind it
    and shift their slots (several detours, side flips); with them (the default) they are routed round the wall
    (sldmpc_agents/route.py) and do not stall. Shifting a slot changes only the robot's own error, so the guard
    still sees every constraint and nothing is hit or predicted to be violated."""
    scn = formation_env.make_scenario(num_robots=4, columns=2, duration=25.0,
                                      obstacles=[(0.0, 2.0, 0.45), (0.2, 3.1, 0.45), (0.2, 0.9, 0.45)])
    ep = run_episode(scn, "sldmpc", {"seed": 0, "config": {"route": route}}, seed=0)
    st = ep.metrics["controller_stats"]
    assert st["routes" if route else "detours"] >= 1
    assert ep.metrics["collisions"] == 0 and ep.metrics["constraint_violations"] == 0
    assert st["predicted_violations_accepted"] == 0


def _plan(n: int, dt: float, speed: float = 1.0) -> np.ndarray:
    """A straight leader plan along +x, (n + 1, 4)."""
    x = speed * dt * np.arange(n + 1)
    return np.stack((x, np.zeros_like(x), np.zeros_like(x), np.full_like(x, speed)), axis=1)


@pytest.mark.parametrize("lateral, side", [(0.0, None), (0.2, -1.0), (-0.2, 1.0)])
def test_a_lane_running_into_an_obstacle_is_previewed_round_it_smoothly_on_the_side_away_from_its_centre(lateral,
                                                                                                    side):
    model = _model([(3.0, 1.0 + lateral, 0.25)])
    cfg = SLDMPCConfig().resolved("online")
    assert Detour(model, SLDMPCConfig().resolved("offline")).preview(
        np.array([[0.0, 1.0, 0.0, 1.0], [0.0, -1.0, 0.0, 1.0]]), np.zeros((2, 4)), np.zeros(2), None) is None
    det = Detour(model, cfg)
    cons = model.constraints
    r_c = cons.obstacle_constraint_radii[0]
    pose = np.array([[0.0, 1.0, 0.0, 1.0], [0.0, -1.0, 0.0, 1.0]])     # both in their slots, moving
    heading = np.zeros(2)
    plan = _plan(40, model.dt)
    # far away: nothing; robot 2's lane (y = -1) never meets the obstacle
    far = pose + [[-5.0, 0, 0, 0], [-5.0, 0, 0, 0]]
    assert det.preview(far, _error(model, far, far[:, :2]), heading, plan) is None
    out = det.preview(pose, _error(model, pose, pose[:, :2]), heading, plan)
    assert out is not None and out.shape == (41, 2, 2)
    assert not out[:, 1].any() and not out[:, 0, 0].any()               # robot 2 untouched; lateral only
    y = out[:, 0, 1]
    expected_side = model.turn_preference[0] if side is None else side
    assert np.all(np.sign(y[y != 0]) == expected_side)
    assert np.all(np.diff(np.abs(y)) >= 0)                              # ramping in as the slot advances
    # beside the obstacle the shifted lane passes preview_clearance outside its constraint circle
    beside = pose.copy()
    beside[0, 0] = 3.0
    full = det.preview(beside, _error(model, beside, beside[:, :2]), heading, None)[0, 0, 1]
    assert abs(1.0 + full - (1.0 + lateral)) == pytest.approx(r_c + cfg.preview_clearance)
    # the errors the policy acts on are those of the shifted slot (stage 0), scaled by eta
    e, shift = det.apply(beside, _error(model, beside, beside[:, :2]), np.zeros((1, 2)))
    np.testing.assert_allclose(shift[0, 0], model.graph.eta[0] * np.array([0.0, full]))
    assert e[0, 1] == pytest.approx(model.graph.eta[0] * full)
    # past the obstacle the shift ramps out, and is gone preview_distance / 2 after it
    gone = pose.copy()
    gone[0, 0] = 3.0 + r_c + cfg.preview_clearance + 0.5 * cfg.preview_distance + 0.01
    assert det.preview(gone, _error(model, gone, gone[:, :2]), heading, None) is None
    assert Detour(model, SLDMPCConfig(preview_distance=0.0)).preview(pose, _error(model, pose, pose[:, :2]),
                                                                     heading, plan) is None


def test_a_preview_that_would_meet_another_obstacle_is_not_taken():
    # a second obstacle where the shifted lane would pass: the shift is left to the stall detour and the guard
    model = _model([(3.0, 1.0, 0.25), (3.0, 1.0 + 0.75, 0.25), (3.0, 1.0 - 0.75, 0.25)])
    det = Detour(model, SLDMPCConfig())
    pose = np.array([[0.0, 1.0, 0.0, 1.0], [0.0, -3.0, 0.0, 1.0]])
    assert det.preview(pose, _error(model, pose, pose[:, :2]), np.zeros(2), _plan(20, model.dt)) is None


def test_preview_parameters_are_checked():
    for name in ("preview_distance", "preview_clearance"):
        with pytest.raises(ValueError, match=name):
            SLDMPCConfig(**{name: -1.0})
