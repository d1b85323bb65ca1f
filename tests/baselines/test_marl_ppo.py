"""baselines.marl_ppo: reward/cost separation, the Lagrange step, GAE against closed forms, resume, policy file."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from baselines.marl_policy import MARLPolicyController, load_policy
from baselines.marl_ppo import PPOConfig, Trainer, gae, lagrange_step, load_config, slot_reward, train

TINY = {"num_envs": 2, "n_steps": 16, "epochs": 2, "minibatch_size": 64, "hidden": 16, "checkpoint_every": 2}


def tiny(algo: str, updates: int = 4, **kw) -> PPOConfig:
    per = TINY["num_envs"] * TINY["n_steps"] * 8
    return PPOConfig(**{**TINY, "algo": algo, "total_robot_steps": per * updates, **kw})


# ------------------------------------------------------------------ reward and cost
def test_slot_reward_keeps_a_gradient_down_to_centimetres():
    d = np.array([0.0, 0.01, 0.02, 1.0, 1.01, 10.0, 20.0])
    r = slot_reward(d, 0.05, 10.0)
    assert r[0] == 1.0 and r[-2] == pytest.approx(0.0) and r[-1] == 0.0
    assert np.all(np.diff(r) <= 0)
    slope_cm = (r[1] - r[2]) / 0.01
    slope_m = (r[3] - r[4]) / 0.01
    assert slope_cm > 10 * slope_m


def test_reward_does_not_see_the_cost(tmp_path):
    """Same seed: IPPO and PPO-Lagrangian sample the same first rollout; the reward buffers are identical while
    only the Lagrangian run learns a (non-zero) cost signal, which the reward never contains."""
    kw = {"n_steps": 64, "curriculum": (("obstacles/random", 1.0),)}
    a = Trainer(tiny("ippo", **kw), tmp_path / "a", tensorboard=False)
    b = Trainer(tiny("ppo-lag", **kw), tmp_path / "b", tensorboard=False)
    ra, rb = a._rollout(), b._rollout()
    assert np.array_equal(ra["act"], rb["act"])
    assert np.array_equal(ra["rew"], rb["rew"])
    assert ra["stats"]["cost_per_robot_step"] == rb["stats"]["cost_per_robot_step"] > 0   # the start violates
    assert np.abs(rb["cost"]).sum() > 0
    raw = slot_reward(0.0, 0.05, 10.0)
    assert ra["stats"]["reward_per_robot_step"] <= raw


# ------------------------------------------------------------------ Lagrange multiplier
@pytest.mark.parametrize("jc, limit, grows", [(5.0, 2.0, True), (0.5, 2.0, False)])
def test_lagrange_multiplier_moves_toward_the_constraint(jc, limit, grows):
    lam = torch.tensor(1.0, requires_grad=True)
    opt = torch.optim.Adam([lam], lr=0.035)
    before = float(lam.detach())
    after = lagrange_step(lam, opt, jc, limit)
    assert (after > before) == grows and after == pytest.approx(before + (0.035 if grows else -0.035), rel=1e-4)


def test_lagrange_multiplier_is_projected_onto_nonnegative():
    lam = torch.tensor(0.01, requires_grad=True)
    opt = torch.optim.Adam([lam], lr=0.035)
    assert lagrange_step(lam, opt, 0.0, 2.0) == 0.0


# ------------------------------------------------------------------ GAE
def test_gae_with_lambda_one_is_the_discounted_return():
    g, t_len = 0.9, 4
    rew = np.ones((t_len, 1))
    adv, ret = gae(rew, np.zeros((t_len, 1)), np.zeros((t_len, 1)), np.array([2.0]), g, 1.0)
    expect = [sum(g ** k for k in range(t_len - t)) + g ** (t_len - t) * 2.0 for t in range(t_len)]
    assert ret[:, 0] == pytest.approx(expect)


def test_gae_with_lambda_zero_is_the_td_error_and_stops_at_episode_ends():
    g = 0.5
    rew = np.array([[1.0], [2.0], [3.0]])
    val = np.array([[0.5], [1.0], [4.0]])
    done = np.array([[0.0], [1.0], [0.0]])
    adv, _ = gae(rew, val, done, np.array([8.0]), g, 0.0)
    assert adv[:, 0] == pytest.approx([1 + g * 1.0 - 0.5, 2 - 1.0, 3 + g * 8.0 - 4.0])
    adv1, _ = gae(rew, val, done, np.array([8.0]), g, 1.0)
    # the episode ends after step 1: step 0 sees step 1's reward but nothing beyond
    assert adv1[0, 0] == pytest.approx(1 + g * 2 - 0.5)


# ------------------------------------------------------------------ resume and files
def _params(path):
    actor, mean, var, _ = load_policy(path)
    return torch.cat([p.detach().flatten() for p in actor.parameters()]).numpy(), mean, var


@pytest.mark.parametrize("algo", ["mappo-lag"])
def test_interrupted_run_resumes_to_the_same_result(tmp_path, monkeypatch, algo):
    cfg = tiny(algo, updates=4, curriculum=(("no-obstacles/scenario", 0.5), ("obstacles/random", 0.5)))
    rec_a = train(cfg, tmp_path / "a", tensorboard=False)
    calls = {"n": 0}
    original = Trainer._update

    def interrupt_third(self, buf):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, buf)

    monkeypatch.setattr(Trainer, "_update", interrupt_third)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "b", tensorboard=False)
    monkeypatch.setattr(Trainer, "_update", original)
    assert (tmp_path / "b" / "checkpoint.pt").is_file()
    rec_b = train(cfg, tmp_path / "b", tensorboard=False)
    pa, pb = _params(tmp_path / "a" / "policy.pt"), _params(tmp_path / "b" / "policy.pt")
    for x, y in zip(pa, pb):
        assert np.array_equal(x, y)
    assert rec_a["robot_steps"] == rec_b["robot_steps"] == cfg.total_robot_steps
    strip = lambda c: [{k: v for k, v in r.items() if k != "robot_steps_per_s"} for r in c]  # noqa: E731
    assert strip(rec_a["curve"]) == strip(rec_b["curve"])
    assert [r["stage"] for r in rec_a["curve"]] == [0, 0, 1, 1]


def test_resume_refuses_another_configuration(tmp_path):
    train(tiny("ippo", updates=1), tmp_path, tensorboard=False)
    with pytest.raises(ValueError, match="another configuration"):
        train(tiny("ippo", updates=2, lr=1e-3), tmp_path, tensorboard=False)


def test_policy_file_runs_as_a_controller(tmp_path):
    import formation_env as fe

    train(tiny("ippo", updates=1), tmp_path, tensorboard=True)
    assert any((tmp_path / "tb").iterdir())
    env = fe.FormationEnv("paper_sim")
    obs, _ = env.reset(seed=0)
    ctrl = MARLPolicyController(tmp_path / "policy.pt", env)
    act = ctrl.act(obs)
    assert set(act) == set(env.agents) and all(np.all(np.abs(u) <= env.model.u_max + 1e-12) for u in act.values())
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a policy")
    with pytest.raises(ValueError, match="bad.pt"):
        load_policy(bad)


def test_config_validation_and_tuned_file(tmp_path):
    with pytest.raises(ValueError, match="PPOConfig.algo"):
        PPOConfig(algo="dqn")
    with pytest.raises(ValueError, match="curriculum"):
        PPOConfig(curriculum=(("obstacles/random", 0.5),))
    f = tmp_path / "tuned.json"
    f.write_text('{"ippo": {"lr": 0.001, "_trial": 3}}')
    assert load_config("ippo", f).lr == 0.001
    assert load_config("mappo", f).lr == PPOConfig().lr
    assert load_config("ippo", f, lr=0.002).lr == 0.002
    assert PPOConfig().total_robot_steps >= 20_000_000


# ------------------------------------------------------------------ command line, search, statistics
def test_cli_trains_seeds_into_folders_and_resumes(tmp_path, capsys):
    from baselines.cli import main

    out = tmp_path / "ippo"
    args = ["train-ppo", "--algo", "ippo", "--scenario", "paper_sim", "--timesteps", "256", "--num-envs", "2",
            "--n-steps", "16", "--seeds", "0,1", "--out", str(out)]
    assert main(args) == 0
    for s in (0, 1):
        assert (out / f"seed{s}" / "policy.pt").is_file() and (out / f"seed{s}" / "checkpoint.pt").is_file()
    before = (out / "seed0" / "policy.pt").read_bytes()
    assert main(args) == 0                          # resumes: the budget is spent, nothing more is trained
    assert (out / "seed0" / "policy.pt").read_bytes() == before
    assert "seed 1: 256 robot-steps" in capsys.readouterr().out
    assert main(["train-ppo", "--algo", "ippo", "--scenario", "paper_sim", "--out", str(tmp_path / "x.zip")]) == 2
    assert "folder" in capsys.readouterr().err


def test_search_writes_the_best_configuration(tmp_path):
    pytest.importorskip("optuna")
    from baselines.rl_search import run_search

    target = tmp_path / "tuned.json"
    res = run_search("ippo", tmp_path / "study", trials=2, trial_steps=512, write_config=target, progress=False,
                     fixed={"num_envs": 1})
    assert res["trials"] == 2
    data = __import__("json").loads(target.read_text())
    cfg = load_config("ippo", target, **{k: v for k, v in TINY.items() if k != "hidden"})
    assert cfg.lr == data["ippo"]["lr"] == res["best_params"]["lr"]


def test_iqm_interval():
    from baselines.rl_stats import iqm, iqm_interval

    assert iqm([1, 2, 3, 4, 100]) == pytest.approx(3.0)
    point, lo, hi = iqm_interval([0.1, 0.2, 0.3, 0.4, 0.5])
    assert point == pytest.approx(0.3) and 0.1 <= lo <= point <= hi <= 0.5
    assert iqm_interval([0.7]) == (0.7, 0.7, 0.7)


def test_compare_uses_published_rl_policies(tmp_path, monkeypatch):
    import baselines.compare as cmp
    from baselines.cli import main

    train(tiny("ippo", updates=1), tmp_path / "run", tensorboard=False)
    pol = tmp_path / "policies"
    pol.mkdir()
    (pol / "ippo_paper_sim.pt").write_bytes((tmp_path / "run" / "policy.pt").read_bytes())
    monkeypatch.setattr(cmp, "POLICIES_DIR", pol)
    assert cmp.published_policy("ippo", "paper_sim") == pol / "ippo_paper_sim.pt"
    assert cmp.published_policy("mappo", "paper_sim") is None
    out = tmp_path / "cmp"
    assert main(["compare", "--scenario", "paper_sim", "--controllers", "ippo", "--seeds", "0", "--start", "random",
                 "--steps", "5", "--workers", "1", "--out", str(out)]) == 0
    assert "ippo" in (out / "results.md").read_text()
    assert main(["compare", "--scenario", "paper_sim", "--controllers", "mappo", "--seeds", "0", "--steps", "5",
                 "--out", str(tmp_path / "cmp2")]) == 2


def test_desync_spreads_the_copies_over_the_episode(tmp_path):
    """Every copy's first episode is cut at its own random step: afterwards the copies are out of phase."""
    cfg = tiny("ippo", updates=1, num_envs=4, n_steps=64, curriculum=(("obstacles/random", 1.0),))
    tr = Trainer(cfg, tmp_path, tensorboard=False)
    tr.first_cut = np.array([5, 17, 40, 0])          # copy 3: no cut
    tr._rollout()
    assert tr.ep_len.tolist() == [64 - 5, 64 - 17, 64 - 40, 64]
    assert not tr.recent                               # cut episodes are not in J_c
    assert tr.first_cut.tolist() == [0, 0, 0, 0]
