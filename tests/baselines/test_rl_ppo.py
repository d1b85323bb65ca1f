"""PPO / PPO-Lagrangian on the native vector env: the multiplier's update, curves, saved models as controllers."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import formation_env as fe  # noqa: E402
from baselines import cli  # noqa: E402
from baselines.rl_ppo import CurveCallback, LagrangianPenalty, RLPolicyController, train_rl_ppo  # noqa: E402
from formation_env.evaluation import rollout  # noqa: E402

SMALL = {"n_steps": 16, "batch_size": 128, "n_epochs": 1}


def test_lagrangian_multiplier_rises_with_violations_and_shapes_the_reward(tmp_path):
    # robots packed closer than r_c: every step violates, so lambda must grow from 0
    scn = fe.make_scenario(3, lateral_spacing=0.4, longitudinal_spacing=0.4, duration=2.0,
                           initial={"min_robot_distance": 0.25, "lateral_spread": 0.1, "lag_spread": 0.1})
    res = train_rl_ppo(scn, 400, seed=0, lagrangian=True, n_copies=4, ppo_kwargs=SMALL, cost_limit=0.01)
    lam, cost = np.array(res.curve["lam"]), np.array(res.curve["cost"])
    assert len(lam) >= 2 and (cost > 0.01).all()
    assert lam[0] > 0 and np.all(np.diff(lam) > 0)
    for key in ("steps", "stage_cost", "formation_error"):
        assert len(res.curve[key]) == len(lam) and np.isfinite(res.curve[key]).all()


def test_penalty_wrapper_reward_is_r_minus_lambda_c_over_one_plus_lambda():
    from baselines.sb3_vec_env import NativeVecEnv

    kw = dict(per_robot=True, num_copies=2, scenario=fe.make_scenario(3, lateral_spacing=0.4, longitudinal_spacing=0.4,
              initial={"min_robot_distance": 0.25, "lateral_spread": 0.1, "lag_spread": 0.1}))
    plain, pen = NativeVecEnv(**kw), LagrangianPenalty(NativeVecEnv(**kw), lam=2.0)
    for v in (plain, pen):
        v.seed(3)
        v.reset()
    act = np.random.default_rng(0).uniform(-1, 1, (plain.num_envs, 2))
    _, r, _, infos = plain.step(act)
    _, rp, _, _ = pen.step(act)
    c = np.array([i["cost"] for i in infos])
    assert c.sum() > 0
    np.testing.assert_allclose(rp, (r - 2.0 * c) / 3.0, rtol=1e-6)


def test_plain_ppo_keeps_lambda_zero_and_saved_model_runs_as_controller(tmp_path):
    res = train_rl_ppo("paper_sim", 300, seed=1, n_copies=2, ppo_kwargs=SMALL)
    assert res.curve["lam"] == [0.0] * len(res.curve["lam"])
    path = tmp_path / "m.zip"
    res.model.save(path)
    env = fe.FormationEnv("paper_sim")
    a = RLPolicyController(path, env)
    b = RLPolicyController(res.model.policy, env)
    traj = rollout(env, a, seed=0, max_steps=20)
    obs, _ = env.reset(seed=0)
    ua, ub = a.act(obs), b.act(obs)
    for k in ua:
        np.testing.assert_allclose(ua[k], ub[k], rtol=1e-6)
        assert np.all(np.abs(ua[k]) <= env.model.u_max)
    assert np.isfinite(traj.poses).all()
    # the CLI runs it by name, and a shaped-cost PPO file is refused with a one-line error
    assert cli.main(["run", "--scenario", "paper_sim", "--controller", "ppo-vec", "--policy", str(path),
                     "--steps", "5", "--video", "none", "--out", str(tmp_path / "run")]) == 0


def test_curve_callback_without_penalty_is_plain():
    cb = CurveCallback()
    assert cb.penalty is None and set(cb.curve) >= {"steps", "stage_cost", "cost", "formation_error", "lam"}


def test_train_ppo_cli_lagrangian_writes_a_ppo_lag_model(tmp_path, capsys):
    # 200 robot-steps: SB3 rounds up to one whole rollout (64 steps x 16 copies x 8 robots)
    out = tmp_path / "lag.zip"
    assert cli.main(["train-ppo", "--scenario", "paper_sim", "--lagrangian", "--timesteps", "200",
                     "--out", str(out)]) == 0, capsys.readouterr().err
    assert out.is_file() and "ppo-lag" in capsys.readouterr().out
    assert cli.main(["run", "--scenario", "paper_sim", "--controller", "ppo", "--policy", str(out),
                     "--steps", "3", "--video", "none", "--out", str(tmp_path / "bad")]) == 2
    assert "rl_features-v1" in capsys.readouterr().err
