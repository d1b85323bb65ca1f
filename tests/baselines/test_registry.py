"""The one controller registry, runner and report: third-party controllers, variant spellings, atomic files,
``--out`` checks and ``status.json``."""

from __future__ import annotations

import importlib.metadata
import json

import numpy as np
import pytest

import formation_env
from baselines import cli
from baselines.compare import run_comparison
from baselines.nominal import LQRController
from formation_env import registry, report
from formation_env.runner import run_episode

ACTS: list[int] = []


def _tiny():
    return formation_env.make_scenario(2, obstacles=[(-5.0, 2.0, 0.25)], duration=1.0, horizon=10)


class CountingLQR(LQRController):
    """A third party's controller: the LQR that counts its act calls."""

    name = "counting-lqr"

    def act(self, observations):
        ACTS.append(1)
        return super().act(observations)


class Interrupting(LQRController):
    name = "interrupting"

    def act(self, observations):
        raise KeyboardInterrupt


FAKE_SPEC = registry.ControllerSpec("counting-lqr", lambda env, options: CountingLQR.from_env(env),
                                    help="LQR that counts its calls (a test plug-in)")


@pytest.fixture
def counting():
    ACTS.clear()
    registry.register_controller(FAKE_SPEC)
    yield ACTS
    registry.unregister_controller("counting-lqr")


def test_entry_points_are_discovered(monkeypatch):
    ep = importlib.metadata.EntryPoint(name="counting-lqr", value="tests.baselines.test_registry:FAKE_SPEC",
                                       group=registry.ENTRY_POINT_GROUP)
    monkeypatch.setattr(registry, "_entry_points", lambda: [ep])
    monkeypatch.setattr(registry, "_DISCOVERED", None)
    assert list(registry.controllers()) == ["counting-lqr"]
    assert registry.get("counting-lqr") is FAKE_SPEC
    monkeypatch.setattr(registry, "_DISCOVERED", None)
    bad = importlib.metadata.EntryPoint(name="other-name", value="tests.baselines.test_registry:FAKE_SPEC",
                                        group=registry.ENTRY_POINT_GROUP)
    monkeypatch.setattr(registry, "_entry_points", lambda: [bad])
    with pytest.raises(ValueError, match="other-name"):
        registry.controllers()


def test_a_registered_controller_reaches_run_compare_and_help(counting, tmp_path, capsys):
    assert cli.main(["run", "--scenario", "paper_sim", "--controller", "counting-lqr", "--steps", "3", "--no-gif",
                     "--out", str(tmp_path / "run")]) == 0
    assert len(counting) == 3
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["controller"] == "counting-lqr" and m["mode"] is None
    res = run_comparison(_tiny(), "counting-lqr,lqr", [0], tmp_path / "cmp", steps=4, progress=False)
    assert [m["controller"] for m in res.metrics] == ["counting-lqr", "lqr"]
    np.testing.assert_array_equal(res.trajectories["counting-lqr"]["0"].poses, res.trajectories["lqr"]["0"].poses)
    capsys.readouterr()
    assert cli.main(["run", "--help"]) == 0
    assert "counting-lqr" in capsys.readouterr().out


def test_variant_spellings_agree():
    env = formation_env.parallel_env(_tiny())
    by_mode = registry.build("dmpc", env, {"mode": "sqp-p3"})
    by_name = registry.build("dmpc-p3", env)
    by_option = registry.build("dmpc", env, {"p_max": 3, "solver": "sqp"})
    for b in (by_mode, by_name, by_option):
        assert (b.controller.config.solver, b.controller.config.max_iterations, b.label) == ("sqp", 3, "sqp-p3")
    assert registry.build("dmpc", env).label == "sqp-p1"
    with pytest.raises(registry.ControllerError, match="modes"):
        registry.build("dmpc", env, {"mode": "fast"})
    with pytest.raises(registry.ControllerError, match="no option 'kappa'"):
        registry.build("lqr", env, {"kappa": 3.0})
    with pytest.raises(registry.ControllerError, match="needs a trained model"):
        registry.build("sldmpc-deployed", env)
    with pytest.raises(registry.ControllerError, match="unknown controller 'warp'; available: .*lqr"):
        registry.get("warp")


