"""Oracles for the vectorised team learner (spec §4.2-4.6, §8 tests 6, 8 and 11).

* (6) The critic Ĵ = zᵀ(Ω⁰ + ρΩ¹)z + W²B: the implementation's values, the Ω-form gradient against finite
  differences, and the Ω-form NLMS update against the monomial-weight update of spec §4.3-4.4 written out with an
  explicit feature vector φ(z) = (z_a z_b)_{a≤b}.
* (8) The desired control (20): 2R u + g_iᵀ Σ_{j∈N̄_i} λ_{j→i} against finite differences of
  ‖u_i‖²_R + Σ_{j∈N̄_i} Ĵ_j(x_Nj(τ+1)) with the prediction re-stepped.
* (11) The NLMS steps reduce their losses (exactly by the NLMS factor while nothing saturates).
* The initial weights of spec §4.6 (LQR actor, P critic, L̂⁰) and the random ablation.

The learner computes u^d inside :meth:`TeamLearner.sweep`; the tests read it without touching the learner's code
by wrapping the model so that its ``saturate`` calls are recorded: per stage, the first call is the actor's
ũ_i(τ) and the second the unclipped desired control −½ R⁻¹ g_iᵀ Σ λ (spec §4.5).
"""

from __future__ import annotations

import numpy as np
import pytest

from formation_env import FormationModel, load_scenario, make_scenario
from formation_env.formation import slot_positions
from sldmpc_agents.config import SLDMPCConfig
from sldmpc_agents.learner import StepContext, TeamLearner, Weights
from sldmpc_agents.network import Network

# ---------------------------------------------------------------------------------------------- helpers


class SaturateSpy:
    """A stand-in for the model that records every ``saturate`` argument (everything else is delegated)."""

    def __init__(self, model) -> None:
        self._model = model
        self.calls: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self._model, name)

    def saturate(self, u):
        self.calls.append(np.array(u, copy=True))
        return self._model.saturate(u)


def _sweep_spied(ln, ctx) -> SaturateSpy:
    """One sweep of ``ln`` with its model's ``saturate`` recorded (the spy is removed afterwards)."""
    spy = SaturateSpy(ln.model)
    ln.model = spy
    ln.sweep(ctx)
    ln.model = spy._model
    return spy


def _learner(scn, config: SLDMPCConfig | None = None, seed: int = 0) -> TeamLearner:
    model = FormationModel.from_scenario(scn)
    net = Network(model.graph, model.observation.max_robots)
    net.set_sensing_radius(model.constraints.sensing_radius)
    return TeamLearner(model, config or SLDMPCConfig(), net, rng=np.random.default_rng(seed))


def _context(learner: TeamLearner, k: int, rng, pos: float = 0.05, th: float = 0.03, dv: float = 0.05) -> StepContext:
    """Robots near their slots at step k (small formation error), collision links set as the controller does."""
    model = learner.model
    m = model.num_robots
    q_r = model.reference(k)
    q = np.zeros((m, 4))
    q[:, :2] = slot_positions(q_r[:2], q_r[2], model.offsets) + rng.uniform(-pos, pos, (m, 2))
    q[:, 2] = q_r[2] + rng.uniform(-th, th, m)
    q[:, 3] = q_r[3] + rng.uniform(-dv, dv, m)
    e = model.formation_error(q, q_r)
    learner.net.connect_collision_sets(q[:, :2])
    plan, _ = model.reference_window(k)
    return StepContext(k, q, e, np.tile(q_r[:2], (m, 1)), plan)


def _critic(learner: TeamLearner, w: Weights, xn: np.ndarray, b: np.ndarray, rho: float) -> np.ndarray:
    """Ĵ_i = zᵀ(Ω⁰ + ρΩ¹)z + W²B_i with z = x_Ni / s_x, for every robot (spec §4.3)."""
    z = xn / learner.cfg.scale_x
    return np.einsum("ma,mab,mb->m", z, w.omega0 + rho * w.omega1, z) + w.barrier_weight * b


def _random_critic(learner: TeamLearner, rng, scale: float = 1.0) -> None:
    """Random symmetric critic matrices (on the real neighbourhood entries) on top of the P initialisation."""
    m, n = learner.m, learner.n
    vv = learner.valid[:, :, None] * learner.valid[:, None, :]
    learner.w.omega0 = learner.w.omega0 + learner._sym(rng.uniform(-scale, scale, (m, n, n))) * vv
    learner.w.omega1 = learner._sym(rng.uniform(-scale, scale, (m, n, n))) * vv
    learner.w.barrier_weight = rng.uniform(0.3, 1.2, m)


