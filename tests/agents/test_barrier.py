"""Oracles for the relaxed, recentred log barrier and its state gradient (spec §3.2-3.3, §8 test 5).

* β is C¹ at s = δ and s = 1 (values and slopes from both sides), β ≥ 0, β(1) = β'(1) = 0, and on (δ, 1) it is
  exactly the log barrier of Definition 2 recentred on the activation circle.
* ``evaluate_barrier``: B_i against the closed form Σ β(s_t), and ∇_{x_i} B_i against central finite differences
  taken the way the learner uses it — perturb the error x_i, map it to the pose through ``model.pose_from_error``
  with the neighbours and the leader held fixed, and recompute B_i (partner positions are parameters).
* ``min_s`` counts only the real constraints (robot position, robot pairs), never the look-ahead terms.
* ``shaped_penalty``: the IPF is piecewise constant, the APF vanishes beyond the activation radius.
"""

from __future__ import annotations

import numpy as np
import pytest

from formation_env import FormationModel, make_scenario
from sldmpc_agents.barrier import beta, evaluate_barrier, lookahead_widening, shaped_penalty

DELTA = 0.05
OBSTACLE = np.array([0.0, 0.0])


def _model(obstacles=((0.0, 0.0, 0.25),), m: int = 4) -> FormationModel:
    # 0.25 m obstacle: r_o = 0.25 + 0.2 + 0.05 = 0.5 m, rho_o = 1.5 m; r_c = 0.5 m, rho_c = 0.9 m.
    return FormationModel.from_scenario(make_scenario(m, obstacles=list(obstacles)))


def _no_partners(m: int) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((m, 0, 2)), np.zeros((m, 0))


def _poses(model: FormationModel, q_r: np.ndarray, special: dict[int, tuple]) -> np.ndarray:
    """Robots on their slots (heading and speed of the leader) except the rows given in ``special``."""
    c, s = np.cos(q_r[2]), np.sin(q_r[2])
    rot = np.array([[c, -s], [s, c]])
    q = np.zeros((model.num_robots, 4))
    q[:, :2] = q_r[:2] + model.offsets @ rot.T
    q[:, 2], q[:, 3] = q_r[2], q_r[3]
    for i, pose in special.items():
        q[i] = pose
    return q


def _s(d: float, r: float, rho: float) -> float:
    return (d * d - r * r) / (rho * rho - r * r)


# ---------------------------------------------------------------------------------------------- β

@pytest.mark.parametrize("delta", [0.05, 0.2])
def test_beta_is_c1_at_delta_and_at_one(delta):
    eps = 1e-7
    for knot in (delta, 1.0):
        v, d = beta(np.array([knot - eps, knot, knot + eps]), delta)
        # values: continuous (the jump over 2 eps is only the slope times 2 eps)
        assert abs(v[2] - v[0]) <= 2 * eps * (abs(d[1]) + 1e-6) * 1.01
        # slopes from both sides agree
        # (up to the curvature 1/δ² times 2 eps; a kink would be a jump of order 1)
        assert d[0] == pytest.approx(d[2], abs=1e-3)
        # one-sided difference quotients of the values reproduce the slope on each side
        h = 1e-7
        vl, _ = beta(np.array([knot - 2 * h, knot - h]), delta)
        vr, _ = beta(np.array([knot + h, knot + 2 * h]), delta)
        assert (vl[1] - vl[0]) / h == pytest.approx(d[1], abs=1e-3)
        assert (vr[1] - vr[0]) / h == pytest.approx(d[1], abs=1e-3)
    # closed-form values at the knots
    v, d = beta(np.array([delta, 1.0]), delta)
    assert v[0] == pytest.approx(-np.log(delta) + delta - 1.0, rel=1e-12)
    assert d[0] == pytest.approx(1.0 - 1.0 / delta, rel=1e-12)
    assert v[1] == 0.0 and d[1] == 0.0


