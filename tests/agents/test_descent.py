"""The descent learner (sldmpc_agents/descent.py): exact gradients, guaranteed decrease, the guard that resolves
conflicts, the shield, offline training, and the relative features."""

from __future__ import annotations

import numpy as np
import pytest

import formation_env
from formation_env.evaluation import rollout
from formation_env.metrics import episode_metrics
from formation_env.runner import run_episode
from sldmpc_agents.barrier import evaluate_barrier
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig, train_offline
from sldmpc_agents.features import relative_features
from sldmpc_agents.learner import StepContext
from sldmpc_agents.network import Network


def _context(ctrl, env, pose, k=0):
    model = env.model
    err = model.formation_error(pose, model.reference(k))
    ctx = StepContext(k, pose, err, np.tile(model.reference(k)[:2], (model.num_robots, 1)),
                      model.reference_window(k)[0])
    ctrl.network.connect_collision_sets(pose[:, :2])
    return ctx


def _fd(f, shape, h=1e-6):
    out = np.zeros(shape)
    for idx in np.ndindex(shape):
        p = np.zeros(shape)
        p[idx] = h
        out[idx] = (f(p) - f(-p)) / (2 * h)
    return out


@pytest.mark.parametrize("braking", [0.0, 0.5])
def test_open_loop_gradient_matches_finite_differences_with_active_barriers(braking):
    """Robot 1 next to an obstacle, robots 2 and 3 inside each other's activation radius: every term of J̄_N
    (formation errors of listeners, inputs, obstacle and pair barriers, terminal cost) is in play. With the
    speed-aware pair term, robot 2 drives at robot 3 fast, so the term's heading and speed derivatives (own and,
    sent back, the partner's) are in play too."""
    env = formation_env.parallel_env(formation_env.make_scenario(num_robots=4, obstacles=[(1.0, 1.2, 0.25)]))
    env.reset(seed=0)
    ctrl = SLDMPC.from_env(env, config=SLDMPCConfig(robot_braking=braking))
    pose = env.world.poses.copy()
    pose[0, :2] = [0.2, 1.4]
    pose[1, :2] = pose[2, :2] + [0.3, 0.45]
    if braking:
        pose[1, 2:] = [np.arctan2(-0.45, -0.3) + 0.2, 1.6]
        pose[2, 2:] = [0.3, 0.8]
    ctx = _context(ctrl, env, pose)
    ln = ctrl.learner
    ro = ln.rollout(ctx, record=True)
    assert ro.margins.min() < 1.0                       # constraints are active along the prediction
    if braking:                                         # the closing pair's speed matters to the barrier
        assert np.abs(ro.bars[1].grad_speed[1:3]).max() > 1e-2
    u = np.array(ro.u)
    assert ln.sequence_cost(ctx, u) == pytest.approx(ro.total, rel=1e-12)
    g = ln.gradient(ctx, ro)
    fd = _fd(lambda p: ln.sequence_cost(ctx, u + p), u.shape)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_closed_loop_gradient_matches_finite_differences():
    """With the policy in the loop (random actor weights), ∂J̄_N/∂ũ includes the feedback through x_Ni."""
    env = formation_env.parallel_env(formation_env.make_scenario(num_robots=6, obstacles=[(30.0, 1.2, 0.25)]))
    env.reset(seed=0)
    ctrl = SLDMPC.from_env(env)
    ln = ctrl.learner
    rng = np.random.default_rng(0)
    ln.w.actor += rng.normal(0, 0.3, ln.w.actor.shape) * (ln.w.actor != 0)
    ctx = _context(ctrl, env, env.world.poses.copy())
    ro = ln.rollout(ctx, record=True)
    g = ln.gradient(ctx, ro, closed_loop=True)
    fd = _fd(lambda p: ln.rollout(ctx, perturb=p).total, g.shape)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    # and it differs from the open-loop one (the feedback matters)
    assert np.abs(g - ln.gradient(ctx, ro)).max() > 1e-3 * np.abs(g).max()


