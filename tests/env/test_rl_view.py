"""The RL view (formation_env.rl): scaled actions, bounded features, the [0, 1] reward, lost-formation ends."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import formation_env as fe
from formation_env.gym_adapter import CentralizedFormationEnv
from formation_env.rl import RLConfig, RLParallelEnv


def _random_scenario(rng: np.random.Generator) -> fe.Scenario:
    m = int(rng.integers(2, 9))
    obstacles = [(float(rng.uniform(-5, 15)), float(rng.uniform(-3, 3)), 0.3) for _ in range(int(rng.integers(0, 3)))]
    return fe.make_scenario(m, obstacles=obstacles)


def test_parallel_api_test_passes():
    parallel_api_test(RLParallelEnv(fe.make_scenario(3)), num_cycles=30)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scaled_actions_reward_and_stage_cost_match_the_physical_env(seed):
    rng = np.random.default_rng(seed)
    scn = _random_scenario(rng)
    rl, raw = RLParallelEnv(scn, rl=RLConfig(terminate_on_lost=False)), fe.FormationEnv(scn)
    rl.reset(seed=seed)
    raw.reset(seed=seed)
    m, umax = raw.model.num_robots, raw.model.u_max
    for _ in range(40):
        a = {ag: rng.uniform(-1, 1, 2).astype(np.float32) for ag in raw.agents}
        _, r_rl, _, _, info = rl.step(a)
        _, r_raw, *_ = raw.step({ag: v.astype(float) * umax for ag, v in a.items()})
        np.testing.assert_array_equal(rl.world.poses, raw.world.poses)
        cost = -np.array([r_raw[ag] for ag in raw.possible_agents])
        assert [info[ag]["stage_cost"] for ag in raw.possible_agents] == pytest.approx(cost, rel=1e-12)
        want = 1.0 - min(cost.sum() / (m * RLConfig().cost_scale), 1.0)
        assert list(r_rl.values()) == [pytest.approx(want, rel=1e-12)] * m
        assert 0.0 <= want <= 1.0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_observations_stay_inside_their_finite_float32_bounds(seed):
    rng = np.random.default_rng(seed)
    env = CentralizedFormationEnv(_random_scenario(rng))
    space = env.observation_space
    assert np.isfinite(space.low).all() and np.isfinite(space.high).all()
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(200):
        assert obs.dtype == np.float32 and space.contains(obs)
        obs, rew, term, trunc, _ = env.step(env.action_space.sample())
        assert 0.0 <= rew <= 1.0
        if term or trunc:
            obs, _ = env.reset()


def test_lost_formation_terminates_only_when_enabled():
    full = np.tile(np.float32([1.0, 1.0]), 8)                  # full throttle in circles: leaves the slots
    for cfg, expect in ((RLConfig(), True), (RLConfig(terminate_on_lost=False), False)):
        env = CentralizedFormationEnv("paper_sim", rl=cfg)
        env.reset(seed=0)
        for k in range(300):
            _, _, term, trunc, info = env.step(full)
            if term:
                break
        assert term is expect
        if expect:
            assert info["formation_error"] > cfg.max_formation_error and not info["collision"]
            with pytest.raises(RuntimeError, match="reset"):
                env._inner.step(dict(zip(env.agents, full.reshape(8, 2))))


@pytest.mark.parametrize("field, value", [("cost_scale", 0.0), ("max_formation_error", -1.0),
                                          ("obs_clip", float("nan")), ("position_scale", True),
                                          ("terminate_on_lost", 1)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        RLConfig(**{field: value})


def test_bad_actions_name_the_agent_and_leave_the_state():
    env = RLParallelEnv(fe.make_scenario(3))
    env.reset(seed=0)
    before = env.state()
    good = {a: np.zeros(2, np.float32) for a in env.agents}
    for bad, what in (({**good, "robot_2": np.array([np.nan, 0.0])}, "robot_2"),
                      ({**good, "robot_9": np.zeros(2)}, "robot_9"),
                      ({**good, "robot_1": np.zeros(3)}, "robot_1"),
                      ({**good, "robot_3": "ab"}, "robot_3")):
        with pytest.raises(ValueError, match=what):
            env.step(bad)
        np.testing.assert_array_equal(env.state(), before)
