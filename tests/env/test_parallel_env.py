"""The ParallelEnv: PettingZoo's own checkers, plus what they do not cover (observations inside their space,
bit-exact seeding with imperfections on, rewards and costs by hand, bad input, episode end, the modelled
radio imperfections).

Scenarios are shortened with a ``duration`` override so that every checker also sees the truncation.
"""

from __future__ import annotations

import math

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, render_test

import formation_env
from formation_env import FormationEnv, load_scenario, make_scenario

INFO_KEYS = {"step", "cost", "collision", "obstacle_clearance", "robot_distance", "formation_error", "error",
             "slot_offset"}

SCENARIOS = {
    "paper_sim": lambda: load_scenario("paper_sim"),
    "paper_real": lambda: load_scenario("paper_real"),
    "M2": lambda: make_scenario(2),
    "M5": lambda: make_scenario(5, obstacles=[(0.0, 2.0, 0.25)]),
    "M16": lambda: make_scenario(16, obstacles=[(0.0, 2.0, 0.25), (25.0, 0.0, 0.25)]),
}


def _short(name: str, steps: int = 40):
    scn = SCENARIOS[name]()
    return scn.replace(duration=steps * scn.dt)


def _random_actions(env, rng, scale: float = 1.0) -> dict[str, np.ndarray]:
    hi = env.model.u_max
    return {a: rng.uniform(-scale * hi, scale * hi) for a in env.agents}


def _same(x, y) -> bool:
    """Bit-exact equality of nested dicts / arrays / floats."""
    if isinstance(x, dict):
        return isinstance(y, dict) and x.keys() == y.keys() and all(_same(x[k], y[k]) for k in x)
    if isinstance(x, (tuple, list)):
        return isinstance(y, type(x)) and len(x) == len(y) and all(_same(a, b) for a, b in zip(x, y))
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        return np.array_equal(np.asarray(x), np.asarray(y))
    return type(x) is type(y) and (x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y)))


# ---------------------------------------------------------------------------------------------- PettingZoo checkers

@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_pettingzoo_parallel_api(name):
    env = FormationEnv(_short(name))
    parallel_api_test(env, num_cycles=60)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_pettingzoo_parallel_seed(name):
    scn = _short(name)
    parallel_seed_test(lambda: formation_env.parallel_env(scn), num_cycles=60)


def test_pettingzoo_aec_api():
    api_test(formation_env.env(_short("paper_sim", 30)), num_cycles=40)
    api_test(formation_env.env(_short("paper_real", 30)), num_cycles=40)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_pettingzoo_render(name):
    pytest.importorskip("formation_env.render")
    scn = _short(name)
    render_test(lambda render_mode=None: formation_env.env(scn, render_mode=render_mode))


def test_human_mode_opens_nothing_until_render():
    """render_test builds with render_mode="human" first: construction and reset must not open a window."""
    pygame = pytest.importorskip("pygame")
    pygame.display.quit()
    env = formation_env.parallel_env(_short("paper_sim"), render_mode="human")
    env.reset(seed=0)
    assert not pygame.display.get_init() or pygame.display.get_surface() is None
    env.close()


def test_bad_render_mode():
    with pytest.raises(ValueError, match="render_mode"):
        FormationEnv("paper_sim", render_mode="ansi")


def test_registered_ids():
    par = pettingzoo.make("parallel", formation_env.ENV_ID, scenario="paper_real")
    assert isinstance(par, FormationEnv) and par.scenario.name == "paper_real"
    obs, infos = par.reset(seed=1)
    assert set(obs) == set(par.possible_agents) == {"robot_1", "robot_2"}
    aec = pettingzoo.make("aec", formation_env.ENV_ID)
    aec.reset(seed=0)
    assert aec.possible_agents == [f"robot_{i}" for i in range(1, 9)]
    for agent in aec.agent_iter(16):
        aec.step(None if any(aec.last()[2:4]) else aec.action_space(agent).sample())
    aec2 = formation_env.env("paper_sim")
    aec2.reset(seed=0)
    assert aec2.agent_selection == "robot_1"


