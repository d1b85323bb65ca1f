"""Shaped-cost PPO: the ParallelEnv -> SB3 VecEnv adapter contract, the IPF/APF penalties on hand-built
geometry, the obstacle randomisation, the controller through ``rollout``, and a small learning test."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from formation_env import FormationEnv, Safety, load_scenario, make_scenario
from formation_env.evaluation import Controller, rollout

from baselines.ppo import (PPOController, RandomObstacleEnv, build_ppo, feature_size, lane_obstacles,
                           policy_features, train_ppo, training_vec_env)
from baselines.sb3_vec_env import ParallelVecEnv
from baselines.shaping import ShapedReward, Shaping, apf_penalty, constraint_distances, ipf_penalty

torch.set_num_threads(1)

SHORT = 6  # steps per episode in the contract tests


def _scn(steps: int = SHORT, **kw):
    scn = make_scenario(2, **kw)
    return scn.replace(duration=steps * scn.dt)


def _fns(scn, n: int):
    return [lambda: FormationEnv(scn) for _ in range(n)]


def _actions(vec, rng):
    return rng.uniform(-3, 3, size=(vec.num_envs, 2)).astype(np.float32)


# ---------------------------------------------------------------------------------------------- VecEnv contract
def test_shapes_dtypes_and_spaces():
    scn = _scn()
    vec = ParallelVecEnv(_fns(scn, 3))
    d = FormationEnv(scn).model.observation.size
    assert vec.num_envs == 3 * 2 and vec.n_copies == 3 and vec.agents == ["robot_1", "robot_2"]
    assert vec.observation_space.shape == (d,) and vec.observation_space.dtype == np.float32
    assert vec.action_space.dtype == np.float32
    np.testing.assert_array_equal(vec.action_space.high, [3.0, 3.0])
    vec.seed(0)
    obs = vec.reset()
    assert obs.shape == (6, d) and obs.dtype == np.float32
    assert all(vec.observation_space.contains(o) for o in obs)
    assert len(vec.reset_infos) == 6 and all("formation_error" in i for i in vec.reset_infos)
    obs, rew, done, infos = vec.step(_actions(vec, np.random.default_rng(0)))
    assert obs.shape == (6, d) and obs.dtype == np.float32
    assert rew.shape == (6,) and rew.dtype == np.float32
    assert done.shape == (6,) and done.dtype == bool and not done.any()
    assert len(infos) == 6 and all(i["step"] == 1 for i in infos)


def test_slots_match_a_plain_env_and_auto_reset_with_terminal_observation():
    """Slot c*A + j is agent j of copy c: compare step by step (through an auto-reset) with a plain env."""
    scn = _scn()
    vec = ParallelVecEnv(_fns(scn, 2))
    vec.seed(11)
    obs = vec.reset()
    ref = FormationEnv(scn)
    ref_obs, _ = ref.reset(seed=12)                      # copy 1 resets with seed 11 + 1
    rng = np.random.default_rng(3)
    np.testing.assert_array_equal(obs[2:4], np.stack([ref_obs[a] for a in ref.possible_agents]).astype(np.float32))
    for k in range(SHORT + 2):
        act = _actions(vec, rng)
        obs, rew, done, infos = vec.step(act)
        ref_obs, ref_rew, term, trunc, ref_inf = ref.step({a: act[2 + j].astype(float)
                                                           for j, a in enumerate(ref.possible_agents)})
        np.testing.assert_array_equal(rew[2:4], np.array(list(ref_rew.values()), np.float32))
        last = np.stack([ref_obs[a] for a in ref.possible_agents]).astype(np.float32)
        if k == SHORT - 1:
            assert done.all()
            for j in range(2):
                np.testing.assert_array_equal(infos[2 + j]["terminal_observation"], last[j])
                assert infos[2 + j]["TimeLimit.truncated"] is True
            ref_obs, ref_inf = ref.reset()              # no seed: the env continues its own generator
            last = np.stack([ref_obs[a] for a in ref.possible_agents]).astype(np.float32)
            assert vec.reset_infos[2]["step"] == 0
        else:
            assert not done.any() and all("terminal_observation" not in i for i in infos)
        np.testing.assert_array_equal(obs[2:4], last)


def test_termination_is_not_a_time_limit():
    # Two robots 0.45 m apart driving at each other at 1 m/s: they collide in the first step.
    scn = make_scenario(2, initial={"kind": "fixed", "poses": [(0.0, 0.225, -math.pi / 2, 1.0),
                                                               (0.0, -0.225, math.pi / 2, 1.0)]},
                        terminate_on_collision=True, duration=1.0)
    vec = ParallelVecEnv(_fns(scn, 1))
    vec.reset()
    _, _, done, infos = vec.step(np.zeros((2, 2), np.float32))
    assert done.all() and all(i["collision"] and i["TimeLimit.truncated"] is False for i in infos)
    assert all("terminal_observation" in i for i in infos)


def test_seeding_is_deterministic():
    scn = _scn()

    def run(seed):
        vec = ParallelVecEnv(_fns(scn, 2))
        seeds = vec.seed(seed)
        rng = np.random.default_rng(0)
        out = [vec.reset()]
        out += [vec.step(_actions(vec, rng))[0] for _ in range(2 * SHORT + 1)]   # crosses two auto-resets
        return seeds, np.array(out)

    seeds_a, a = run(7)
    seeds_b, b = run(7)
    _, c = run(8)
    assert seeds_a == [7, 7, 8, 8] == seeds_b
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # Seeds are used once: a second reset() without seed() does not repeat the first episode.
    vec = ParallelVecEnv(_fns(scn, 1))
    vec.seed(5)
    first = vec.reset()
    assert vec._seeds == [None, None]
    assert not np.array_equal(first, vec.reset())


def test_reward_fn_gets_the_reached_observations_and_obs_fn_maps_them():
    scn = _scn()
    seen = []

    def reward_fn(rew, obs, infos):
        seen.append((rew.copy(), obs.copy(), infos))
        return obs[:, 4]                                  # px of the reached pose

    vec = ParallelVecEnv(_fns(scn, 1), reward_fn=reward_fn, obs_fn=lambda o: o[:, :4] * 2.0)
    assert vec.observation_space.shape == (4,)
    vec.seed(0)
    obs0 = vec.reset()
    ref = FormationEnv(scn)
    ro, _ = ref.reset(seed=0)
    np.testing.assert_allclose(obs0, 2.0 * np.stack([ro[a][:4] for a in ref.possible_agents]), rtol=1e-6)
    obs, rew, _, _ = vec.step(np.ones((2, 2), np.float32))
    ro, rr, *_ , ri = ref.step({a: np.ones(2) for a in ref.possible_agents})
    raw = np.stack([ro[a] for a in ref.possible_agents])
    np.testing.assert_array_equal(seen[0][1], raw)
    np.testing.assert_array_equal(seen[0][0], list(rr.values()))
    assert seen[0][2][0]["step"] == 1
    np.testing.assert_allclose(rew, raw[:, 4], rtol=1e-6)
    np.testing.assert_allclose(obs, 2.0 * raw[:, :4], rtol=1e-6)


class _CountingEnv(FormationEnv):
    pings = 0

    def ping(self, x):
        self.pings += 1
        return x + self.pings


def test_attribute_access_acts_once_per_copy():
    scn = _scn()
    vec = ParallelVecEnv([lambda: _CountingEnv(scn) for _ in range(2)])
    assert vec.get_attr("render_mode") == [None] * 4
    assert vec.get_attr("possible_agents", indices=3) == [["robot_1", "robot_2"]]
    assert vec.env_method("ping", 10) == [11, 11, 11, 11]           # once per copy, one result per slot
    assert vec.env_method("ping", 10, indices=[2, 3]) == [12, 12]
    assert vec.get_attr("pings") == [1, 1, 2, 2]
    vec.set_attr("pings", 5, indices=[0])
    assert vec.get_attr("pings") == [5, 5, 2, 2]
    assert vec.env_is_wrapped(Monitor) == [False] * 4
    assert vec.env_is_wrapped(FormationEnv, indices=[0]) == [True]
    assert vec.has_attr("model") and not vec.has_attr("no_such_attribute")


def test_render_delegates_to_copy_zero():
    scn = _scn()
    vec = ParallelVecEnv([lambda: FormationEnv(scn, render_mode="rgb_array") for _ in range(2)])
    vec.reset()
    frame = vec.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    images = vec.get_images()
    assert len(images) == 4 and images[0].shape == frame.shape


def test_bad_inputs_raise():
    scn = _scn()
    with pytest.raises(ValueError, match="at least one"):
        ParallelVecEnv([])
    env = FormationEnv(scn)
    with pytest.raises(ValueError, match="same env instance"):
        ParallelVecEnv([lambda: env, lambda: env])
    with pytest.raises(ValueError, match="agents"):
        ParallelVecEnv([lambda: FormationEnv(scn), lambda: FormationEnv(make_scenario(3, duration=1.0))])
    vec = ParallelVecEnv(_fns(scn, 1))
    vec.reset()
    with pytest.raises(ValueError, match="shape"):
        vec.step_async(np.zeros((3, 2)))


def test_sb3_ppo_constructs_learns_and_wrappers_work():
    scn = _scn(steps=20)
    vec = ParallelVecEnv(_fns(scn, 2), reward_fn=ShapedReward.from_env(FormationEnv(scn)))
    model = PPO("MlpPolicy", VecMonitor(vec), seed=0, n_steps=32, batch_size=64, n_epochs=1, device="cpu")
    model.learn(256)
    assert model.num_timesteps >= 256 and len(model.ep_info_buffer) > 0       # VecMonitor saw episodes
    norm = VecNormalize(VecMonitor(ParallelVecEnv(_fns(scn, 1))), gamma=0.99)
    PPO("MlpPolicy", norm, seed=0, n_steps=32, batch_size=64, n_epochs=1, device="cpu").learn(128)
    assert norm.obs_rms.count > 128


# ---------------------------------------------------------------------------------------------- shaping
SAFETY = Safety()       # r_o = 0.25 + 0.20 + 0.05 = 0.5, rho_o = 1.5; r_c = 0.5, rho_c = 0.9
LAYOUT = FormationEnv(_scn()).model.observation


def _obs(obstacles=(), robots=()):
    """One robot's observation (1, D) with sensed obstacles (dx, dy, radius) and robots (dx, dy), body frame."""
    o = np.zeros((1, LAYOUT.size))
    sl = LAYOUT.slices
    rb = o[0, sl["robots"]].reshape(LAYOUT.max_robots, 3)
    for k, (dx, dy) in enumerate(robots):
        rb[k] = (1.0, dx, dy)
    ob = o[0, sl["obstacles"]].reshape(LAYOUT.max_obstacles, 4)
    for k, (dx, dy, r) in enumerate(obstacles):
        ob[k] = (1.0, dx, dy, r)
    o[0, sl["robots"]] = rb.ravel()
    o[0, sl["obstacles"]] = ob.ravel()
    return o