@pytest.mark.parametrize("everywhere", [False, True])
def test_accepted_updates_only_lower_the_horizon_cost_and_keep_margins(everywhere):
    """The start transient of S1 (robots close to each other, so they learn under the default too)."""
    env = formation_env.parallel_env("paper_sim", duration=6.0)
    ctrl = SLDMPC.from_env(env, SLDMPCConfig(learn_near_constraints=not everywhere))
    rollout(env, ctrl, seed=0)
    log = np.array(ctrl.learner.log)
    st = ctrl.stats()
    assert st["descent_accepted"] > 20 and st["descent_decrease"] > 0
    assert np.all(log[:, 2] <= log[:, 1])               # Theorem 1's monotone decrease, step by step
    assert (log[:, 2] < log[:, 1]).sum() > (50 if everywhere else 15)
    assert st["predicted_violations_accepted"] == 0 and st["weights_finite"]


def test_learning_lowers_the_closed_loop_cost_below_u0_on_the_paper_start():
    """What learning adds, on the first 20 s of the fixed start (the start transient and the first obstacle)."""
    costs = {}
    for learner in ("descent", "none"):
        env = formation_env.parallel_env("paper_sim", duration=20.0)
        traj = rollout(env, SLDMPC.from_env(env, SLDMPCConfig(learner=learner)), seed=0)
        met = episode_metrics(traj, env.model, scenario="paper_sim", controller=learner, mode="online", seed=0)
        assert met["collisions"] == 0 and met["constraint_violations"] == 0
        costs[learner] = met["closed_loop_cost"]
    assert costs["descent"] < 0.95 * costs["none"]


@pytest.mark.parametrize("reverse", [0.0, 0.5])
@pytest.mark.parametrize("v0", [0.5, 3.5, -1.0])
def test_conflict_plans_keep_the_speed_in_its_band(v0, reverse):
    """An open-loop plan of full throttle (or full reverse) is predicted within [−reverse, v_ref + margin]
    (by default no reverse at all: the plan brakes to a stop); a robot outside the band is brought back into it
    at the acceleration limit."""
    env = formation_env.parallel_env(formation_env.make_scenario(num_robots=3, obstacles=[]))
    env.reset(seed=0)
    cfg = SLDMPCConfig(plan_speed_margin=0.5, plan_reverse_speed=reverse)
    ctrl = SLDMPC.from_env(env, cfg)
    ln = ctrl.learner
    pose = env.world.poses.copy()
    pose[:, 3] = v0
    ctx = _context(ctrl, env, pose)
    v_ref, amax, dt = ctx.plan[0, 3], env.model.u_max[0], env.model.dt
    for sign in (1.0, -1.0):
        seq = np.zeros((ln.horizon, 3, 2))
        seq[..., 0] = sign * amax
        ro = ln.rollout(ctx, record=True, sequence=seq)
        v = np.array([q[:, 3] for q in ro.q])
        expect = [v0]
        for _ in range(ln.horizon):
            hi, lo = v_ref + 0.5, -reverse
            a = np.clip(sign * amax, np.clip((lo - expect[-1]) / dt, -amax, amax),
                        np.clip((hi - expect[-1]) / dt, -amax, amax))
            expect.append(expect[-1] + dt * a)
        np.testing.assert_allclose(v, np.tile(np.array(expect)[:, None], (1, 3)), atol=1e-12)
        assert v[-1].max() <= v_ref + 0.5 + 1e-9 and v[-1].min() >= min(-reverse, v0) - 1e-9
        if v0 >= 0:
            assert v.min() >= -reverse - 1e-9
    assert SLDMPCConfig().plan_reverse_speed == 0.0
    with pytest.raises(ValueError, match="plan_reverse_speed"):
        SLDMPCConfig(plan_reverse_speed=-0.1)


