"""Interrupted ``sldmpc`` runs: Ctrl-C (SIGINT) keeps the finished runs; a killed run (SIGKILL) is reported as
interrupted; the next run in the same folder removes the temporary files the killed one left."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from baselines import cli
from formation_env import report

ROOT = Path(__file__).parents[2]


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy",
           "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "baselines.cli", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(predicate, proc: subprocess.Popen, timeout: float = 180.0) -> None:
    t0 = time.monotonic()
    while not predicate():
        if proc.poll() is not None:
            raise AssertionError(f"the command ended early ({proc.returncode}): {proc.communicate()[1][-2000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("timed out waiting for the command")
        time.sleep(0.1)


def _rows(path: Path) -> int:
    with open(path, newline="") as fh:
        return sum(1 for _ in csv.DictReader(fh))


@pytest.mark.parametrize("command, workers", [
    (["compare", "--scenario", "paper_sim", "--controllers", "lqr"], "1"),
    (["compare", "--scenario", "paper_sim", "--controllers", "lqr"], "2"),
    (["sweep", "--family", "mixed", "--controllers", "lqr"], "1"),
])
def test_ctrl_c_keeps_the_finished_runs(command, workers, tmp_path):
    out = tmp_path / "out"
    proc = _start([*command, "--seeds", "0-1999", "--steps", "20", "--workers", workers, "--out", str(out)], tmp_path)
    csv_path = out / "results.csv"
    _wait_for(lambda: csv_path.exists() and _rows(csv_path) >= 2, proc)
    proc.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=60)
    stopped_in = time.monotonic() - t0
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == "sldmpc: interrupted"
    assert stopped_in < 30                                   # a pool is terminated, not drained
    kept = _rows(csv_path)
    assert 2 <= kept < 2000
    status = json.loads((out / "status.json").read_text())
    assert status["status"] == "interrupted" and status["pid"] == proc.pid
    assert not list(out.glob(".*.tmp*"))                     # no half-written file is left


def test_a_killed_run_reads_as_interrupted_and_its_temporaries_go(tmp_path, capsys):
    out = tmp_path / "run"
    proc = _start(["run", "--scenario", "paper_sim", "--controller", "lqr", "--no-gif", "--out", str(out)], tmp_path)
    status = out / "status.json"
    _wait_for(lambda: status.exists(), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    raw = json.loads(status.read_text())
    assert raw["status"] == "running" and raw["pid"] == proc.pid and "heartbeat" in raw
    seen = report.read_status(out)
    assert seen["status"] == "interrupted" and "is gone" in seen["stale"] and not seen["live"]
    assert cli.main(["status", str(tmp_path)]) == 0
    assert f"{out}: interrupted (process {proc.pid} is gone)" in capsys.readouterr().out
    # what a kill during GIF encoding leaves, removed by the next run in the folder
    tmp_gif = out / ".rollout.1a2b3c4d.tmp.gif"
    tmp_gif.write_bytes(b"")
    keep = out / "notes.tmp.gif"                             # not one of ours: kept
    keep.write_bytes(b"")
    assert cli.main(["run", "--scenario", "paper_sim", "--controller", "lqr", "--steps", "2", "--no-gif",
                     "--out", str(out)]) == 0
    assert not tmp_gif.exists() and keep.exists()
    assert report.read_status(out)["status"] == "complete"


def test_a_live_run_is_running_and_an_old_heartbeat_is_not(tmp_path):
    import datetime

    with report.RunStatus(tmp_path, command="test"):
        seen = report.read_status(tmp_path)
        assert seen["status"] == "running" and seen["live"] and seen["pid"] == os.getpid()
        later = datetime.datetime.now(datetime.timezone.utc) + datetime.timedelta(seconds=report.STALE_AFTER_S + 5)
        stale = report.read_status(tmp_path, now=later)
        assert stale["status"] == "interrupted" and "heartbeat" in stale["stale"]
    assert report.read_status(tmp_path)["status"] == "complete"
    # another host's run: only the heartbeat can tell
    data = json.loads((tmp_path / "status.json").read_text())
    data.update(status="running", host="elsewhere", pid=1)
    (tmp_path / "status.json").write_text(json.dumps(data))
    assert report.read_status(tmp_path)["status"] == "running"
    assert report.read_status(tmp_path, now=later)["status"] == "interrupted"


def test_a_failed_run_status_has_no_terminal_escapes(tmp_path):
    with pytest.raises(ValueError):
        with report.RunStatus(tmp_path):
            raise ValueError("Weights only load failed. \x1b[1mWeightsUnpickler error:\x1b[0m bad\nsecond line")
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["status"] == "failed"
    assert status["error"] == "Weights only load failed. WeightsUnpickler error: bad second line"


def test_ctrl_c_inside_a_casadi_solve_is_an_interrupt(tmp_path, capsys):
    """CasADi turns Ctrl-C during a solve into a RuntimeError; DMPC raises it as KeyboardInterrupt again."""
    pytest.importorskip("casadi")
    import threading

    from baselines.dmpc import _solve

    def solver(**_):
        raise RuntimeError("Error in Function::call for 'dmpc_hard_3' [Sqpmethod] at .../function.cpp:514:\n"
                           "KeyboardInterrupt")
    with pytest.raises(KeyboardInterrupt):
        _solve(solver)
    with pytest.raises(RuntimeError, match="other"):
        _solve(lambda **_: (_ for _ in ()).throw(RuntimeError("other")))

    out = tmp_path / "dmpc"
    stop = threading.Event()

    def interrupt():                              # Ctrl-C a second into the episode (almost all of it is solves)
        while not stop.wait(0.05):
            if (out / "status.json").exists():
                if not stop.wait(1.0):
                    os.kill(os.getpid(), signal.SIGINT)
                return
    thread = threading.Thread(target=interrupt)
    thread.start()
    try:
        code = cli.main(["run", "--scenario", "paper_sim", "--controller", "dmpc", "--no-gif", "--out", str(out)])
    finally:
        stop.set()
        thread.join()
    err = capsys.readouterr().err
    assert code == 130 and "Traceback" not in err and err.strip().splitlines()[-1] == "sldmpc: interrupted"
    assert report.read_status(out)["status"] == "interrupted"


def _cli_running(command, monkeypatch):
    """``sldmpc anything`` runs ``command(args)``: the CLI's own error and interrupt handling around a test's code."""
    import argparse

    parser = argparse.ArgumentParser()
    parser.add_argument("name")
    parser.set_defaults(func=command)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    return parser


def test_ctrl_c_that_a_library_turns_into_another_error_is_still_an_interrupt(tmp_path, capsys, monkeypatch):
    """numpy's structured-array comparison catches a Ctrl-C mid-call and raises "TypeError: Cannot compare
    structured arrays" instead (seen once in CI, inside ``np.unique(axis=0)`` of ``model.lqr``): once SIGINT has
    fired, whatever the command raises is reported as the interruption, and status.json says so."""

    out = tmp_path / "run"
    out.mkdir()

    def command(_args):
        with report.RunStatus(out, command="test"):
            try:
                signal.raise_signal(signal.SIGINT)
            except KeyboardInterrupt:
                raise TypeError("Cannot compare structured arrays unless they have a common dtype.") from None
        return 0

    parser = _cli_running(command, monkeypatch)
    assert cli.main(["anything"]) == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == "sldmpc: interrupted" and "Traceback" not in err
    assert report.read_status(out)["status"] == "interrupted"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler      # the handler is put back

    # without a Ctrl-C the same error is a bug and propagates (the record of the last one is cleared)
    def failing(_args):
        raise TypeError("a real bug")
    parser.set_defaults(func=failing)
    with pytest.raises(TypeError, match="a real bug"):
        cli.main(["anything"])


def test_a_ctrl_c_that_python_drops_still_stops_the_run(monkeypatch, capsys):
    """A KeyboardInterrupt raised inside a weakref callback or ``__del__`` is dropped by Python ("Exception ignored
    in ..."; a sweep ran on after one, in this suite). The episode loop and the backends check the record of the
    Ctrl-C at every step and run, so the command still stops and reports it."""

    from baselines.backends import LocalBackend
    from formation_env import make_scenario, parallel_env
    from formation_env.evaluation import rollout
    from baselines.nominal import LQRController

    steps = []

    def task(i):
        if i == 1:
            try:
                signal.raise_signal(signal.SIGINT)
            except KeyboardInterrupt:
                pass                                   # what Python does with it inside a weakref callback
        steps.append(i)
        return i

    def command(_args):
        list(LocalBackend(workers=1).map(task, list(range(100))))
        return 0

    parser = _cli_running(command, monkeypatch)
    assert cli.main(["anything"]) == 130
    assert steps == [0, 1]                               # stopped at the next task
    assert capsys.readouterr().err.strip().splitlines()[-1] == "sldmpc: interrupted"
    assert not report.interrupt_requested()              # the record ends with the command

    # the episode loop checks it too
    env = parallel_env(make_scenario(2, duration=1.0))
    report.note_interrupt()
    try:
        with pytest.raises(KeyboardInterrupt):
            rollout(env, LQRController.from_env(env), seed=0)
    finally:
        report.note_interrupt(False)
    assert rollout(env, LQRController.from_env(env), seed=0).num_steps == 20