def _phi(kind, obs, kappa=1.0, **kw):
    return ShapedReward(LAYOUT, SAFETY, Shaping(kind=kind, kappa=kappa, **kw)).penalty(obs)[0]


def test_shaping_is_zero_far_away_and_without_contacts():
    for obs in (_obs(), _obs(obstacles=[(3.0, 0.0, 0.25)], robots=[(0.0, 1.5)])):
        assert _phi("ipf", obs) == 0.0 and _phi("apf", obs) == 0.0


def test_ipf_counts_constraints_closer_than_radius_plus_margin():
    # Obstacle 1.0 m dead ahead: position point d = 1.0 (r + 0.3 = 0.8: no), look-ahead point d = 0.7
    # (r_la + 0.3 = 1.1: yes). The same obstacle 1.0 m behind: look-ahead d = 1.3, nothing fires.
    assert _phi("ipf", _obs(obstacles=[(1.0, 0.0, 0.25)]), kappa=100.0) == 100.0
    assert _phi("ipf", _obs(obstacles=[(-1.0, 0.0, 0.25)]), kappa=100.0) == 0.0
    assert _phi("ipf", _obs(obstacles=[(1.0, 0.0, 0.25)]), kappa=100.0, lookahead=0.0) == 0.0
    # 0.7 m ahead: both obstacle terms; a robot at 0.79 m fires (0.5 + 0.3), one at 0.81 m does not.
    assert _phi("ipf", _obs(obstacles=[(0.7, 0.0, 0.25)], robots=[(0.0, 0.79), (0.81, 0.0)]), kappa=10.0) == 30.0
    # Piecewise constant in the distance, with the step exactly at r_t + 0.3 (robot term: 0.8 m).
    vals = [_phi("ipf", _obs(robots=[(d, 0.0)])) for d in (0.3, 0.6, 0.79, 0.801, 1.5)]
    assert vals == [1.0, 1.0, 1.0, 0.0, 0.0]