def test_guard_resolves_the_seed_11_conflict_without_halting():
    """The random start of seed 11 puts a fast robot right behind a slow one in its lane: the old guard braked
    everyone for the whole episode (final ε_p 57.6 m). u⁰ with the guard must now finish in formation, with no
    contact, by resolving the conflict (plans) rather than by stopping."""
    env = formation_env.parallel_env("paper_sim", initial={"kind": "random"})
    ctrl = SLDMPC.from_env(env, SLDMPCConfig(learner="none"))
    traj = rollout(env, ctrl, seed=11)
    met = episode_metrics(traj, env.model, scenario="paper_sim", controller="u0", mode="online", seed=11)
    st = ctrl.stats()
    assert met["collisions"] == 0 and met["final_formation_error_m"] <= 0.10
    assert st["guard_plans"] > 0 and st["guard_unsafe"] == 0


def test_shield_keeps_the_frozen_weights_and_is_collision_free_where_the_frozen_policy_is_not():
    """Two robots in one lane, the chaser fast: the frozen u⁰ with the position-only pair barrier drives inside
    r_c; behind the shield it does not, and the weights never change (the shield decides per step). With the
    deployed default, the speed-aware pair term, the frozen policy alone brakes in time."""
    scn = formation_env.make_scenario(2, columns=1, duration=6.0, initial={
        "kind": "fixed", "poses": [[-9.6, 1.0, 0.0, 1.6], [-8.5, 1.05, 0.0, 0.1]]})
    out = {}
    for mode, braking in (("offline", 0.0), ("shielded", 0.0), ("offline", None)):
        env = formation_env.parallel_env(scn)
        ctrl = SLDMPC.from_env(env, SLDMPCConfig(robot_braking=braking), mode=mode)
        w0 = ctrl.weights.copy()
        traj = rollout(env, ctrl, seed=0)
        out[mode, braking] = episode_metrics(traj, env.model, scenario="chase", controller="s", mode=mode,
                                             seed=0), ctrl
        for name in ("actor", "gain", "obstacle"):
            np.testing.assert_array_equal(getattr(ctrl.weights, name), getattr(w0, name))
    assert out["offline", 0.0][0]["robot_constraint_violations"] > 0
    assert out["shielded", 0.0][0]["robot_constraint_violations"] == 0
    assert out["shielded", 0.0][1].stats()["shield_interventions"] > 0
    deployed = out["offline", None]
    assert deployed[1].config.robot_braking == 1.0
    assert deployed[0]["robot_constraint_violations"] == 0 and deployed[0]["min_robot_distance_m"] > 0.5


def test_offline_training_is_seeded_and_returns_a_frozen_policy(tmp_path):
    kw = dict(episodes=1, seed=5, progress=False, training_overrides={"duration": 3.0}, validation_episodes=0)
    a = train_offline("paper_real", **kw)
    b = train_offline("paper_real", **kw)
    assert a.mode == "offline" and len(a.training_history) == 1
    init = SLDMPC.from_env(formation_env.parallel_env("paper_real"), seed=5).weights
    assert np.abs(a.weights.actor - init.actor).max() > 0               # it learned something
    for name in ("actor", "gain", "obstacle"):
        np.testing.assert_array_equal(getattr(a.weights, name), getattr(b.weights, name))
    path = a.save(tmp_path / "p.npz")
    env = formation_env.parallel_env("paper_real")
    back = SLDMPC.load(path, env)
    np.testing.assert_array_equal(back.weights.obstacle, a.weights.obstacle)