# ---------------------------------------------------------------------------------------------- spaces

@pytest.mark.parametrize("name", ["paper_sim", "paper_real", "M16"])
def test_observations_stay_in_their_space(name):
    env = FormationEnv(SCENARIOS[name]())
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    size = env.model.observation.size
    for k in range(201):
        for a, o in obs.items():
            space = env.observation_space(a)
            assert o.shape == (size,) and o.dtype == space.dtype
            assert np.all(np.isfinite(o)), (k, a)
            assert space.contains(o), (k, a, o[(o < space.low) | (o > space.high)])
        if k < 200:
            obs, *_ = env.step(_random_actions(env, rng, scale=1.5))


def test_spaces_and_unknown_agent():
    env = FormationEnv("paper_sim")
    assert env.observation_space("robot_1") is env.observation_space("robot_8")
    assert env.action_space("robot_3").shape == (2,)
    np.testing.assert_array_equal(env.action_space("robot_3").high, [3.0, 3.0])
    for fn in (env.observation_space, env.action_space):
        with pytest.raises(ValueError, match="robot_99"):
            fn("robot_99")
    assert env.state_space.shape == (4 * 8 + 4,)
    env.reset(seed=0)
    np.testing.assert_array_equal(env.state(), np.concatenate((env.world.poses.ravel(), env.world.reference)))


def test_observation_content_matches_world():
    """Without imperfections, each observation field is what the layout says, computed from the true world."""
    env = FormationEnv(SCENARIOS["M16"]())
    m = env.model
    lay = m.observation
    rng = np.random.default_rng(1)
    env.reset(seed=3)
    for _ in range(30):
        obs, _, _, _, infos = env.step(_random_actions(env, rng, 0.5))
    w = env.world
    b = lay.unpack(np.stack([obs[a] for a in m.agents]))
    np.testing.assert_array_equal(b.pose, w.poses)
    np.testing.assert_allclose(b.error, m.formation_error(w.poses, w.reference), atol=1e-12)
    np.testing.assert_allclose(b.error, np.stack([infos[a]["error"] for a in m.agents]), atol=1e-12)
    pin = m.graph.pinning
    np.testing.assert_allclose(b.reference[:, :2], pin[:, None] * w.reference[None, :2])
    np.testing.assert_allclose(b.reference[:, 2:4], np.tile(w.reference[2:], (16, 1)))
    np.testing.assert_array_equal(b.pinned, pin)
    nearest = m.constraints.collision_pairs(w.poses[:, :2])
    sensing = env.scenario.safety.sensing_radius
    for i in range(16):
        nb = m.graph.in_neighbors(i)
        np.testing.assert_array_equal(b.neighbor_valid[i], [1.0] * len(nb) + [0.0] * (lay.max_neighbors - len(nb)))
        np.testing.assert_array_equal(b.neighbor_pose[i, :len(nb)], w.poses[list(nb)])
        # nearest robots within the sensing radius, nearest first, body frame
        d = np.hypot(*(w.poses[:, :2] - w.poses[i, :2]).T)
        d[i] = np.inf
        close = [j for j in np.argsort(d, kind="stable") if d[j] < sensing][:lay.max_robots]
        assert b.robot_valid[i].sum() == len(close)
        assert set(nearest[1][nearest[0] == i].tolist()) >= set(close)
        world_pos = b.robot_world_positions()[i, :len(close)]
        np.testing.assert_allclose(world_pos, w.poses[close, :2], atol=1e-9)
        # obstacles within the obstacle sensing radius
        od = np.hypot(*(m.constraints.obstacle_centers - w.poses[i, :2]).T)
        seen = np.sort(od[od < env.scenario.safety.obstacle_sensing_radius])[:lay.max_obstacles]
        assert b.obstacle_valid[i].sum() == len(seen)
        np.testing.assert_allclose(np.sort(np.hypot(*b.obstacle_rel[i, :len(seen)].T)), seen, atol=1e-9)


