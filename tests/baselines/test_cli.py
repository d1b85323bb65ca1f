"""The ``sldmpc`` command line: files written by ``run``, wiring of ``train``, one-line user errors."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest

from formation_env.evaluation import Trajectory
from baselines import cli

METRIC_KEYS = {
    "scenario", "controller", "mode", "seed", "steps", "dt", "collisions", "constraint_violations",
    "min_obstacle_clearance_m", "min_obstacle_distance_m", "min_robot_distance_m", "final_formation_error_m",
    "final_heading_error_rad", "final_speed_error_mps", "rms_formation_error_m", "max_formation_error_m",
    "closed_loop_cost", "compute_ms_per_step", "guard_rejections", "time_below_0.5m_fraction", "obstacles",
    "max_formation_error_during_avoidance_m", "formation_error_between_obstacles_m",
    "formation_error_after_obstacles_m", "success", "controller_stats",
}


def assert_png(path):
    import matplotlib.image

    assert path.is_file() and path.stat().st_size > 1000
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    assert img[..., :3].std() > 0.01                       # not a blank canvas


def test_run_lqr_writes_every_file(tmp_path, capsys):
    out = tmp_path / "run"
    code = cli.main(["run", "--scenario", "paper_sim", "--controller", "lqr", "--steps", "60", "--no-gif",
                     "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    m = json.loads((out / "metrics.json").read_text())
    assert METRIC_KEYS <= set(m)
    assert (m["scenario"], m["controller"], m["mode"], m["seed"], m["steps"]) == ("paper_sim", "lqr", None, 0, 60)
    assert set(m["compute_ms_per_step"]) == {"median", "p95", "max"}
    assert_png(out / "trajectories.png")
    assert_png(out / "errors.png")
    traj = Trajectory.load(out / "trajectory.npz")
    assert traj.poses.shape == (61, 8, 4) and traj.actions.shape == (60, 8, 2)
    assert not (out / "rollout.gif").exists()
    assert "success:" in captured.out and "collisions:" in captured.out and "compute per step" in captured.out


def test_run_random_start_and_gif(tmp_path, capsys):
    pytest.importorskip("formation_env.video")
    pytest.importorskip("formation_env.render")
    import imageio.v3 as iio

    out = tmp_path / "gif"
    code = cli.main(["run", "--scenario", "paper_real", "--controller", "lqr", "--start", "random", "--seed", "3",
                     "--steps", "12", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    frames = iio.imread(out / "rollout.gif", index=None)
    assert frames.ndim == 4 and 2 <= len(frames) <= 13
    m = json.loads((out / "metrics.json").read_text())
    assert m["seed"] == 3 and m["run"]["start"] == "random"
    # A random start is seeded: the same seed gives the same start, and it is not the fixed one.
    traj = Trajectory.load(out / "trajectory.npz")
    assert cli.main(["run", "--scenario", "paper_real", "--controller", "lqr", "--start", "random", "--seed", "3",
                     "--steps", "2", "--no-gif", "--out", str(tmp_path / "again")]) == 0
    again = Trajectory.load(tmp_path / "again" / "trajectory.npz")
    np.testing.assert_array_equal(traj.poses[0], again.poses[0])


def _bad_toml(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("name = 'broken'\ndt = [0.05\n")
    return str(p)


def _bad_field(tmp_path):
    p = tmp_path / "bad_dt.toml"
    p.write_text(
        "name = 'bad'\ndt = -0.1\n[formation]\noffsets = [[0, 0]]\ngraph = 'star'\n")
    return str(p)


@pytest.mark.parametrize("make_args, needle", [
    (lambda tmp: ["run", "--scenario", "no_such_scenario", "--controller", "lqr"], "unknown scenario"),
    (lambda tmp: ["run", "--scenario", _bad_toml(tmp), "--controller", "lqr"], "not valid TOML"),
    (lambda tmp: ["run", "--scenario", _bad_field(tmp), "--controller", "lqr"], "scenario field"),
    (lambda tmp: ["run", "--scenario", "paper_sim", "--controller", "sldmpc", "--policy",
                  str(tmp / "missing.npz")], "does not exist"),
    (lambda tmp: ["run", "--scenario", "paper_sim", "--controller", "nope"], "unknown controller 'nope'"),
    (lambda tmp: ["run", "--scenario", "paper_sim", "--controller", "ppo"], "needs --policy"),
    (lambda tmp: ["run", "--scenario", "paper_sim", "--controller", "dmpc", "--mode", "fast"], "modes"),
    (lambda tmp: ["run", "--scenario", "paper_sim", "--seed", "abc"], "--seed"),
    (lambda tmp: ["run", "--scenario", "paper_sim", "--seed", "-1"], "--seed"),
    (lambda tmp: ["run", "--scenario", "paper_sim", "--steps", "0"], "--steps"),
    (lambda tmp: ["run", "--scenario", "paper_sim", "--controller", "sldmpc", "--mode", "sideways"], "modes"),
    (lambda tmp: ["run", "--scenario", "paper_sim"], "--out"),
    (lambda tmp: ["train", "--scenario", "no_such_scenario"], "unknown scenario"),
    (lambda tmp: ["train", "--scenario", "paper_sim", "--episodes", "0"], "--episodes"),
    (lambda tmp: ["train", "--scenario", "paper_sim", "--out", "policy.txt"], ".npz"),
    (lambda tmp: ["fly"], "invalid choice"),
])
def test_user_mistakes_print_one_line_and_exit_2(make_args, needle, tmp_path, capsys):
    args = make_args(tmp_path)
    if args and args[0] in ("run", "train") and "--out" not in args and needle != "--out":
        args += ["--out", str(tmp_path / ("out.npz" if args[0] == "train" else "out"))]
    code = cli.main(args)
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("sldmpc: error: ") and needle in lines[0], lines[0]
    assert "Traceback" not in captured.err and captured.out == ""
    assert not (tmp_path / "out").exists()


def test_lqr_rejects_a_policy(tmp_path, capsys):
    pol = tmp_path / "p.npz"
    np.savez(pol, x=np.zeros(1))
    assert cli.main(["run", "--scenario", "paper_sim", "--controller", "lqr", "--policy", str(pol),
                     "--out", str(tmp_path / "o")]) == 2
    assert "takes no --policy" in capsys.readouterr().err


def test_bare_command_prints_usage_and_version_works(capsys):
    assert cli.main([]) == 2                  # the argparse convention: usage and the error on stderr
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("usage: sldmpc")
    assert captured.err.splitlines()[-1].startswith("sldmpc: error: a command is required")
    assert "train-ppo" in captured.err and "compare" in captured.err
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("sldmpc 0.")
    assert cli.main(["run", "--help"]) == 0
    text = capsys.readouterr().out
    assert "{cbf,dmpc," in text and "ppo-lag" in text and "--video {gif,mp4,none}" in text


def test_run_writes_an_mp4_or_no_video(tmp_path, capsys):
    pytest.importorskip("imageio_ffmpeg")
    import imageio.v2 as iio2

    base = ["run", "--scenario", "paper_sim", "--controller", "lqr", "--steps", "8"]
    assert cli.main(base + ["--video", "mp4", "--out", str(tmp_path / "m")]) == 0, capsys.readouterr().err
    assert not (tmp_path / "m" / "rollout.gif").exists()
    with iio2.get_reader(tmp_path / "m" / "rollout.mp4", format="FFMPEG") as reader:
        assert reader.count_frames() >= 2
    assert cli.main(base + ["--video", "none", "--out", str(tmp_path / "n")]) == 0
    assert not any(p.suffix in (".gif", ".mp4") for p in (tmp_path / "n").iterdir())


def test_help_exits_zero(capsys):
    assert cli.main(["run", "--help"]) == 0
    assert "--scenario" in capsys.readouterr().out


# ------------------------------------------------------------------ wiring of the sldmpc controller
@pytest.fixture
def fake_sldmpc(monkeypatch):
    """Replace sldmpc_agents.controller with a recorder whose controller is the LQR baseline."""
    from baselines.nominal import LQRController

    calls = []

    class FakeConfig:
        pass

    class FakeSLDMPC(LQRController):
        name = "sldmpc"

        @classmethod
        def from_env(cls, env, config=None, mode="online"):
            calls.append(("from_env", type(config).__name__, mode))
            return cls(env.model)

        @classmethod
        def load(cls, path, env, mode="offline"):
            calls.append(("load", str(path), mode))
            return cls(env.model)

        def save(self, path, extra=None):
            calls.append(("save", str(path)))
            return path

    def train_offline(scenario, episodes=20, *, seed=0, config=None, progress=True, validation_episodes=6,
                      gain_search=5, workers=1):
        import formation_env

        calls.append(("train_offline", scenario, episodes, seed, type(config).__name__, progress,
                      validation_episodes, gain_search))
        ctrl = FakeSLDMPC(formation_env.parallel_env(scenario).model)
        ctrl.training_history, ctrl.validation_history = [1.0] * episodes, []
        return ctrl

    mod = types.ModuleType("sldmpc_agents.controller")
    mod.SLDMPC, mod.SLDMPCConfig, mod.train_offline = FakeSLDMPC, FakeConfig, train_offline
    mod.training_record = lambda ctrl: {"episodes": len(ctrl.training_history)}
    monkeypatch.setitem(sys.modules, "sldmpc_agents.controller", mod)
    return calls


def test_run_sldmpc_modes_and_policy(tmp_path, capsys, fake_sldmpc):
    base = ["run", "--scenario", "paper_sim", "--steps", "3", "--no-gif"]
    assert cli.main(base + ["--out", str(tmp_path / "a")]) == 0
    pol = tmp_path / "policy.npz"
    np.savez(pol, x=np.zeros(1))
    assert cli.main(base + ["--policy", str(pol), "--out", str(tmp_path / "b")]) == 0
    assert cli.main(base + ["--policy", str(pol), "--mode", "online", "--out", str(tmp_path / "c")]) == 0
    # offline without a policy would run the untrained initial policy: refused, pointing at sldmpc-u0
    capsys.readouterr()
    assert cli.main(base + ["--mode", "offline", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pass --policy" in err[0] and "sldmpc-u0" in err[0] and not (tmp_path / "d").exists()
    # each policy is loaded once to check it before the run folder exists, then once by the run
    assert fake_sldmpc == [("from_env", "FakeConfig", "online"), ("load", str(pol), "offline"),
                           ("load", str(pol), "offline"), ("load", str(pol), "online"), ("load", str(pol), "online")]
    modes = [json.loads((tmp_path / d / "metrics.json").read_text())["mode"] for d in "abc"]
    assert modes == ["online", "offline", "online"]
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["run"]["policy"] == str(pol)


def test_train_calls_train_offline_and_saves(tmp_path, capsys, fake_sldmpc):
    out = tmp_path / "pol" / "s2.npz"
    assert cli.main(["train", "--method", "descent", "--scenario", "paper_real", "--episodes", "3", "--seed", "4",
                     "--out", str(out)]) == 0
    assert fake_sldmpc == [("train_offline", "paper_real", 3, 4, "FakeConfig", True, 6, 5), ("save", str(out))]
    assert str(out) in capsys.readouterr().out
    fake_sldmpc.clear()
    assert cli.main(["train", "--method", "descent", "--scenario", "paper_real", "--episodes", "2", "--validation-episodes", "0",
                     "--gain-search", "0", "--out", str(out)]) == 0
    assert fake_sldmpc[0] == ("train_offline", "paper_real", 2, 0, "FakeConfig", True, 0, 0)
    assert cli.main(["train", "--scenario", "paper_real", "--gain-search", "-2", "--out", str(out)]) == 2
    assert "--gain-search" in capsys.readouterr().err
    assert cli.main(["train", "--scenario", "paper_real", "--validation-episodes", "-1", "--out", str(out)]) == 2
    assert "--validation-episodes" in capsys.readouterr().err


def test_run_real_sldmpc_briefly(tmp_path, capsys):
    """The real controller through the command line, a few online steps."""
    pytest.importorskip("sldmpc_agents.controller")
    out = tmp_path / "sl"
    code = cli.main(["run", "--scenario", "paper_sim", "--controller", "sldmpc", "--steps", "5", "--no-gif",
                     "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    m = json.loads((out / "metrics.json").read_text())
    assert m["controller"] == "sldmpc" and m["mode"] == "online" and m["steps"] == 5
    assert isinstance(m["controller_stats"], dict) and isinstance(m["guard_rejections"], int)


def test_missing_baselines_extra_is_one_line(monkeypatch, capsys, tmp_path):
    """Without the optional extra (e.g. CasADi), a baseline controller prints what to install, no traceback."""
    import builtins

    real_import = builtins.__import__

    def no_casadi(name, *args, **kwargs):
        if name == "casadi" or name.startswith("casadi."):
            raise ModuleNotFoundError("No module named 'casadi'", name="casadi")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_casadi)
    import sys
    monkeypatch.delitem(sys.modules, "baselines.dmpc", raising=False)
    from baselines.cli import main

    code = main(["run", "--scenario", "paper_sim", "--controller", "dmpc", "--steps", "2", "--no-gif",
                 "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "casadi" in err[0] and "baselines" in err[0]


def test_train_refuses_to_overwrite_a_foreign_json(tmp_path, capsys, fake_sldmpc):
    out = tmp_path / "p.npz"
    foreign = tmp_path / "p.json"
    foreign.write_text('{"somebody": "else"}')
    assert cli.main(["train", "--scenario", "paper_sim", "--episodes", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "p.json" in err[0] and "--force" in err[0]
    assert fake_sldmpc == [] and foreign.read_text() == '{"somebody": "else"}'
    assert cli.main(["train", "--method", "descent", "--scenario", "paper_sim", "--episodes", "1", "--force",
                     "--out", str(out)]) == 0
    assert [c[0] for c in fake_sldmpc] == ["train_offline", "save"]


def test_saved_policy_has_its_own_header_and_retraining_may_replace_it(tmp_path):
    """SLDMPC.save writes the .npz and its .json header atomically; that header counts as the policy's own."""
    pytest.importorskip("sldmpc_agents.controller")
    import formation_env
    from sldmpc_agents.controller import SLDMPC
    from sldmpc_agents.plugin import _own_header

    env = formation_env.parallel_env(formation_env.make_scenario(2, duration=0.5))
    out = SLDMPC.from_env(env).save(tmp_path / "p.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.json", "p.npz"]
    assert _own_header(out, tmp_path / "p.json")
    (tmp_path / "p.json").write_text("{}")
    assert not _own_header(out, tmp_path / "p.json")