def test_validated_training_keeps_only_changes_that_help_the_frozen_policy():
    """Each episode's weight change is kept only if the frozen policy scores better on the validation
    episodes (violations, then formation misses, then mean J_cl), so the recorded score never rises; the
    recorded score is what the returned policy really gets when deployed on those episodes."""
    ctrl = train_offline("paper_real", episodes=4, seed=2, progress=False, validation_episodes=2,
                         training_overrides={"duration": 6.0})
    hist = ctrl.validation_history
    search = [r for r in hist if r.get("gain_scale") is not None]
    episodes = [r for r in hist if r.get("gain_scale") is None]
    assert [r["episode"] for r in episodes] == [0, 1, 2, 3, 4] and len(ctrl.validation_cases) == 2
    # first u⁰, then the L̂ scale search (halvings until one is not better, at most 5), then the episodes
    assert hist[1:1 + len(search)] == search and 1 <= len(search) <= 5
    assert [r["gain_scale"] for r in search] == [0.5 ** (k + 1) for k in range(len(search))]
    acc = [r["accepted"] for r in search]
    assert acc == sorted(acc, reverse=True) and (len(search) == 5 or not acc[-1])
    key = lambda r: (r["violations"], r["misses"], r["cost"])       # noqa: E731
    keys = [key(r) for r in hist]
    assert all(b <= a for a, b in zip(keys, keys[1:]))
    for a, b, r in zip(keys, keys[1:], hist[1:]):
        assert r["accepted"] == (b < a)
        if "tried" in r:
            assert r["accepted"] == (key(r["tried"]) < a)
        else:
            assert (r["alpha"] in (1.0, 0.5, 0.25)) == r["accepted"]
    init = SLDMPC.from_env(formation_env.parallel_env("paper_real"), seed=2).weights
    changed = np.abs(ctrl.weights.actor - init.actor).max() > 0
    assert changed == any(r["accepted"] for r in episodes[1:])
    if not changed:                  # then L̂ is u⁰'s at the scale the search kept
        scale = min((r["gain_scale"] for r in search if r["accepted"]), default=1.0)
        np.testing.assert_allclose(ctrl.weights.gain, init.gain * scale)
    costs = []
    for reset_seed, obst in ctrl.validation_cases:            # the scenario's own plant: delays, noise, RK4
        env = formation_env.parallel_env("paper_real", initial={"kind": "random"}, duration=6.0, obstacles=obst)
        ctrl.set_model(env.model)
        costs.append(episode_metrics(rollout(env, ctrl, seed=reset_seed), env.model)["closed_loop_cost"])
    assert np.mean(costs) == pytest.approx(hist[-1]["cost"], rel=1e-12)
    with pytest.raises(ValueError, match="validation_episodes"):
        train_offline("paper_real", episodes=1, validation_episodes=-1, progress=False)
    with pytest.raises(ValueError, match="validation_margin"):
        train_offline("paper_real", episodes=1, validation_margin=-0.1, progress=False)
    with pytest.raises(ValueError, match="gain_search"):
        train_offline("paper_real", episodes=1, gain_search=-1, progress=False)


def test_fused_relative_features_equal_the_reference_and_vanish_far_away():
    scn = formation_env.make_scenario(num_robots=6, obstacles=[(0.5, 1.0, 0.25), (2, 0, 0.4)])
    env = formation_env.parallel_env(scn)
    env.reset(seed=0)
    ctrl = SLDMPC.from_env(env)
    rng = np.random.default_rng(0)
    q = env.world.poses.copy()
    q[:, :2] = rng.uniform(-1, 3, (6, 2))
    q[:, 2] = rng.uniform(-3, 3, 6)
    ctrl.network.connect_collision_sets(q[:, :2])
    partners = ctrl.network.gather("collision", q[:, :2])
    model = env.model
    e = model.formation_error(q, model.reference(0))
    bv = evaluate_barrier(model, q, e, model.reference(0), partners, ctrl.network.partner_mask, 0.3, 0.05, (2.0, 0.4))
    c = model.constraints
    ref = relative_features(q, c.obstacle_centers, c.obstacle_constraint_radii, partners, ctrl.network.partner_mask,
                            2.0, c.robot_constraint_radius, 0.4)
    np.testing.assert_allclose(bv.features, ref, rtol=1e-13, atol=1e-13)
    assert np.abs(ref).max() > 0.1
    far = q.copy()
    far[:, 0] += 100.0
    far[:, :2] += np.arange(6)[:, None] * 5.0            # robots 5 m apart, obstacles 100 m away
    ctrl.network.connect_collision_sets(far[:, :2])
    f2 = relative_features(far, c.obstacle_centers, c.obstacle_constraint_radii,
                           ctrl.network.gather("collision", far[:, :2]), ctrl.network.partner_mask, 2.0,
                           c.robot_constraint_radius, 0.4)
    assert np.all(f2 == 0.0)


