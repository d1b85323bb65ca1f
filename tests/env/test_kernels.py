"""The env's compiled kernels (formation_env.kernels): oracles, and the same results as plain Python.

The kernels are also the whole per-step path of the env, which ``test_env_reference.py`` checks against the
stored outputs of the numpy implementation; here: the cell-grid neighbour search against all pairs, and a
couple of env tests re-run with ``NUMBA_DISABLE_JIT=1`` (the debugging / coverage mode must keep working).
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from formation_env.kernels import constraints as kc

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _all_pairs(p, radius, rc, k):
    d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    d_min = np.sqrt(d2.min(axis=1))
    n_viol = (d2 < rc * rc).sum(axis=1)
    order = np.argsort(d2, axis=1, kind="stable")[:, :k]         # nearest first, ties by index
    near_d2 = np.take_along_axis(d2, order, 1)
    return d_min, n_viol, np.where(near_d2 < radius * radius, order, -1)


@pytest.mark.parametrize("m, spread", [(3, 2.0), (40, 8.0), (500, 30.0), (500, 3000.0)])
def test_grid_neighbour_search_matches_all_pairs(m, spread):
    """Dense and sparse clouds (many robots with nobody in range), integer positions for exact ties."""
    rng = np.random.default_rng(m)
    p = rng.uniform(-spread, spread, (m, 2))
    p[: m // 3] = np.round(p[: m // 3])                            # ties in distance
    d_min, n_viol, near, near_d2 = kc.robot_neighbors(p, 2.0, 0.5, 4)
    ref_d, ref_n, ref_near = _all_pairs(p, 2.0, 0.5, min(4, m - 1))
    np.testing.assert_array_equal(d_min, ref_d)
    np.testing.assert_array_equal(n_viol, ref_n)
    np.testing.assert_array_equal(near[:, :ref_near.shape[1]], ref_near)
    assert np.all(near_d2[near < 0] == np.inf)


def test_a_single_robot_is_alone():
    d_min, n_viol, near, _ = kc.robot_neighbors(np.zeros((1, 2)), 2.0, 0.5, 3)
    assert d_min.tolist() == [np.inf] and n_viol.tolist() == [0] and near.tolist() == [[-1, -1, -1]]


def test_env_tests_pass_as_plain_python():
    """``NUMBA_DISABLE_JIT=1`` runs the kernels as Python: the stored reference still holds (small cases)."""
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/env/test_env_reference.py",
           "-k", "paper_sim or paper_real or real_drops or arc_slot", "tests/env/test_kernels.py::"
           "test_grid_neighbour_search_matches_all_pairs"]
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert " passed" in out.stdout and "failed" not in out.stdout


_CACHE_PROBE = """
import sys
from numba.core import caching
def refuse(self):
    raise OSError("read-only (simulated)")
for name in sys.argv[1:]:
    setattr(getattr(caching, name), "ensure_cache_path", refuse)
import numpy as np
from formation_env.kernels import kinematics
assert kinematics.wrap_array(np.array([4.0])).tolist() == [4.0 - 2 * np.pi]
cache = kinematics.wrap_array._cache
print("cache:", getattr(cache, "_cache_path", None))
"""


def _probe(tmp_path, *refused: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(tmp_path), HOME=str(tmp_path), NUMBA_DISABLE_JIT="0")
    return subprocess.run([sys.executable, "-c", _CACHE_PROBE, *refused], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)


def test_read_only_sources_cache_in_the_user_cache_dir(tmp_path):
    """A read-only install (the kernels' ``__pycache__`` not writable): Numba caches under ~/.cache/numba."""
    out = _probe(tmp_path, "InTreeCacheLocator")
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"cache: {tmp_path}" in out.stdout
    assert list(tmp_path.rglob("*.nbi")), "no cache index written in the user cache dir"


def test_no_writable_cache_dir_still_runs_with_a_warning(tmp_path):
    out = _probe(tmp_path, "_CacheLocator")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "compile on every start" in out.stderr and "NUMBA_CACHE_DIR" in out.stderr
    assert "cache: None" in out.stdout


def test_a_changed_callee_recompiles_its_cached_callers(tmp_path):
    """Numba alone would keep a cached caller's copy of a callee from another file after that file changed."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from formation_env.kernels._jit import kernel\n\n\n@kernel\ndef callee(x):\n"
                              "    return x + 1\n")
    (pkg / "b.py").write_text("from formation_env.kernels._jit import kernel\n\nfrom .a import callee\n\n\n"
                              "@kernel\ndef caller(x):\n    return callee(x) * 10\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "NUMBA_CACHE_DIR": str(tmp_path / "cache"),
           "NUMBA_DISABLE_JIT": "0"}

    def caller() -> str:
        out = subprocess.run([sys.executable, "-c", "from pkg.b import caller; print(caller(1), "
                              "sum(caller.stats.cache_hits.values()))"], cwd=tmp_path, env=env, capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return out.stdout.split()

    assert caller() == ["20", "0"]                    # compiled and cached
    assert caller() == ["20", "1"]                    # loaded from the cache
    (pkg / "a.py").write_text((pkg / "a.py").read_text().replace("x + 1", "x + 2"))
    assert caller() == ["30", "0"]                    # the callee's file changed: recompiled, not the stale 20
