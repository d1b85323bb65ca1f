"""Tests of the numerical DMPC baseline (baselines/dmpc.py, spec §5.1)."""

from __future__ import annotations

import ast
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from baselines import dmpc
from baselines.dmpc import DMPCConfig, DMPCController, formation_error_casadi
from baselines.nominal import LQRController
from formation_env import FormationEnv, make_scenario, metrics
from formation_env.evaluation import Controller, rollout
from formation_env.formation import context, formation_error


def _single_robot_env(pose_offset=(-0.05, 0.04, 0.03, -0.05), obstacles=()):
    """One pinned robot near its slot (no neighbours): the DMPC reduces to a local NMPC."""
    base = FormationEnv(make_scenario(1))
    qr = base.model.reference(0)
    c, s = np.cos(qr[2]), np.sin(qr[2])
    d = base.model.offsets[0]
    slot = qr[:2] + (c * d[0] - s * d[1], s * d[0] + c * d[1])
    pose = [slot[0] + pose_offset[0], slot[1] + pose_offset[1], qr[2] + pose_offset[2], qr[3] + pose_offset[3]]
    return FormationEnv(make_scenario(1, obstacles=obstacles, initial={"kind": "fixed", "poses": [pose]}))


def test_symbolic_error_matches_formation_env():
    env = FormationEnv("paper_sim")
    m, g = env.model, env.model.graph
    rng = np.random.default_rng(3)
    q = np.column_stack((rng.uniform(-3, 3, (8, 2)), rng.uniform(-0.8, 0.8, 8), rng.uniform(0, 2, 8)))
    p_r, th_r, v_r = np.array([0.4, 1.2]), 0.3, 0.9
    expected = formation_error(q, p_r, th_r, v_r, m.offsets, g)
    rot = np.array([[np.cos(th_r), -np.sin(th_r)], [np.sin(th_r), np.cos(th_r)]])
    kappa = context(g.neighbor_sum(q[:, :2] - m.offsets @ rot.T), p_r, th_r, m.offsets, g)
    qs, ks = ca.SX.sym("q", 4), ca.SX.sym("k", 2)
    for i in range(8):
        f = ca.Function("e", [qs, ks], [formation_error_casadi(qs, ks, g.eta[i], th_r, v_r)])
        np.testing.assert_allclose(np.asarray(f(q[i], kappa[i])).ravel(), expected[i], atol=1e-12)
        np.testing.assert_allclose(dmpc.formation_error_np(q[i], kappa[i], g.eta[i], th_r, v_r), expected[i],
                                   atol=1e-12)


@pytest.mark.parametrize("solver", ["ipopt", "sqp"])
def test_unconstrained_single_robot_matches_lqr(solver):
    # Finite horizon with terminal weight P = DARE under the linearised model costs exactly e0' P e0 and
    # starts with u = K e0; for a small error the nonlinear model must be close to both.
    env = _single_robot_env()
    obs, _ = env.reset(seed=0)
    e0 = env.model.observation.unpack(obs["robot_1"]).error[0]
    p, k = env.model.lqr()
    ctrl = DMPCController.from_env(env, DMPCConfig(solver=solver, relaxation=1.0))
    ctrl.reset(0)
    u = ctrl.act(obs)["robot_1"]
    dare = e0 @ p[0] @ e0
    assert abs(ctrl.last_objective[0] - dare) / dare < 0.02
    np.testing.assert_allclose(u, k[0] @ e0, atol=0.01 * np.linalg.norm(k[0] @ e0) + 2e-3)
    assert ctrl.stats()["slack_fallbacks"] == 0


def test_paper_sim_closed_loop_keeps_constraints_and_converges():
    # 9 s of the paper's start: robot 1 (lane y = 2) reaches the obstacle at (0, 2); plain LQR drives into it.
    env = FormationEnv("paper_sim")
    steps = 180
    ctrl = DMPCController.from_env(env, DMPCConfig(solver="ipopt", max_iterations=1))
    tr = rollout(env, ctrl, seed=0, max_steps=steps)
    lqr = rollout(env, LQRController.from_env(env), seed=0, max_steps=steps)
    r_o = env.model.constraints.obstacle_constraint_radii.min()
    assert metrics.obstacle_distance_series(lqr, env.model).min() < r_o          # the obstacle is in the way
    assert metrics.obstacle_distance_series(tr, env.model).min() >= r_o
    assert metrics.pairwise_min_distance_series(tr).min() >= env.model.constraints.robot_constraint_radius
    eps = metrics.slot_error_series(tr, env.model)
    assert eps[-1] < 0.5 * eps[0]
    st = ctrl.stats()
    assert st["solves"] == 8 * steps and st["solver_failures"] == 0
    assert np.isfinite(st["median_solve_ms"])


