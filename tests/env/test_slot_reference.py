"""Oracles for ``formation.reference = "slot"`` (issue 11): per-robot heading/speed targets on curved paths.

The error is exactly zero along a rigid formation's motion on an arc; the slot error model matches the
simulated error to O(dt^2) and its Jacobians match central differences; the inverse map inverts the slot
error; under leader targets the slot model is eq. (25); the default resolves by the path's curvature.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import formation_env
from formation_env import FormationModel, ScenarioError, integrate, make_scenario, wrap_angle
from formation_env import formation as fm


def _arc(m=6, yaw=0.25, speed=1.0, graph="paper", **kw):
    return make_scenario(m, graph=graph, reference={"kind": "arc", "start": (0.0, 0.0, 0.3), "speed": speed,
                                                    "yaw_rate": yaw}, duration=10.0, **kw)


def _model(scn) -> FormationModel:
    return FormationModel.from_scenario(scn)


def test_default_reference_mode_follows_curvature():
    assert make_scenario(4).reference_mode == "leader"
    assert _arc().reference_mode == "slot"
    assert _arc(yaw=0.0).reference_mode == "leader"
    wp = make_scenario(4, reference={"kind": "waypoints", "waypoints": [(5.0, 5.0)]})
    assert wp.reference_mode == "slot"
    scn = _arc().replace(formation={"reference": "leader"})
    assert scn.reference_mode == "leader" and _model(scn).reference_mode == "leader"
    with pytest.raises(ScenarioError, match="formation.reference"):
        _arc().replace(formation={"reference": "slots"})


def test_slot_targets_are_the_slot_paths_velocity():
    """theta*_i, v*_i equal the heading and speed of the finite-differenced slot positions p_r + R_r d_i."""
    rng = np.random.default_rng(0)
    for _ in range(5):
        yaw, speed = rng.uniform(-0.6, 0.6), rng.uniform(0.3, 1.5)
        model = _model(_arc(m=int(rng.integers(2, 17)), yaw=yaw, speed=speed))
        k = int(rng.integers(0, 100))
        h = 1e-6 / model.dt                        # tiny fraction of a step on the exact arc
        q_r = model.reference(k)
        q_r2 = q_r.copy()
        th2 = q_r[2] + yaw * h * model.dt
        q_r2[:2] += speed / yaw * np.array([math.sin(th2) - math.sin(q_r[2]), -(math.cos(th2) - math.cos(q_r[2]))])
        q_r2[2] = th2
        vel = (fm.slot_positions(q_r2[:2], q_r2[2], model.offsets)
               - fm.slot_positions(q_r[:2], q_r[2], model.offsets)) / (h * model.dt)
        t = model.targets(k)
        np.testing.assert_allclose(t.speed, np.hypot(*vel.T), rtol=1e-5)
        np.testing.assert_allclose(wrap_angle(t.heading - np.arctan2(vel[:, 1], vel[:, 0])), 0.0, atol=1e-5)
        np.testing.assert_allclose(t.yaw_rate, yaw, atol=1e-9)
        np.testing.assert_allclose(t.accel, 0.0, atol=1e-9)


@pytest.mark.parametrize("graph", ["paper", "chain", "star"])
def test_error_is_exactly_zero_along_rigid_motion_on_arc(graph):
    """Robots sitting in their slots with the slot heading and speed have e = 0 at every step of the arc
    (the leader reference gives e_theta, e_v != 0 there: the paper's targets are unreachable)."""
    scn = _arc(m=16, yaw=0.2, graph=graph)
    model = _model(scn)
    for k in range(0, model.num_steps, 17):
        q_r = model.reference(k)
        t = model.targets(k)
        q = np.column_stack((fm.slot_positions(q_r[:2], q_r[2], model.offsets), t.heading, t.speed))
        e = model.formation_error(q, q_r, targets=t)
        np.testing.assert_allclose(e, 0.0, atol=1e-9)
        f, g = model.error_model(e, k)               # and the model predicts it stays there under u = u*
        u = np.column_stack((t.accel, t.yaw_rate))
        np.testing.assert_allclose(f + np.einsum("mij,mj->mi", g, u), 0.0, atol=1e-9)
        lead = fm.formation_error(q, q_r[:2], q_r[2], q_r[3], model.offsets, model.graph)
        assert np.abs(lead[:, 2:]).max() > 1e-2


def test_env_reports_zero_error_for_a_start_in_the_slots():
    """The env's observed error (and the targets it publishes in the observation) follow the model."""
    base = _arc(m=8, yaw=0.2)
    model = _model(base)
    q_r, t = model.reference(0), model.targets(0)
    poses = np.column_stack((fm.slot_positions(q_r[:2], q_r[2], model.offsets), t.heading, t.speed))
    env = formation_env.parallel_env(base.replace(initial={"kind": "fixed", "poses": poses.tolist()},
                                                  integrator="rk4"))
    obs, _ = env.reset(seed=0)
    lay = env.model.observation
    for k in range(40):
        b = lay.unpack(np.stack([obs[a] for a in env.possible_agents]))
        np.testing.assert_allclose(b.error, env.model.formation_error(b.pose, env.model.reference(k),
                                                                      targets=env.model.targets(k)), atol=1e-12)
        np.testing.assert_allclose(b.reference[:, 2:4], np.column_stack(env.model.targets(k)[:2]))
        assert np.abs(b.error).max() < 1e-6            # RK4 follows the arc almost exactly
        tk = env.model.targets(k)
        obs, *_ = env.step(dict(zip(env.possible_agents, np.column_stack((tk.accel, tk.yaw_rate)))))


def _mismatch(model, dt_scale_seed):
    rng = np.random.default_rng(dt_scale_seed)
    worst = 0.0
    for _ in range(10):
        k = int(rng.integers(0, model.num_steps - 1))
        q_r, t = model.reference(k), model.targets(k)
        slots = fm.slot_positions(q_r[:2], q_r[2], model.offsets)
        m = model.num_robots
        q = np.column_stack((slots + rng.uniform(-1, 1, (m, 2)), wrap_angle(t.heading + rng.uniform(-.5, .5, m)),
                             t.speed + rng.uniform(-.5, .5, m)))
        u = rng.uniform(-2, 2, (m, 2))
        e0 = model.formation_error(q, q_r, targets=t)
        f, g = model.error_model(e0, k)
        pred = f + np.einsum("mij,mj->mi", g, u)
        e1 = model.formation_error(integrate(q, u, model.dt), model.reference(k + 1), targets=model.targets(k + 1))
        d = pred - e1
        d[:, 2] = wrap_angle(d[:, 2])
        worst = max(worst, float(np.abs(d).max()))
    return worst


def test_simulation_matches_slot_error_model_to_second_order():
    """No dropped rotating-frame term: the mismatch shrinks ~100x for a 10x smaller dt, on randomised arcs."""
    coarse = max(_mismatch(_model(_arc(m=7, yaw=0.4).replace(dt=0.05)), s) for s in range(3))
    fine = max(_mismatch(_model(_arc(m=7, yaw=0.4).replace(dt=0.005)), s) for s in range(3))
    assert coarse < 5e-2 and coarse / fine > 50.0


@pytest.mark.parametrize("graph", ["paper", "chain", "star"])
def test_slot_jacobians_match_central_differences(graph):
    model = _model(_arc(m=6, yaw=-0.35, graph=graph))
    m = model.num_robots
    rng = np.random.default_rng(4)
    h = 1e-6
    g_ = model.graph
    for k in (0, 33):
        e = rng.normal(scale=0.8, size=(m, 4))
        u = rng.uniform(-3, 3, (m, 2))

        def step(ee):
            f, g = model.error_model(ee.reshape(m, 4), k)
            return (f + np.einsum("mij,mj->mi", g, u)).ravel()

        fd = np.zeros((4 * m, 4 * m))
        for c in range(4 * m):
            d = np.zeros(4 * m)
            d[c] = h
            fd[:, c] = (step(e.ravel() + d) - step(e.ravel() - d)) / (2 * h)
        a_self, a_edge, b = model.error_jacobians(e, u, k)
        jac = np.zeros((4 * m, 4 * m))
        for i in range(m):
            jac[4 * i:4 * i + 4, 4 * i:4 * i + 4] = a_self[i]
        for n, (i, j) in enumerate(zip(g_.edge_dst, g_.edge_src)):
            jac[4 * i:4 * i + 4, 4 * j:4 * j + 4] = a_edge[n]
        assert np.abs(jac - fd).max() < 1e-6
        np.testing.assert_array_equal(b, model.error_model(e, k)[1])


def test_slot_model_with_leader_targets_is_eq25():
    model = _model(make_scenario(7, graph="paper"))
    rng = np.random.default_rng(1)
    e = rng.normal(size=(7, 4))
    u = rng.normal(size=(7, 2))
    lead = fm.SlotTargets(np.full(7, 0.4), np.full(7, 1.2), np.zeros(7), np.zeros(7))
    f_s, g_s = fm.slot_error_model(e, model.graph, 0.05, lead)
    f_l, g_l = fm.error_model(e, model.graph, 0.05, 1.2)
    np.testing.assert_allclose(f_s, f_l, atol=1e-12)
    np.testing.assert_array_equal(g_s, g_l)
    for a, b in zip(fm.slot_error_jacobians(e, u, model.graph, 0.05, lead),
                    fm.error_jacobians(e, u, model.graph, 0.05, 1.2)):
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_inverse_map_and_its_jacobian_under_slot_targets():
    model = _model(_arc(m=6, yaw=0.3))
    rng = np.random.default_rng(2)
    k = 50
    q_r, t = model.reference(k), model.targets(k)
    nbr = fm.slot_positions(q_r[:2], q_r[2], model.offsets) + rng.normal(scale=0.3, size=(6, 2))
    e = rng.normal(scale=0.4, size=(6, 4))
    q = model.pose_from_error(e, nbr, q_r, targets=t)
    # the error of q with the neighbours' terms evaluated at nbr (held fixed) is e
    neighbor_q = np.column_stack((nbr, np.zeros((6, 2))))[model.graph.edge_src]
    np.testing.assert_allclose(model.formation_error(q, q_r, neighbor_q=neighbor_q, targets=t), e, atol=1e-10)
    gj = model.pose_jacobian(e, q_r, targets=t)
    h = 1e-6
    for c in range(4):
        d = np.zeros_like(e)
        d[:, c] = h
        fd = (model.pose_from_error(e + d, nbr, q_r, targets=t) - model.pose_from_error(e - d, nbr, q_r, targets=t))
        np.testing.assert_allclose(gj[:, :, c], fd / (2 * h), atol=1e-6)


def test_slot_mode_requires_targets():
    model = _model(_arc())
    q_r = model.reference(0)
    with pytest.raises(ValueError, match="targets"):
        model.formation_error(np.zeros((6, 4)), q_r)


@pytest.mark.parametrize("controller", ["lqr", "cbf", "sldmpc-u0"])
def test_controllers_hold_a_rigid_formation_on_an_arc(controller):
    """Started in their slots, the controllers that read the published model keep the formation on a curve
    (under eq. 23's leader targets they leave it: the check has teeth)."""
    from formation_env.metrics import slot_error_series
    from formation_env.runner import run_episode

    worst = {}
    for mode in ("slot", "leader"):
        base = _arc(m=6, yaw=0.15, graph="paper").replace(formation={"reference": mode}, duration=12.0)
        model = _model(base)
        q_r, t = model.reference(0), _model(_arc(m=6, yaw=0.15)).targets(0)      # the same start: in the slots
        poses = np.column_stack((fm.slot_positions(q_r[:2], q_r[2], model.offsets), t.heading, t.speed))
        scn = base.replace(initial={"kind": "fixed", "poses": poses.tolist()})
        ep = run_episode(scn, controller, {}, seed=0)
        worst[mode] = float(slot_error_series(ep.trajectory, model).max())
    assert worst["slot"] < 0.05 < worst["leader"]