def test_apf_closed_form_values():
    # Robot at 0.7 m: r_c = 0.5, rho_c = 0.9 -> 1/2 (1/0.2 - 1/0.4)^2 = 3.125.
    assert _phi("apf", _obs(robots=[(0.0, -0.7)])) == pytest.approx(3.125)
    # Obstacle 1.0 m ahead: position 1/2 (1/0.5 - 1/1.0)^2 = 0.5; look-ahead d = 0.7 < r_la = 0.8 is
    # floored at the 0.05 m gap: 1/2 (1/0.05 - 1/1.0)^2 = 180.5.
    assert _phi("apf", _obs(obstacles=[(1.0, 0.0, 0.25)]), kappa=2.0) == pytest.approx(2.0 * (0.5 + 180.5))
    # Zero at and beyond the activation radius, continuous there, growing monotonically inside.
    d = np.array([0.55, 0.6, 0.7, 0.8, 0.89, 0.8999, 0.9, 1.2])
    phi = apf_penalty(d[None], np.full((1, 8), 0.5), np.full((1, 8), 0.9), np.ones((1, 8), bool), 1.0)
    per = [apf_penalty(np.array([[x]]), np.array([[0.5]]), np.array([[0.9]]), np.array([[True]]), 1.0)[0]
           for x in d]
    assert phi[0] == pytest.approx(sum(per))
    assert per[-1] == 0.0 and per[-2] == 0.0 and per[-3] < 1e-6 and np.all(np.diff(per[:6]) < 0)
    # ipf_penalty ignores invalid slots.
    assert ipf_penalty(np.array([[0.1, 0.1]]), np.array([[0.5, 0.5]]), np.array([[True, False]]), 4.0)[0] == 4.0