def test_spec_validation():
    with pytest.raises(ValueError, match="alphanumeric"):
        registry.ControllerSpec("no spaces", lambda env, o: None)
    with pytest.raises(ValueError, match="common options"):
        registry.ControllerSpec("x", lambda env, o: None, options={"seed": "clash"})
    with pytest.raises(ValueError, match="policy_mode"):
        registry.ControllerSpec("x", lambda env, o: None, modes=("a",), policy_mode="b")


# ------------------------------------------------------------------------------------------ report
def test_atomic_write_never_leaves_half_a_file(tmp_path):
    target = tmp_path / "metrics.json"
    report.write_json(target, {"a": 1})

    def broken(tmp):
        tmp.write_text("{half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        report.atomic_write(target, broken)
    assert json.loads(target.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
    with report.atomic_paths(tmp_path / "p.npz", tmp_path / "p.json") as (npz, js):
        assert npz.suffix == ".npz" and npz.with_suffix(".json") == js and npz.parent == tmp_path
        np.savez(npz, x=np.zeros(2))
        js.write_text("{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json", "p.json", "p.npz"]


def test_prepare_out_dir(tmp_path):
    assert report.prepare_out_dir(tmp_path / "a" / "b").is_dir()
    for bad, needle in (("", "must name a folder"), (tmp_path / "file", "not a directory"),
                        (tmp_path / "file" / "sub", "not writable")):
        (tmp_path / "file").write_text("x")
        with pytest.raises(report.OutputError, match=needle):
            report.prepare_out_dir(bad)


@pytest.mark.parametrize("out", ["", "FILE/sub"])
def test_cli_unusable_out_is_one_line_before_the_rollout(out, counting, tmp_path, capsys):
    (tmp_path / "FILE").write_text("x")
    arg = "" if out == "" else str(tmp_path / out)
    for argv in (["run", "--scenario", "paper_sim", "--controller", "counting-lqr", "--steps", "3", "--no-gif"],
                 ["compare", "--scenario", "paper_sim", "--controllers", "counting-lqr", "--seeds", "0",
                  "--steps", "3"]):
        assert cli.main(argv + ["--out", arg]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("sldmpc: error: ") and "out" in err[0], err
    assert counting == []


def test_status_json_complete_and_interrupted(tmp_path, capsys):
    ep = run_episode(_tiny(), "lqr", steps=2, out=tmp_path / "ok")
    assert json.loads((tmp_path / "ok" / "status.json").read_text())["status"] == "complete"
    assert set(ep.files) == {"status.json", "metrics.json", "trajectory.npz"}
    registry.register_controller(registry.ControllerSpec("interrupting",
                                                         lambda env, o: Interrupting.from_env(env)))
    try:
        with pytest.raises(KeyboardInterrupt):
            run_episode(_tiny(), "interrupting", steps=2, out=tmp_path / "int")
        st = json.loads((tmp_path / "int" / "status.json").read_text())
        assert st["status"] == "interrupted" and "finished" in st
        assert not (tmp_path / "int" / "metrics.json").exists()
        assert cli.main(["run", "--scenario", "paper_sim", "--controller", "interrupting", "--no-gif",
                         "--out", str(tmp_path / "cli")]) == 130
        assert json.loads((tmp_path / "cli" / "status.json").read_text())["status"] == "interrupted"
    finally:
        registry.unregister_controller("interrupting")
    with pytest.raises(registry.ControllerError):
        run_episode(_tiny(), "ppo", out=tmp_path / "bad")
    st = json.loads((tmp_path / "bad" / "status.json").read_text())
    assert st["status"] == "failed" and "needs a trained model" in st["error"]
