"""The centralised Gymnasium adapter: API checkers, registration, and equivalence with the ParallelEnv.

The id's default is the RL view (formation_env.rl, tests/env/test_rl_view.py); the tests of the physical
spaces' equivalence with the ParallelEnv pass ``rl=None``.
"""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import formation_env as fe
from formation_env.gym_adapter import CentralizedFormationEnv
from formation_env.rl import rl_feature_size


def _tight(m: int = 4, **kw) -> fe.Scenario:
    """Robots closer than the constraint radius, so that costs are non-zero."""
    return fe.make_scenario(m, lateral_spacing=0.45, longitudinal_spacing=0.45,
                            initial={"min_robot_distance": 0.3, "lateral_spread": 0.3, "lag_spread": 0.3},
                            obstacles=[(-6.5, 1.0, 0.3)], **kw)


def _no_warnings(check, *args, **kwargs) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check(*args, **kwargs)
    assert [str(w.message) for w in caught] == []


def test_gymnasium_check_env_paper_sim_through_make_has_no_warnings():
    env = gymnasium.make(fe.ENV_ID)
    # unwrapped, as check_env recommends; its spec makes the checker also build every render mode
    _no_warnings(check_env, env.unwrapped)
    env.close()


def test_gymnasium_check_env_generated_scenario():
    env = CentralizedFormationEnv(fe.make_scenario(3))
    _no_warnings(check_env, env, skip_render_check=True)
    assert env.observation_space.shape == (3 * rl_feature_size(env.model.observation),)
    assert env.action_space.shape == (6,)
    assert env.observation_space.dtype == env.action_space.dtype == np.float32
    raw = CentralizedFormationEnv(fe.make_scenario(3), rl=None)
    assert raw.observation_space.shape == (3 * env.model.observation.size,)


@pytest.mark.parametrize("scenario", ["paper_sim", "paper_real"])
def test_stable_baselines3_check_env_has_no_warnings(scenario):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    _no_warnings(sb3_checker.check_env, gymnasium.make(fe.ENV_ID, scenario=scenario).unwrapped, warn=True)


def _wrapper_chain(env) -> list[type]:
    chain = []
    while isinstance(env, gymnasium.Wrapper):
        chain.append(type(env))
        env = env.env
    return chain + [type(env)]


def test_make_by_id_has_no_time_limit_and_truncates_itself():
    env = gymnasium.make(fe.ENV_ID, duration=0.5)                       # 10 steps at dt = 0.05
    assert env.spec.max_episode_steps is None
    assert gymnasium.wrappers.TimeLimit not in _wrapper_chain(env)
    assert isinstance(env.unwrapped, CentralizedFormationEnv)
    assert env.unwrapped.model.num_steps == 10
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape)
    flags = [env.step(zero)[2:4] for _ in range(10)]
    assert flags[:-1] == [(False, False)] * 9 and flags[-1] == (False, True)
    # an explicit max_episode_steps is the user's own (shorter) limit, applied once by TimeLimit
    env3 = gymnasium.make(fe.ENV_ID, duration=0.5, max_episode_steps=3)
    env3.reset(seed=0)
    assert [env3.step(zero)[3] for _ in range(3)] == [False, False, True]


def test_make_forwards_scenario_overrides_and_render_mode():
    env = gymnasium.make(fe.ENV_ID, scenario=fe.make_scenario(3), dt=0.1, render_mode="rgb_array")
    inner = env.unwrapped
    assert inner.model.num_robots == 3 and inner.model.dt == 0.1
    assert inner.metadata["render_fps"] == inner.parallel_env.metadata["render_fps"] == 10
    assert inner.metadata["render_modes"] == fe.FormationEnv.metadata["render_modes"]
    env.reset(seed=1)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    env.close()