def test_beta_nonnegative_nonincreasing_and_derivative_matches_fd():
    s = np.linspace(-3.0, 3.0, 6001)
    v, d = beta(s, DELTA)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(d))     # the relaxation keeps it finite at s <= 0
    assert np.all(v >= 0.0)
    assert np.all(d <= 0.0)
    assert np.all(v[s >= 1.0] == 0.0) and np.all(d[s >= 1.0] == 0.0)
    assert np.all(v[s < 1.0 - 1e-9] > 0.0)
    h = 1e-6
    vp, _ = beta(s + h, DELTA)
    vm, _ = beta(s - h, DELTA)
    np.testing.assert_allclose((vp - vm) / (2 * h), d, rtol=1e-5, atol=1e-6)
    # near s = 1 it is second order: β(1 - e) = e²/2 + O(e³)
    e = 1e-3
    assert beta(np.array(1.0 - e), DELTA)[0] == pytest.approx(e * e / 2, rel=2e-3)
    # vectorised over any shape
    v2, d2 = beta(s[:6000].reshape(20, 300), DELTA)
    np.testing.assert_array_equal(v2.ravel(), v[:6000])


def test_beta_is_the_recentred_log_barrier_in_w():
    """On (δ, 1): β = −ln(w − r²) + ln(w_c − r²) + (w − w_c)/(w_c − r²) with w_c = ρ² (spec §3.2)."""
    r, rho = 0.5, 1.5
    w = np.linspace(r * r + DELTA * (rho * rho - r * r) + 1e-3, rho * rho - 1e-3, 200)
    s = (w - r * r) / (rho * rho - r * r)
    expected = -np.log(w - r * r) + np.log(rho * rho - r * r) + (w - rho * rho) / (rho * rho - r * r)
    np.testing.assert_allclose(beta(s, DELTA)[0], expected, rtol=1e-12, atol=1e-13)


# ---------------------------------------------------------------------------------------------- B and ∇_x B

def _barrier_of_error(model, q, e, q_r, i, e_i, partners, mask, lookahead):
    """B_i after replacing x_i by ``e_i``: pose through the inverse map with neighbours and leader fixed."""
    e2 = e.copy()
    e2[i] = e_i
    q2 = q.copy()
    q2[i] = model.pose_from_error(e2, q[:, :2], q_r)[i]
    return evaluate_barrier(model, q2, e2, q_r, partners, mask, lookahead, DELTA).value[i]


def _fd_grad(model, q, e, q_r, i, partners, mask, lookahead, h=1e-6):
    g = np.zeros(4)
    for a in range(4):
        ep, em = e[i].copy(), e[i].copy()
        ep[a] += h
        em[a] -= h
        g[a] = (_barrier_of_error(model, q, e, q_r, i, ep, partners, mask, lookahead)
                - _barrier_of_error(model, q, e, q_r, i, em, partners, mask, lookahead)) / (2 * h)
    return g


# Robot 2 (in-degree 2, so eta = 3 and G_i is not trivial) placed near the obstacle at the origin.
OBSTACLE_CASES = {
    # distance 1.0 m, heading across the obstacle: the position and the look-ahead term both in the log region
    "both_active": (-0.95, -0.31, 1.6, 0.8),
    # look-ahead point inside its relaxation zone (s < δ), position term in the log region
    "lookahead_relaxed": (-0.74, 0.1, -0.1, 1.1),
    # position itself in the relaxation zone (0 < s < δ)
    "position_relaxed": (0.3, -0.42, 1.9, 0.5),
    # only the look-ahead term active (position beyond rho_o = 1.5 m, look-ahead point within 1.8 m)
    "lookahead_only": (-1.6, 0.2, -0.05, 1.0),
}


@pytest.mark.parametrize("lookahead", [0.3, 0.0])
@pytest.mark.parametrize("case", sorted(OBSTACLE_CASES))
def test_obstacle_barrier_value_and_gradient(case, lookahead):
    model = _model()
    q_r = model.reference(0)
    i = 2
    q = _poses(model, q_r, {i: OBSTACLE_CASES[case]})
    e = model.formation_error(q, q_r)
    np.testing.assert_allclose(model.pose_from_error(e, q[:, :2], q_r)[i], q[i], atol=1e-12)
    partners, mask = _no_partners(model.num_robots)
    bv = evaluate_barrier(model, q, e, q_r, partners, mask, lookahead, DELTA)

    # value: closed form Σ_t β(s_t) on the position and the look-ahead point
    r, rho = 0.5, 1.5
    d_pos = np.hypot(*(q[i, :2] - OBSTACLE))
    expected = beta(np.array(_s(d_pos, r, rho)), DELTA)[0]
    if lookahead > 0:
        la = q[i, :2] + lookahead * np.array([np.cos(q[i, 2]), np.sin(q[i, 2])])
        expected += beta(np.array(_s(np.hypot(*(la - OBSTACLE)), r + lookahead, rho + lookahead)), DELTA)[0]
    assert bv.value[i] == pytest.approx(float(expected), rel=1e-12)
    if case != "lookahead_only" or lookahead > 0:
        assert bv.value[i] > 0.0
    # robots sitting on their (far) slots have no active constraint
    others = [j for j in range(model.num_robots) if j != i]
    assert np.all(bv.value[others] == 0.0) and np.all(bv.grad_x[others] == 0.0)

    # gradient in the error coordinates: central differences through the inverse map
    g_fd = _fd_grad(model, q, e, q_r, i, partners, mask, lookahead)
    scale = max(np.abs(g_fd).max(), 1e-8)
    np.testing.assert_allclose(bv.grad_x[i], g_fd, rtol=1e-6, atol=1e-6 * scale)
    if lookahead > 0:
        assert abs(bv.grad_x[i, 2]) > 1e-3 * scale    # the look-ahead point makes e_theta "see" the obstacle
    else:
        # position-only barrier: no e_v component (relative degree 2, spec §3.1)
        assert bv.grad_x[i, 3] == 0.0
    # min_s is the position margin only
    assert bv.min_s[i] == pytest.approx(_s(d_pos, r, rho), rel=1e-12)


