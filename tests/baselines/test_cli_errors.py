"""At least 150 bad ``sldmpc`` command lines: each is refused with exit 2, exactly one line on stderr, no
traceback, nothing on stdout, and nothing written (the check runs before any work or folder).

``{F}`` in a line is the folder of prepared bad inputs (files and directories made by :func:`inputs`), ``{O}``
an output path that must not exist afterwards.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from baselines import cli, limits

PAPER_REAL = (Path(__file__).parents[2] / "formation_env" / "scenarios" / "paper_real.toml").read_text()


def _make_inputs(root: Path) -> None:
    root.mkdir()
    (root / "bad.toml").write_text("name = 'broken'\ndt = [0.05\n")
    (root / "badfield.toml").write_text("name = 'bad'\ndt = -0.1\n[formation]\noffsets = [[0, 0]]\ngraph = 'star'\n")
    (root / "nograph.toml").write_text(PAPER_REAL.replace("adjacency = [[0, 1], [1, 0]]\n", ""))
    (root / "blocked.toml").write_text(PAPER_REAL.replace("center = [6.0, 0.0]\nradius = 0.25",
                                                          "center = [-1.0, -0.5]\nradius = 0.5"))
    fixed = PAPER_REAL.replace("[initial]\nkind = \"random\"", "[initial]\nkind = \"fixed\"\n"
                               "poses = [[-1.0, 0.0, 0.0, 0.5], [-1.0, -1.0, 0.0, 0.5]]")
    (root / "fixed_blocked.toml").write_text(fixed.replace("center = [6.0, 0.0]\nradius = 0.25",
                                                           "center = [-2.0, -0.5]\nradius = 0.2"))
    (root / "empty.toml").write_text("")
    (root / "unknown.toml").write_text(PAPER_REAL + "\nbogus = 1\n")
    (root / "latin1.toml").write_bytes(b"name = '\xe9'\n")
    (root / "dir.toml").mkdir()
    (root / "adir").mkdir()
    (root / "afile").write_text("x")
    (root / "empty.npz").write_bytes(b"")
    (root / "random.npz").write_bytes(np.random.default_rng(0).bytes(300))
    np.savez(root / "other.npz", x=np.zeros(3))
    (root / "text.zip").write_text("not a zip")
    (root / "ansi.npz").write_bytes(b"\x1b[1mPK\x03\x04 not really\x1b[0m")
    (root / "foreign.json").write_text('{"mine": true}')
    offsets = ", ".join(f"[{-(i // 50)}, {i % 50}]" for i in range(3000))
    (root / "big.toml").write_text(f"name = 'big'\nduration = 60.0\n[formation]\noffsets = [{offsets}]\n"
                                   "graph = 'star'\n")


# Each entry is one command line (a list of words).
RUN = ["run", "--scenario", "paper_sim", "--controller", "lqr", "--out", "{O}"]
CMP = ["compare", "--scenario", "paper_sim", "--controllers", "lqr", "--out", "{O}"]
SWP = ["sweep", "--family", "mixed", "--controllers", "lqr", "--out", "{O}"]
TRN = ["train", "--scenario", "paper_sim", "--out", "{O}.npz"]
PPO = ["train-ppo", "--scenario", "paper_sim", "--out", "{O}.zip"]
REP = ["reproduce", "--out", "{O}"]


def _with(base: list[str], *args: str) -> list[str]:
    return base + list(args)


def _set(base: list[str], word: str, value: str) -> list[str]:
    """``base`` with its word ``word`` replaced by ``value``."""
    out = list(base)
    out[out.index(word)] = value
    return out


BAD_NUMBERS = ["0", "-1", "abc", "1.5", "1e3", "", " ", "nan", "inf", "0x10", "١٢", "²", "10**3", "+-1", "9" * 40]
HUGE = str(10**12)

LINES: list[list[str]] = [
    # the program and its commands
    ["fly"], ["--bogus"], ["-x"], ["--version=3"], ["run"], ["train"], ["train-ppo"], ["compare"], ["sweep"],
    ["status"], ["run", "--bogus"], ["compare", "extra-word", "--scenario", "paper_sim", "--out", "{O}"],
    # run: scenario
    _set(RUN, "paper_sim", "no_such_scenario"), _set(RUN, "paper_sim", "{F}/bad.toml"),
    _set(RUN, "paper_sim", "{F}/badfield.toml"), _set(RUN, "paper_sim", "{F}/nograph.toml"),
    _set(RUN, "paper_sim", "{F}/blocked.toml"),
    _with(_set(RUN, "paper_sim", "{F}/fixed_blocked.toml"), "--start", "random"),
    _set(RUN, "paper_sim", "{F}/empty.toml"), _set(RUN, "paper_sim", "{F}/unknown.toml"),
    _set(RUN, "paper_sim", "{F}/latin1.toml"), _set(RUN, "paper_sim", "{F}/dir.toml"),
    _set(RUN, "paper_sim", "{F}/missing.toml"), _set(RUN, "paper_sim", ""), _set(RUN, "paper_sim", "x" * 5000),
    _set(RUN, "paper_sim", "../paper_sim"), _set(RUN, "paper_sim", "{F}/adir"),
    ["run", "--controller", "lqr", "--out", "{O}"], ["run", "--scenario", "paper_sim", "--controller", "lqr"],
    # run: controller, mode, policy
    _set(RUN, "lqr", "nope"), _set(RUN, "lqr", ""), _set(RUN, "lqr", "ppo"), _set(RUN, "lqr", "ppo-lag"),
    _set(RUN, "lqr", "sldmpc-deployed"), _with(_set(RUN, "lqr", "dmpc"), "--mode", "fast"),
    _with(_set(RUN, "lqr", "sldmpc"), "--mode", "sideways"), _with(_set(RUN, "lqr", "sldmpc"), "--mode", "offline"),
    _with(_set(RUN, "lqr", "sldmpc"), "--mode", ""), _with(RUN, "--policy", "{F}/afile"),
    _with(_set(RUN, "lqr", "sldmpc"), "--policy", "{F}/missing.npz"),
    _with(_set(RUN, "lqr", "sldmpc"), "--policy", "{F}/adir"),
    _with(_set(RUN, "lqr", "sldmpc"), "--policy", "{F}/empty.npz"),
    _with(_set(RUN, "lqr", "sldmpc"), "--policy", "{F}/random.npz"),
    _with(_set(RUN, "lqr", "sldmpc"), "--policy", "{F}/other.npz"),
    _with(_set(RUN, "lqr", "sldmpc"), "--policy", "{F}/ansi.npz"),
    _with(_set(RUN, "lqr", "sldmpc"), "--policy", ""),
    _with(_set(RUN, "lqr", "sldmpc-deployed"), "--policy", "{F}/text.zip"),
    _with(_set(RUN, "lqr", "ppo"), "--policy", "{F}/text.zip"),
    _with(_set(RUN, "lqr", "ppo"), "--policy", "{F}/adir"),
    _with(_set(RUN, "lqr", "ppo"), "--policy", "{F}/other.npz"),
    # run: numbers and choices
    *[_with(RUN, "--seed", v) for v in ["-1", "abc", "1.5", "nan", str(limits.MAX_SEED + 1), "", "0x1"]],
    *[_with(RUN, "--steps", v) for v in ["0", "-5", "abc", str(limits.MAX_STEPS + 1), HUGE, "1.0"]],
    _with(RUN, "--start", "sideways"), _with(RUN, "--video", "avi"), _with(RUN, "--no-gif=1"),
    _set(RUN, "{O}", ""), _set(RUN, "{O}", "{F}/afile"), _set(RUN, "{O}", "{F}/afile/sub"),
    _set(RUN, "{O}", "/proc/version/run"),
    # too many robot-steps; then a start that cannot be drawn (3,000 robots crowding 1 m slots)
    _set(RUN, "paper_sim", "{F}/big.toml"), _set(CMP, "paper_sim", "{F}/big.toml"),
    _with(_set(RUN, "paper_sim", "{F}/big.toml"), "--steps", "900"),
    _with(_set(CMP, "paper_sim", "{F}/big.toml"), "--steps", "900"),
    _with(_set(CMP, "paper_sim", "{F}/big.toml"), "--steps", "600", "--workers", "2"),
    # train
    *[_with(TRN, "--episodes", v) for v in BAD_NUMBERS[:9] + [str(limits.MAX_EPISODES + 1), HUGE]],
    *[_with(TRN, "--validation-episodes", v) for v in ["-1", "x", str(limits.MAX_VALIDATION_EPISODES + 1)]],
    *[_with(TRN, "--gain-search", v) for v in ["-2", "1.5", str(limits.MAX_GAIN_SEARCH + 1)]],
    _with(TRN, "--workers", "0"), _with(TRN, "--workers", "1000"), _with(TRN, "--seed", "-3"), _set(TRN, "{O}.npz", "policy.txt"), _set(TRN, "{O}.npz", ""),
    _set(TRN, "{O}.npz", "{F}/afile/p.npz"), _set(TRN, "paper_sim", "no_such_scenario"),
    _set(TRN, "paper_sim", "{F}/blocked.toml"), ["train", "--out", "{O}.npz"], _set(TRN, "{O}.npz", "{F}/foreign.npz"),
    # train-ppo
    *[_with(PPO, "--timesteps", v) for v in ["0", "-1", "abc", "2.5", str(limits.MAX_TIMESTEPS + 1)]],
    *[_with(PPO, "--kappa", v) for v in ["0", "-1", "nan", "inf", "abc", "1e7", "1e400", ""]],
    _with(PPO, "--shaping", "xyz"), _with(PPO, "--vector", "--lagrangian"), _with(PPO, "--seed", "x"),
    _set(PPO, "{O}.zip", "{O}.npz"), _set(PPO, "{O}.zip", "{F}/afile/m.zip"), _set(PPO, "paper_sim", "nope"),
    # compare: seeds
    *[_with(CMP, "--seeds", v) for v in [
        "0-1000000000", "", "a", "3-1", "1,1", "-1", "1.5", "0-", "-", ",", "0,,1", str(limits.MAX_SEED + 1),
        f"0-{limits.MAX_SEEDS}", "0-9,5", "0-9999999999999999999999", "1e3", "0x3", "٣", "1-2-3", "0-4294967296",
        "0 1", "+1"]],
    _with(_set(CMP, "lqr", "lqr,cbf,dmpc"), "--seeds", "0-9999"),
    # compare: controllers and numbers
    _set(CMP, "lqr", ""), _set(CMP, "lqr", "nope"), _set(CMP, "lqr", "lqr,lqr"), _set(CMP, "lqr", ","),
    _set(CMP, "lqr", "lqr,nope"), _set(CMP, "lqr", "sldmpc-deployed"), _set(CMP, "lqr", "sldmpc-shielded"),
    *[_with(CMP, "--steps", v) for v in ["0", str(limits.MAX_STEPS + 1), "x"]],
    *[_with(CMP, "--workers", v) for v in ["0", "-1", str(limits.max_workers() + 1), "1000", "x", "1.5"]],
    *[_with(CMP, "--ppo-timesteps", v) for v in ["0", str(limits.MAX_TIMESTEPS + 1)]],
    _with(CMP, "--kappa", "0"), _with(CMP, "--kappa", "1e9"), _with(CMP, "--shaping", "x"),
    _with(CMP, "--start", "x"), _with(CMP, "--backend", "x"), _with(CMP, "--address", "ray://x:1"),
    # compare: policy files
    _with(CMP, "--policy", "nosuch=x.zip"), _with(CMP, "--policy", "noequals"), _with(CMP, "--policy", "=x.zip"),
    _with(CMP, "--policy", "ppo-lag="), _with(CMP, "--policy", "ppo-lag={F}/missing.zip"),
    _with(CMP, "--policy", "ppo-lag={F}/adir"), _with(CMP, "--policy", "lqr={F}/afile"),
    _with(CMP, "--policy", "ppo-lag={F}/afile", "--policy", "ppo-lag={F}/afile"),
    _with(_set(CMP, "lqr", "lqr,ppo-lag"), "--policy", "ppo-lag={F}/text.zip"),
    _with(CMP, "--ppo-model", "{F}/missing.zip"), _with(CMP, "--ppo-model", "{F}/adir"),
    _with(_set(CMP, "lqr", "lqr,ppo"), "--ppo-model", "{F}/other.npz"),
    _with(_set(CMP, "lqr", "lqr,ppo"), "--ppo-model", "{F}/ansi.npz"),
    _with(CMP, "--sldmpc-policy", "{F}/random.npz"), _with(CMP, "--sldmpc-policy", "{F}/missing.npz"),
    _with(CMP, "--sldmpc-policy", "{F}/adir"), _with(CMP, "--sldmpc-policy", "{F}/empty.npz"),
    _with(CMP, "--sldmpc-policy", "{F}/other.npz"), _with(CMP, "--sldmpc-policy", "{F}/ansi.npz"),
    # compare: scenario and output
    _set(CMP, "paper_sim", "nope"), _set(CMP, "paper_sim", "{F}/bad.toml"), _set(CMP, "paper_sim", "{F}/blocked.toml"),
    _set(CMP, "{O}", "{F}/afile"), _set(CMP, "{O}", ""), ["compare", "--scenario", "paper_sim"],
    # sweep
    _set(SWP, "mixed", "nosuch"), ["sweep", "--controllers", "lqr", "--out", "{O}"], ["sweep", "--family", "mixed"],
    *[_with(SWP, "--seeds", v) for v in ["0-1000000000", "", "x", "2-1", "0,0", f"0-{limits.MAX_SEEDS}"]],
    _with(_set(SWP, "lqr", "lqr,cbf,dmpc"), "--seeds", "0-9999"),
    _set(SWP, "lqr", "nope"), _set(SWP, "lqr", ""), _with(SWP, "--steps", "0"), _with(SWP, "--workers", "0"),
    _with(SWP, "--workers", "1000"), _set(SWP, "{O}", "{F}/afile"), _with(SWP, "--backend", "x"),
    # reproduce
    *[_with(REP, flag, v) for flag in ("--seeds", "--ablation-seeds", "--deploy-seeds")
      for v in ["0", "x", str(limits.MAX_REPRODUCE_SEEDS + 1)]],
    _with(REP, "--episodes", str(limits.MAX_EPISODES + 1)), _with(REP, "--workers", "0"),
    _with(REP, "--workers", "1000"), _set(REP, "{O}", "{F}/afile"), _with(REP, "--backend", "x"),
    _with(REP, "--address", "ray://x:1"), _with(SWP, "--address", "auto"),
    _with(PPO, "--tensorboard", "{F}/afile"), _with(PPO, "--tensorboard", ""),
    # status
    ["status", "{F}/missing"], ["status", "{F}/afile"], ["status", ""],
]


def test_there_are_at_least_150_bad_lines():
    assert len(LINES) >= 150
    assert len({tuple(line) for line in LINES}) == len(LINES)          # no line twice


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli") / "inputs"
    _make_inputs(root)
    return root


@pytest.mark.parametrize("line", LINES, ids=[" ".join(x)[:70] for x in LINES])
def test_bad_command_line(line, inputs, tmp_path, monkeypatch, capsys):
    (inputs / "foreign.npz").unlink(missing_ok=True)
    out = tmp_path / "out"
    argv = [w.replace("{F}", str(inputs)).replace("{O}", str(out)) for w in line]
    monkeypatch.chdir(tmp_path)                   # relative defaults (runs/reproduce) land here
    before = _tree(inputs) | {"<tmp>" + p for p in _tree(tmp_path)}
    code = cli.main(argv)
    captured = capsys.readouterr()
    assert code == 2, captured.err
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("sldmpc: error: ") and "Traceback" not in captured.err
    assert "\x1b" not in lines[0] and lines[0].isprintable()
    assert captured.out == ""
    assert _tree(inputs) | {"<tmp>" + p for p in _tree(tmp_path)} == before, "something was written"


def test_foreign_header_is_named(inputs, tmp_path, capsys):
    """``train --out p.npz`` beside a .json that is not its header: refused before training."""
    (inputs / "foreign.npz").unlink(missing_ok=True)
    assert cli.main(["train", "--scenario", "paper_sim", "--out", str(inputs / "foreign.npz")]) == 2
    assert "is not the header of" in capsys.readouterr().err


def test_messages_of_the_issue(inputs, tmp_path, capsys):
    """The messages issue 29 measured, as they read now."""
    def err(*argv):
        assert cli.main([w.replace("{F}", str(inputs)).replace("{O}", str(tmp_path / "o")) for w in argv]) == 2
        return capsys.readouterr().err.strip()

    assert "at most 10,000 seeds" in err(*_with(CMP, "--seeds", "0-1000000000"))
    assert "at most 10,000" in err(*_with(TRN, "--episodes", "1000000000000"))
    assert "unknown controller 'nosuch'" in err(*_with(CMP, "--policy", "nosuch=x.zip"))
    assert "is a directory" in err(*_with(_set(RUN, "lqr", "ppo"), "--policy", "{F}/adir"))
    assert "cannot load SL-DMPC policy" in err(*_with(CMP, "--sldmpc-policy", "{F}/random.npz"))
    msg = err(*_with(_set(RUN, "lqr", "sldmpc"), "--mode", "offline"))
    assert "pass --policy" in msg and "--controller sldmpc-u0" in msg
    assert "formation.graph" in err(*_set(RUN, "paper_sim", "{F}/nograph.toml"))
    assert "pass --steps 999 or fewer" in err(*_set(RUN, "paper_sim", "{F}/big.toml"))
    assert "could not place robot_" in err(*_with(_set(CMP, "paper_sim", "{F}/big.toml"), "--steps", "900"))
    assert "obstacles[0]" in err(*_set(RUN, "paper_sim", "{F}/blocked.toml"))
    # a fixed-start scenario whose obstacle blocks the random start: refused before any run of compare
    assert "obstacles[0]" in err(*_set(CMP, "paper_sim", "{F}/fixed_blocked.toml"))


def test_help_shows_the_bounds(capsys):
    assert cli.main(["compare", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert f"at most {limits.MAX_SEEDS:,} seeds" in text and f"{limits.MAX_RUNS:,} runs" in text
    assert f"1 to {limits.MAX_STEPS:,}" in text
    assert cli.main(["train", "--help"]) == 0
    assert f"1 to {limits.MAX_EPISODES:,}" in " ".join(capsys.readouterr().out.split())


def test_errors_page_lists_the_bounds():
    page = (Path(__file__).parents[2] / "docs" / "errors.md").read_text()
    for value in (limits.MAX_SEEDS, limits.MAX_RUNS, limits.MAX_EPISODES, limits.MAX_TIMESTEPS, limits.MAX_STEPS):
        assert f"{value:,}" in page, value
    assert "sldmpc status" in page and "interrupted" in page


def test_fixed_blocked_start_scenario_is_itself_valid(inputs):
    """The fixture behind the compare line above: its own fixed start is fine, only the random one is blocked."""
    import formation_env

    formation_env.load_scenario(str(inputs / "fixed_blocked.toml"))
    assert os.path.exists(inputs / "fixed_blocked.toml")