def test_sqp_and_ipopt_agree_on_first_actions():
    env = FormationEnv("paper_sim")
    obs, _ = env.reset(seed=0)
    acts = {}
    for solver in ("ipopt", "sqp"):
        ctrl = DMPCController.from_env(env, DMPCConfig(solver=solver))
        ctrl.reset(0)
        acts[solver] = np.array(list(ctrl.act(obs).values()))
        assert ctrl.stats()["slack_fallbacks"] == 0
    assert np.abs(acts["ipopt"]).max() > 0.1                                   # a non-trivial action
    np.testing.assert_allclose(acts["sqp"], acts["ipopt"], atol=1e-3)


def test_iterated_variant_runs_and_counts_solves():
    env = FormationEnv("paper_sim")
    obs, _ = env.reset(seed=0)
    ctrl = DMPCController.from_env(env, DMPCConfig(solver="sqp", max_iterations=3))
    assert isinstance(ctrl, Controller)
    ctrl.reset(0)
    for _ in range(2):
        act = ctrl.act(obs)
        obs, *_ = env.step(act)
    assert ctrl.stats()["solves"] == 2 * 3 * 8
    assert all(np.all(np.abs(a) <= env.model.u_max) for a in act.values())


def test_soft_fallback_when_the_hard_problem_is_infeasible():
    # The obstacle sits 0.47 m ahead (r_o = 0.5 m): p(k+1) is fixed by the current speed and heading (Euler), so no input
    # keeps ||p - o|| >= r_o and the hard NLP is infeasible.
    env = _single_robot_env()
    obs, _ = env.reset(seed=0)
    p = env.model.observation.unpack(obs["robot_1"]).pose[0]
    env = _single_robot_env(obstacles=[(p[0] + 0.47, p[1], 0.25)])
    obs, _ = env.reset(seed=0)
    ctrl = DMPCController.from_env(env)
    ctrl.reset(0)
    u = ctrl.act(obs)["robot_1"]
    st = ctrl.stats()
    assert st["slack_fallbacks"] == 1 and st["solver_failures"] == 0
    assert st["failure_events"][0]["agent"] == "robot_1"
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= env.model.u_max)
    assert u[0] < 0                                                          # it brakes


def test_action_uses_only_neighbourhood_information():
    # With p_max = 1, robot 8's NLP sees robots 6, 7 (in-neighbours), 7 (out-neighbour) and its
    # collision set {7}, and robot 7's consensus vector (which involves robot 5): moving robot 1, five
    # metres away and no neighbour, must not change robot 8's action, but must change robot 1's.
    env = FormationEnv("paper_sim")
    obs, _ = env.reset(seed=0)
    moved = {a: o.copy() for a, o in obs.items()}
    pose = env.model.observation.slices["pose"]
    moved["robot_1"][pose.start + 1] += 0.3
    ctrl = DMPCController.from_env(env)
    ctrl.reset(0)
    a0 = ctrl.act(obs)
    ctrl.reset(0)
    a1 = ctrl.act(moved)
    np.testing.assert_array_equal(a1["robot_8"], a0["robot_8"])
    assert np.abs(a1["robot_1"] - a0["robot_1"]).max() > 1e-3


def test_reads_no_private_env_or_model_state():
    tree = ast.parse(Path(dmpc.__file__).read_text())
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            owner = node.value
            name = owner.id if isinstance(owner, ast.Name) else owner.attr if isinstance(owner, ast.Attribute) else ""
            if name in ("env", "model", "scenario", "graph", "constraints", "observation"):
                bad.append(f"{name}.{node.attr} (line {node.lineno})")
    assert not bad, bad


@pytest.mark.parametrize("field,value", [("solver", "qpoases"), ("max_iterations", 0), ("relaxation", 0.0),
                                         ("max_partners", -1), ("cost_weighting", "x"), ("slack_penalty", 0.0),
                                         ("solver_guess", "zero")])
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        DMPCConfig(**{field: value})