def test_robot_pair_barrier_value_and_gradient():
    """Inter-robot terms: partner positions are parameters (not differentiated), no look-ahead."""
    model = _model(obstacles=())
    q_r = model.reference(0)
    i = 3
    q = _poses(model, q_r, {})
    q[i] += np.array([0.1, -0.15, 0.3, -0.2])
    e = model.formation_error(q, q_r)
    partner_a = q[i, :2] + np.array([0.55, 0.35])      # 0.652 m: active (r_c = 0.5 < d < rho_c = 0.9)
    partner_b = q[i, :2] + np.array([-0.2, -0.47])     # 0.511 m: inside the relaxation zone
    partner_c = q[i, :2] + np.array([1.5, 0.0])        # inactive
    m = model.num_robots
    partners = np.zeros((m, 4, 2))
    mask = np.zeros((m, 4))
    partners[i, :3] = (partner_a, partner_b, partner_c)
    mask[i, :3] = 1.0
    partners[i, 3] = q[i, :2] + 0.01                   # padding slot: ignored because its mask is 0
    for lookahead in (0.3, 0.0):                       # look-ahead applies to obstacles only
        bv = evaluate_barrier(model, q, e, q_r, partners, mask, lookahead, DELTA)
        ds = [np.hypot(*(q[i, :2] - p)) for p in (partner_a, partner_b, partner_c)]
        ss = np.array([_s(d, 0.5, 0.9) for d in ds])
        assert bv.value[i] == pytest.approx(float(beta(ss, DELTA)[0].sum()), rel=1e-12)
        assert bv.min_s[i] == pytest.approx(ss.min(), rel=1e-12)
        assert 0.0 < bv.min_s[i] < DELTA
        g_fd = _fd_grad(model, q, e, q_r, i, partners, mask, lookahead)
        np.testing.assert_allclose(bv.grad_x[i], g_fd, rtol=1e-6, atol=1e-6 * np.abs(g_fd).max())
        assert bv.grad_x[i, 3] == 0.0
    # robots with no partner and no obstacle: nothing, and min_s = inf
    assert bv.value[0] == 0.0 and np.isinf(bv.min_s[0])


def test_min_s_ignores_the_lookahead_terms():
    """Look-ahead point inside r_o + ℓ, position outside r_o: not a violation (min_s > 0), but a large B."""
    model = _model()
    q_r = model.reference(0)
    i = 1
    q = _poses(model, q_r, {i: (-0.6, 0.0, 0.0, 1.0)})   # 0.6 m from the obstacle, heading straight at it
    e = model.formation_error(q, q_r)
    partners, mask = _no_partners(model.num_robots)
    bv = evaluate_barrier(model, q, e, q_r, partners, mask, 0.3, DELTA)
    s_pos = _s(0.6, 0.5, 1.5)
    s_la = _s(0.3, 0.8, 1.8)
    assert s_la < 0.0 < s_pos
    assert bv.min_s[i] == pytest.approx(s_pos, rel=1e-12)
    assert bv.value[i] == pytest.approx(float(beta(np.array([s_pos, s_la]), DELTA)[0].sum()), rel=1e-12)
    # a position inside r_o is a violation
    q[i, 0] = -0.45
    e = model.formation_error(q, q_r)
    bv = evaluate_barrier(model, q, e, q_r, partners, mask, 0.3, DELTA)
    assert bv.min_s[i] < 0.0
    # with no constraints at all, min_s = inf and B = 0
    free = _model(obstacles=())
    bv = evaluate_barrier(free, q, free.formation_error(q, q_r), q_r, *_no_partners(free.num_robots), 0.3, DELTA)
    assert np.all(np.isinf(bv.min_s)) and np.all(bv.value == 0.0) and np.all(bv.grad_x == 0.0)


