"""Closed-form and finite-difference oracles for the maths of ``formation_env`` (spec §1, §2.1, §3, §8).

Numbered as the unit tests of spec §8: (1) eq. (25) vs the exact corrected (23) is O(Δt²); (2) f_i(0) = 0,
g_i and the Jacobians; (3) e ≡ 0 iff in formation and ε = −((L + D_s) ⊗ I_2) δ; (4) the inverse map and
G_i; (5) constraint values and gradients; (7) the P_i and K_LQR numbers. Kinematics and reference-plan
oracles come last.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation_env import (ConstraintSet, FormationModel, Graph, Reference, integrate, load_scenario, make_scenario,
                           wrap_angle)
from formation_env import formation as fm
from formation_env import constraints as constraints_module


# ---------------------------------------------------------------------------------------------- helpers

def _model(scn) -> FormationModel:
    return FormationModel.from_scenario(load_scenario(scn) if isinstance(scn, str) else scn)


MODELS = {
    "paper_sim": lambda: _model("paper_sim"),
    "paper_real": lambda: _model("paper_real"),
    "chain_6": lambda: _model(make_scenario(6, graph="chain")),
    "star_5": lambda: _model(make_scenario(5, graph="star")),
    "paper_7": lambda: _model(make_scenario(7, graph="paper")),
}


def _rot(th: float) -> np.ndarray:
    return np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])


def error_by_loops(q, q_r, offsets, adjacency, pinning) -> np.ndarray:
    """Corrected eq. (23) written term by term, with Python loops, straight from spec §1.4."""
    m = len(q)
    r_r = _rot(q_r[2])
    out = np.zeros((m, 4))
    for i in range(m):
        eps = np.zeros(2)
        for j in range(m):
            if adjacency[i, j]:
                eps += q[j, :2] - q[i, :2] + r_r @ (offsets[i] - offsets[j])
        if pinning[i]:
            eps += q_r[:2] - q[i, :2] + r_r @ offsets[i]
        out[i, :2] = _rot(q[i, 2]).T @ eps
        out[i, 2] = wrap_angle(q_r[2] - q[i, 2])
        out[i, 3] = q_r[3] - q[i, 3]
    return out


def random_poses_near_slots(model: FormationModel, q_r: np.ndarray, rng, pos=1.0, th=0.5, dv=0.5) -> np.ndarray:
    slots = fm.slot_positions(q_r[:2], q_r[2], model.offsets)
    m = model.num_robots
    q = np.empty((m, 4))
    q[:, :2] = slots + rng.uniform(-pos, pos, (m, 2))
    q[:, 2] = wrap_angle(q_r[2] + rng.uniform(-th, th, m))
    q[:, 3] = q_r[3] + rng.uniform(-dv, dv, m)
    return q


def dense_error_jacobian(model: FormationModel, e: np.ndarray, u: np.ndarray, k: int = 0) -> np.ndarray:
    """Assemble d(f + g u)/de as a (4M, 4M) matrix from the per-robot and per-edge analytic blocks."""
    a_self, a_edge, _ = model.error_jacobians(e, u, k)
    m = model.num_robots
    jac = np.zeros((4 * m, 4 * m))
    for i in range(m):
        jac[4 * i:4 * i + 4, 4 * i:4 * i + 4] = a_self[i]
    g = model.graph
    for n, (i, j) in enumerate(zip(g.edge_dst, g.edge_src)):
        jac[4 * i:4 * i + 4, 4 * j:4 * j + 4] = a_edge[n]
    return jac


# ---------------------------------------------------------------------------------------------- test 1

def _one_step_mismatch(model: FormationModel, dt: float, seed: int) -> float:
    rng = np.random.default_rng(seed)
    q_r = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi), 1.0])
    worst = 0.0
    for _ in range(20):
        q = random_poses_near_slots(model, q_r, rng)
        u = rng.uniform(-2, 2, (model.num_robots, 2))
        e0 = fm.formation_error(q, q_r[:2], q_r[2], q_r[3], model.offsets, model.graph)
        f, g = fm.error_model(e0, model.graph, dt, q_r[3])
        e_pred = f + np.einsum("mij,mj->mi", g, u)
        q1 = integrate(q, u, dt, "euler")
        q_r1 = q_r + dt * np.array([q_r[3] * math.cos(q_r[2]), q_r[3] * math.sin(q_r[2]), 0.0, 0.0])
        e1 = fm.formation_error(q1, q_r1[:2], q_r1[2], q_r1[3], model.offsets, model.graph)
        diff = e_pred - e1
        diff[:, 2] = wrap_angle(diff[:, 2])
        worst = max(worst, float(np.abs(diff).max()))
    return worst


@pytest.mark.parametrize("name", ["paper_sim", "paper_real", "chain_6"])
def test_error_model_is_euler_of_exact_error_second_order(name):
    """Spec §1.5 finding 1: (25) vs (23) after an Euler robot step differs by O(Δt²)."""
    model = MODELS[name]()
    coarse = max(_one_step_mismatch(model, 0.05, s) for s in range(3))
    fine = max(_one_step_mismatch(model, 0.005, s) for s in range(3))
    assert 1e-4 < coarse < 5e-2          # spec measured 3-9e-3 at Δt = 0.05
    assert coarse / fine > 50.0          # ~100x for a 10x smaller Δt


def test_error_model_theta_and_speed_rows_are_exact():
    """The e_θ and e_v rows of (25) are exact for the Euler plant (only e_xy carries the O(Δt²) term)."""
    model = MODELS["paper_sim"]()
    rng = np.random.default_rng(3)
    q_r = np.array([0.0, 1.0, 0.0, 1.0])
    q = random_poses_near_slots(model, q_r, rng)
    u = rng.uniform(-2, 2, (8, 2))
    dt = 0.05
    f, g = fm.error_model(model.formation_error(q, q_r), model.graph, dt, 1.0)
    e_pred = f + np.einsum("mij,mj->mi", g, u)
    q_r1 = q_r + np.array([dt, 0, 0, 0])
    e1 = model.formation_error(integrate(q, u, dt), q_r1)
    np.testing.assert_allclose(e_pred[:, 2:], e1[:, 2:], atol=1e-12)


# ---------------------------------------------------------------------------------------------- test 2

@pytest.mark.parametrize("name", sorted(MODELS))
def test_f_vanishes_at_origin_and_g_matches_spec(name):
    model = MODELS[name]()
    m = model.num_robots
    f0, g0 = model.error_model(np.zeros((m, 4)), 0)
    np.testing.assert_array_equal(model.reference_inputs[0], [0.0, 0.0])   # straight line: a_r = ω_r = 0
    np.testing.assert_allclose(f0, 0.0, atol=1e-15)
    rng = np.random.default_rng(0)
    e = rng.normal(size=(m, 4))
    _, g = model.error_model(e, 0)
    dt = model.dt
    for i in range(m):
        expected = dt * np.array([[0.0, e[i, 1]], [0.0, -e[i, 0]], [0.0, -1.0], [-1.0, 0.0]])
        np.testing.assert_array_equal(g[i], expected)


def f_by_loops(e, adjacency, pinning, dt, v_r):
    """f_i of spec §1.6, term by term."""
    m = len(e)
    out = e.copy()
    for i in range(m):
        eta = adjacency[i].sum() + pinning[i]
        sx = sy = 0.0
        for j in range(m):
            if adjacency[i, j]:
                sx += (v_r - e[j, 3]) * math.cos(e[i, 2] - e[j, 2])
                sy += (v_r - e[j, 3]) * math.sin(e[i, 2] - e[j, 2])
        sx += pinning[i] * v_r * math.cos(e[i, 2]) - eta * (v_r - e[i, 3])
        sy += pinning[i] * v_r * math.sin(e[i, 2])
        out[i, 0] += dt * sx
        out[i, 1] += dt * sy
    return out


@pytest.mark.parametrize("name", ["paper_sim", "chain_6", "paper_7"])
def test_f_matches_spec_formula(name):
    model = MODELS[name]()
    e = np.random.default_rng(1).normal(scale=0.7, size=(model.num_robots, 4))
    f, _ = model.error_model(e, 0)
    np.testing.assert_allclose(f, f_by_loops(e, model.graph.adjacency, model.graph.pinning, model.dt, 1.0),
                               atol=1e-13)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_error_jacobians_match_central_differences(name):
    model = MODELS[name]()
    m = model.num_robots
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(3):
        e = rng.normal(scale=0.8, size=(m, 4))
        u = rng.uniform(-3, 3, (m, 2))

        def step(ee):
            f, g = model.error_model(ee, 0)
            return (f + np.einsum("mij,mj->mi", g, u)).ravel()

        fd = np.zeros((4 * m, 4 * m))
        for c in range(4 * m):
            d = np.zeros(4 * m)
            d[c] = h
            fd[:, c] = (step(e + d.reshape(m, 4)) - step(e - d.reshape(m, 4))) / (2 * h)
        analytic = dense_error_jacobian(model, e, u)
        assert np.abs(analytic - fd).max() < 1e-6
        # B is g itself
        _, g = model.error_model(e, 0)
        np.testing.assert_array_equal(model.error_jacobians(e, u, 0)[2], g)


def test_linearisation_closed_form():
    """A_ii = I + Δt (η E_14 + η v_r E_23), A_ij = −Δt c_ij (E_14 + v_r E_23), B as in spec §1.6."""
    model = MODELS["paper_sim"]()
    a_self, a_edge, b = model.linearization()
    dt, g = model.dt, model.graph
    for i in range(8):
        expected = np.eye(4)
        expected[0, 3] += dt * g.eta[i]
        expected[1, 2] += dt * g.eta[i] * 1.0
        np.testing.assert_allclose(a_self[i], expected, atol=1e-15)
        np.testing.assert_allclose(b[i], dt * np.array([[0, 0], [0, 0], [0, -1], [-1, 0]]), atol=1e-15)
    expected_edge = np.zeros((4, 4))
    expected_edge[0, 3] = -dt
    expected_edge[1, 2] = -dt * 1.0
    for n in range(g.num_edges):
        np.testing.assert_allclose(a_edge[n], expected_edge, atol=1e-15)


# ---------------------------------------------------------------------------------------------- test 3

@pytest.mark.parametrize("name", sorted(MODELS))
def test_formation_error_matches_eq23_by_loops(name):
    model = MODELS[name]()
    rng = np.random.default_rng(11)
    for _ in range(5):
        q_r = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 2)])
        q = random_poses_near_slots(model, q_r, rng, pos=3.0, th=3.0)
        np.testing.assert_allclose(model.formation_error(q, q_r),
                                   error_by_loops(q, q_r, model.offsets, model.graph.adjacency,
                                                  model.graph.pinning), atol=1e-12)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_error_zero_iff_in_formation(name):
    model = MODELS[name]()
    m = model.num_robots
    q_r = np.array([3.0, -2.0, 0.7, 1.3])          # a rotated leader frame exercises R_r
    q = np.empty((m, 4))
    q[:, :2] = q_r[:2] + model.offsets @ _rot(q_r[2]).T
    q[:, 2] = q_r[2]
    q[:, 3] = q_r[3]
    np.testing.assert_allclose(model.formation_error(q, q_r), 0.0, atol=1e-12)
    for i in range(m):
        for comp, delta in ((0, 0.1), (1, -0.2), (2, 0.05), (3, 0.3)):
            qq = q.copy()
            qq[i, comp] += delta
            e = model.formation_error(qq, q_r)
            assert np.abs(e[i]).max() > 1e-3, f"robot {i} perturbed in component {comp} but e_i = 0"
            # Other robots see it only if they listen to i (and only through the position).
            others = [j for j in range(m) if j != i and model.graph.adjacency[j, i] == 0]
            np.testing.assert_allclose(e[others], 0.0, atol=1e-12)
    # "only if": L + D_s is nonsingular, so e = 0 forces δ = 0.
    lds = model.graph.laplacian + np.diag(model.graph.pinning)
    assert np.linalg.matrix_rank(lds) == m


def test_unreachable_graph_makes_laplacian_singular():
    """Why the scenario rejects unreachable robots: L + D_s loses rank and e = 0 no longer means formation."""
    g = Graph(np.array([[0, 0, 0], [0, 0, 1], [0, 1, 0]]), np.array([1, 0, 0]))
    assert np.linalg.matrix_rank(g.laplacian + np.diag(g.pinning)) < 3
    offsets = np.array([[0.0, 1.0], [0.0, -1.0], [-1.0, -1.0]])
    q_r = np.array([0.0, 0.0, 0.0, 1.0])
    q = np.array([[0.0, 1.0, 0.0, 1.0], [5.0, 4.0, 0.0, 1.0], [4.0, 4.0, 0.0, 1.0]])   # robots 2, 3 shifted together
    e = fm.formation_error(q, q_r[:2], 0.0, 1.0, offsets, g)
    np.testing.assert_allclose(e, 0.0, atol=1e-12)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_laplacian_identity(name):
    """ε = −((L + D_s) ⊗ I_2) δ with ε_i = R(θ_i) e_i,xy (world frame) and δ the slot errors."""
    model = MODELS[name]()
    m = model.num_robots
    rng = np.random.default_rng(5)
    lds = model.graph.laplacian + np.diag(model.graph.pinning)
    for _ in range(5):
        q_r = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi), 1.0])
        q = random_poses_near_slots(model, q_r, rng, pos=4.0, th=np.pi)
        e = model.formation_error(q, q_r)
        eps = np.einsum("mab,mb->ma", fm.rotation(q[:, 2]), e[:, :2])
        delta = model.slot_errors(q, q_r)
        np.testing.assert_allclose(eps.ravel(), -np.kron(lds, np.eye(2)) @ delta.ravel(), atol=1e-11)


def test_formation_error_with_received_states_equals_true_when_fresh():
    model = MODELS["paper_sim"]()
    rng = np.random.default_rng(2)
    q_r = np.array([0.0, 1.0, 0.0, 1.0])
    q = random_poses_near_slots(model, q_r, rng)
    g = model.graph
    e_true = model.formation_error(q, q_r)
    e_recv = model.formation_error(q, q_r, neighbor_q=q[g.edge_src], p_r=np.tile(q_r[:2], (8, 1)))
    np.testing.assert_allclose(e_recv, e_true, atol=1e-12)
    # A stale neighbour message changes exactly the receivers of that sender.
    stale = q[g.edge_src].copy()
    stale[g.edge_src == 0, :2] += 0.5
    e_stale = model.formation_error(q, q_r, neighbor_q=stale)
    changed = np.flatnonzero(np.abs(e_stale - e_true).max(axis=1) > 1e-9)
    np.testing.assert_array_equal(changed, g.out_neighbors(0))


# ---------------------------------------------------------------------------------------------- test 4

@pytest.mark.parametrize("name", sorted(MODELS))
def test_inverse_map_recovers_pose(name):
    model = MODELS[name]()
    rng = np.random.default_rng(9)
    for _ in range(5):
        q_r = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-3, 3), rng.uniform(0.5, 1.5)])
        q = random_poses_near_slots(model, q_r, rng, pos=2.0, th=2.5)
        e = model.formation_error(q, q_r)
        back = model.pose_from_error(e, q[:, :2], q_r)
        np.testing.assert_allclose(back[:, [0, 1, 3]], q[:, [0, 1, 3]], atol=1e-12)
        np.testing.assert_allclose(wrap_angle(back[:, 2] - q[:, 2]), 0.0, atol=1e-12)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_pose_jacobian_matches_central_differences(name):
    model = MODELS[name]()
    m = model.num_robots
    rng = np.random.default_rng(4)
    q_r = np.array([1.0, -1.0, 0.4, 1.0])
    q = random_poses_near_slots(model, q_r, rng, pos=1.5, th=1.0)
    e = model.formation_error(q, q_r)
    nbr = q[:, :2]
    jac = model.pose_jacobian(e, q_r)
    h = 1e-6
    for c in range(4):
        # Row i of the inverse map depends on e_i only (neighbours held fixed), so one perturbation of
        # column c of every robot gives column c of every G_i at once.
        d = np.zeros((m, 4))
        d[:, c] = h
        plus, minus = model.pose_from_error(e + d, nbr, q_r), model.pose_from_error(e - d, nbr, q_r)
        diff = plus - minus
        diff[:, 2] = wrap_angle(diff[:, 2])
        fd = diff / (2 * h)
        assert np.abs(jac[:, :, c] - fd).max() < 1e-7
    # Structure of G_i (spec §3.3): θ and v rows are -1 on their own column.
    np.testing.assert_array_equal(jac[:, 2], np.tile([0, 0, -1, 0], (m, 1)))
    np.testing.assert_array_equal(jac[:, 3], np.tile([0, 0, 0, -1], (m, 1)))


# ---------------------------------------------------------------------------------------------- test 5

def _cset(**kw) -> ConstraintSet:
    base = dict(obstacle_centers=np.array([[0.0, 2.0], [25.0, 0.0], [1.0, -1.0]]),
                obstacle_radii=np.array([0.25, 0.25, 0.4]), robot_radius=0.2,
                obstacle_constraint_radii=np.array([0.5, 0.5, 0.65]),
                obstacle_activation_radii=np.array([1.5, 1.5, 1.65]), robot_constraint_radius=0.5,
                robot_activation_radius=0.9, sensing_radius=2.0)
    base.update(kw)
    return ConstraintSet(**base)


@pytest.mark.parametrize("lookahead", [0.0, 0.3])
def test_obstacle_constraints_values_and_gradients(lookahead):
    cons = _cset()
    rng = np.random.default_rng(12)
    m = 10
    q = np.column_stack((rng.uniform(-3, 5, m), rng.uniform(-3, 4, m), rng.uniform(-np.pi, np.pi, m),
                         rng.uniform(0, 2, m)))
    h, grad = cons.obstacle_constraints(q, lookahead)
    assert h.shape == (m, 3) and grad.shape == (m, 3, 4)
    for i in range(m):
        pt = q[i, :2] + lookahead * np.array([math.cos(q[i, 2]), math.sin(q[i, 2])])
        for k in range(3):
            r = cons.obstacle_constraint_radii[k] + lookahead
            assert h[i, k] == pytest.approx(r ** 2 - np.sum((pt - cons.obstacle_centers[k]) ** 2), abs=1e-12)
    eps = 1e-6
    for c in range(4):
        d = np.zeros((m, 4))
        d[:, c] = eps
        plus, minus = cons.obstacle_constraints(q + d, lookahead)[0], cons.obstacle_constraints(q - d, lookahead)[0]
        fd = (plus - minus) / (2 * eps)
        np.testing.assert_allclose(grad[..., c], fd, atol=1e-6)
    if lookahead == 0.0:
        np.testing.assert_array_equal(grad[..., 2:], 0.0)
    else:
        assert np.abs(grad[..., 2]).max() > 0.1       # the look-ahead point makes the heading matter
    # Sign convention: h <= 0 is safe; a robot at an obstacle centre violates, a far one does not.
    far_and_in = np.array([[100.0, 100.0, 0.0, 1.0], [0.0, 2.0, 0.0, 1.0]])
    hh, _ = cons.obstacle_constraints(far_and_in, lookahead)
    assert np.all(hh[0] < 0) and hh[1, 0] > 0


def test_robot_constraints_values_and_gradients():
    cons = _cset()
    rng = np.random.default_rng(13)
    p_i, p_j = rng.uniform(-1, 1, (20, 2)), rng.uniform(-1, 1, (20, 2))
    h, grad = cons.robot_constraints(p_i, p_j)
    np.testing.assert_allclose(h, 0.25 - np.sum((p_i - p_j) ** 2, axis=1), atol=1e-14)
    eps = 1e-6
    for c in range(2):
        d = np.zeros((20, 2))
        d[:, c] = eps
        fd = (cons.robot_constraints(p_i + d, p_j)[0] - cons.robot_constraints(p_i - d, p_j)[0]) / (2 * eps)
        np.testing.assert_allclose(grad[:, c], fd, atol=1e-7)


def _brute_pairs(p, r):
    m = len(p)
    return sorted((i, j) for i in range(m) for j in range(m) if i != j and np.hypot(*(p[i] - p[j])) < r)


@pytest.mark.parametrize("m", [2, 30, 64, 65, 100])
def test_collision_pairs_match_brute_force(m):
    cons = _cset()
    p = np.random.default_rng(m).uniform(0, 12, (m, 2))
    for r in (None, 0.5, 2.0):
        ii, jj = cons.collision_pairs(p, r)
        got = list(zip(ii.tolist(), jj.tolist()))
        assert got == _brute_pairs(p, cons.sensing_radius if r is None else r)   # also checks the (i, j) order
    d2 = np.sum((p[:, None] - p[None]) ** 2, -1)
    np.fill_diagonal(d2, np.inf)
    np.testing.assert_allclose(cons.nearest_robot_distance(p), np.sqrt(d2.min(1)), atol=1e-12)


def test_collision_pairs_dense_and_kdtree_paths_agree(monkeypatch):
    """The same 100 points through the dense path (threshold raised) and the KD-tree path."""
    cons = _cset()
    p = np.random.default_rng(0).uniform(0, 15, (100, 2))
    kd = cons.collision_pairs(p)
    kd_near = cons.nearest_robot_distance(p)
    monkeypatch.setattr(constraints_module, "_DENSE_MAX", 1000)
    dense = cons.collision_pairs(p)
    dense_near = cons.nearest_robot_distance(p)
    assert len(kd[0]) > 50                         # the test means something
    np.testing.assert_array_equal(kd[0], dense[0])
    np.testing.assert_array_equal(kd[1], dense[1])
    np.testing.assert_allclose(kd_near, dense_near, atol=1e-12)


def test_collision_pairs_degenerate_inputs():
    cons = _cset()
    for p in (np.zeros((0, 2)), np.zeros((1, 2)), np.array([[0.0, 0.0], [50.0, 0.0]]),
              np.random.default_rng(1).uniform(0, 1000, (80, 2))):
        ii, jj = cons.collision_pairs(p, 0.5)
        assert len(ii) == len(jj) == 0
    assert np.all(np.isinf(cons.nearest_robot_distance(np.zeros((1, 2)))))


# ---------------------------------------------------------------------------------------------- test 7

P3 = [[57.63, 0, 0, 37.48], [0, 57.63, 37.48, 0], [0, 37.48, 68.26, 0], [37.48, 0, 0, 68.26]]
K3 = [[1.601, 0, 0, 3.075], [0, 1.601, 3.075, 0]]
P2 = [[41.17, 0, 0, 30.31], [0, 41.17, 30.31, 0], [0, 30.31, 59.36, 0], [30.31, 0, 0, 59.36]]
K2 = [[1.320, 0, 0, 2.716], [0, 1.320, 2.716, 0]]
P_REAL = [[21.64, 0, 0, 16.24], [0, 21.64, 16.24, 0], [0, 16.24, 31.89, 0], [16.24, 0, 0, 31.89]]


def test_lqr_numbers_paper_sim():
    model = MODELS["paper_sim"]()
    np.testing.assert_array_equal(model.graph.num_users, [3, 3, 3, 3, 3, 3, 2, 2])
    p, k = model.lqr()
    assert p.shape == (8, 4, 4) and k.shape == (8, 2, 4)
    for i in range(6):
        np.testing.assert_allclose(p[i], P3, atol=1e-2)
        np.testing.assert_allclose(k[i], K3, atol=1e-3)
    for i in (6, 7):
        np.testing.assert_allclose(p[i], P2, atol=1e-2)
        np.testing.assert_allclose(k[i], K2, atol=1e-3)


def test_lqr_numbers_paper_real_and_riccati_equation():
    model = MODELS["paper_real"]()
    p, k = model.lqr()
    for i in range(2):
        np.testing.assert_allclose(p[i], P_REAL, atol=1e-2)
    # P solves the DARE and K = -(R + BᵀPB)⁻¹ BᵀPA makes A + BK Schur stable.
    a, _, b = model.linearization()
    r = model.input_weight
    for i in range(2):
        q = model.graph.num_users[i] * np.diag(model.q_weights)
        ai, bi, pi = a[i], b[i], p[i]
        resid = ai.T @ pi @ ai - pi - ai.T @ pi @ bi @ np.linalg.solve(r + bi.T @ pi @ bi, bi.T @ pi @ ai) + q
        assert np.abs(resid).max() < 1e-8
        assert np.abs(np.linalg.eigvals(ai + bi @ k[i])).max() < 1.0
    # lqr() hands out copies: mutating them does not poison the cache.
    p[:] = 0
    assert np.abs(model.lqr()[0]).max() > 1.0


# ---------------------------------------------------------------------------------------------- kinematics

METHODS = ["euler", "semi_implicit", "rk4"]


@pytest.mark.parametrize("method", METHODS)
def test_zero_yaw_rate_drives_straight_line(method):
    rng = np.random.default_rng(0)
    q0 = np.column_stack((rng.normal(size=5), rng.normal(size=5), rng.uniform(-3, 3, 5), rng.uniform(0, 2, 5)))
    a = rng.uniform(-1, 1, 5)
    u = np.column_stack((a, np.zeros(5)))
    q = q0.copy()
    dt = 0.05
    for k in range(40):
        q = integrate(q, u, dt, method)
    heading = np.column_stack((np.cos(q0[:, 2]), np.sin(q0[:, 2])))
    disp = q[:, :2] - q0[:, :2]
    cross = heading[:, 0] * disp[:, 1] - heading[:, 1] * disp[:, 0]
    np.testing.assert_allclose(cross, 0.0, atol=1e-12)
    np.testing.assert_allclose(q[:, 2], q0[:, 2], atol=1e-12)
    np.testing.assert_allclose(q[:, 3], q0[:, 3] + 40 * dt * a, atol=1e-12)
    # Distance travelled: exact for constant acceleration under RK4; Euler uses the old speed each step.
    along = np.sum(heading * disp, axis=1)
    t = 40 * dt
    exact = q0[:, 3] * t + 0.5 * a * t ** 2
    if method == "rk4":
        np.testing.assert_allclose(along, exact, atol=1e-10)
    elif method == "euler":
        np.testing.assert_allclose(along, exact - 0.5 * a * dt * t, atol=1e-10)
    else:
        np.testing.assert_allclose(along, exact + 0.5 * a * dt * t, atol=1e-10)


def _circle_exact(q0, v, om, t):
    th = q0[2] + om * t
    cx, cy = q0[0] - v / om * math.sin(q0[2]), q0[1] + v / om * math.cos(q0[2])
    return np.array([cx + v / om * math.sin(th), cy - v / om * math.cos(th)]), (cx, cy)


@pytest.mark.parametrize("method,tol", [("rk4", 1e-6), ("euler", 0.1), ("semi_implicit", 0.1)])
def test_constant_inputs_trace_circle(method, tol):
    v, om, dt, n = 1.2, 0.8, 0.05, 160          # a bit more than one revolution (2π/0.8 ≈ 7.85 s)
    q0 = np.array([1.0, -2.0, 0.3, v])
    q = q0[None].copy()
    u = np.array([[0.0, om]])
    radii = []
    for k in range(n):
        q = integrate(q, u, dt, method)
        _, (cx, cy) = _circle_exact(q0, v, om, (k + 1) * dt)
        radii.append(math.hypot(q[0, 0] - cx, q[0, 1] - cy))
    exact, _ = _circle_exact(q0, v, om, n * dt)
    assert np.abs(q[0, :2] - exact).max() < tol
    assert np.abs(np.array(radii) - v / om).max() < tol
    assert q[0, 3] == v
    assert wrap_angle(q[0, 2] - (q0[2] + om * n * dt)) == pytest.approx(0.0, abs=1e-9)


def test_euler_error_shrinks_with_dt():
    """Euler is first order: the circle error halves when Δt halves."""
    v, om, t = 1.0, 1.0, 3.0
    q0 = np.array([0.0, 0.0, 0.0, v])
    errs = []
    for dt in (0.02, 0.01):
        q = q0[None].copy()
        for _ in range(int(round(t / dt))):
            q = integrate(q, np.array([[0.0, om]]), dt, "euler")
        errs.append(np.abs(q[0, :2] - _circle_exact(q0, v, om, t)[0]).max())
    assert 1.8 < errs[0] / errs[1] < 2.2


def test_semi_implicit_uses_new_speed():
    q = np.array([[1.0, 2.0, 0.5, 0.4]])
    u = np.array([[2.0, 0.3]])
    dt = 0.1
    out = integrate(q, u, dt, "semi_implicit")
    v_new = 0.4 + dt * 2.0
    np.testing.assert_allclose(out[0], [1.0 + dt * v_new * math.cos(0.5), 2.0 + dt * v_new * math.sin(0.5),
                                        0.5 + dt * 0.3, v_new], atol=1e-15)
    eu = integrate(q, u, dt, "euler")
    np.testing.assert_allclose(eu[0], [1.0 + dt * 0.4 * math.cos(0.5), 2.0 + dt * 0.4 * math.sin(0.5),
                                       0.5 + dt * 0.3, v_new], atol=1e-15)


@pytest.mark.parametrize("method", METHODS)
def test_theta_is_wrapped(method):
    q = np.array([[0.0, 0.0, np.pi - 0.01, 1.0], [0.0, 0.0, -np.pi + 0.01, 1.0]])
    u = np.array([[0.0, 1.0], [0.0, -1.0]])
    out = integrate(q, u, 0.05, method)
    assert np.all(out[:, 2] >= -np.pi) and np.all(out[:, 2] < np.pi)
    np.testing.assert_allclose(out[:, 2], [-np.pi + 0.04, np.pi - 0.04], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(np.array([3 * np.pi, -3 * np.pi, 0.5, 7.0])),
                               [-np.pi, -np.pi, 0.5, 7.0 - 2 * np.pi], atol=1e-12)


def test_speed_limits_and_bad_integrator():
    q = np.array([[0.0, 0.0, 0.0, 1.9], [0.0, 0.0, 0.0, 0.05]])
    out = integrate(q, np.array([[5.0, 0.0], [-5.0, 0.0]]), 0.1, "euler", speed_limits=(0.0, 2.0))
    np.testing.assert_allclose(out[:, 3], [2.0, 0.0])
    with pytest.raises(ValueError, match="integrator"):
        integrate(q, np.zeros((2, 2)), 0.1, "midpoint")


def test_integrate_is_vectorised_over_leading_axes():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(3, 5, 4))
    u = rng.normal(size=(3, 5, 2))
    for method in METHODS:
        batched = integrate(q, u, 0.05, method)
        for b in range(3):
            np.testing.assert_allclose(batched[b], integrate(q[b], u[b], 0.05, method), atol=1e-14)


# ---------------------------------------------------------------------------------------------- reference plan

def test_reference_line():
    ref = Reference(kind="line", start=(-8.0, 1.0, 0.3), speed=1.5)
    q, u = ref.plan(0.05, 100)
    assert q.shape == (101, 4) and u.shape == (100, 2)
    t = np.arange(101) * 0.05
    np.testing.assert_allclose(q[:, 0], -8.0 + 1.5 * t * math.cos(0.3), atol=1e-12)
    np.testing.assert_allclose(q[:, 1], 1.0 + 1.5 * t * math.sin(0.3), atol=1e-12)
    np.testing.assert_allclose(q[:, 2:], np.tile([0.3, 1.5], (101, 1)))
    np.testing.assert_array_equal(u, 0.0)


def test_reference_arc_stays_on_circle():
    ref = Reference(kind="arc", start=(0.0, 0.0, 0.0), speed=2.0, yaw_rate=0.5)
    q, u = ref.plan(0.1, 200)                      # more than one revolution
    center = np.array([0.0, 2.0 / 0.5])           # left turn: centre to the left of the start heading
    np.testing.assert_allclose(np.hypot(*(q[:, :2] - center).T), 2.0 / 0.5, atol=1e-9)
    np.testing.assert_allclose(u[:, 1], 0.5)
    np.testing.assert_allclose(wrap_angle(q[:, 2] - 0.5 * 0.1 * np.arange(201)), 0.0, atol=1e-9)
    assert np.all(q[:, 2] >= -np.pi) and np.all(q[:, 2] < np.pi)


def test_reference_waypoints_visits_each_waypoint():
    wps = ((8.0, 0.0), (14.0, 8.0), (6.0, 14.0), (-2.0, 6.0))
    ref = Reference(kind="waypoints", start=(0.0, 0.0, 0.0), speed=1.0, waypoints=wps, max_yaw_rate=0.5,
                    waypoint_tolerance=1.0)
    q, u = ref.plan(0.05, 1400)
    assert np.abs(u[:, 1]).max() <= 0.5 + 1e-12
    order = []
    for w in wps:
        d = np.hypot(q[:, 0] - w[0], q[:, 1] - w[1])
        assert d.min() < 1.0 + 0.05, f"waypoint {w} missed by {d.min():.3f} m"
        order.append(int(np.argmax(d < 1.05)))
    assert order == sorted(order)                 # visited in the given order
    np.testing.assert_allclose(q[:, 3], 1.0)
    # after the last waypoint the leader goes straight
    assert np.all(u[order[-1] + 25:, 1] == 0.0)