def test_matches_parallel_env_for_same_seed_and_actions():
    scn = _tight(4)
    gym_env, par = CentralizedFormationEnv(scn, rl=None), fe.parallel_env(scn)
    m, d = 4, gym_env.model.observation.size
    obs, info = gym_env.reset(seed=7)
    pobs, pinfo = par.reset(seed=7)
    np.testing.assert_array_equal(obs, np.concatenate([pobs[a] for a in par.possible_agents]))
    assert info["agents"].keys() == pinfo.keys()
    rng = np.random.default_rng(3)
    total_cost = 0.0
    for _ in range(15):
        u = rng.uniform(-4.0, 4.0, 2 * m)                                # also out of range: clipped
        obs, rew, term, trunc, info = gym_env.step(u)
        pobs, prew, pterm, ptrunc, pinfo = par.step({a: u[2 * i:2 * i + 2] for i, a in enumerate(par.agents)})
        np.testing.assert_array_equal(obs, np.concatenate([pobs[a] for a in par.possible_agents]))
        # perfect sensing: the observed formation errors are the true ones of the infos
        np.testing.assert_array_equal(obs.reshape(m, d)[:, 0:4], [i["error"] for i in info["agents"].values()])
        assert rew == sum(prew.values())                                   # same terms, same order: exact
        assert info["cost"] == sum(i["cost"] for i in pinfo.values())
        assert info["collision"] == any(i["collision"] for i in pinfo.values())
        assert (term, trunc) == (any(pterm.values()), any(ptrunc.values()))
        assert [i["formation_error"] for i in info["agents"].values()] == \
            [i["formation_error"] for i in pinfo.values()]
        total_cost += info["cost"]
    assert total_cost > 0                                                 # the comparison covered violations


def test_physical_view_reward_is_minus_total_stage_cost():
    env = CentralizedFormationEnv("paper_sim", rl=None)
    obs, _ = env.reset(seed=0)
    m = env.model
    e = m.observation.unpack(obs.reshape(m.num_robots, -1)).error        # perfect sensing: the true errors
    u = np.tile([0.5, -0.25], m.num_robots)
    _, rew, *_ = env.step(u)
    expected = -float(np.sum(m.stage_cost(e, u.reshape(-1, 2))))
    assert rew == pytest.approx(expected, rel=1e-12)


def test_same_seed_is_deterministic_and_seeds_differ():
    def rollout(env, seed):
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(5):
            obs, rew, *_ = env.step(env.action_space.sample())
            out += [obs, np.array([rew])]
        return np.concatenate(out)

    env = CentralizedFormationEnv(fe.make_scenario(5))                  # random initial condition
    a, b = rollout(env, 11), rollout(CentralizedFormationEnv(fe.make_scenario(5)), 11)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(env.reset(seed=11)[0], env.reset(seed=12)[0])
    # an unseeded reset continues the seeded stream deterministically
    env.reset(seed=5)
    o1 = env.reset()[0]
    env.reset(seed=5)
    np.testing.assert_array_equal(o1, env.reset()[0])


def test_action_errors_name_the_robot_or_the_shape():
    env = CentralizedFormationEnv(fe.make_scenario(3))
    env.reset(seed=0)
    bad = np.zeros(6)
    bad[3] = np.nan                                                       # robot_2's yaw rate
    with pytest.raises(ValueError, match="robot_2"):
        env.step(bad)
    with pytest.raises(ValueError, match=r"\(6,\)"):
        env.step(np.zeros(5))


def test_out_of_range_actions_are_clipped():
    env_a, env_b = CentralizedFormationEnv("paper_sim"), CentralizedFormationEnv("paper_sim")
    env_a.reset(seed=0)
    env_b.reset(seed=0)
    hi = env_a.action_space.high
    ra = env_a.step(10.0 * hi)
    rb = env_b.step(hi)
    np.testing.assert_array_equal(ra[0], rb[0])
    assert ra[1] == rb[1]


def test_termination_on_collision():
    # 0.45 m apart (inside r_c = 0.5, outside contact at 2 x 0.2), driving head-on at 1 m/s
    poses = [[0.0, 0.0, 0.0, 1.0], [0.45, 0.0, np.pi, 1.0]]
    scn = fe.make_scenario(2, initial={"kind": "fixed", "poses": poses}, terminate_on_collision=True)
    env = CentralizedFormationEnv(scn, rl=None)
    _, info = env.reset(seed=0)
    assert not info["collision"] and info["cost"] == 2.0                 # one violation per robot
    _, _, term, trunc, info = env.step(np.zeros(4))                      # 0.35 m apart after one step
    assert term and not trunc and info["collision"]
    assert [i["robot_distance"] for i in info["agents"].values()] == pytest.approx([0.35, 0.35])