# ---------------------------------------------------------------------------------------------- determinism

def _rollout(scn, seed: int, steps: int = 200, action_seed: int = 123):
    env = FormationEnv(scn)
    rng = np.random.default_rng(action_seed)
    out = [env.reset(seed=seed)]
    for _ in range(steps):
        if not env.agents:
            break
        out.append(env.step(_random_actions(env, rng)))
    return out


@pytest.mark.parametrize("name", ["paper_real", "M5"])
def test_same_seed_bit_identical(name):
    scn = SCENARIOS[name]()
    a, b = _rollout(scn, 7), _rollout(scn, 7)
    assert len(a) == len(b) == 201
    for k, (x, y) in enumerate(zip(a, b)):
        assert _same(x, y), f"rollouts diverge at step {k}"


def test_imperfect_rollout_bit_identical_with_drops():
    scn = load_scenario("paper_real").replace(imperfections={"drop_prob": 0.3})
    a, b = _rollout(scn, 2, 100), _rollout(scn, 2, 100)
    assert all(_same(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("name", ["paper_real", "M5"])
def test_different_seeds_differ(name):
    scn = SCENARIOS[name]()
    a, b = _rollout(scn, 7, 20), _rollout(scn, 8, 20)
    assert not _same(a[0][0], b[0][0])              # the start (random IC and, for paper_real, noise) differs
    assert not _same(a[-1][0], b[-1][0])


def test_fixed_start_without_noise_ignores_the_seed():
    scn = load_scenario("paper_sim")
    a, b = _rollout(scn, 1, 10), _rollout(scn, 2, 10)
    assert all(_same(x, y) for x, y in zip(a, b))


# ---------------------------------------------------------------------------------------------- rewards, costs, infos

def test_reward_is_negative_stage_cost_by_hand():
    """reward_i = −(x_Niᵀ Q_i x_Ni + u_iᵀ R u_i) with the true errors at the start of the step (eq. 5)."""
    q_w, r_w = np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.5, 2.0])
    env = FormationEnv("paper_sim", cost={"q": q_w.tolist(), "r": r_w.tolist()})
    m = env.model
    rng = np.random.default_rng(4)
    _, infos = env.reset(seed=0)
    for _ in range(5):
        w = env.world
        e = m.formation_error(w.poses, w.reference)
        np.testing.assert_allclose(np.stack([infos[a]["error"] for a in m.agents]), e, atol=1e-12)
        actions = _random_actions(env, rng, 0.8)
        _, rew, _, _, infos = env.step(actions)
        for i, a in enumerate(m.agents):
            x = np.concatenate([e[j] for j in m.graph.neighborhood(i)])
            q_mat = np.diag(np.tile(q_w, len(m.graph.neighborhood(i))))
            u = actions[a]
            assert rew[a] == pytest.approx(-(x @ q_mat @ x + u @ np.diag(r_w) @ u), rel=1e-12)
            assert isinstance(rew[a], float)


def test_reward_uses_the_clipped_action():
    env1, env2 = FormationEnv("paper_sim"), FormationEnv("paper_sim")
    env1.reset(seed=0)
    env2.reset(seed=0)
    big = {a: np.array([10.0, -7.5]) for a in env1.agents}
    clipped = {a: np.array([3.0, -3.0]) for a in env1.agents}
    o1, r1, *_ = env1.step(big)
    o2, r2, *_ = env2.step(clipped)
    np.testing.assert_array_equal(env1.world.actions, np.tile([3.0, -3.0], (8, 1)))
    np.testing.assert_array_equal(env1.world.poses, env2.world.poses)
    assert _same(r1, r2) and _same(o1, o2)