def _monomials(z: np.ndarray) -> np.ndarray:
    """φ(z) = (z_a z_b)_{a≤b}, written out (row-major upper triangle)."""
    a, b = np.triu_indices(len(z))
    return z[a] * z[b]


def _omega_to_w(om: np.ndarray) -> np.ndarray:
    """Monomial weights of a symmetric Ω: w_aa = Ω_aa, w_ab = 2 Ω_ab (a < b)."""
    a, b = np.triu_indices(om.shape[0])
    return np.where(a == b, 1.0, 2.0) * om[a, b]


def _w_to_omega(w: np.ndarray, n: int) -> np.ndarray:
    a, b = np.triu_indices(n)
    om = np.zeros((n, n))
    om[a, b] = np.where(a == b, 1.0, 0.5) * w
    om[b, a] = om[a, b]
    return om


# Paper geometry at step 135: the leader is at x = -1.25 m, so robot_1's slot (-1.25, 2) is 1.25 m from the
# obstacle at (0, 2) and its look-ahead point 0.95 m: both barrier terms are active for robot_1 only.
NEAR_OBSTACLE_STEP = 135


def _paper(**overrides):
    return load_scenario("paper_sim").replace(**overrides) if overrides else load_scenario("paper_sim")


# ---------------------------------------------------------------------------------------------- (6) critic

def test_critic_values_match_the_implementation_and_the_monomial_form():
    rng = np.random.default_rng(1)
    ln = _learner(_paper(horizon=3))
    _random_critic(ln, rng)
    ctx = _context(ln, NEAR_OBSTACLE_STEP, rng)
    w0 = ln.w.copy()
    xn = ln._neigh(ctx.error)
    bar = ln._barrier(ctx.pose, ctx.error, ctx.plan[0])
    assert bar.value[0] > 0 and np.all(bar.value[1:] == 0)
    j_hist = ln.sweep(ctx)
    np.testing.assert_allclose(j_hist[0], _critic(ln, w0, xn, bar.value, 1.0), rtol=1e-12)
    # zᵀ Ω(w) z = Σ_{a≤b} w_ab z_a z_b on each robot's real neighbourhood
    for i in range(ln.m):
        nr = 4 * len(ln.model.graph.neighborhood(i))
        z = xn[i, :nr] / ln.cfg.scale_x
        phi = _monomials(z)
        value = _omega_to_w(w0.omega0[i, :nr, :nr]) @ phi + _omega_to_w(w0.omega1[i, :nr, :nr]) @ phi \
            + w0.barrier_weight[i] * bar.value[i]
        assert value == pytest.approx(j_hist[0, i], rel=1e-12)