def test_observation_distances_match_model_constraints():
    """Distances from the observation equal those from env.model.constraints and the true pose."""
    scn = make_scenario(2, obstacles=[(-7.0, 2.0, 0.25), (-6.0, 0.0, 0.3)], duration=1.0,
                        initial={"kind": "fixed", "poses": [(-8.0, 1.8, 0.4, 1.0), (-8.2, 0.3, -0.3, 1.0)]})
    env = FormationEnv(scn)
    obs, _ = env.reset(seed=0)
    raw = np.stack([obs[a] for a in env.possible_agents])
    d, r, rho, valid = constraint_distances(raw, env.model.observation, scn.safety, lookahead=0.3)
    cons, q = env.model.constraints, env.world.poses
    ko = env.model.observation.max_obstacles
    for pts, block, extra in ((q[:, :2], slice(0, ko), 0.0),
                              (cons.lookahead_points(q, 0.3), slice(ko, 2 * ko), 0.3)):
        truth = np.sort(cons.obstacle_distances(pts), axis=1)
        np.testing.assert_allclose(np.sort(d[:, block][:, :2], axis=1), truth, atol=1e-9)
        np.testing.assert_allclose(np.sort(r[:, block][:, :2], axis=1),
                                   np.sort(np.broadcast_to(cons.obstacle_constraint_radii + extra, (2, 2)), axis=1))
    assert valid[:, :2 * ko].sum() == 8
    np.testing.assert_allclose(d[:, 2 * ko], np.hypot(*(q[0, :2] - q[1, :2])))