def _hand_safety(env):
    """cost, collision, clearance and nearest distance per robot, from the true poses and the scenario radii."""
    scn = env.scenario
    p = env.world.poses[:, :2]
    m = len(p)
    rr = scn.safety.robot_radius
    cost = np.zeros(m)
    clear = np.full(m, np.inf)
    near = np.full(m, np.inf)
    for i in range(m):
        for ob in scn.obstacles:
            d = math.hypot(*(p[i] - ob.center))
            cost[i] += d < ob.radius + rr + scn.safety.obstacle_margin
            clear[i] = min(clear[i], d - ob.radius - rr)
        for j in range(m):
            if j != i:
                d = math.hypot(*(p[i] - p[j]))
                cost[i] += d < scn.safety.robot_constraint_radius
                near[i] = min(near[i], d)
    return cost, (clear < 0) | (near < 2 * rr), clear, near


def _check_infos(env, infos):
    cost, collision, clear, near = _hand_safety(env)
    slot = np.hypot(*env.model.slot_errors(env.world.poses, env.world.reference).T)
    for i, a in enumerate(env.possible_agents):
        info = infos[a]
        assert set(info) == INFO_KEYS
        assert info["step"] == env.world.step
        assert info["cost"] == cost[i] and (info["cost"] > 0) == (cost[i] > 0)
        assert info["collision"] == bool(collision[i])
        assert info["obstacle_clearance"] == pytest.approx(clear[i], abs=1e-12)
        assert info["robot_distance"] == pytest.approx(near[i], abs=1e-12)
        assert info["formation_error"] == pytest.approx(slot[i], abs=1e-12)
        assert np.array_equal(info["slot_offset"], env.model.offsets_at(env.world.step)[i])


def _two_robots_head_on(**kw):
    # robots 1.13 m apart driving at each other at 0.75 m/s: cost > 0 (d < 0.5) one step before contact (d < 0.4)
    return make_scenario(2, initial={"kind": "fixed", "poses": [[0.0, 0.565, -math.pi / 2, 0.75],
                                                                [0.0, -0.565, math.pi / 2, 0.75]]}, **kw)


def _robot_into_obstacle(**kw):
    return make_scenario(1, obstacles=[(2.0, 0.0, 0.25)], initial={"kind": "fixed", "poses": [[0.013, 0.0, 0.0, 1.0]]},
                         **kw)


@pytest.mark.parametrize("maker", [_two_robots_head_on, _robot_into_obstacle])
def test_terminate_on_collision(maker):
    env = FormationEnv(maker(terminate_on_collision=True))
    _, infos = env.reset(seed=0)
    _check_infos(env, infos)
    zero = dict.fromkeys(env.agents, np.zeros(2))
    saw_cost_without_collision = False
    for k in range(1, 60):
        agents = list(env.agents)
        _, _, term, trunc, infos = env.step(dict.fromkeys(agents, np.zeros(2)))
        _check_infos(env, infos)
        collided = any(infos[a]["collision"] for a in agents)
        saw_cost_without_collision |= (not collided) and any(infos[a]["cost"] > 0 for a in agents)
        assert set(term) == set(trunc) == set(agents)
        assert all(v == collided for v in term.values())
        assert not any(trunc.values())
        if collided:
            assert env.agents == []
            break
    else:
        pytest.fail("no collision happened")
    assert saw_cost_without_collision           # the constraint radius is violated before contact
    with pytest.raises(RuntimeError, match="reset"):
        env.step(zero)


@pytest.mark.parametrize("maker", [_two_robots_head_on, _robot_into_obstacle])
def test_collision_without_termination_keeps_running(maker):
    env = FormationEnv(maker(duration=3.0))
    env.reset(seed=0)
    collisions = 0
    while env.agents:
        _, _, term, trunc, infos = env.step(dict.fromkeys(env.agents, np.zeros(2)))
        _check_infos(env, infos)
        collisions += any(i["collision"] for i in infos.values())
        assert not any(term.values())
    assert collisions > 0 and all(trunc.values()) and env.world.step == 60


