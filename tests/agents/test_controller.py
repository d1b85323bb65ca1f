"""The SL-DMPC controller end to end (spec §4.6-4.9, §8 test 9, AC1-AC4, AC9).

* (9) The initial policy u⁰ is safe over one horizon (Definition 3) from the S1 initial condition, and from every
  state along its own closed loop, which passes both obstacles without violating a constraint.
* Online learning on S1 keeps the weights finite and violates no constraint while avoiding an obstacle.
* Offline training returns a frozen controller; save/load round-trips to identical actions; bad files, a
  mismatched graph and bad settings are rejected with clear errors; runs are deterministic under a seed.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import formation_env
from formation_env.evaluation import rollout
from sldmpc_agents.config import SLDMPCConfig
from sldmpc_agents.controller import SLDMPC, train_offline
from sldmpc_agents.learner import StepContext

WEIGHT_ARRAYS = ("actor", "gain", "omega0", "omega1", "barrier_weight")


def _context(ctrl: SLDMPC, obs: dict, k: int) -> StepContext:
    """What the controller builds from the observations at step k (and its sensing links)."""
    model = ctrl.model
    ob = model.observation.unpack(np.stack([obs[a] for a in ctrl.agents]))
    plan, _ = model.reference_window(k)
    ctrl.network.connect_collision_sets(ob.pose[:, :2])
    return StepContext(k, ob.pose, ob.error, ob.reference[:, :2], plan)


def _clearances(poses: np.ndarray, model) -> tuple[float, float]:
    """(min over time and robots of obstacle distance − r_o, min pairwise robot distance) [m] of poses (K, M, 4)."""
    cons = model.constraints
    d_obs = min(float((cons.obstacle_distances(q[:, :2]) - cons.obstacle_constraint_radii).min()) for q in poses)
    p = poses[:, :, :2]
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
    m = p.shape[1]
    d[:, np.arange(m), np.arange(m)] = np.inf
    return d_obs, float(d.min())


def _same_weights(a, b) -> bool:
    return all(np.array_equal(getattr(a, n), getattr(b, n)) for n in WEIGHT_ARRAYS)


# ---------------------------------------------------------------------------------------------- (9) u⁰

@pytest.mark.parametrize("noise", [0.02, 0.0])
def test_initial_policy_is_safe_over_one_horizon_from_the_s1_start(noise):
    env = formation_env.parallel_env("paper_sim")
    obs, _ = env.reset(seed=0)
    ctrl = SLDMPC.from_env(env, SLDMPCConfig(init_noise=noise), mode="offline")
    ctx = _context(ctrl, obs, 0)
    assert ctrl.model.horizon == 20
    assert ctrl.learner.forward(ctx, ctrl.learner.initial) > 0.0
    # the disordered start has robots within sensing range of each other: the check is not empty
    assert sum(len(ctrl.network.links("collision", i)) for i in range(8)) > 0


def test_initial_policy_closed_loop_on_s1_is_safe_and_safe_over_every_horizon():
    """u⁰ alone on the full 60 s S1 episode: no constraint violation (prototype: ≥ 0.93 m from the obstacle
    centres), and its own one-horizon prediction is safe from every 10th state along the way."""
    env = formation_env.parallel_env("paper_sim")
    ctrl = SLDMPC.from_env(env, mode="offline")
    obs, _ = env.reset(seed=0)
    ctrl.reset(0)
    model = env.model
    poses = [env.world.poses]
    worst_predicted = np.inf
    for k in range(model.num_steps):
        if k % 10 == 0:
            worst_predicted = min(worst_predicted, ctrl.learner.forward(_context(ctrl, obs, k), ctrl.learner.initial))
        obs, *_ = env.step(ctrl.act(obs))
        poses.append(env.world.poses)
    poses = np.array(poses)
    d_obs, d_rr = _clearances(poses, model)
    assert worst_predicted > 0.0
    assert d_obs > 0.3                    # > 0.8 m from the obstacle centres (measured 0.93 m, prototype 0.93-0.97)
    assert d_rr > model.constraints.robot_constraint_radius
    # and it passes both obstacles: every robot ends beyond the second one
    assert np.all(poses[-1, :, 0] > 25.0 + 1.5)


# ---------------------------------------------------------------------------------------------- online

def test_online_learning_on_s1_is_finite_and_violates_no_constraint():
    """100 steps of online SL-DMPC on S1 with the first obstacle moved to (−4, 2) so that the left column meets
    it within the run (at t ≈ 4 s)."""
    env = formation_env.parallel_env("paper_sim", duration=5.0, obstacles=[(-4.0, 2.0, 0.25), (25.0, 0.0, 0.25)])
    ctrl = SLDMPC.from_env(env, seed=0)
    w0 = ctrl.weights.copy()
    traj = rollout(env, ctrl, seed=0)
    assert traj.num_steps == 100
    stats = ctrl.stats()
    assert stats["weights_finite"] and ctrl.weights.finite()
    assert max(stats[f"max_abs_{k}"] for k in ("actor", "gain", "critic")) < 1e3          # AC9
    # robots learn only near constraints (the default): here at most steps, not all (the start is far from both)
    assert 0 < stats["sweeps"] < 100 and stats["nonfinite_events"] == 0 and stats["guard_unsafe"] == 0
    assert stats["predicted_violations_accepted"] == 0
    assert not _same_weights(ctrl.weights, w0)                                             # it did learn
    d_obs, d_rr = _clearances(traj.poses, env.model)
    assert d_obs > 0.0                                         # no obstacle constraint violation (AC1, AC2)
    assert d_obs < 1.0                                         # ... while the obstacle was really met
    assert d_rr > env.model.constraints.robot_constraint_radius                              # AC3
    assert np.all(np.isfinite(traj.actions)) and np.all(np.abs(traj.actions) <= env.model.u_max + 1e-12)


def test_same_seed_gives_identical_trajectories():
    def run(seed):
        env = formation_env.parallel_env("paper_sim", duration=1.0)
        ctrl = SLDMPC.from_env(env, seed=seed)
        return rollout(env, ctrl, seed=0), ctrl

    (a, ca), (b, cb), (c, cc) = run(0), run(0), run(1)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert _same_weights(ca.weights, cb.weights)
    assert not _same_weights(ca.weights, cc.weights)            # the seed drives the initial-weight noise
    assert not np.array_equal(a.actions, c.actions)


# ---------------------------------------------------------------------------------------------- offline

@pytest.fixture(scope="module")
def offline_policy():
    ctrl = train_offline("paper_real", episodes=1, seed=0, progress=False, training_overrides={"duration": 3.0},
                         validation_episodes=0)
    return ctrl


def test_train_offline_returns_a_frozen_controller(offline_policy):
    ctrl = offline_policy
    assert ctrl.mode == "offline"
    assert len(ctrl.training_history) == 1 and np.isfinite(ctrl.training_history[0])
    assert ctrl.weights.finite()
    assert ctrl.learner.stats["sweeps"] == 30                  # 3 s at dt = 0.1 s, one sweep per step
    # it is bound to the scenario itself, not to the last training episode (random obstacles, 3 s plan)
    base = formation_env.parallel_env("paper_real").model
    np.testing.assert_array_equal(ctrl.model.constraints.obstacle_centers, base.constraints.obstacle_centers)
    assert ctrl.model.num_steps == base.num_steps and ctrl.learner.model is ctrl.model
    # deploy on the real-robot scenario (delays, noise, RK4 plant): acting never changes the weights
    env = formation_env.parallel_env("paper_real", duration=2.0)
    frozen = ctrl.weights.copy()
    sweeps = ctrl.learner.stats["sweeps"]
    traj = rollout(env, ctrl, seed=4)
    assert traj.num_steps == 20
    assert _same_weights(ctrl.weights, frozen)
    assert ctrl.learner.stats["sweeps"] == sweeps
    assert np.all(np.isfinite(traj.actions))


def test_save_and_load_round_trip_gives_identical_actions(offline_policy, tmp_path):
    ctrl = offline_policy
    path = ctrl.save(tmp_path / "policy")
    assert path.suffix == ".npz" and path.exists()
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["scenario"] == "paper_real" and meta["config"] == ctrl.config.to_dict()
    env = formation_env.parallel_env("paper_real", duration=2.0)
    loaded = SLDMPC.load(path, env)
    assert loaded.mode == "offline" and loaded.config == ctrl.config
    assert _same_weights(loaded.weights, ctrl.weights)
    a = rollout(env, ctrl, seed=5)
    b = rollout(formation_env.parallel_env("paper_real", duration=2.0), loaded, seed=5)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.poses, b.poses)
    # loading for online use keeps the weights and resumes learning from them
    online = SLDMPC.load(path, env, mode="online")
    assert online.mode == "online" and _same_weights(online.weights, ctrl.weights)


def test_load_rejects_other_graphs_missing_and_foreign_files(offline_policy, tmp_path):
    path = offline_policy.save(tmp_path / "policy.npz")
    with pytest.raises(ValueError, match="different graph"):
        SLDMPC.load(path, formation_env.parallel_env("paper_sim"))
    # same number of robots, different links: both pinned, no edge between them
    two_star = formation_env.parallel_env(formation_env.make_scenario(2, graph="star"))
    with pytest.raises(ValueError, match="different graph"):
        SLDMPC.load(path, two_star)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SLDMPC.load(tmp_path / "nowhere.npz", formation_env.parallel_env("paper_real"))
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.zeros(3))
    with pytest.raises(ValueError, match="not an SL-DMPC policy"):
        SLDMPC.load(foreign, formation_env.parallel_env("paper_real"))


# ---------------------------------------------------------------------------------------------- settings

@pytest.mark.parametrize("field, value", [
    ("mu", 0.0), ("mu", -1.0), ("mu", float("nan")), ("scale_x", 0.0), ("delta", 0.0), ("delta", 1.5),
    ("gamma_c", -0.1), ("gamma_a", -1e-3), ("gamma_L", -1.0), ("q_c2", -0.1), ("lookahead", -0.3),
    ("init_noise", -0.01), ("weight_cap", -1.0), ("sweeps", 0), ("init", "xavier"), ("shaping", "quadratic"),
    ("terminal_scale", 0.0), ("tolerance", -1e-3),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"SLDMPCConfig\.{field}\b"):
        SLDMPCConfig(**{field: value})


def test_config_defaults_are_the_spec_values_and_frozen():
    cfg = SLDMPCConfig()
    assert (cfg.mu, cfg.scale_x, cfg.gamma_c, cfg.gamma_a, cfg.gamma_L) == (0.5, 2.0, 0.05, 0.05, 0.01)
    assert (cfg.q_c1, cfg.q_c2, cfg.sweeps, cfg.tolerance, cfg.lookahead, cfg.delta) == (1.0, 0.1, 1, 1e-3, 0.3, 0.05)
    assert cfg.guard and cfg.init == "lqr" and cfg.normalize
    assert SLDMPCConfig(**cfg.to_dict()) == cfg
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.mu = 1.0


def test_controller_rejects_bad_mode_and_missing_observations():
    env = formation_env.parallel_env("paper_real", duration=1.0)
    with pytest.raises(ValueError, match="mode"):
        SLDMPC.from_env(env, mode="batch")
    ctrl = SLDMPC.from_env(env)
    obs, _ = env.reset(seed=0)
    del obs["robot_2"]
    with pytest.raises(ValueError, match="robot_2"):
        ctrl.act(obs)


def test_guard_backup_keeps_a_chaser_out_of_the_robot_ahead():
    """Robot 1 must overtake robot 2, which sits slowly in its lane: u⁰ alone (the spec's last resort) drives it
    inside r_c; the guard's backup (a conflict plan, else a weaker formation term and the yield rule) does not.
    The guard is tested on its own (learner "none": u⁰ and the guard), then with the default learner."""
    import formation_env as fe
    from formation_env.evaluation import rollout
    from formation_env.metrics import episode_metrics
    from sldmpc_agents.controller import SLDMPC, SLDMPCConfig

    scn = fe.make_scenario(2, columns=1, duration=6.0, initial={
        "kind": "fixed", "poses": [[-9.6, 1.0, 0.0, 1.6], [-8.5, 1.05, 0.0, 0.1]]})
    out = {}
    for backup in (False, True, "learning"):
        env = fe.parallel_env(scn)
        cfg = SLDMPCConfig() if backup == "learning" else SLDMPCConfig(learner="none", guard_backup=backup)
        ctrl = SLDMPC.from_env(env, cfg)
        traj = rollout(env, ctrl, seed=0)
        out[backup] = (episode_metrics(traj, env.model, scenario="swap", controller="sldmpc", mode="online",
                                       seed=0), ctrl.stats())
    assert out[False][0]["robot_constraint_violations"] > 0
    assert out[False][1]["guard_unsafe"] > 0
    assert out[True][0]["robot_constraint_violations"] == 0
    assert out[True][0]["min_robot_distance_m"] >= 0.5
    assert out[True][1]["guard_plans"] + out[True][1]["guard_backups"] > 0
    assert out["learning"][0]["robot_constraint_violations"] == 0


def test_delay_compensation_brings_the_error_back_to_the_truth():
    """With delayed messages (no noise) the advanced messages give an e_i(k) far closer to the true one than the
    raw received data; without delays nothing is changed."""
    import formation_env as fe
    from sldmpc_agents.controller import SLDMPC

    env = fe.parallel_env("paper_real", imperfections={"delay_max": 2, "noise_std": [0.0, 0.0, 0.0]})
    ctrl = SLDMPC.from_env(env, mode="offline")
    obs, infos = env.reset(seed=1)
    ctrl.reset(1)
    raw_err, comp_err = [], []
    for _ in range(60):
        ob = env.model.observation.unpack(np.stack([obs[a] for a in env.model.agents]))
        true_e = np.stack([infos[a]["error"] for a in env.model.agents])
        if ob.leader_age.any() or ob.neighbor_age.any():
            comp, _ = ctrl._compensate(ob)
            raw_err.append(np.abs(ob.error - true_e)[:, :2].max())
            comp_err.append(np.abs(comp - true_e)[:, :2].max())
        obs, _, _, _, infos = env.step(ctrl.act(obs))
    assert len(raw_err) > 20
    assert np.mean(comp_err) < 0.2 * np.mean(raw_err)
    clean = fe.parallel_env("paper_sim")
    obs, _ = clean.reset(seed=0)
    ob = clean.model.observation.unpack(np.stack([obs[a] for a in clean.model.agents]))
    assert not ob.neighbor_age.any() and not ob.leader_age.any()      # so act() leaves e_i as observed


@pytest.mark.parametrize("scenario", ["paper_sim", "paper_real"])
def test_the_frozen_fast_path_gives_the_general_paths_actions(scenario):
    """Deployed frozen, the lean path (own error and pose straight from the observation, one compiled call) and
    the general one (the unpacked observation, delay compensation, StepContext, the learner's act) apply the
    same inputs at every step, with obstacles ahead and, on paper_real, delayed messages."""
    import formation_env as fe
    from formation_env.evaluation import rollout as run

    trajs = []
    for fast in (True, False):
        env = fe.parallel_env(scenario, duration=12.0)
        ctrl = SLDMPC.from_env(env, mode="offline")
        ctrl.frozen_fast_path = fast
        trajs.append(run(env, ctrl, seed=3))
    np.testing.assert_array_equal(trajs[0].actions, trajs[1].actions)
    assert np.abs(trajs[0].actions).max() > 0.1


def test_validation_workers_do_not_change_the_result():
    """Validation episodes in two worker processes give the very histories and weights of the in-process run."""
    scn = dataclasses.replace(formation_env.load_scenario("paper_real"), duration=4.0)
    kwargs = dict(episodes=1, seed=2, validation_episodes=2, gain_search=1, progress=False)
    runs = [train_offline(scn, workers=w, **kwargs) for w in (1, 2)]
    assert runs[0].validation_history == runs[1].validation_history
    np.testing.assert_array_equal(runs[0].weights.actor, runs[1].weights.actor)
    np.testing.assert_array_equal(runs[0].weights.gain, runs[1].weights.gain)
    with pytest.raises(ValueError, match="workers"):
        train_offline(scn, workers=0, **kwargs)