def test_shaped_reward_is_scaled_reward_minus_penalty():
    sr = ShapedReward(LAYOUT, SAFETY, Shaping("ipf", kappa=100.0, reward_scale=0.5))
    obs = np.vstack([_obs(robots=[(0.6, 0.0)]), _obs()])
    np.testing.assert_allclose(sr(np.array([-4.0, -2.0]), obs, [{}, {}]), [0.5 * (-4.0 - 100.0), -1.0])
    with pytest.raises(ValueError, match="Shaping.kind"):
        Shaping(kind="barrier")
    with pytest.raises(ValueError, match="Shaping.reward_scale"):
        Shaping(reward_scale=0.0)


# ---------------------------------------------------------------------------------------------- randomisation
def test_lane_obstacles_sit_on_lanes_and_are_seeded():
    scn = load_scenario("paper_sim")
    obs_a = lane_obstacles(scn, np.random.default_rng(1))
    assert obs_a == lane_obstacles(scn, np.random.default_rng(1))
    assert obs_a != lane_obstacles(scn, np.random.default_rng(2))
    for seed in range(20):
        obs = lane_obstacles(scn, np.random.default_rng(seed))
        assert len(obs) == 2 and all(o.radius == 0.25 for o in obs)
        for o in obs:
            assert o.center[1] in (2.0, 0.0)                  # the two column lanes (leader at y = 1)
            assert -8.0 + 4.0 <= o.center[0] <= -8.0 + 57.0 + 1e-9
        assert math.dist(obs[0].center, obs[1].center) >= 3.0
    env = RandomObstacleEnv(scn)
    env.reset(seed=3)
    first = env.model.constraints.obstacle_centers.copy()
    env.reset()
    assert not np.array_equal(first, env.model.constraints.obstacle_centers)
    env.reset(seed=3)
    np.testing.assert_array_equal(first, env.model.constraints.obstacle_centers)


# ---------------------------------------------------------------------------------------------- controller
def test_features_drop_world_position():
    env = FormationEnv(load_scenario("paper_sim").replace(duration=1.0))
    obs, _ = env.reset(seed=0)
    raw = np.stack([obs[a] for a in env.possible_agents])
    f = policy_features(env.model.observation, raw)
    assert f.shape == (8, feature_size(env.model.observation))
    shifted = raw.copy()
    lay = env.model.observation
    shifted[:, 4:6] += 100.0                                           # own position
    nb = shifted[:, lay.slices["neighbors"]].reshape(8, lay.max_neighbors, 5)
    nb[..., 1:3] += 100.0 * nb[..., :1]                                # valid neighbours' positions
    shifted[:, lay.slices["neighbors"]] = nb.reshape(8, -1)
    np.testing.assert_allclose(policy_features(lay, shifted), f, atol=1e-9)


