"""The distilled policy (sldmpc_agents.distill): its compiled network against a numpy reference, DAgger on a
tiny budget, the validated acceptance, policy files (round trip on another team, one-line refusals)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

import formation_env
from formation_env.evaluation import rollout
from sldmpc_agents import distill
from sldmpc_agents.controller import SLDMPC
from sldmpc_agents.distill import PolicyNet, frozen_config, frozen_controller
from sldmpc_agents.kernels.policy_net import GATE_GAIN, GATE_GRADIENT, MARGIN_GATE, NUM_INPUTS, V1_INPUTS, net_forward


def _net(seed: int = 0, hidden: int = 6, scale: float = 0.3) -> PolicyNet:
    rng = np.random.default_rng(seed)
    return PolicyNet(rng.normal(0, 0.2, NUM_INPUTS), rng.uniform(0.5, 2.0, NUM_INPUTS),
                     rng.normal(0, 1, (NUM_INPUTS, hidden)), rng.normal(0, 1, hidden),
                     scale * rng.normal(0, 1, (hidden, 2)), scale * rng.normal(0, 1, 2))


@pytest.mark.parametrize("v1", [False, True])
def test_network_kernel_equals_numpy_reference(v1):
    net = _net()
    rng = np.random.default_rng(1)
    x = rng.normal(0, 1, (7, NUM_INPUTS))
    x[:, (8, 13)] = np.abs(x[:, (8, 13)]) * [[0.0], [0.01], [0.05], [0.2], [1.0], [0.0], [0.03]]
    x[:, 18:22] = np.tanh(x[:, 18:22]) * (np.arange(7) % 2)[:, None]     # some robots with ∇B = 0
    x[:, 25] = [0.5, 0.05, 0.15, 0.2, 0.35, 1.0, -0.2]                    # margins: closed, fading, open
    lo, hi = MARGIN_GATE
    near = np.minimum(1.0, GATE_GAIN * (x[:, 8] + x[:, 13]))
    if v1:      # a format-v1 network: the first 25 inputs, the gate faded by the barrier gradient
        net = PolicyNet(net.mean[:V1_INPUTS], net.std[:V1_INPUTS], net.w1[:V1_INPUTS], net.b1, net.w2, net.b2,
                        gate_mode=GATE_GRADIENT)
        g = near * (1.0 - np.abs(x[:, 18:22]).max(axis=1))
    else:
        g = near * np.clip((x[:, 25] - lo) / (hi - lo), 0.0, 1.0)
    d = len(net.mean)
    out = np.full((7, 2), 0.5)
    net_forward(x, *net.kernel_args(), out)
    ref = 0.5 + g[:, None] * (np.tanh(((x[:, :d] - net.mean) / net.std) @ net.w1 + net.b1) @ net.w2 + net.b2)
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)
    assert np.array_equal(out[[0, 5]], np.full((2, 2), 0.5))      # closed gate: exactly u⁰'s input
    np.testing.assert_allclose(net.gate_values(x), g, atol=1e-15)


def test_deployed_step_adds_the_gated_network_to_u0():
    env = formation_env.parallel_env("paper_real", duration=2.0, obstacles=[(3.0, 0.0, 0.4)])
    net = _net(scale=0.5)
    base = frozen_controller(env.model, frozen_config(), 1.0, None)
    with_net = frozen_controller(env.model, frozen_config(), 1.0, net)
    base.learner.record_inputs = True
    obs, _ = env.reset_arrays(seed=0)
    for _ in range(5):
        u0 = base.act_arrays(obs)
        u = with_net.act_arrays(obs)
        add = np.zeros((env.model.num_robots, 2))
        net_forward(base.learner.last_inputs, *net.kernel_args(), add)
        want = np.clip(base.learner.last_base + add, -env.model.u_max, env.model.u_max)
        np.testing.assert_allclose(u, want, atol=1e-12)
        np.testing.assert_allclose(u0, np.clip(base.learner.last_base, -env.model.u_max, env.model.u_max))
        obs = env.step_arrays(u)[0]


TINY = dict(iterations=2, episodes=1, validation_episodes=1, gain_search=0, hidden=8, epochs=40, progress=False)


@pytest.fixture(scope="module")
def tiny():
    """A DAgger run on paper_real (2 robots) shortened to 8 s, and a labelled held-out episode."""
    scn = formation_env.load_scenario("paper_real").replace(duration=8.0)
    ctrl = distill.train_distilled(scn, seed=3, **TINY)
    draw = distill.scenario_sampler(scn, None, (0.3, 0.5))
    x, t, _ = distill._label_episode((draw(np.random.default_rng(99)), frozen_config(), 1.0, None, 1.0, False))
    return scn, ctrl, x, t


def test_dagger_tiny_budget_improves_imitation_and_is_deterministic(tiny):
    scn, ctrl, x, t = tiny
    rec = ctrl.distilled["training"]
    assert rec["samples"] > 0 and len(rec["fits"]) == 2
    fitted = [distill.fit_policy_net(x, t, hidden=8, epochs=40, seed=0)[0]]
    # the fit of the held-out episode's own labels is closer to them than u⁰ is
    assert distill.imitation_loss(fitted[0], x, t) < distill.imitation_loss(None, x, t)
    again = distill.train_distilled(scn, seed=3, **TINY)
    assert again.distilled["training"]["fits"] == rec["fits"]
    assert again.validation_history == ctrl.validation_history
    a, b = ctrl.learner.policy_net, again.learner.policy_net
    assert (a is None) == (b is None)
    if a is not None:
        for u, v in zip(a.arrays(), b.arrays()):
            assert np.array_equal(u, v)


@pytest.mark.parametrize("better", [True, False])
def test_validation_keeps_only_a_better_refit(monkeypatch, better):
    scn = formation_env.load_scenario("paper_real").replace(duration=3.0)

    def score(job):
        net = job[3]
        return (90.0 if better else 110.0) if net is not None else 100.0, 0, 0

    monkeypatch.setattr(distill, "_validate_one", score)
    ctrl = distill.train_distilled(scn, seed=0, **{**TINY, "iterations": 1})
    last = ctrl.validation_history[-1]
    assert last["accepted"] is better
    assert (ctrl.learner.policy_net is not None) is better
    assert last["cost"] == (90.0 if better else 100.0)


def test_policy_file_round_trip_on_another_team_and_refusals(tmp_path):
    env = formation_env.parallel_env(formation_env.make_scenario(3, duration=2.0))
    ctrl = frozen_controller(env.model, frozen_config(), 0.5, _net())
    ctrl.distilled["team_size"] = [2, 16]
    path = ctrl.save(tmp_path / "d.npz")
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["format"] == "sldmpc-distilled-v2" and meta["gain_scale"] == 0.5
    assert meta["gate"] == {"kind": "margin", "bounds": list(MARGIN_GATE)}
    loaded = SLDMPC.load(path, env)
    obs, _ = env.reset_arrays(seed=1)
    np.testing.assert_array_equal(loaded.act_arrays(obs), ctrl.act_arrays(obs))
    # another team of the same robots: 6 robots on a line
    other = formation_env.parallel_env(formation_env.make_scenario(6, duration=2.0))
    other_ctrl = SLDMPC.load(path, other)
    assert other_ctrl.learner.policy_net is not None
    rollout(other, other_ctrl, seed=0)
    with pytest.raises(ValueError, match=r"trained on teams of 2-16 robots, this scenario has 20") as err:
        SLDMPC.load(path, formation_env.parallel_env(formation_env.make_scenario(20, duration=2.0)))
    assert "\n" not in str(err.value) and "d.npz" in str(err.value)
    with pytest.raises(ValueError, match="deployed frozen"):
        SLDMPC.load(path, env, mode="shielded")
    meta["robot_type"]["u_max"] = [9.0, 9.0]
    bad = tmp_path / "bad.npz"
    with np.load(path) as z:
        np.savez(bad, **{k: z[k] for k in z.files if k != "meta"}, meta=np.array(json.dumps(meta)))
    with pytest.raises(ValueError, match=r"trained for robots with u_max \[9.0, 9.0\].*another robot type"):
        SLDMPC.load(bad, env)
    meta["robot_type"] = json.loads(path.with_suffix(".json").read_text())["robot_type"]
    meta["inputs"] = meta["inputs"][:24] + meta["inputs"][25:]
    with np.load(path) as z:
        np.savez(bad, **{k: z[k] for k in z.files if k != "meta"}, meta=np.array(json.dumps(meta)))
    with pytest.raises(ValueError, match=r"network inputs \['eta'\] are not this version's"):
        SLDMPC.load(bad, env)
    with pytest.raises(ValueError, match="dt 0.05, this scenario's have 0.1"):
        SLDMPC.load(path, formation_env.parallel_env("paper_real", duration=1.0))


def test_format_v1_distilled_files_still_load_with_their_gradient_gate(tmp_path):
    env = formation_env.parallel_env("paper_real", duration=2.0, obstacles=[(2.0, 0.0, 0.4)])
    n = _net(scale=0.5)
    net = PolicyNet(n.mean[:V1_INPUTS], n.std[:V1_INPUTS], n.w1[:V1_INPUTS], n.b1, n.w2, n.b2,
                    gate_mode=GATE_GRADIENT)
    ctrl = frozen_controller(env.model, frozen_config(), 1.0, net)
    path = ctrl.save(tmp_path / "v1.npz")
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["gate"]["kind"] == "gradient" and len(meta["inputs"]) == V1_INPUTS
    del meta["gate"]                    # what a file of format v1 holds
    meta["format"] = "sldmpc-distilled-v1"
    old = tmp_path / "old.npz"
    with np.load(path) as z:
        np.savez(old, **{k: z[k] for k in z.files if k != "meta"}, meta=np.array(json.dumps(meta)))
    loaded = SLDMPC.load(old, env)
    assert loaded.learner.policy_net.gate_mode == GATE_GRADIENT
    obs, _ = env.reset_arrays(seed=0)
    for _ in range(20):
        u = loaded.act_arrays(obs)
        np.testing.assert_array_equal(u, ctrl.act_arrays(obs))
        obs = env.step_arrays(u)[0]


def test_old_linear_policy_files_still_load(tmp_path):
    env = formation_env.parallel_env("paper_real", duration=1.0)
    old = SLDMPC.from_env(env, mode="offline")
    path = old.save(tmp_path / "linear.npz")
    loaded = SLDMPC.load(path, env)
    assert loaded.learner.policy_net is None
    obs, _ = env.reset_arrays(seed=0)
    np.testing.assert_array_equal(loaded.act_arrays(obs), old.act_arrays(obs))


def test_cli_train_dagger_on_a_family_writes_a_distilled_policy(tmp_path, monkeypatch, capsys):
    from baselines import cli
    calls = []

    def fake(scenario, **kw):
        calls.append((scenario, kw["family"], kw["iterations"], kw["episodes"], kw["seed"]))
        env = formation_env.parallel_env(formation_env.make_scenario(2, duration=1.0))
        ctrl = frozen_controller(env.model, frozen_config(), 1.0, _net())
        ctrl.distilled["team_size"] = [2, 16]
        return ctrl

    monkeypatch.setattr(distill, "train_distilled", fake)
    out = tmp_path / "d.npz"
    assert cli.main(["train", "--family", "mixed", "--episodes", "6", "--iterations", "3", "--seed", "2",
                     "--out", str(out)]) == 0
    assert calls == [(None, "mixed", 3, 2, 2)]
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["format"] == "sldmpc-distilled-v2" and meta["command"].startswith("sldmpc train --family mixed")
    for argv, needle in ((["train", "--out", str(out)], "one of --scenario"),
                         (["train", "--family", "mixed", "--method", "descent", "--out", str(out)], "not on a family")):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0]


def test_fit_targets_the_network_itself_and_the_fading_gate_scales_it():
    rng = np.random.default_rng(4)
    x = rng.normal(0, 0.3, (400, NUM_INPUTS))
    x[:, (8, 13)] = (0.5, 0.0)                            # an obstacle in range: the gate's first factor is 1
    x[:, 18:22] = 0.0
    x[:, 25] = rng.uniform(0.15, 1.0, 400)                # margins: the gate fades below MARGIN_GATE[1]
    t = np.stack((np.tanh(x[:, 0]), 0.5 * x[:, 1]), axis=1)
    net, fit = distill.fit_policy_net(x, t, hidden=16, epochs=200, seed=0)
    assert fit["samples"] == 400
    raw = np.zeros((400, 2))                              # π_θ itself: the same network with its gate open
    net_forward(x, *replace(net, gate_bounds=(-1.0, -0.99)).kernel_args(), raw)
    assert np.sqrt(np.mean((raw - t) ** 2)) < 0.1 * np.sqrt(np.mean(t ** 2))
    applied = np.zeros((400, 2))
    net_forward(x, *net.kernel_args(), applied)
    np.testing.assert_allclose(applied, net.gate_values(x)[:, None] * raw, atol=1e-12)


def test_validation_holds_robots_to_the_online_guards_margin():
    model = formation_env.parallel_env("paper_sim").model
    cfg = frozen_config()
    m = distill.guard_robot_margin(model, cfg)
    cons = model.constraints
    r, rho = cons.robot_constraint_radius, cons.robot_activation_radius
    # at r_c + m the normalised margin s is the guard's buffer: what the online learner itself keeps
    assert ((r + m) ** 2 - r ** 2) / (rho ** 2 - r ** 2) == pytest.approx(cfg.guard_robot_buffer)
    assert 0.0 < m < 0.15
    with pytest.raises(ValueError, match="robot_margin must be 'guard' or 'margin'"):
        distill.train_distilled("paper_sim", robot_margin="none", progress=False)