def test_reverse_deliveries_equal_per_robot_sums():
    model = formation_env.FormationModel.from_scenario(formation_env.load_scenario("paper_sim"))
    g = model.graph
    net = Network(g, max_partners=3)
    rng = np.random.default_rng(2)
    pos = rng.uniform(0, 3, (g.num_robots, 2))
    net.set_sensing_radius(1.5)
    net.connect_collision_sets(pos)
    v = rng.standard_normal((g.num_robots, 2))
    got = net.reverse_sum(v)
    for i in range(g.num_robots):
        np.testing.assert_allclose(got[i], sum((v[j] for j in g.out_neighbors(i)), np.zeros(2)), atol=1e-14)
    blocks = rng.standard_normal((g.num_robots, net.max_partners, 2))
    got = net.collision_reverse_sum(blocks)
    for i in range(g.num_robots):
        want = np.zeros(2)
        for j in range(g.num_robots):
            for c in range(net.max_partners):
                if net.partner_index[j, c] == i:
                    want += blocks[j, c]
        np.testing.assert_allclose(got[i], want, atol=1e-14)


def test_registry_has_the_reference_controllers():
    from formation_env import registry
    env = formation_env.parallel_env("paper_real", duration=1.0)
    u0 = registry.build("sldmpc-u0", env, {}).controller
    paper = registry.build("sldmpc-paper", env, {}).controller
    assert u0.config.learner == "none" and paper.config.learner == "paper"
    assert registry.build("sldmpc", env, {}).controller.config.learn_near_constraints
    assert not registry.build("sldmpc-everywhere", env, {}).controller.config.learn_near_constraints
    assert "shielded" in registry.get("sldmpc").modes and registry.get("sldmpc-shielded").policy == "required"


def test_learning_near_constraints_only_runs_u0_in_free_space_and_learns_near_obstacles():
    """``learn_near_constraints`` (the default): with nothing in feature range the policy is u⁰'s exactly (the
    same trajectory as the no-learning controller), with or without the relative features; near obstacles it
    still learns, safely."""
    free = formation_env.make_scenario(4, duration=8.0)
    poses = {}
    for name, cfg in (("near", SLDMPCConfig()), ("no features", SLDMPCConfig(obstacle_features=False)),
                      ("u0", SLDMPCConfig(learner="none"))):
        env = formation_env.parallel_env(free)
        poses[name] = rollout(env, SLDMPC.from_env(env, cfg), seed=0).poses
    np.testing.assert_array_equal(poses["near"], poses["u0"])
    np.testing.assert_array_equal(poses["no features"], poses["u0"])
    env = formation_env.parallel_env("paper_sim", duration=20.0)
    ctrl = SLDMPC.from_env(env, SLDMPCConfig())
    traj = rollout(env, ctrl, seed=0)
    met = episode_metrics(traj, env.model, scenario="paper_sim", controller="sldmpc", mode="online", seed=0)
    assert ctrl.stats()["descent_accepted"] > 0
    assert met["collisions"] == 0 and met["constraint_violations"] == 0


def _straight_at_obstacle(terminal_stop: bool, gap: float, v: float = 1.5):
    """Robot 1 driving at ``v`` straight at an obstacle whose constraint circle is ``gap`` beyond where it will
    be after the horizon at constant speed; the predicted horizon of zero inputs."""
    scn = formation_env.make_scenario(num_robots=2, columns=2, obstacles=[(5.0, 1.0, 0.3)])
    env = formation_env.parallel_env(scn)
    env.reset(seed=0)
    ctrl = SLDMPC.from_env(env, SLDMPCConfig(terminal_stop=terminal_stop))
    cons, model = env.model.constraints, env.model
    pose = env.world.poses.copy()
    travel = v * model.horizon * model.dt
    pose[0] = [5.0 - cons.obstacle_constraint_radii[0] - gap - travel, 1.0, 0.0, v]
    pose[1] = [pose[0, 0], -3.0, 0.0, v]
    ctx = _context(ctrl, env, pose)
    ro = ctrl.learner.rollout(ctx, sequence=np.zeros((model.horizon, 2, 2)), record=True)
    return ctrl, ro, np.array(ro.q)