def test_controller_runs_through_rollout_and_round_trips(tmp_path):
    scn = make_scenario(2, obstacles=[(-2.0, 2.0, 0.25)], duration=1.0)
    model = build_ppo(scn, seed=0, n_copies=1, ppo_kwargs=dict(n_steps=16, batch_size=32, n_epochs=1))
    env = FormationEnv(scn)
    ctrl = PPOController(model, env)
    assert isinstance(ctrl, Controller) and ctrl.name == "ppo"
    traj = rollout(env, ctrl, seed=0, max_steps=5)
    assert traj.actions.shape == (5, 2, 2)
    assert np.all(np.abs(traj.actions) <= env.model.u_max)
    # A raw, unsaturated network output is still bounded: push the policy to extreme inputs.
    obs, _ = env.reset(seed=0)
    big = {a: o * 1e3 for a, o in obs.items()}
    assert all(np.all(np.abs(u) <= env.model.u_max) for u in ctrl.act(big).values())
    path = tmp_path / "ppo.zip"
    model.save(path)
    loaded = PPOController.from_env(env, path)
    for a, u in ctrl.act(obs).items():
        np.testing.assert_allclose(loaded.act(obs)[a], u, rtol=1e-6)
    with pytest.raises(ValueError, match="policy expects"):
        PPOController(model, FormationEnv(load_scenario("paper_sim")))
    with pytest.raises(ValueError, match="does not exist"):
        PPOController(tmp_path / "missing.zip", env)


def test_train_ppo_validates_and_seeds():
    with pytest.raises(ValueError, match="timesteps"):
        train_ppo(_scn(), 0)
    kw = dict(n_steps=16, batch_size=32, n_epochs=1)
    a = train_ppo(_scn(steps=10), 64, seed=3, progress=False, n_copies=1, ppo_kwargs=kw)
    b = train_ppo(_scn(steps=10), 64, seed=3, progress=False, n_copies=1, ppo_kwargs=kw)
    for pa, pb in zip(a.policy.parameters(), b.policy.parameters()):
        assert torch.equal(pa, pb)
    assert a.formation_shaping["kind"] == "ipf" and a.formation_shaping["kappa"] == 100.0


def test_tensorboard_logs_are_written(tmp_path):
    """tensorboard is a pinned dependency of the baselines extra: training with a log dir writes event files."""
    kw = dict(n_steps=16, batch_size=32, n_epochs=1)
    train_ppo(_scn(steps=10), 64, seed=0, progress=False, n_copies=1, ppo_kwargs=kw, tensorboard_log=str(tmp_path))
    events = list(tmp_path.rglob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0


def test_training_vec_env_randomises_a_fixed_start():
    vec = training_vec_env("paper_sim", n_copies=2)
    vec.seed(0)
    obs = vec.reset()
    assert obs.shape == (16, feature_size(vec.envs[0].model.observation))
    assert isinstance(vec.envs[0], RandomObstacleEnv) and vec.envs[0].scenario.initial.kind == "random"
    assert not np.array_equal(obs[:8], obs[8:])


def test_train_centralized_with_gymnasium():
    pytest.importorskip("formation_env.gym_adapter")
    from baselines.ppo import train_centralized
    model = train_centralized(_scn(steps=10), 64, seed=0, ppo_kwargs=dict(n_steps=32, batch_size=32, n_epochs=1))
    assert model.num_timesteps >= 64


# ---------------------------------------------------------------------------------------------- learning
@pytest.mark.slow
def test_ppo_learns_on_an_easy_setting():
    """Two robots, no obstacles, 10 s episodes at dt = 0.2 s: 16k robot-steps (~12 s) must cut the
    untrained policy's cost at least in half on fixed evaluation seeds (measured: about 5x)."""
    scn = make_scenario(2, dt=0.2, duration=10.0)
    env = FormationEnv(scn)

    def mean_return(model):
        ctrl = PPOController(model, env)
        return float(np.mean([rollout(env, ctrl, seed=s).rewards.sum(axis=0).mean() for s in range(100, 105)]))

    model = build_ppo(scn, seed=0, ppo_kwargs=dict(gamma=0.95))
    before = mean_return(model)
    model.learn(16384)
    after = mean_return(model)
    print(f"mean episode return per robot: untrained {before:.1f}, trained {after:.1f}")
    assert after > 0.5 * before          # returns are negative: the cost at least halves