def test_infos_in_formation_have_zero_cost():
    scn = load_scenario("paper_sim")
    m = formation_env.FormationModel.from_scenario(scn)
    q_r = m.reference(0)
    slots = q_r[:2] + m.offsets
    poses = [[*s, 0.0, 1.0] for s in slots.tolist()]
    env = FormationEnv(scn, initial={"kind": "fixed", "poses": poses})
    _, infos = env.reset(seed=0)
    _check_infos(env, infos)
    for a in env.agents:
        assert infos[a]["cost"] == 0 and not infos[a]["collision"] and infos[a]["formation_error"] == 0.0
        np.testing.assert_allclose(infos[a]["error"], 0.0, atol=1e-12)
    # holding the formation at zero input costs nothing (f(0) = 0 with a straight reference)
    _, rew, _, _, infos = env.step(dict.fromkeys(env.agents, np.zeros(2)))
    assert all(r == pytest.approx(0.0, abs=1e-20) for r in rew.values())
    assert max(infos[a]["formation_error"] for a in env.agents) < 1e-12


def test_truncation_after_num_steps():
    env = FormationEnv("paper_sim", duration=0.5)
    assert env.model.num_steps == 10
    _, infos = env.reset(seed=0)
    assert all(i["step"] == 0 for i in infos.values())
    for k in range(1, 11):
        _, rew, term, trunc, infos = env.step(dict.fromkeys(env.possible_agents, np.zeros(2)))
        assert set(rew) == set(env.possible_agents)
        assert not any(term.values())
        assert all(trunc.values()) == (k == 10) and any(trunc.values()) == (k == 10)
        assert all(i["step"] == k for i in infos.values())
    assert env.agents == [] and env.world.step == 10
    with pytest.raises(RuntimeError):
        env.step({})
    env.reset(seed=0)                             # a new episode after the end
    assert env.agents == env.possible_agents and env.world.step == 0


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        FormationEnv("paper_sim").step({})


# ---------------------------------------------------------------------------------------------- bad input

BAD_ACTIONS = {
    "nan": lambda acts: {**acts, "robot_2": np.array([np.nan, 0.0])},
    "inf": lambda acts: {**acts, "robot_2": np.array([0.0, -np.inf])},
    "wrong shape": lambda acts: {**acts, "robot_2": np.zeros(3)},
    "scalar": lambda acts: {**acts, "robot_2": 0.5},
    "matrix": lambda acts: {**acts, "robot_2": np.zeros((1, 2))},
    "non-numeric": lambda acts: {**acts, "robot_2": "fast"},
    "none": lambda acts: {**acts, "robot_2": None},
    "nested junk": lambda acts: {**acts, "robot_2": [1.0, "x"]},
    "missing agent": lambda acts: {a: v for a, v in acts.items() if a != "robot_2"},
    "unknown agent": lambda acts: {**acts, "robot_99": np.zeros(2)},
}


@pytest.mark.parametrize("case", sorted(BAD_ACTIONS))
def test_bad_action_raises_naming_agent_and_changes_nothing(case):
    """A rejected step leaves the env exactly as before: the next valid steps match an untouched twin."""
    scn = load_scenario("paper_real")                        # imperfections on: the rng must not advance either
    env, twin = FormationEnv(scn), FormationEnv(scn)
    env.reset(seed=5)
    twin.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(3):
        acts = _random_actions(env, rng)
        env.step(acts)
        twin.step(acts)
    before = env.world
    state_before = env.state()
    good = _random_actions(env, rng)
    agent = "robot_99" if case == "unknown agent" else "robot_2"
    with pytest.raises(ValueError, match=agent):
        env.step(BAD_ACTIONS[case](good))
    after = env.world
    assert after.step == before.step
    np.testing.assert_array_equal(after.poses, before.poses)
    np.testing.assert_array_equal(after.actions, before.actions)
    np.testing.assert_array_equal(after.reference, before.reference)
    np.testing.assert_array_equal(env.state(), state_before)
    assert env.agents == env.possible_agents
    for _ in range(3):
        assert _same(env.step(good), twin.step(good))
        good = _random_actions(env, rng)
    assert env.world.step == before.step + 3


