"""CBF-QP safety filter: barrier oracle, the discrete CBF condition on random states, the QP against its
closed-form projection, pass-through without active constraints, closed loop on paper_sim, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.cbf import CBFConfig, CBFController, whisker_barrier
from baselines.nominal import LQRController
from formation_env import FormationEnv, make_scenario
from formation_env.evaluation import Controller, rollout

OBSTACLE = (0.0, 0.0, 0.25)


@pytest.fixture(scope="module")
def single_model():
    """One robot, one obstacle of radius 0.25 at the origin (r_o = 0.5 m, rho_o = 1.5 m)."""
    scn = make_scenario(1, obstacles=[OBSTACLE], initial={"kind": "fixed", "poses": [[-5.0, 0.0, 0.0, 1.0]]})
    return FormationEnv(scn).model


def _obstacle_h(model, q, cfg):
    cons = model.constraints
    h, _ = whisker_barrier(q, cons.obstacle_centers[None].repeat(len(q), 0), cons.obstacle_constraint_radii,
                           np.full(cons.num_obstacles, cfg.lookahead), cfg.lookahead_time)
    return h[:, 0]


def _sample_near_obstacle(ctrl, rng):
    """A pose with the obstacle constraint active and h > 0, mostly heading toward the obstacle."""
    while True:
        ang = rng.uniform(-np.pi, np.pi)
        rad = rng.uniform(0.5, 2.2)
        p = rad * np.array([np.cos(ang), np.sin(ang)])
        th = np.arctan2(-p[1], -p[0]) + rng.uniform(-1.2, 1.2)
        q = np.array([[p[0], p[1], th, rng.uniform(0.0, 2.0)]])
        rows = ctrl.constraint_rows(q, np.zeros((1, 2)))
        if rows.active[0, 0] and rows.h[0, 0] > 0:
            return q


def test_whisker_barrier_gradient_and_safe_set():
    rng = np.random.default_rng(1)
    speeds = rng.uniform(-1.5, 2, 50)
    speeds = np.where(np.abs(speeds) < 0.05, 0.5, speeds)   # away from the kink of |L| at L = 0 (l = 0)
    q = np.column_stack((rng.uniform(-2, 2, (50, 2)), rng.uniform(-np.pi, np.pi, 50), speeds))
    centers = rng.uniform(-1, 1, (50, 3, 2))
    radii = np.array([0.5, 0.6, 0.4])
    ell = np.array([0.3, 0.0, 0.2])
    h, grad = whisker_barrier(q, centers, radii, ell, 0.3)
    assert np.all(np.abs(ell[None] + 0.3 * q[:, 3:4]) > 1e-3)
    eps = 1e-6
    for c in range(4):
        dq = np.zeros(4)
        dq[c] = eps
        fd = (whisker_barrier(q + dq, centers, radii, ell, 0.3)[0]
              - whisker_barrier(q - dq, centers, radii, ell, 0.3)[0]) / (2 * eps)
        np.testing.assert_allclose(grad[..., c], fd, atol=1e-7)
    # h >= 0 => the whole whisker segment [p, pi] is outside the constraint disc (triangle inequality),
    # also when reversing (L < 0: the whisker points backwards)
    length = ell[None] + 0.3 * q[:, 3:4]
    assert np.any(length < 0)
    s = np.linspace(0, 1, 21)
    head = np.stack((np.cos(q[:, 2]), np.sin(q[:, 2])), -1)
    seg = q[:, None, None, :2] + (s[None, None, :, None] * length[..., None, None]) * head[:, None, None, :]
    d = np.linalg.norm(seg - centers[:, :, None, :], axis=-1).min(axis=-1)
    safe = h >= 0
    assert safe.sum() > 20
    assert np.all(d[safe] >= radii[None].repeat(50, 0)[safe] - 1e-12)


def test_filter_keeps_discrete_barrier_condition(single_model):
    """(1) Random states near the obstacle, random nominal inputs: bounds, linearised and true condition."""
    cfg = CBFConfig()
    ctrl = CBFController(single_model, cfg)
    rng = np.random.default_rng(0)
    u_max = single_model.u_max
    margins, lin_res, changed = [], [], 0
    for _ in range(300):
        q = _sample_near_obstacle(ctrl, rng)
        u_nom = rng.uniform(-u_max, u_max)[None]
        u, rows = ctrl.filter(q, u_nom)
        assert np.all(np.abs(u) <= u_max + 1e-12)
        lin_res.append(rows.g[0, 0] @ u[0] - rows.b[0, 0])
        h = _obstacle_h(single_model, q, cfg)
        h_next = _obstacle_h(single_model, single_model.predict(q, u), cfg)
        margins.append(h_next[0] - (1 - cfg.gamma) * h[0])
        changed += not np.array_equal(u, u_nom)
    st = ctrl.stats()
    assert st["infeasible"] == 0
    assert changed == st["interventions"] >= 60            # the filter really acted on many samples
    # the linearised condition holds to solver tolerance (rows are solved with eps = 1e-9, unit-normalised)
    assert min(lin_res) >= -1e-7
    # The true one-step condition holds up to the linearisation error: h(q+(u)) is linearised at u_nom and
    # is curved in omega (e_theta rotates), second order ~ dt^2 L |u - u_nom|^2 / 2 <= a few mm here. About
    # 1/3 of the samples are binding, so about half of those land slightly on the wrong side.
    margins = np.array(margins)
    assert np.mean(margins >= -1e-6) >= 0.75
    assert np.mean(margins >= -1e-3) >= 0.95
    assert margins.min() >= -5e-3


def test_relinearisation_removes_linearisation_error(single_model):
    ctrl = CBFController(single_model, CBFConfig(sqp_iterations=3))
    rng = np.random.default_rng(0)
    worst = np.inf
    for _ in range(150):
        q = _sample_near_obstacle(ctrl, rng)
        u, _ = ctrl.filter(q, rng.uniform(-single_model.u_max, single_model.u_max)[None])
        h = _obstacle_h(single_model, q, ctrl.config)
        worst = min(worst, _obstacle_h(single_model, single_model.predict(q, u), ctrl.config)[0] - 0.9 * h[0])
    assert worst >= -1e-6


def test_qp_matches_closed_form_projection(single_model):
    """One active row, solution inside the box: u = u_nom + W^-1 g (b - g.u_nom) / (g W^-1 g)."""
    w = np.array([2.0, 0.5])
    ctrl = CBFController(single_model, CBFConfig(input_weights=tuple(w), turn_bias=0.0))
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(400):
        q = _sample_near_obstacle(ctrl, rng)
        u_nom = rng.uniform(-1.0, 1.0, (1, 2))
        u, rows = ctrl.filter(q, u_nom)
        g, b = rows.g[0, 0], rows.b[0, 0]
        if g @ u_nom[0] >= b:
            np.testing.assert_array_equal(u, u_nom)
            continue
        proj = u_nom[0] + g / w * (b - g @ u_nom[0]) / (g @ (g / w))
        if np.all(np.abs(proj) < single_model.u_max - 1e-6):
            np.testing.assert_allclose(u[0], proj, atol=1e-7)
            checked += 1
    assert checked >= 20


def test_no_active_constraint_returns_nominal_exactly(single_model):
    """(2) Far from everything, and near the obstacle but driving away: u is u_nom bit for bit."""
    ctrl = CBFController(single_model)
    rng = np.random.default_rng(5)
    for _ in range(50):
        u_nom = rng.uniform(-4, 4, (1, 2))        # also outside the box: the filter saturates like LQR
        far = np.array([[rng.uniform(5, 10), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi), rng.uniform(0, 2)]])
        u, rows = ctrl.filter(far, u_nom)
        assert not rows.active.any()
        np.testing.assert_array_equal(u, single_model.saturate(u_nom))
    leaving = np.array([[0.8, 0.0, 0.0, 1.0]])      # just outside r_o, pointing away, gentle inputs
    u, rows = ctrl.filter(leaving, np.array([[0.2, 0.1]]))
    assert rows.active.any()
    np.testing.assert_array_equal(u, [[0.2, 0.1]])
    st = ctrl.stats()
    assert st["qps"] == 0 and st["interventions"] == 0 and st["infeasible"] == 0


def test_infeasible_case_falls_back_to_least_violation(single_model):
    """Fast and straight at the obstacle, just outside the barrier: no input keeps h >= (1 - gamma) h."""
    ctrl = CBFController(single_model, CBFConfig(turn_bias=0.0))
    q = np.array([[-1.9, 0.05, 0.0, 2.0]])          # h ~ 0: ||pi - o|| = 1.9 - 0.9, radius 0.5 + 0.9
    u_nom = np.array([[1.0, 0.0]])
    rows = ctrl.constraint_rows(q, u_nom)
    g, b = rows.g[0, 0], rows.b[0, 0]
    corners = np.array([[sa * 3.0, so * 3.0] for sa in (-1, 1) for so in (-1, 1)])
    assert np.max(corners @ g) < b                  # infeasible over the whole input box (linear rows)
    u, _ = ctrl.filter(q, u_nom)
    st = ctrl.stats()
    assert st["infeasible"] == 1 and st["solver_failures"] == 0
    assert np.all(np.abs(u) <= single_model.u_max)
    # least violation of the linear row: the box corner that maximises g.u
    np.testing.assert_allclose(g @ u[0], np.max(corners @ g), atol=1e-7)
    assert u[0, 0] == pytest.approx(-3.0)           # it brakes at full rate


def test_head_on_turns_the_preferred_way(single_model):
    """Dead ahead the omega-gradient vanishes: without the turn preference the filter can only brake; with
    it the robot also turns toward sigma_i (+1 here) at least at turn_bias."""
    q = np.array([[-1.6, 0.0, 0.0, 1.0]])
    u_nom = np.array([[0.5, 0.0]])
    plain = CBFController(single_model, CBFConfig(turn_bias=0.0))
    u0, rows = plain.filter(q, u_nom)
    assert abs(rows.g[0, 0, 1]) < 1e-12 and rows.g[0, 0, 0] < 0    # only braking raises h
    assert u0[0, 0] < u_nom[0, 0] and u0[0, 1] == pytest.approx(0.0, abs=1e-9)
    assert single_model.turn_preference[0] == 1.0
    biased = CBFController(single_model, CBFConfig(turn_bias=1.0))
    u1, _ = biased.filter(q, u_nom)
    assert u1[0, 1] >= 1.0 - 1e-9 and u1[0, 0] < u_nom[0, 0]


def _two_robot_model():
    scn = make_scenario(2, initial={"kind": "fixed", "poses": [[-5.0, 1.0, 0.0, 1.0], [-5.0, -1.0, 0.0, 1.0]]})
    return FormationEnv(scn).model


def test_robot_constraint_static_versus_constant_velocity():
    """Robot 1 follows a robot 0.85 m ahead at the same speed (0.4 m/s): taken as static it forces braking;
    known to move at the same velocity it does not (at most a gentler correction)."""
    model = _two_robot_model()
    q = np.array([[0.0, 0.0, 0.0, 0.4], [5.0, 5.0, 0.0, 1.0]])       # robot 2 senses nothing near
    kr = model.observation.max_robots
    pos = np.zeros((2, kr, 2))
    ok = np.zeros((2, kr), bool)
    pos[0, 0] = (0.85, 0.0)                                          # robot 1 senses a robot ahead
    ok[0, 0] = True
    u_nom = np.array([[0.5, 0.0], [0.0, 0.0]])
    vel = np.zeros((2, kr, 2))
    vel[0, 0] = (0.4, 0.0)
    static = CBFController(model, CBFConfig(robot_motion="static"))
    u_static, rows = static.filter(q, u_nom, pos, ok)
    assert rows.active[0, -kr] and rows.h[0, -kr] > 0
    assert u_static[0, 0] < 0                                         # brakes for a "static" robot ahead
    np.testing.assert_array_equal(u_static[1], u_nom[1])
    moving = CBFController(model)
    u_cv, _ = moving.filter(q, u_nom, pos, ok, vel)
    # same velocity: the predicted gap does not shrink; the gentle push only shortens the whisker margin
    assert u_cv[0, 0] > u_static[0, 0]
    h = moving.constraint_rows(q, u_cv, pos, ok, vel)
    assert h.h_next[0, -kr] >= 0.9 * h.h[0, -kr] - 1e-6


def test_velocity_estimate_tracks_constant_motion():
    model = _two_robot_model()
    ctrl = CBFController(model)
    kr = model.observation.max_robots
    dt = model.dt
    ok = np.zeros((2, kr), bool)
    ok[0, :2] = True
    p0 = np.zeros((2, kr, 2))
    p0[0, 0], p0[0, 1] = (1.0, 0.0), (0.0, 1.5)
    v = np.array([[0.8, -0.2], [-0.5, 0.0]])
    first = ctrl.estimate_robot_velocities(p0, ok)
    np.testing.assert_array_equal(first, 0.0)                         # nothing to difference yet
    p1 = p0.copy()
    p1[0, 0], p1[0, 1] = p0[0, 1] + dt * v[1], p0[0, 0] + dt * v[0]   # the slots swap order: no ids
    est = ctrl.estimate_robot_velocities(p1, ok)
    np.testing.assert_allclose(est[0, 0], v[1], atol=1e-12)
    np.testing.assert_allclose(est[0, 1], v[0], atol=1e-12)
    ctrl.reset()
    np.testing.assert_array_equal(ctrl.estimate_robot_velocities(p1, ok), 0.0)
    assert CBFController(model, CBFConfig(robot_motion="static")).estimate_robot_velocities(p1, ok) is None


def _clearances(env, traj):
    cons = env.model.constraints
    d_obs = np.array([cons.obstacle_distances(p[:, :2]).min() for p in traj.poses])
    d_rob = np.array([cons.nearest_robot_distance(p[:, :2]).min() for p in traj.poses])
    return d_obs, d_rob


def test_closed_loop_paper_sim_lqr_collides_cbf_does_not():
    """(3) 400 steps (20 s) of paper_sim: every robot passes the obstacle at (0, 2)."""
    env = FormationEnv("paper_sim")
    lqr = rollout(env, LQRController.from_env(env), max_steps=400)
    d_obs, _ = _clearances(env, lqr)
    assert d_obs.min() < 0.45                       # the nominal alone drives into the obstacle

    ctrl = CBFController.from_env(env)
    assert isinstance(ctrl, Controller) and ctrl.name == "cbf"
    traj = rollout(env, ctrl, max_steps=400)
    d_obs, d_rob = _clearances(env, traj)
    assert d_obs.min() >= env.model.constraints.obstacle_constraint_radii[0]   # no violation (0.5 m)
    assert d_rob.min() >= env.model.constraints.robot_constraint_radius
    assert np.all(traj.costs == 0)                  # the env's own violation count
    assert np.all(traj.poses[-1, :, 0] > 1.5)       # all robots are past the first obstacle
    st = traj.controller_stats
    assert st["interventions"] > 0 and st["infeasible"] == 0
    assert st["robot_steps"] == 400 * env.model.num_robots
    assert np.all(np.abs(traj.actions) <= env.model.u_max)


def test_deterministic_across_resets_and_instances():
    """(4) The same episode twice with one controller, and once with a fresh one: identical actions."""
    env = FormationEnv("paper_sim")
    ctrl = CBFController.from_env(env)
    a = rollout(env, ctrl, seed=0, max_steps=220)
    b = rollout(env, ctrl, seed=0, max_steps=220)
    c = rollout(env, CBFController.from_env(env), seed=0, max_steps=220)
    assert a.controller_stats["qps"] > 0
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.actions, c.actions)
    assert a.controller_stats == b.controller_stats == c.controller_stats


@pytest.mark.parametrize("field, value", [("gamma", 0.0), ("gamma", 1.5), ("lookahead", -0.1),
                                          ("robot_responsibility", 0.0), ("input_weights", (1.0, 0.0)),
                                          ("sqp_iterations", 0), ("robot_motion", "teleport"),
                                          ("robot_activation_time", -1.0), ("violation_penalty", 0.0)])
def test_config_validation_names_field(field, value):
    with pytest.raises(ValueError, match=field):
        CBFConfig(**{field: value})


def test_filter_rejects_wrong_shapes(single_model):
    ctrl = CBFController(single_model)
    with pytest.raises(ValueError, match="q must have shape"):
        ctrl.filter(np.zeros((2, 4)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="u_nom"):
        ctrl.filter(np.zeros((1, 4)), np.zeros((1, 3)))
