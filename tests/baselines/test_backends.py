"""Run backends (issue 11): the local pool and Ray give the same results.csv (timing columns aside), a run
whose worker process dies is retried, partial results are written as runs finish, and ``sldmpc sweep``'s
files. The Ray part starts a local instance with 2 CPUs and is skipped when Ray is not installed."""

from __future__ import annotations

import csv
import os
import sys
from pathlib import Path

import pytest

from baselines import backends
from baselines.cli import main
from baselines.sweep import is_timing_column, run_sweep
from formation_env import families


def _square_or_die_once(task):
    """x**2, but the first attempt of a marked task kills its own worker process (as an OOM kill would)."""
    x, marker = task
    if marker is not None and not os.path.exists(marker):
        Path(marker).write_text("died once")
        os._exit(1)
    return x * x


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if not is_timing_column(k)} for r in csv.DictReader(fh)]


def test_families_are_seeded_and_cover_their_ranges():
    for fam in families.FAMILIES:
        a, b = families.generate(fam, 3), families.generate(fam, 3)
        assert a.params == b.params and a.scenario == b.scenario
        assert families.generate(fam, 4).params != a.params
    mixed = [families.generate("mixed", s).params for s in range(40)]
    assert all(2 <= p["robots"] <= 16 and 1 <= p["obstacles"] <= 4 and 0.5 <= p["v_ref"] <= 1.5 for p in mixed)
    assert {p["reference"] for p in mixed} == {"line", "arc", "waypoints"}
    assert any(p["obstacles_on_lane"] < p["obstacles"] for p in mixed)          # some off the lanes
    assert any(p["delay_kind"] != "none" for p in mixed)
    large = [families.generate("large", s).params["robots"] for s in range(10)]
    assert min(large) >= 32 and max(large) <= 128
    with pytest.raises(ValueError, match="unknown family"):
        families.generate("circle", 0)


def test_local_pool_retries_a_killed_worker(tmp_path):
    be = backends.LocalBackend(workers=2)
    tasks = [(x, str(tmp_path / "marker") if x == 3 else None) for x in range(6)]
    got = dict(be.map(_square_or_die_once, tasks))
    assert got == {x: x * x for x in range(6)}
    assert (tmp_path / "marker").exists() and be.resubmitted >= 1


def test_sweep_local_pool_equals_serial_and_writes_its_files(tmp_path):
    kw = dict(steps=60)
    serial = run_sweep("mixed", [0, 1], ["lqr", "cbf"], tmp_path / "a", **kw)
    pooled = run_sweep("mixed", [0, 1], ["lqr", "cbf"], tmp_path / "b", backend=backends.LocalBackend(2), **kw)
    assert _rows(serial.files["results.csv"]) == _rows(pooled.files["results.csv"])
    rows = _rows(serial.files["results.csv"])
    assert len(rows) == 4 and {"controller", "success", "collisions", "family", "robots", "reference",
                               "obstacles", "delay_kind", "halted"} <= set(rows[0])
    md = serial.files["results.md"].read_text()
    assert "| lqr | 2 |" in md and "## success by reference" in md
    assert serial.files["sweep_success.png"].stat().st_size > 1000


def test_sweep_command(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", "--family", "line", "--seeds", "0-1", "--controllers", "lqr", "--steps", "40",
                 "--out", str(out)]) == 0
    assert "| lqr | 2 |" in capsys.readouterr().out
    assert len(_rows(out / "results.csv")) == 2
    assert main(["sweep", "--family", "line", "--seeds", "0", "--controllers", "lqr", "--address", "x:1",
                 "--out", str(out)]) == 2


@pytest.fixture(scope="module")
def ray_2cpu():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    # this module's helpers travel by value (Ray's workers need not import the tests package)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.shutdown()


def test_ray_backend_matches_local_and_retries(ray_2cpu, tmp_path):
    be = backends.make_backend("ray")
    assert "2 CPUs" in be.describe()
    got = dict(be.map(_square_or_die_once, [(x, str(tmp_path / "m") if x == 2 else None) for x in range(4)]))
    assert got == {x: x * x for x in range(4)}                     # the killed run was re-executed
    local = run_sweep("mixed", [2, 3], ["lqr"], tmp_path / "local", steps=60)
    remote = run_sweep("mixed", [2, 3], ["lqr"], tmp_path / "ray", steps=60, backend=be)
    assert _rows(local.files["results.csv"]) == _rows(remote.files["results.csv"])
    assert "Ray" in remote.files["results.md"].read_text()