def test_barrier_vanishes_in_formation_away_from_obstacles():
    """B_i(0) = 0 and ∇B_i(0) = 0 when the slot is clear: the barrier term of the policy vanishes at the origin."""
    model = _model(obstacles=((30.0, 5.0, 0.25),))
    q_r = model.reference(0)
    q = _poses(model, q_r, {})
    e = model.formation_error(q, q_r)
    np.testing.assert_allclose(e, 0.0, atol=1e-12)
    m = model.num_robots
    # the robots' own formation partners at 1 m and 2 m are beyond rho_c = 0.9 m
    partners = np.stack([np.delete(q[:, :2], j, axis=0) for j in range(m)])
    bv = evaluate_barrier(model, q, e, q_r, partners, np.ones((m, m - 1)), 0.3, DELTA)
    assert np.all(bv.value == 0.0) and np.all(bv.grad_x == 0.0) and np.all(bv.min_s > 1.0)


# ---------------------------------------------------------------------------------------------- shaped penalty

def test_ipf_is_piecewise_constant_and_apf_vanishes_beyond_rho():
    model = _model()
    m = model.num_robots
    q_r = model.reference(0)
    kappa = 7.0
    partners, mask = _no_partners(m)
    ds = np.linspace(0.5213, 2.4987, 173)        # no grid point on a threshold (0.8, 1.1, 1.5 m)
    ipf0, ipf3, apf0 = [], [], []
    for d in ds:
        q = _poses(model, q_r, {0: (-d, 0.0, np.pi, 1.0)})      # heading away: look-ahead point at d + 0.3
        ipf0.append(shaped_penalty(model, q, partners, mask, 0.0, "ipf", kappa)[0])
        ipf3.append(shaped_penalty(model, q, partners, mask, 0.3, "ipf", kappa)[0])
        apf0.append(shaped_penalty(model, q, partners, mask, 0.0, "apf", kappa)[0])
    ipf0, ipf3, apf0 = map(np.array, (ipf0, ipf3, apf0))
    # IPF: κ per constraint whose distance is below r_t + 0.3 m
    np.testing.assert_array_equal(ipf0, kappa * (ds < 0.8))
    np.testing.assert_array_equal(ipf3, kappa * ((ds < 0.8).astype(float) + (ds + 0.3 < 1.1)))
    # APF: Khatib form inside rho_o, exactly zero beyond, decreasing with the distance
    inside = ds < 1.5
    np.testing.assert_allclose(apf0[inside], 0.5 * kappa * (1 / (ds[inside] - 0.5) - 1.0) ** 2, rtol=1e-12)
    assert np.all(apf0[~inside] == 0.0)
    assert np.all(np.diff(apf0[inside]) < 0.0)
    # "none" is zero, an unknown kind is rejected by name
    q = _poses(model, q_r, {0: (-0.6, 0.0, 0.0, 1.0)})
    assert np.all(shaped_penalty(model, q, partners, mask, 0.3, "none", kappa) == 0.0)
    with pytest.raises(ValueError, match="shaping"):
        shaped_penalty(model, q, partners, mask, 0.3, "quadratic", kappa)


def test_shaped_penalty_robot_pairs_respect_the_mask():
    model = _model(obstacles=())
    m = model.num_robots
    q = _poses(model, model.reference(0), {})
    partners = np.zeros((m, 2, 2))
    mask = np.zeros((m, 2))
    partners[0] = (q[0, :2] + (0.7, 0.0), q[0, :2] + (0.0, 0.85))   # both inside r_c + 0.3 = 0.8? 0.7 yes, 0.85 no
    mask[0, 0] = 1.0
    mask[0, 1] = 1.0
    partners[1, 0] = q[1, :2] + (0.1, 0.0)                            # padding: masked out
    out = shaped_penalty(model, q, partners, mask, 0.3, "ipf", 3.0)
    np.testing.assert_array_equal(out, [3.0, 0.0, 0.0, 0.0])
    apf = shaped_penalty(model, q, partners, mask, 0.3, "apf", 2.0)
    expected = sum(0.5 * 2.0 * (1 / (d - 0.5) - 1 / 0.4) ** 2 for d in (0.7, 0.85))
    assert apf[0] == pytest.approx(expected, rel=1e-9)
    assert np.all(apf[1:] == 0.0)


