"""Neighbour release (sldmpc_agents/release.py): each in-neighbour term of a robot's formation error is clipped
to ``neighbor_release`` metres, so a robot that is held up does not hold up the robots that follow it."""

from __future__ import annotations

import numpy as np
import pytest

import formation_env
from formation_env.evaluation import observation_array
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig
from sldmpc_agents.network import Network
from sldmpc_agents.release import NeighborRelease


def _setup(cfg):
    env = formation_env.parallel_env("paper_sim")
    obs, _ = env.reset(seed=0)
    model = env.model
    net = Network(model.graph, model.observation.max_robots)
    return env, model, NeighborRelease(model, cfg, net), obs


def _slot_poses(model, q_r):
    c_r, s_r = np.cos(q_r[2]), np.sin(q_r[2])
    d = model.offsets
    pose = np.tile(q_r, (model.num_robots, 1))
    pose[:, 0] += c_r * d[:, 0] - s_r * d[:, 1]
    pose[:, 1] += s_r * d[:, 0] + c_r * d[:, 1]
    return pose


def _received(model, net, pose):
    g = model.graph
    nb = np.zeros((model.num_robots, model.observation.max_robots, 4))
    valid = np.zeros(nb.shape[:2])
    nb[g.edge_dst, net.edge_slot] = pose[g.edge_src]
    valid[g.edge_dst, net.edge_slot] = 1.0
    return nb, valid


def test_terms_within_the_release_length_are_left_alone():
    env, model, rel, _ = _setup(SLDMPCConfig(neighbor_release=1.0))
    q_r = model.reference(0)
    pose = _slot_poses(model, q_r) + np.random.default_rng(0).uniform(-0.3, 0.3, (model.num_robots, 4))
    assert rel.shift(pose, *_received(model, rel.net, pose), q_r[2], np.full(model.num_robots, q_r[2])) is None
    assert rel.stats["released_edge_steps"] == 0


def test_a_neighbour_far_behind_pulls_back_as_one_at_the_release_length():
    c = 1.0
    env, model, rel, _ = _setup(SLDMPCConfig(neighbor_release=c))
    q_r = model.reference(0)
    pose = _slot_poses(model, q_r)
    assert np.abs(model.formation_error(pose, q_r)).max() < 1e-12
    g = model.graph
    held = 7                                    # robot_8, 6 m behind its slot and 0.5 m to the side
    moved = pose.copy()
    moved[held, :2] += (-6.0, 0.5)
    nb, valid = _received(model, rel.net, moved)
    heading = np.full(model.num_robots, q_r[2])
    shift = rel.shift(moved, nb, valid, q_r[2], heading)
    assert shift is not None
    eps = model.formation_error(moved, q_r)
    for i in range(model.num_robots):
        th = moved[i, 2]
        rot = np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])    # world -> body
        if held in g.in_neighbors(i):
            # a follower of robot_8, itself in its slot: its whole error is robot_8's term, whose backward
            # part is clipped to c and whose sideways part is kept
            np.testing.assert_allclose(eps[i, :2] + rot @ shift[i], rot @ np.array([-c, 0.5]), atol=1e-9)
        else:
            # robot_8 itself (its neighbours are ahead of it: full pull) and everyone else: untouched
            np.testing.assert_allclose(shift[i], 0.0, atol=1e-12)
    # a term whose message did not arrive is left alone
    assert rel.shift(moved, nb, np.zeros_like(valid), q_r[2], heading) is None
    # "behind" is measured along each robot's own reference heading: with the path turned round, robot_8 is
    # ahead of its followers (untouched) and its own neighbours are the ones far behind
    back = rel.shift(moved, nb, valid, q_r[2], heading + np.pi)
    followers = [i for i in range(model.num_robots) if held in g.in_neighbors(i)]
    np.testing.assert_allclose(back[followers], 0.0, atol=1e-12)
    assert back[held, 0] < 0


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), "1"])
def test_the_release_length_is_checked(value):
    with pytest.raises(ValueError, match="neighbor_release"):
        SLDMPCConfig(neighbor_release=value)


def _run_with_a_robot_held(release, steps=300):
    """paper_sim with robot_8 held at a standstill (its input overridden by a brake); the rest of the team is
    SL-DMPC's (no learning: the release is what is tested). Returns the lead robot's and robot_7's final x."""
    env = formation_env.parallel_env("paper_sim", obstacles=[])
    ctrl = SLDMPC.from_env(env, SLDMPCConfig(learn=False, neighbor_release=release))
    obs, _ = env.reset(seed=0)
    ctrl.reset(seed=0)
    a_lo = env.action_space("robot_8").low[0]
    for _ in range(steps):
        act = ctrl.act(obs)
        v = env.model.observation.unpack(observation_array(obs, env.model)).pose[7, 3]
        act["robot_8"] = np.array([max(-v / env.model.dt, a_lo), 0.0], dtype=act["robot_8"].dtype)
        obs, *_ = env.step(act)
    pose = env.model.observation.unpack(observation_array(obs, env.model)).pose
    return pose, env.model.reference(steps)


def test_a_held_robot_no_longer_holds_up_its_followers():
    """Without the release robot_7 (whose in-neighbours are robot_5 and the held robot_8) is pulled back to
    half speed and falls further behind every second; with it, it keeps up with the formation at a lag of about
    the release length."""
    model = formation_env.parallel_env("paper_sim").model
    free, q_r = _run_with_a_robot_held(1.0)
    linear, _ = _run_with_a_robot_held(None)
    assert free[7, 3] == 0.0 and linear[7, 3] == 0.0          # robot_8 really is held
    lag_free = np.hypot(*model.slot_errors(free, q_r)[6])
    lag_linear = np.hypot(*model.slot_errors(linear, q_r)[6])
    assert lag_linear > 5.0 and linear[6, 3] < 0.75 * q_r[3]
    assert lag_free < 1.5 and abs(free[6, 3] - q_r[3]) < 0.05
    # the robots that do not listen to robot_8 are in their slots either way
    others = np.hypot(*model.slot_errors(free, q_r)[:6].T)
    assert others.max() < 0.05


def test_the_release_can_be_switched_off_in_a_policy_file(tmp_path):
    """None (the paper's linear coupling) survives a save and load (JSON null); other non-numbers do not load."""
    env = formation_env.parallel_env("paper_sim")
    ctrl = SLDMPC.from_env(env, SLDMPCConfig(neighbor_release=None))
    path = ctrl.save(tmp_path / "p.npz")
    assert SLDMPC.load(path, env).config.neighbor_release is None
    assert SLDMPCConfig.from_dict({"neighbor_release": 2}).neighbor_release == 2.0
    with pytest.raises(ValueError, match="neighbor_release must be a finite number or null"):
        SLDMPCConfig.from_dict({"neighbor_release": "1"})


def test_the_frozen_policy_keeps_the_papers_error():
    """Offline (frozen, no guard) the release stays off: the robots act on the env's error as published."""
    env = formation_env.parallel_env("paper_sim")
    obs, _ = env.reset(seed=0)           # a scattered start: the online release clips some terms here
    online = SLDMPC.from_env(env, SLDMPCConfig(learn=False), mode="online")
    offline = SLDMPC.from_env(env, SLDMPCConfig(learn=False), mode="offline")
    online.act(obs)
    offline.act(obs)
    assert online.stats()["released_edge_steps"] > 0
    assert offline.stats()["released_edge_steps"] == 0
