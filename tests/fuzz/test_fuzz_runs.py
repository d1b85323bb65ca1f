"""Fuzzing interrupted runs and the SL-DMPC policy's ``.json`` header.

* ``status.json`` left by a run killed at any point (any JSON, any bytes, any pid, host or heartbeat):
  :func:`formation_env.report.read_status` returns a dict whose ``status`` is a string and ``live`` a bool, a
  stale ``running`` becomes ``interrupted``; it never raises.
* A run folder with leftover files: :class:`formation_env.report.RunStatus` removes exactly the temporaries of
  :func:`formation_env.report.atomic_paths` (``.<stem>.<8 hex>.tmp<suffix>``), nothing else.
* The ``.json`` beside ``sldmpc train --out p.npz``: any content is either that policy's own header (training
  may replace it) or refused with one line naming it, before training.
"""

from __future__ import annotations

import contextlib
import datetime
import io
import json
import os
import tempfile
from pathlib import Path

from hypothesis import event, given, settings
from hypothesis import strategies as st

import formation_env
from baselines import cli
from formation_env import report
from sldmpc_agents import plugin

from .strategies import json_values

TMP = Path(tempfile.mkdtemp(prefix="fuzz-runs-"))
NOW = datetime.datetime.now(datetime.timezone.utc)

times = st.one_of(st.datetimes(timezones=st.just(datetime.timezone.utc)).map(lambda t: t.isoformat()),
                  st.integers(-4000, 4000).map(lambda s: (NOW + datetime.timedelta(seconds=s)).isoformat()),
                  st.text(max_size=10), st.integers(), st.none())
pids = st.one_of(st.just(os.getpid()), st.integers(-5, 2**70), st.sampled_from([0, 1, True, "12", None, 2**31 - 1]))
statuses = st.fixed_dictionaries({}, optional={
    "status": st.sampled_from(["running", "complete", "failed", "interrupted", "", 3, None]),
    "pid": pids, "host": st.sampled_from([os.uname().nodename, "elsewhere", "", 5]),
    "heartbeat": times, "started": times, "error": st.text(max_size=20)})
contents = st.one_of(statuses.map(lambda d: json.dumps(d).encode()), json_values().map(
    lambda v: json.dumps(v, allow_nan=True).encode()), st.binary(max_size=40),
    st.sampled_from([b"", b"{", b"\xff\xfe", b"[" * 5000 + b"]" * 5000]))


@given(raw=contents)
def test_read_status_of_any_file(raw):
    folder = TMP / "status"
    folder.mkdir(exist_ok=True)
    (folder / "status.json").write_bytes(raw)
    st_ = report.read_status(folder, now=NOW)
    assert isinstance(st_, dict) and isinstance(st_.get("status"), (str, int, type(None)))
    assert isinstance(st_["live"], bool)
    event(str(st_.get("status")))
    if st_["live"]:
        assert st_["status"] == "running"
    try:
        data = json.loads(raw)
    except (ValueError, RecursionError):
        assert st_["status"] == "unreadable"
        return
    if isinstance(data, dict) and data.get("status") == "running" and not st_["live"]:
        assert st_["status"] == "interrupted" and st_["stale"]


names = st.one_of(
    st.tuples(st.text("abcxyz_-", min_size=1, max_size=6), st.text("0123456789abcdef", min_size=8, max_size=8),
              st.sampled_from(["", ".gif", ".csv", ".npz", ".json", ".mp4"])
              ).map(lambda t: f".{t[0]}.{t[1]}.tmp{t[2]}"),
    st.text("abc.tmp-gif0123456789", min_size=1, max_size=16).filter(lambda n: n not in (".", "..")))


@settings(max_examples=150)
@given(files=st.lists(names, max_size=6, unique=True))
def test_next_run_removes_only_its_temporaries(files):
    folder = TMP / f"run{abs(hash(tuple(files))) % 10**9}"
    folder.mkdir()
    for n in files:
        (folder / n).write_bytes(b"x")
    with report.RunStatus(folder):
        pass
    left = {p.name for p in folder.iterdir()} - {"status.json"}
    ours = {n for n in files if report._TEMPORARY.fullmatch(n)}
    assert left == set(files) - ours - {"status.json"}
    assert report.read_status(folder)["status"] == "complete"


ENV = formation_env.parallel_env("paper_real", duration=1.0)
POLICY = plugin._controller_module().SLDMPC.from_env(ENV).save(TMP / "policy.npz")
HEADER = POLICY.with_suffix(".json")
OWN = HEADER.read_bytes()


class Trained(Exception):
    """The header check passed; training would start now."""


@contextlib.contextmanager
def no_training():
    class Module:
        SLDMPCConfig = dict

        @staticmethod
        def train_offline(*args, **kwargs):
            raise Trained

    orig = plugin._controller_module
    plugin._controller_module = lambda: Module
    try:
        yield
    finally:
        plugin._controller_module = orig


headers = st.one_of(st.just(OWN), json_values().map(lambda v: json.dumps(v, allow_nan=True).encode()),
                    st.binary(max_size=60), st.sampled_from([b"", b"\xff", b"[" * 3000, OWN[:-3], OWN + b" ",
                                                             OWN.replace(b"1", b"2", 1)]))


@settings(max_examples=40)
@given(raw=headers)
def test_policy_header_beside_train_out(raw):
    HEADER.write_bytes(raw)
    assert isinstance(plugin._own_header(POLICY, HEADER), bool)
    err = io.StringIO()
    with no_training(), contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = cli.main(["train", "--method", "descent", "--scenario", "paper_real", "--out", str(POLICY)])
        except Trained:
            event("own header: training may replace it")
            assert json.loads(raw) == json.loads(OWN)
            return
    event("refused")
    lines = err.getvalue().splitlines()
    assert code == 2 and len(lines) == 1 and "is not the header of" in lines[0], err.getvalue()