def test_actions_not_a_dict():
    env = FormationEnv("paper_sim")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="dict"):
        env.step([np.zeros(2)] * 8)
    assert env.world.step == 0


def test_out_of_range_actions_are_clipped_per_component():
    env = FormationEnv("paper_sim")
    env.reset(seed=0)
    acts = {a: np.array([0.5, 0.2]) for a in env.agents}
    acts["robot_1"] = np.array([-100.0, 2.0])
    acts["robot_4"] = np.array([1.0, 4.0])
    acts["robot_8"] = [3.5, -3.5]                                  # lists are accepted too
    env.step(acts)
    u = env.world.actions
    np.testing.assert_array_equal(u[0], [-3.0, 2.0])
    np.testing.assert_array_equal(u[3], [1.0, 3.0])
    np.testing.assert_array_equal(u[7], [3.0, -3.0])
    np.testing.assert_array_equal(u[1], [0.5, 0.2])


# ---------------------------------------------------------------------------------------------- imperfections

def _imperfect_run(imperfections: dict, steps: int = 120, seed: int = 0):
    """paper_real with the given imperfections; returns per step the true poses, leader and observations."""
    env = FormationEnv(load_scenario("paper_real").replace(imperfections=imperfections, duration=40.0))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    true_q, true_r, seen = [env.world.poses], [env.world.reference], [obs]
    for _ in range(steps):
        obs, *_ = env.step(_random_actions(env, rng, 0.3))
        true_q.append(env.world.poses)
        true_r.append(env.world.reference)
        seen.append(obs)
    lay = env.model.observation
    batches = [lay.unpack(np.stack([o[a] for a in env.possible_agents])) for o in seen]
    return env, np.array(true_q), np.array(true_r), batches


def test_delay_gives_a_past_true_pose():
    env, true_q, true_r, obs = _imperfect_run({"delay_max": 2, "drop_prob": 0.0, "noise_std": [0.0, 0.0, 0.0]})
    delays = []
    for k, b in enumerate(obs):
        np.testing.assert_array_equal(b.pose, true_q[k])                 # no noise: own pose is exact
        for i, j in ((0, 1), (1, 0)):                                    # each robot's only in-neighbour
            got = b.neighbor_pose[i, 0]
            past = [d for d in range(3) if np.array_equal(got, true_q[max(k - d, 0), j])]
            assert past, f"step {k}: robot_{i + 1} received a pose of robot_{j + 1} that it never had"
            if k >= 2:
                delays.append(min(past))
            # the leader position of a pinned robot is delayed the same way
            assert any(np.array_equal(b.reference[i, :2], true_r[max(k - d, 0), :2]) for d in range(3))
        # the observed error is computed from what was received
        # (edges are sorted by receiver: edge 0 is 2 -> 1, edge 1 is 1 -> 2)
        e = env.model.formation_error(b.pose, true_r[k], neighbor_q=b.neighbor_pose[:, 0], p_r=b.reference[:, :2])
        np.testing.assert_allclose(b.error, e, atol=1e-12)
    counts = np.bincount(delays, minlength=3)
    assert np.all(counts > 0.2 * len(delays)), counts                    # U{0, 1, 2}: each about a third
    assert counts[1:].sum() > 0                                          # received differs from the truth


def test_drop_holds_the_last_message():
    _, true_q, true_r, obs = _imperfect_run({"delay_max": 0, "drop_prob": 0.5, "noise_std": [0.0, 0.0, 0.0]})
    held = fresh = 0
    for k in range(1, len(obs)):
        for i, j in ((0, 1), (1, 0)):
            got = obs[k].neighbor_pose[i, 0]
            if np.array_equal(got, true_q[k, j]):
                fresh += 1
            else:
                np.testing.assert_array_equal(got, obs[k - 1].neighbor_pose[i, 0])   # the message is held
                held += 1
            got_r = obs[k].reference[i, :2]
            assert np.array_equal(got_r, true_r[k, :2]) or np.array_equal(got_r, obs[k - 1].reference[i, :2])
    total = held + fresh
    assert 0.3 * total < held < 0.7 * total, (held, fresh)