def test_a_horizon_that_ends_too_fast_in_front_of_an_obstacle_is_unsafe_under_the_terminal_stop():
    """1.5 m/s, 0.2 m short of the constraint circle at the horizon's end: every predicted stage keeps its
    margin, but braking at 3 m/s² needs 0.375 m, so there is no safe continuation."""
    ctrl, ro, q = _straight_at_obstacle(False, gap=0.2)
    assert q[-1, 0, 3] == pytest.approx(1.5) and ro.margins[0] > 0          # the horizon itself is safe
    ctrl, ro, q = _straight_at_obstacle(True, gap=0.2)
    assert ro.margins[0] < 0 and not ctrl.learner._safe(ro.margins, np.ones(2))
    stop = 1.5 ** 2 / (2 * ctrl.model.u_max[0])
    cons = ctrl.model.constraints
    r, rho = cons.obstacle_constraint_radii[0], cons.obstacle_activation_radii[0]
    d = 0.2 + r - stop                                                       # the stop point's centre distance
    assert ctrl.learner.stop_margin(q[-1])[0] == pytest.approx((d * d - r * r) / (rho * rho - r * r))
    # with room to stop, the same horizon is safe
    ctrl, ro, _ = _straight_at_obstacle(True, gap=0.5)
    assert ro.margins[0] > 0


def test_the_stop_point_of_a_reversing_or_standing_robot():
    ctrl, _, q = _straight_at_obstacle(True, gap=0.5)
    cons = ctrl.model.constraints
    r, rho = cons.obstacle_constraint_radii[0], cons.obstacle_activation_radii[0]
    last = q[-1].copy()
    for v, shift in ((0.0, 0.0), (-1.5, -1.5 ** 2 / (2 * ctrl.model.u_max[0]))):
        last[:, 3] = v
        d = 5.0 - (last[0, 0] + shift)
        assert ctrl.learner.stop_margin(last)[0] == pytest.approx((d * d - r * r) / (rho * rho - r * r))


def test_without_the_terminal_stop_a_robot_is_driven_into_the_pocket_between_two_obstacles():
    """The three-obstacle wall of test_detour with μ = 1, the paper's e_θ entry of ∇B and no lane preview:
    without the terminal condition the guard finds a robot 0.2 m from the pocket between two overlapping
    constraint circles at 1.4 m/s, too late to stop, and it collides; with it nothing is hit or predicted to be
    violated. The default heading steering (the derivative at the robot's position) with the lane preview does
    not drive the robot there in the first place. (Look-ahead circles widened by ℓ everywhere: narrowed next to
    the 0.8 m gap between the outer two, the robot is not driven into the pocket either.)"""
    scn = formation_env.make_scenario(num_robots=4, columns=2, duration=12.0,
                                      obstacles=[(0.0, 2.0, 0.45), (0.2, 3.1, 0.45), (0.2, 0.9, 0.45)])
    paper = {"mu": 1.0, "barrier_heading": "error", "preview_distance": 0.0, "lookahead_gaps": False,
             "lookahead_circle": "full"}
    off = run_episode(scn, "sldmpc", {"seed": 0, "config": paper}, seed=0).metrics
    on = run_episode(scn, "sldmpc", {"seed": 0, "config": {**paper, "terminal_stop": True}}, seed=0).metrics
    assert off["collisions"] > 0
    assert on["collisions"] == 0 and on["constraint_violations"] == 0
    assert on["controller_stats"]["predicted_violations_accepted"] == 0
    pose = run_episode(scn, "sldmpc", {"seed": 0, "config": {"mu": 1.0}}, seed=0).metrics
    assert pose["collisions"] == 0