def _pair_setup(model, i, partner_poses):
    m = model.num_robots
    partners = np.zeros((m, len(partner_poses) + 1, 4))
    mask = np.zeros((m, len(partner_poses) + 1))
    partners[i, :len(partner_poses)] = partner_poses
    mask[i, :len(partner_poses)] = 1.0
    partners[i, -1] = [0.0, 0.0, 0.0, 5.0]                  # padding slot: ignored because its mask is 0
    return partners, mask


def test_speed_aware_pair_term_is_the_position_barrier_when_robots_keep_their_distance():
    """A partner beside robot i driving the same way at the same speed, one moving away: no closing speed, so
    ``robot_braking`` changes nothing (value, ∇_x B, margins, what is sent back) and needs no heading or speed."""
    model = _model(obstacles=())
    q_r = model.reference(0)
    i = 2
    q = _poses(model, q_r, {i: (0.0, 0.0, 0.2, 1.0)})
    e = model.formation_error(q, q_r)
    same = (0.3, 0.55, 0.2, 1.0)                            # 0.63 m, the same velocity
    away = (-0.55, -0.3, 0.2 + np.pi, 0.8)                  # behind, driving away
    partners, mask = _pair_setup(model, i, [same, away])
    ref = evaluate_barrier(model, q, e, q_r, partners[..., :2], mask, 0.3, DELTA)
    new = evaluate_barrier(model, q, e, q_r, partners, mask, 0.3, DELTA, robot_braking=1.0)
    assert ref.value[i] > 0
    np.testing.assert_allclose(new.value, ref.value, rtol=1e-12)
    np.testing.assert_allclose(new.grad_x, ref.grad_x, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(new.min_s, ref.min_s)
    np.testing.assert_array_equal(new.pair_grad, ref.pair_grad)     # (position-only: nothing to send for θ, v)
    assert not new.grad_speed.any()                                  # nothing depends on the speed
    # a closing pair elsewhere in the team makes the speed-aware terms run for everybody: still the same for i
    q[0, 2:] = [0.0, 1.5]
    partners[0, 0] = (q[0, 0] + 1.0, q[0, 1], np.pi, 1.0)
    mask = mask.copy()                                  # (a new mask object, as the network makes)
    mask[0, 0] = 1.0
    ref = evaluate_barrier(model, q, e, q_r, partners[..., :2], mask, 0.3, DELTA)
    new = evaluate_barrier(model, q, e, q_r, partners, mask, 0.3, DELTA, robot_braking=1.0)
    assert new.value[0] > ref.value[0] and new.grad_speed[0] > 0
    assert new.value[i] == pytest.approx(ref.value[i], rel=1e-12)
    np.testing.assert_allclose(new.grad_x[i], ref.grad_x[i], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(new.pair_grad[i, :, :2], ref.pair_grad[i, :, :2], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(new.pair_grad[i, :, 2:], 0.0, atol=1e-12)
    assert new.grad_speed[i] == 0.0


def test_speed_aware_pair_term_brakes_a_robot_closing_fast_and_its_gradients_are_exact():
    """Robot i at 1.8 m/s heading at a partner 1.2 m away (beyond ρ_c = 0.9 m: the position barrier is silent):
    with κ = 1 the term is active — d − c²/(2 a_max) = 1.2 − 3.24/6 = 0.66 m — its ∂B/∂v is positive (braking
    lowers it), ``min_s`` stays the real distance's, and ∇_x B and the derivatives sent to the partner match
    central finite differences."""
    model = _model(obstacles=())
    q_r = model.reference(0)
    i = 2
    q = _poses(model, q_r, {i: (0.0, 0.0, 0.1, 1.8)})
    e = model.formation_error(q, q_r)
    target = (1.2 * np.cos(0.05), 1.2 * np.sin(0.05), 2.5, 0.3)
    partners, mask = _pair_setup(model, i, [target])
    kw = dict(robot_braking=1.0)
    assert evaluate_barrier(model, q, e, q_r, partners[..., :2], mask, 0.3, DELTA).value[i] == 0.0
    bv = evaluate_barrier(model, q, e, q_r, partners, mask, 0.3, DELTA, **kw)
    assert bv.value[i] > 0.1 and bv.grad_speed[i] > 0
    assert bv.min_s[i] == pytest.approx(_s(1.2, 0.5, 0.9), rel=1e-12)
    h = 1e-6
    g = np.zeros(4)
    for a in range(4):                                  # ∇_x B the way the learner uses it (pose from error)
        vals = []
        for sign in (1, -1):
            e2 = e.copy()
            e2[i, a] += sign * h
            q2 = q.copy()
            q2[i] = model.pose_from_error(e2, q[:, :2], q_r)[i]
            vals.append(evaluate_barrier(model, q2, e2, q_r, partners, mask, 0.3, DELTA, **kw).value[i])
        g[a] = (vals[0] - vals[1]) / (2 * h)
    np.testing.assert_allclose(bv.grad_x[i], g, rtol=1e-6, atol=1e-8)
    gp = np.zeros(4)
    for a in range(4):                                  # the partner's share: its own pose, as received
        vals = []
        for sign in (1, -1):
            p2 = partners.copy()
            p2[i, 0, a] += sign * h
            vals.append(evaluate_barrier(model, q, e, q_r, p2, mask, 0.3, DELTA, **kw).value[i])
        gp[a] = (vals[0] - vals[1]) / (2 * h)
    np.testing.assert_allclose(bv.pair_grad[i, 0], gp, rtol=1e-6, atol=1e-8)
    # slower, the term is weaker: at 1 m/s, d − 1/6 = 1.03 m is beyond ρ_c again
    q[i, 3] = 1.0
    assert evaluate_barrier(model, q, model.formation_error(q, q_r), q_r, partners, mask, 0.3, DELTA,
                            **kw).value[i] < bv.value[i]



def _widening_brute(centers, r_o, ell):
    d = np.hypot(*(centers[:, None] - centers[None]).transpose(2, 0, 1)) - r_o[:, None] - r_o[None]
    np.fill_diagonal(d, np.inf)
    return np.minimum(np.where(d < 0.1, np.inf, 0.25 * d).min(axis=1), ell)


def test_the_look_ahead_widening_keeps_l_for_lone_obstacles_and_a_quarter_of_a_narrow_gap():
    # two constraint circles 0.256 m apart (a single-file gate), an overlapping pair and one 0.05 m apart (closed
    # walls: nothing to keep open), one alone
    c = np.array([[0.0, 0.0], [0.0, 1.256], [10.0, 0.0], [10.0, 0.8], [20.0, 0.0], [20.0, 1.05], [30.0, 30.0]])
    r = np.full(7, 0.5)
    w = lookahead_widening(c, r, 0.3)
    assert np.allclose(w, [0.064, 0.064, 0.3, 0.3, 0.3, 0.3, 0.3])
    assert np.array_equal(lookahead_widening(c, r, 0.0), np.zeros(7))
    assert np.array_equal(lookahead_widening(c[:1], r[:1], 0.3), [0.3])


def test_the_look_ahead_widening_equals_the_all_pairs_minimum_on_random_maps():
    rng = np.random.default_rng(7)
    for k in (2, 5, 40, 300):
        c = rng.uniform(0.0, 3.0 * np.sqrt(k), (k, 2))
        r = rng.uniform(0.4, 0.9, k)
        assert np.allclose(lookahead_widening(c, r, 0.3), _widening_brute(c, r, 0.3))


def test_an_obstacle_alone_has_the_same_look_ahead_term_as_before():
    # far from every other obstacle the widening is exactly ℓ, so the circles of the term are r + ℓ and ρ + ℓ
    model = _model([(0.0, 0.0, 0.25), (40.0, 0.0, 0.25)], m=1)
    q = np.array([[-1.3, 0.1, 0.05, 0.8]])
    bv = evaluate_barrier(model, q, np.zeros((1, 4)), np.zeros(4), np.zeros((1, 0, 2)), np.zeros((1, 0)), 0.3,
                          DELTA)
    px, py = q[0, 0] + 0.3 * np.cos(q[0, 2]), q[0, 1] + 0.3 * np.sin(q[0, 2])
    expect = 0.0
    for (x, y), (r, rho) in (((q[0, 0], q[0, 1]), (0.5, 1.5)), ((px, py), (0.8, 1.8))):
        s = ((x ** 2 + y ** 2) - r * r) / (rho * rho - r * r)
        expect += beta(s, DELTA)[0] if s < 1 else 0.0
    assert bv.value[0] == pytest.approx(expect, rel=1e-12)