def test_noise_statistics_and_broadcast():
    sig = np.array([0.05, 0.03, 0.04])
    _, true_q, _, obs = _imperfect_run({"delay_max": 0, "drop_prob": 0.0, "noise_std": sig.tolist()}, steps=300)
    err = np.array([b.pose for b in obs]) - true_q                         # (K, 2, 4)
    err[..., 2] = (err[..., 2] + np.pi) % (2 * np.pi) - np.pi
    std = err.reshape(-1, 4).std(axis=0)
    np.testing.assert_allclose(std, [sig[0], sig[0], sig[1], sig[2]], rtol=0.15)
    assert np.abs(err.reshape(-1, 4).mean(axis=0)).max() < 0.01
    # with no delay a robot receives exactly the pose its neighbour measured (robots broadcast measurements)
    for b in obs:
        np.testing.assert_array_equal(b.neighbor_pose[0, 0], b.pose[1])
        np.testing.assert_array_equal(b.neighbor_pose[1, 0], b.pose[0])


def test_imperfections_do_not_touch_the_true_world_or_reward():
    """Noise and delays change what robots see, not the plant: same actions -> same true trajectory."""
    base = load_scenario("paper_real")
    clean = base.replace(imperfections={"delay_max": 0, "noise_std": [0.0, 0.0, 0.0]})
    e1, e2 = FormationEnv(base), FormationEnv(clean)
    e1.reset(seed=3)
    e2.reset(seed=3)
    np.testing.assert_array_equal(e1.world.poses, e2.world.poses)
    rng = np.random.default_rng(0)
    for _ in range(50):
        acts = _random_actions(e1, rng)
        _, r1, *_ = e1.step(acts)
        _, r2, *_ = e2.step(acts)
        assert _same(r1, r2)
    np.testing.assert_array_equal(e1.world.poses, e2.world.poses)


def test_message_ages_say_how_old_each_received_pose_is():
    """With delays and drops, each in-neighbour slot's pose is the sender's true pose exactly `age` steps ago and
    the leader position the leader's `age` steps ago; without imperfections every age is 0."""
    env = FormationEnv("paper_real", imperfections={"delay_max": 2, "drop_prob": 0.3, "noise_std": [0.0, 0.0, 0.0]})
    obs, _ = env.reset(seed=4)
    lay = env.model.observation
    g = env.model.graph
    rng = np.random.default_rng(0)
    history, leader = [env.world.poses], [env.world.reference]
    ages_seen = set()
    for _ in range(60):
        obs, *_ = env.step(_random_actions(env, rng, scale=1.0))
        history.append(env.world.poses)
        leader.append(env.world.reference)
        b = lay.unpack(np.stack([obs[a] for a in env.possible_agents]))
        for e, (i, j) in enumerate(zip(g.edge_dst, g.edge_src)):
            slot = list(g.in_neighbors(i)).index(j)
            age = int(b.neighbor_age[i, slot])
            ages_seen.add(age)
            np.testing.assert_allclose(b.neighbor_pose[i, slot], history[-1 - age][j], atol=1e-12)
        for i in np.flatnonzero(g.pinning):
            age = int(b.leader_age[i])
            np.testing.assert_allclose(b.reference[i, :2], leader[-1 - age][:2], atol=1e-12)
    assert max(ages_seen) > 2                      # a dropped message keeps ageing beyond delay_max
    clean = FormationEnv("paper_sim")
    obs, _ = clean.reset(seed=0)
    obs, *_ = clean.step(_random_actions(clean, rng))
    b = clean.model.observation.unpack(np.stack([obs[a] for a in clean.possible_agents]))
    assert not b.neighbor_age.any() and not b.leader_age.any()