def test_critic_gradient_via_omega_matches_finite_differences():
    """∂Ĵ_i/∂x_j = (2/s_x)[(Ω⁰ + ρΩ¹)z]_j + δ_ij W² ∇B_i; B_i moves with x_i through the inverse map."""
    rng = np.random.default_rng(2)
    ln = _learner(_paper())
    _random_critic(ln, rng)
    ctx = _context(ln, NEAR_OBSTACLE_STEP, rng, pos=0.2, th=0.1, dv=0.2)
    model, w, sx, rho = ln.model, ln.w, ln.cfg.scale_x, 0.35
    q_r = ctx.plan[0]
    xn = ln._neigh(ctx.error)
    bar = ln._barrier(ctx.pose, ctx.error, q_r)
    z = xn / sx
    grad = (2.0 / sx) * np.einsum("mab,mb->ma", w.omega0 + rho * w.omega1, z)
    grad[:, :4] += w.barrier_weight[:, None] * bar.grad_x
    h = 1e-6
    for i in range(ln.m):
        nr = 4 * len(model.graph.neighborhood(i))
        fd = np.zeros(nr)
        for a in range(nr):
            vals = []
            for sgn in (1.0, -1.0):
                if a < 4:   # own state: the pose (and hence B_i) follows through pose_from_error
                    e2 = ctx.error.copy()
                    e2[i, a] += sgn * h
                    q2 = ctx.pose.copy()
                    q2[i] = model.pose_from_error(e2, ctx.pose[:, :2], q_r)[i]
                    xn2 = ln._neigh(e2)
                    b2 = ln._barrier(q2, e2, q_r).value
                else:       # a neighbour's state only enters through z
                    xn2 = xn.copy()
                    xn2[i, a] += sgn * h
                    b2 = bar.value
                vals.append(_critic(ln, w, xn2, b2, rho)[i])
            fd[a] = (vals[0] - vals[1]) / (2 * h)
        np.testing.assert_allclose(grad[i, :nr], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    assert np.abs(bar.grad_x[0]).max() > 0.1          # the barrier part of the gradient was exercised


def _stage0(ln: TeamLearner, ctx: StepContext, u: np.ndarray):
    """Stage-0 data of a sweep recomputed from the learner's pieces: x_N(τ), B(τ), q, x, B at τ+1."""
    xn0 = ln._neigh(ctx.error)
    bar0 = ln._barrier(ctx.pose, ctx.error, ctx.plan[0])
    q1, x1 = ln._predict(ctx.pose, u, ctx, 0)
    xn1 = ln._neigh(x1)
    bar1 = ln._barrier(q1, x1, ctx.plan[1])
    return xn0, bar0, q1, x1, xn1, bar1


def _expected_critic_update(ln, w, i, xn0, b0, u, x1, b1, terminal):
    """Spec §4.4 with explicit monomial features for robot i, horizon N = 1 (stage 0 is terminal, ρ = 1)."""
    cfg, model = ln.cfg, ln.model
    nr = 4 * len(model.graph.neighborhood(i))
    sx, mu = cfg.scale_x, cfg.mu
    z = xn0[i, :nr] / sx
    phi = _monomials(z)
    h = np.concatenate((phi, 1.0 * phi, [b0[i]]))
    wv = np.concatenate((_omega_to_w(w.omega0[i, :nr, :nr]), _omega_to_w(w.omega1[i, :nr, :nr]),
                         [w.barrier_weight[i]]))
    p = model.lqr()[0][i]
    r_bar = xn0[i, :nr] @ model.stage_weight(i) @ xn0[i, :nr] + u[i] @ model.input_weight @ u[i] + mu * b0[i]
    target = r_bar + x1[i] @ p @ x1[i] + mu * b1[i]             # exact terminal cost at τ + 1 = k + N
    eps = target - wv @ h
    step = cfg.q_c1 * eps * h
    eps_t = None
    if terminal is not None:                                   # terminal consistency, previous rollout
        xt, zt, bt = terminal
        phit = _monomials(zt[i, :nr])
        ht = np.concatenate((phit, 0.0 * phit, [bt[i]]))       # ρ = 0 at the terminal stage
        eps_t = xt[i] @ p @ xt[i] + mu * bt[i] - wv @ ht      # with the same (pre-update) weights
        step = step + cfg.q_c2 * eps_t * ht
    norm = 1.0 + h @ h if cfg.normalize else 1.0
    wv = wv + cfg.gamma_c * step / norm
    q = len(phi)
    return (_w_to_omega(wv[:q], nr), _w_to_omega(wv[q:2 * q], nr), max(wv[-1], 0.0), eps, eps_t, h)


@pytest.mark.parametrize("normalize", [True, False])
def test_omega_update_equals_the_monomial_weight_update(normalize):
    rng = np.random.default_rng(3)
    cfg = SLDMPCConfig(normalize=normalize, gamma_c=0.05 if normalize else 1e-4)
    ln = _learner(_paper(horizon=1), cfg)
    _random_critic(ln, rng, scale=0.3)
    ctx = _context(ln, NEAR_OBSTACLE_STEP, rng)
    for sweep in range(2):        # the second sweep adds the terminal-consistency term of the first
        spy = SaturateSpy(ln.model)
        ln.model = spy
        w = ln.w.copy()
        terminal = ln._terminal
        assert (terminal is None) == (sweep == 0)
        ln.sweep(ctx)
        ln.model = spy._model
        u = ln.model.saturate(spy.calls[0])
        xn0, bar0, q1, x1, xn1, bar1 = _stage0(ln, ctx, u)
        for i in range(ln.m):
            nr = 4 * len(ln.model.graph.neighborhood(i))
            om0, om1, bw, *_ = _expected_critic_update(ln, w, i, xn0, bar0.value, u, x1, bar1.value, terminal)
            np.testing.assert_allclose(ln.w.omega0[i, :nr, :nr], om0, rtol=1e-11, atol=1e-11)
            np.testing.assert_allclose(ln.w.omega1[i, :nr, :nr], om1, rtol=1e-11, atol=1e-11)
            assert ln.w.barrier_weight[i] == pytest.approx(bw, rel=1e-11, abs=1e-12)
            # the padding (robots with fewer in-neighbours) is never touched
            pad = np.ones((ln.n, ln.n), bool)
            pad[:nr, :nr] = False
            np.testing.assert_array_equal(ln.w.omega0[i][pad], w.omega0[i][pad])
            np.testing.assert_array_equal(ln.w.omega1[i][pad], w.omega1[i][pad])


# ---------------------------------------------------------------------------------------------- (8) u^d

def _objective_fd(ln, w, ctx, u, i, rho1, terminal, h=1e-6):
    """Central differences of ‖u_i‖²_R + Σ_{j∈N̄_i} Ĵ_j(x_Nj(τ+1)) (or of the own terminal cost)."""
    model = ln.model
    users = list(model.graph.users(i))
    p = model.lqr()[0]
    out = np.zeros(2)
    for c in range(2):
        vals = []
        for sgn in (1.0, -1.0):
            u2 = u.copy()
            u2[i, c] += sgn * h
            q1, x1 = ln._predict(ctx.pose, u2, ctx, 0)
            bar1 = ln._barrier(q1, x1, ctx.plan[1])
            if terminal:
                nxt = x1[i] @ p[i] @ x1[i] + ln.cfg.mu * bar1.value[i]
            else:
                nxt = _critic(ln, w, ln._neigh(x1), bar1.value, rho1)[users].sum()
            vals.append(u2[i] @ model.input_weight @ u2[i] + nxt)
        out[c] = (vals[0] - vals[1]) / (2 * h)
    return out


def _costates(ln, w, x1, xn1, bar1, rho1, terminal):
    """λ_i(τ+1) = Σ_{j∈N̄_i} ∂Ĵ_j/∂x_i from the Ω-form gradient of each listener (spec §4.3, §4.5)."""
    g = ln.model.graph
    sx = ln.cfg.scale_x
    lam = np.zeros((ln.m, 4))
    for i in range(ln.m):
        if terminal:      # the terminal cost is own-state only
            lam[i] = 2.0 * ln.P[i] @ x1[i] + ln.cfg.mu * bar1.grad_x[i]
            continue
        for j in g.users(i):
            blk = g.neighborhood(j).index(i)
            grad_j = (2.0 / sx) * (w.omega0[j] + rho1 * w.omega1[j]) @ (xn1[j] / sx)
            lam[i] += grad_j[4 * blk:4 * blk + 4]
        lam[i] += w.barrier_weight[i] * bar1.grad_x[i]
    return lam


def _g(e: np.ndarray, dt: float) -> np.ndarray:
    """g_i(e) of spec §1.6, (M, 4, 2)."""
    g = np.zeros((len(e), 4, 2))
    g[:, 0, 1], g[:, 1, 1], g[:, 2, 1], g[:, 3, 0] = dt * e[:, 1], -dt * e[:, 0], -dt, -dt
    return g


@pytest.mark.parametrize("horizon", [4, 1])
@pytest.mark.parametrize("step", [0, NEAR_OBSTACLE_STEP])
def test_desired_control_matches_finite_differences(horizon, step):
    """u^d of (20) against FD of the one-step objective ‖u_i‖²_R + Σ_{j∈N̄_i} Ĵ_j(x_Nj(τ+1)), re-stepping the
    prediction (own terminal cost instead when τ+1 = k+N).

    Three checks: (a) the implementation's u^d is −½R⁻¹ g_i(x_i(τ))ᵀ Σ_{j∈N̄_i} λ_{j→i} with the costates of the
    Ω-form critic gradient; (b) with g evaluated at x_i(τ+1) that expression is the exact derivative (FD to
    1e-6): ∂x_i(τ+1)/∂ω_i = Δt [e_y(τ+1), −e_x(τ+1), −1, 0] while ∂x_i(τ+1)/∂a_i = Δt [0, 0, 0, −1], and no
    other robot's x(τ+1) depends on u_i(τ) (explicit Euler: positions at τ+1 do not depend on u(τ));
    (c) the spec's g_i(x_i(τ)) is exact only up to Δt·(e_xy(τ+1) − e_xy(τ)) = O(Δt·(ω e + velocity error)) in
    the ω column, so at a small formation error and small inputs the spec gradient 2R u + g_i(x_i(τ))ᵀ Σλ
    matches the FD one to a few percent of the costate term; the a column is exact.
    """
    rng = np.random.default_rng(4 + step)
    ln = _learner(_paper(horizon=horizon))
    if horizon > 1:
        _random_critic(ln, rng, scale=0.5)       # random neighbour blocks: the reverse-edge costates matter
    ctx = _context(ln, step, rng, pos=0.03, th=0.02, dv=0.03)
    w = ln.w.copy()
    spy = _sweep_spied(ln, ctx)
    u = ln.model.saturate(spy.calls[0])
    ud_raw = spy.calls[1]                          # −½ R⁻¹ g_iᵀ Σ_{j∈N̄_i} λ_{j→i}(τ+1), before clipping
    r = ln.model.r_weights
    rho1 = (horizon - 1) / horizon
    q1, x1 = ln._predict(ctx.pose, u, ctx, 0)
    xn1 = ln._neigh(x1)
    bar1 = ln._barrier(q1, x1, ctx.plan[1])
    lam = _costates(ln, w, x1, xn1, bar1, rho1, terminal=horizon == 1)
    dt = ln.model.dt
    g_now, g_next = _g(ctx.error, dt), _g(x1, dt)
    np.testing.assert_allclose(g_now, ln.model.error_model(ctx.error, ctx.k)[1], rtol=1e-15)
    # (a) the implementation's desired control is eq. (20) summed over N̄_i
    np.testing.assert_allclose(-2.0 * r * ud_raw, np.einsum("mab,ma->mb", g_now, lam), rtol=1e-9, atol=1e-15)
    for i in range(ln.m):
        fd = _objective_fd(ln, w, ctx, u, i, rho1, terminal=horizon == 1)
        # (b) exact derivative with g at τ+1
        exact = 2.0 * r * u[i] + g_next[i].T @ lam[i]
        np.testing.assert_allclose(exact, fd, rtol=1e-5, atol=1e-9 * np.abs(fd).max())
        # (c) the spec's gradient: exact a column, a few percent of the costate term in the ω column
        spec = 2.0 * r * (u[i] - ud_raw[i])
        assert spec[0] == pytest.approx(fd[0], rel=1e-5, abs=1e-12)
        costate_term = np.linalg.norm(fd - 2.0 * r * u[i])
        assert abs(spec[1] - fd[1]) <= 0.03 * costate_term, (i, spec, fd, costate_term)
    if step == NEAR_OBSTACLE_STEP:
        assert bar1.value[0] > 0.0 and np.abs(bar1.grad_x[0]).max() > 0.1    # λ includes W² ∇B at τ+1


def test_desired_control_includes_the_costates_of_the_listeners():
    """The paper's literal (20) sums over N_i; summing the agent's own costate only would give a visibly
    different u^d for robots that others listen to. The implementation's u^d matches the N̄_i sum, not that."""
    rng = np.random.default_rng(5)
    ln = _learner(_paper(horizon=4))
    _random_critic(ln, rng, scale=0.5)
    i = 0                                          # robot_1: robots 2 and 3 listen to it
    sx = ln.cfg.scale_x
    for j in ln.model.graph.out_neighbors(i):      # the listeners weigh robot_1's error like their own
        b = 4 * ln.model.graph.neighborhood(j).index(i)
        ln.w.omega0[j, b:b + 4, b:b + 4] += sx * sx * ln.P[i]
    ctx = _context(ln, 0, rng, pos=0.03, th=0.02, dv=0.03)
    w = ln.w.copy()
    spy = _sweep_spied(ln, ctx)
    u = ln.model.saturate(spy.calls[0])
    q1, x1 = ln._predict(ctx.pose, u, ctx, 0)
    xn1 = ln._neigh(x1)
    bar1 = ln._barrier(q1, x1, ctx.plan[1])
    assert len(ln.model.graph.users(i)) == 3
    rho1 = 0.75
    own = (2 / sx) * ((w.omega0[i] + rho1 * w.omega1[i]) @ (xn1[i] / sx))[:4] + w.barrier_weight[i] * bar1.grad_x[i]
    g_now = _g(ctx.error, ln.model.dt)[i]
    lam = _costates(ln, w, x1, xn1, bar1, rho1, terminal=False)[i]
    implemented = -2.0 * ln.model.r_weights * spy.calls[1][i]
    np.testing.assert_allclose(implemented, g_now.T @ lam, rtol=1e-9)
    assert np.linalg.norm(g_now.T @ own - implemented) > 0.1 * np.linalg.norm(implemented)


# ---------------------------------------------------------------------------------------------- (11) NLMS

@pytest.mark.parametrize("normalize", [True, False])
def test_critic_step_reduces_the_squared_td_error(normalize):
    """Horizon 1: the stage target is the exact terminal cost, so the semi-gradient step is the true gradient
    step of ε² and the error shrinks by exactly the NLMS factor 1 − γ_c ‖h‖²/(1 + ‖h‖²) (raw: 1 − γ_c ‖h‖²)."""
    rng = np.random.default_rng(6)
    gamma = 0.05 if normalize else 1e-4
    ln = _learner(_paper(horizon=1), SLDMPCConfig(normalize=normalize, gamma_c=gamma, gamma_a=0.0, gamma_L=0.0))
    ctx = _context(ln, NEAR_OBSTACLE_STEP, rng, pos=0.3, th=0.2, dv=0.3)
    w = ln.w.copy()
    spy = _sweep_spied(ln, ctx)
    u = ln.model.saturate(spy.calls[0])
    xn0, bar0, q1, x1, xn1, bar1 = _stage0(ln, ctx, u)
    mu = ln.cfg.mu
    # paper_sim: Q_i = I, R_i = I
    target = (np.sum(xn0 * xn0, axis=1) + np.sum(u * u, axis=1) + mu * bar0.value
              + np.einsum("ma,mab,mb->m", x1, ln.P, x1) + mu * bar1.value)
    before = target - _critic(ln, w, xn0, bar0.value, 1.0)
    after = target - _critic(ln, ln.w, xn0, bar0.value, 1.0)
    for i in range(ln.m):
        *_, eps, _, h = _expected_critic_update(ln, w, i, xn0, bar0.value, u, x1, bar1.value, None)
        assert eps == pytest.approx(before[i], rel=1e-10)
        hh = h @ h
        factor = 1.0 - gamma * hh / (1.0 + hh) if normalize else 1.0 - gamma * hh
        assert 0.0 < factor < 1.0
        assert after[i] == pytest.approx(factor * before[i], rel=1e-8)
        assert after[i] ** 2 < before[i] ** 2
    # the actor was frozen (γ_a = γ_L = 0)
    np.testing.assert_array_equal(ln.w.actor, w.actor)
    np.testing.assert_array_equal(ln.w.gain, w.gain)


def test_combined_critic_loss_decreases_with_the_terminal_term():
    """Second sweep (the terminal-consistency term is on): q_c1 ε² + q_c2 (ε^T)² decreases for a small γ_c."""
    rng = np.random.default_rng(7)
    ln = _learner(_paper(horizon=1), SLDMPCConfig(gamma_c=0.01, gamma_a=0.0, gamma_L=0.0))
    _random_critic(ln, rng, scale=0.3)
    ctx = _context(ln, NEAR_OBSTACLE_STEP, rng)
    ln.sweep(ctx)
    term = ln._terminal
    w = ln.w.copy()
    ln.sweep(ctx)
    u = ln.model.saturate(ln._actor(ctx.error, ln._barrier(ctx.pose, ctx.error, ctx.plan[0]).grad_x,
                                    1.0, w)[0])
    xn0, bar0, q1, x1, xn1, bar1 = _stage0(ln, ctx, u)
    cfg = ln.cfg

    def loss(weights):
        out = np.zeros(ln.m)
        for i in range(ln.m):
            _, _, _, eps, eps_t, _ = _expected_critic_update(ln, weights, i, xn0, bar0.value, u, x1, bar1.value, term)
            out[i] = cfg.q_c1 * eps ** 2 + cfg.q_c2 * eps_t ** 2
        return out

    before, after = loss(w), loss(ln.w)
    assert np.all(after < before)


def test_actor_step_reduces_the_desired_control_error():
    """‖u^d − u‖² with u^d held fixed (semi-gradient): the W_a and L̂ steps shrink ε_a by exactly
    1 − γ_a ‖σ‖²/(1 + ‖σ‖²) − γ_L ‖∇B‖²/(1 + ‖∇B‖²) while nothing saturates."""
    rng = np.random.default_rng(8)
    ga, gl = 0.02, 0.01
    ln = _learner(_paper(horizon=1), SLDMPCConfig(gamma_c=0.0, gamma_a=ga, gamma_L=gl))
    ctx = _context(ln, NEAR_OBSTACLE_STEP, rng, pos=0.3, th=0.2, dv=0.3)
    w = ln.w.copy()
    spy = _sweep_spied(ln, ctx)
    u_raw = spy.calls[0]
    ud = ln.model.saturate(spy.calls[1])
    xn0 = ln._neigh(ctx.error)
    bar0 = ln._barrier(ctx.pose, ctx.error, ctx.plan[0])
    u_old, sig = ln._actor(ctx.error, bar0.grad_x, 1.0, w)
    np.testing.assert_allclose(u_old, ln.model.saturate(u_raw), rtol=1e-12)
    u_new, _ = ln._actor(ctx.error, bar0.grad_x, 1.0, ln.w)
    before = np.sum((ud - u_old) ** 2, axis=1)
    after = np.sum((ud - u_new) ** 2, axis=1)
    moved = before > 1e-20
    assert moved.sum() >= ln.m - 1
    assert np.all(after[moved] < before[moved])
    s2 = np.sum(sig * sig, axis=1)
    g2 = np.sum(bar0.grad_x ** 2, axis=1)
    factor = 1.0 - ga * s2 / (1.0 + s2) - gl * g2 / (1.0 + g2)
    free = np.all(np.abs(u_raw) < ln.model.u_max, axis=1) & np.all(np.abs(u_new) < ln.model.u_max, axis=1)
    assert free.sum() >= ln.m - 1
    np.testing.assert_allclose((ud - u_new)[free], factor[free, None] * (ud - u_old)[free], rtol=1e-9, atol=1e-14)
    # the barrier gain moved exactly for the robots with an active barrier (robot_1 among them)
    active = np.abs(bar0.grad_x).max(axis=1) > 0
    assert active[0]
    np.testing.assert_array_equal(np.any(ln.w.gain != w.gain, axis=(1, 2)), active)
    # the critic was frozen (γ_c = 0)
    np.testing.assert_array_equal(ln.w.omega0, w.omega0)


# ---------------------------------------------------------------------------------------------- initial weights

def test_lqr_initialisation_reproduces_the_lqr_policy_and_the_p_critic():
    cfg = SLDMPCConfig(init_noise=0.0)
    ln = _learner(_paper(), cfg)
    w, sx, m = ln.w, cfg.scale_x, ln.m
    p, k = ln.model.lqr()
    rng = np.random.default_rng(9)
    e = rng.uniform(-1e-3, 1e-3, (m, 4))
    for rho in (1.0, 0.3):                                  # the ρ-half of the actor starts at zero
        u, _ = ln._actor(e, np.zeros((m, 4)), rho, w)
        np.testing.assert_allclose(u, np.einsum("mab,mb->ma", k, e), rtol=1e-5, atol=1e-12)
    for i in range(m):
        np.testing.assert_allclose(w.omega0[i, :4, :4], sx * sx * p[i], rtol=1e-14)
    own = np.zeros((ln.n, ln.n), bool)
    own[:4, :4] = True
    assert np.all(w.omega0[:, ~own] == 0.0)
    assert np.all(w.omega1 == 0.0)
    np.testing.assert_array_equal(w.barrier_weight, np.full(m, cfg.mu))
    # Ĵ⁰ = x_iᵀ P_i x_i at ρ = 1 and at the terminal stage
    j = _critic(ln, w, ln._neigh(e), np.zeros(m), 1.0)
    np.testing.assert_allclose(j, np.einsum("ma,mab,mb->m", e, p, e), rtol=1e-12)
    # L̂⁰ of spec §4.6 with the turn preference σ_i
    sigma = ln.model.turn_preference
    for i in range(m):
        np.testing.assert_array_equal(w.gain[i], [[0.3, 0.0, 0.0, 1.0], [-sigma[i], 1.0, 1.0, 0.0]])
    assert set(sigma) == {1.0, -1.0}
    # the learner starts from a copy of the initial weights
    assert w.actor is not ln.initial.actor
    np.testing.assert_array_equal(w.actor, ln.initial.actor)


def test_lqr_initialisation_noise_is_bounded_and_respects_the_padding():
    cfg = SLDMPCConfig(init_noise=0.02)
    ln = _learner(_paper(), cfg)
    ref = _learner(_paper(), SLDMPCConfig(init_noise=0.0))
    w = ln.w
    valid2 = np.concatenate((ln.valid, ln.valid), axis=1)
    assert np.abs(w.actor - ref.w.actor).max() <= 0.02
    assert np.abs(w.actor - ref.w.actor).max() > 0.01
    assert np.all(w.actor[valid2 == 0] == 0.0)              # robots 1-2 have one in-neighbour: a padded slot
    assert np.any(ln.valid == 0)
    for om in (w.omega0, w.omega1):
        np.testing.assert_array_equal(om, np.transpose(om, (0, 2, 1)))
        vv = ln.valid[:, :, None] * ln.valid[:, None, :]
        assert np.all(om[vv == 0] == 0.0)
    assert np.abs(w.omega0 - ref.w.omega0).max() <= 0.02 + 1e-12


def test_random_initialisation_ablation_has_finite_weights_of_the_right_shapes():
    scn = make_scenario(6, graph="paper")
    cfg = SLDMPCConfig(init="random", random_init_scale=0.05)
    ln = _learner(scn, cfg, seed=11)
    w, m = ln.w, 6
    n = 4 * (1 + ln.model.graph.max_in_degree)
    assert w.actor.shape == (m, 2 * n, 2)
    assert w.gain.shape == (m, 2, 4)
    assert w.omega0.shape == w.omega1.shape == (m, n, n)
    assert w.barrier_weight.shape == (m,)
    assert w.finite()
    assert np.abs(w.actor).max() <= 0.05 and np.abs(w.actor).max() > 0.03
    assert np.abs(w.omega0).max() <= 0.05 and np.abs(w.omega1).max() <= 0.05
    assert np.all(w.barrier_weight >= 0.0) and np.all(w.barrier_weight <= 0.05)
    np.testing.assert_array_equal(w.omega0, np.transpose(w.omega0, (0, 2, 1)))
    np.testing.assert_array_equal(w.gain, ln.initial_gain())        # L̂ = L̂⁰ also in the ablation
    # not the LQR actor, and seeded
    assert not np.allclose(w.actor, _learner(scn, SLDMPCConfig(init_noise=0.0)).w.actor, atol=0.1)
    np.testing.assert_array_equal(w.actor, _learner(scn, cfg, seed=11).w.actor)
    # a forward pass with these weights stays finite
    rng = np.random.default_rng(12)
    ctx = _context(ln, 0, rng)
    assert np.isfinite(ln.forward(ctx))


@pytest.mark.parametrize("scenario, overrides", [("paper_sim", {}), ("paper_real", {}),
                                                ("paper_sim", {"integrator": "semi_implicit",
                                                               "limits": {"speed_min": 0.0, "speed_max": 1.2}})])
def test_compiled_prediction_equals_the_model_path(scenario, overrides):
    """The learner's compiled stage (its hot path) gives the numbers of the published model's own functions,
    model.predict followed by model.formation_error of eq. (23) (and the slot shift of a detour)."""
    import formation_env as fe
    from sldmpc_agents.controller import SLDMPC
    from sldmpc_agents.learner import StepContext, shifted_error

    env = fe.parallel_env(scenario, duration=2.0, **overrides)
    ctrl = SLDMPC.from_env(env)
    obs, _ = env.reset(seed=0)
    ctrl.reset(0)
    for _ in range(5):
        obs, *_ = env.step(ctrl.act(obs))
    lrn = ctrl.learner
    model = env.model
    ob = model.observation.unpack(np.stack([obs[a] for a in model.agents]))
    plan = model.reference_window(5)[0]
    rng = np.random.default_rng(1)
    shift = rng.normal(0, 0.2, (len(plan), model.num_robots, 2))
    for with_shift in (False, True):
        ctx = StepContext(5, ob.pose, ob.error, ob.reference[:, :2], plan, slot_shift=shift if with_shift else None)
        for stage in range(model.horizon):
            u = rng.uniform(-3, 3, (model.num_robots, 2))
            q = ob.pose + rng.normal(0, 0.3, ob.pose.shape)
            q_k, x_k = lrn._predict(q, u, ctx, stage)
            q_ref = model.predict(q, u)
            pr = ctx.leader_pos + (plan[stage + 1, :2] - plan[0, :2])
            x_ref = model.formation_error(q_ref, plan[stage + 1], neighbor_q=q_ref[model.graph.edge_src], p_r=pr)
            if with_shift:
                x_ref = shifted_error(x_ref, q_ref[:, 2], shift[stage + 1])
            np.testing.assert_allclose(q_k, q_ref, atol=1e-12)
            np.testing.assert_allclose(x_k, x_ref, atol=1e-10)


def test_prediction_costate_gradient_matches_finite_differences():
    """costate_gradient="prediction" evaluates g's ω column at x_i(τ+1): the exact derivative of the prediction."""
    import formation_env as fe
    from sldmpc_agents.controller import SLDMPC, SLDMPCConfig
    from sldmpc_agents.learner import StepContext

    env = fe.parallel_env("paper_sim", duration=2.0)
    ctrl = SLDMPC.from_env(env, SLDMPCConfig(costate_gradient="prediction"))
    obs, _ = env.reset(seed=0)
    ob = env.model.observation.unpack(np.stack([obs[a] for a in env.model.agents]))
    lrn = ctrl.learner
    ctx = StepContext(0, ob.pose, ob.error, ob.reference[:, :2], env.model.reference_window(0)[0])
    u = np.random.default_rng(0).uniform(-1, 1, (8, 2))
    q1, x1 = lrn._predict(ob.pose, u, ctx, 0)
    h = 1e-6
    up = u.copy()
    up[:, 1] += h
    _, x1p = lrn._predict(ob.pose, up, ctx, 0)
    fd = (x1p - x1) / h                                   # ∂x_i(τ+1)/∂ω_i (own robot; Euler: no cross terms)
    dt = env.model.dt
    exact = np.stack((dt * x1[:, 1], -dt * x1[:, 0], np.full(8, -dt), np.zeros(8)), axis=1)
    np.testing.assert_allclose(fd, exact, atol=1e-6)
    with pytest.raises(ValueError, match="costate_gradient"):
        SLDMPCConfig(costate_gradient="other")