def test_the_pose_heading_option_steers_by_the_heading_alone():
    """``barrier_heading="pose"``: the e_θ entry of the policy's ∇B is −∂B/∂θ at the robot's position, the same
    whatever the formation error; the paper's ∂B/∂e_θ (e_xy held fixed) changes with it. Other entries agree."""
    env = formation_env.parallel_env(formation_env.make_scenario(num_robots=2, obstacles=[(1.0, 0.3, 0.25)]))
    env.reset(seed=0)
    q = env.world.poses.copy()
    q[0] = [0.0, 0.0, 0.4, 1.0]                           # the obstacle ahead-left, inside the activation radius
    out = {}
    for heading in ("error", "pose"):
        ctrl = SLDMPC.from_env(env, SLDMPCConfig(barrier_heading=heading))
        ln = ctrl.learner
        ln._step_cons = env.model.constraints
        ctrl.network.connect_collision_sets(q[:, :2])
        rows = []
        for lag in (0.0, 2.0):                            # the same pose, two formation errors
            x = env.model.formation_error(q, env.model.reference(0))
            x[0, 0] += lag
            rows.append(ln._barrier(q, x, env.model.reference(0)))
        out[heading] = rows
    pose, err = out["pose"], out["error"]
    assert pose[0].grad_x[0, 2] == pose[1].grad_x[0, 2] == -pose[0].grad_theta[0] != 0.0
    assert abs(err[0].grad_x[0, 2] - err[1].grad_x[0, 2]) > 1.0
    np.testing.assert_array_equal(pose[1].grad_x[0, :2], err[1].grad_x[0, :2])
    with pytest.raises(ValueError, match="barrier_heading"):
        SLDMPCConfig(barrier_heading="world")


def test_online_look_ahead_circles_are_widened_only_as_far_as_a_passing_robot_needs():
    """``lookahead_circle``: online ("pass", resolved) the look-ahead term widens the circles of an obstacle that
    touches no other by √(r² + ℓ²) − r (touching ones by ℓ), an explicit policy ("full") by ℓ; a value that is
    neither is refused by name. On a
    ``paper_real`` start with an obstacle on robot 2's lane the online learner then passes closer and cheaper,
    still outside the constraint."""
    from sldmpc_agents.experiments import run_episode as run_sldmpc
    assert SLDMPCConfig().resolved("online").lookahead_circle == "pass"
    assert SLDMPCConfig().resolved("offline").lookahead_circle == "full"
    assert SLDMPCConfig(lookahead_circle="full").resolved("online").lookahead_circle == "full"
    assert SLDMPCConfig.from_dict({"lookahead_circle": None}).lookahead_circle is None
    with pytest.raises(ValueError, match="lookahead_circle"):
        SLDMPCConfig(lookahead_circle="wide")
    env = formation_env.parallel_env(formation_env.make_scenario(num_robots=2, obstacles=[(3.0, 0.0, 0.3)]))
    r = float(env.model.constraints.obstacle_constraint_radii[0])
    ell = SLDMPCConfig().lookahead
    online = SLDMPC.from_env(env, mode="online").learner._map_widening()
    offline = SLDMPC.from_env(env, mode="offline").learner._map_widening()
    assert online[0] == pytest.approx(np.sqrt(r * r + ell * ell) - r)
    assert offline[0] == pytest.approx(ell)
    wall = formation_env.parallel_env(formation_env.make_scenario(
        num_robots=2, obstacles=[(3.0, 0.0, 0.3), (3.5, 0.0, 0.3), (9.0, 0.0, 0.3)]))   # two touch, one alone
    widened = SLDMPC.from_env(wall, mode="online").learner._map_widening()
    assert widened[:2] == pytest.approx([ell, ell]) and widened[2] == pytest.approx(online[0])
    runs = {c: run_sldmpc("paper_real", 200, {"lookahead_circle": c}, "online", None, {"obstacles": [(7.0, -1.0, 0.3)]})
            for c in ("full", "pass")}
    for met in runs.values():
        assert met["collisions"] == 0 and met["constraint_violations"] == 0
    assert runs["pass"]["min_obstacle_distance_m"] < runs["full"]["min_obstacle_distance_m"] - 0.05
    assert runs["pass"]["closed_loop_cost"] < 0.9 * runs["full"]["closed_loop_cost"]
