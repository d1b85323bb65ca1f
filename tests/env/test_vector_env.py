"""The native vector env: same trajectories as K independent envs, autoreset, registration, SB3 views."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import formation_env as fe
from formation_env.gym_adapter import CentralizedFormationEnv
from formation_env.rl import RLConfig
from formation_env.vector_env import FormationVectorEnv

SCENARIOS = [
    ("paper_sim", {"initial": {"kind": "random"}}),
    (fe.make_scenario(5, obstacles=[(-4.0, 0.5, 0.3), (3.0, -1.0, 0.4)], terminate_on_collision=True), {}),
    (fe.make_scenario(3, lateral_spacing=0.45, longitudinal_spacing=0.45,
                      initial={"min_robot_distance": 0.3, "lateral_spread": 0.3, "lag_spread": 0.3}), {}),
    # a curve under the paper's (leader) reference: the reference plan varies per step
    (fe.make_scenario(4, reference={"kind": "arc", "yaw_rate": 0.1}, formation_reference="leader"), {}),
]


@pytest.mark.parametrize("case", range(len(SCENARIOS)))
def test_same_seeds_give_the_trajectories_of_independent_envs(case):
    scn, kw = SCENARIOS[case]
    k = 5
    vec = gymnasium.make_vec(fe.ENV_ID, num_envs=k, vectorization_mode="vector_entry_point", scenario=scn, **kw)
    assert isinstance(vec, FormationVectorEnv)
    singles = [CentralizedFormationEnv(scn, **kw) for _ in range(k)]
    obs, _ = vec.reset(seed=20)
    np.testing.assert_array_equal(obs, [e.reset(seed=20 + c)[0] for c, e in enumerate(singles)])
    assert len({o.tobytes() for o in obs}) == k                    # different starts per copy
    rng = np.random.default_rng(case)
    pending = [False] * k                                          # NEXT_STEP: this copy resets at this step
    ends, cost = 0, 0.0
    for _ in range(250):
        act = rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32)
        obs, rew, term, trunc, info = vec.step(act)
        for c, env in enumerate(singles):
            if pending[c]:
                o, _ = env.reset()                                 # continues the copy's seeded generator
                assert rew[c] == 0.0 and not term[c] and not trunc[c]
                pending[c] = False
            else:
                o, r, te, tr, i = env.step(act[c])
                assert (te, tr) == (term[c], trunc[c])
                assert rew[c] == pytest.approx(r, rel=1e-12, abs=1e-12)
                assert info["stage_cost"][c] == pytest.approx(i["stage_cost"], rel=1e-12)
                assert info["cost"][c] == i["cost"] and info["collision"][c] == i["collision"]
                assert info["formation_error"][c] == pytest.approx(i["formation_error"], rel=1e-12)
                pending[c] = te or tr
                ends += te or tr
                cost += i["cost"]
            np.testing.assert_allclose(obs[c], o, rtol=1e-5, atol=1e-6)
    assert ends >= 3                                               # autoreset was exercised


def test_same_step_autoreset_reports_the_final_observation():
    kw = {"initial": {"kind": "random"}}
    vec = FormationVectorEnv(3, autoreset_mode="SameStep", **kw)
    singles = [CentralizedFormationEnv(**kw) for _ in range(3)]
    vec.reset(seed=4)
    for c, e in enumerate(singles):
        e.reset(seed=4 + c)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(200):
        act = rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32)
        obs, rew, term, trunc, info = vec.step(act)
        for c, e in enumerate(singles):
            o, r, te, tr, _ = e.step(act[c])
            assert rew[c] == pytest.approx(r, rel=1e-12)
            if te or tr:
                ends += 1
                assert info["_final_obs"][c]
                np.testing.assert_allclose(info["final_obs"][c], o, rtol=1e-5, atol=1e-6)
                o, _ = e.reset()
            np.testing.assert_allclose(obs[c], o, rtol=1e-5, atol=1e-6)
    assert ends >= 2


def test_same_seed_same_result_and_sync_mode_still_available():
    def run(seed):
        vec = FormationVectorEnv(4, initial={"kind": "random"})
        out = [vec.reset(seed=seed)[0]]
        rng = np.random.default_rng(1)
        for _ in range(30):
            out.append(vec.step(rng.uniform(-1, 1, vec.action_space.shape))[0])
        return np.stack(out)

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))
    sync = gymnasium.make_vec(fe.ENV_ID, num_envs=2, vectorization_mode="sync")
    assert isinstance(sync, gymnasium.vector.SyncVectorEnv)
    assert sync.single_observation_space == FormationVectorEnv(2).single_observation_space


def test_bad_input_is_refused_with_a_clear_error():
    with pytest.raises(fe.ScenarioError, match="imperfections"):
        FormationVectorEnv(2, imperfections={"delay_max": 2})
    with pytest.raises(fe.ScenarioError, match="formation.reference"):    # a curve resolves to slot targets
        FormationVectorEnv(2, scenario=fe.make_scenario(4, reference={"kind": "arc", "yaw_rate": 0.1}))
    with pytest.raises(ValueError, match="num_envs"):
        FormationVectorEnv(0)
    with pytest.raises(ValueError, match="autoreset_mode"):
        FormationVectorEnv(2, autoreset_mode="sometimes")
    vec = FormationVectorEnv(3)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((3, 16)))
    vec.reset(seed=0)
    before = vec._q.copy()
    bad = np.zeros((3, 16))
    bad[2, 5] = np.nan
    with pytest.raises(ValueError, match="copy 2"):
        vec.step(bad)
    with pytest.raises(ValueError, match=r"\(3, 16\)"):
        vec.step(np.zeros((3, 15)))
    with pytest.raises(ValueError, match="seed"):
        vec.reset(seed=[1, 2])
    np.testing.assert_array_equal(vec._q, before)


@pytest.mark.parametrize("per_robot", [False, True])
def test_sb3_views_train_and_report_episode_ends(per_robot):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from baselines.sb3_vec_env import NativeVecEnv

    venv = NativeVecEnv(per_robot=per_robot, num_copies=2, initial={"kind": "random"},
                        rl=RLConfig(max_formation_error=3.0))
    m = venv.n_robots
    assert venv.num_envs == (2 * m if per_robot else 2)
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (venv.num_envs, *venv.observation_space.shape) and obs.dtype == np.float32
    rng = np.random.default_rng(0)
    dones_seen = 0
    for _ in range(150):
        obs, rew, done, infos = venv.step(rng.uniform(-1, 1, (venv.num_envs, *venv.action_space.shape)))
        assert rew.dtype == np.float32 and ((rew >= 0) & (rew <= 1)).all()
        for i in np.flatnonzero(done):
            assert infos[i]["terminal_observation"].shape == venv.observation_space.shape
            assert "TimeLimit.truncated" in infos[i]
        dones_seen += int(done.sum())
    assert dones_seen > 0
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(64)
