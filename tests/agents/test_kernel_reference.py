"""The compiled kernels against step outputs recorded from the numpy implementation they replaced.

``tests/agents/data/kernel_reference.npz`` holds 19 step contexts of six cases (paper_sim online and shielded,
arc5's slot reference with delays, a 64-robot knn formation, a semi-implicit prediction with speed limits, the
paper learner) with the weights and collision sets in force, and what the numpy code computed from them: the
recorded rollout (poses, errors, inputs, actor features, barrier values, gradients, margins, relative features,
costs), the open- and closed-loop adjoint gradients, and the paper learner's sweep. Every number must agree to
1e-9 relative (recorded by ``tests/agents/data/record_kernel_reference.py`` at commit b6f3ee2).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import formation_env
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig
from sldmpc_agents.learner import StepContext, Weights

DATA = Path(__file__).parent / "data" / "kernel_reference.npz"
REF = np.load(DATA)
INDEX = json.loads(str(REF["index"]))
CASES = {c["name"]: c for c in INDEX["cases"]}
RTOL = 1e-9


def _build(spec):
    if "preset" in spec:
        return formation_env.load_scenario(spec["preset"])
    if "toml" in spec:
        return formation_env.load_scenario(str(Path(__file__).parents[2] / spec["toml"]))
    return formation_env.make_scenario(**spec["make"])


def _close(got, want, what):
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    assert got.shape == want.shape, what
    finite = np.abs(want[np.isfinite(want)])
    scale = max(finite.max(initial=0.0), 1e-12)
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=RTOL * scale, err_msg=what)


def _setup(case: str, k: int):
    c = CASES[case]
    env = formation_env.parallel_env(_build(c["spec"]))
    # recorded with the look-ahead circles widened by ℓ in every mode (before lookahead_circle): the kernels are
    # the same, only the widening they are given differs online now
    ctrl = SLDMPC.from_env(env, SLDMPCConfig(**{"lookahead_circle": "full", **c["config"]}), mode=c["mode"], seed=0)
    p = f"{case}/{k}/"
    ctx = StepContext(int(REF[p + "k"]), REF[p + "pose"], REF[p + "error"], REF[p + "leader_pos"], REF[p + "plan"],
                      *(REF[p + f] if p + f in REF.files else None for f in ("targets", "feedforward", "slot_shift")))
    ctrl.network.set_partners(REF[p + "partner_index"])
    ln = ctrl.learner
    if p + "terminal_x" in REF.files:       # the paper learner's x^prev(k+N) of the previous sweep
        ln._terminal = tuple(REF[p + "terminal_" + t] for t in ("x", "z", "b"))
    ln.w = Weights(*(REF[p + "w_" + n].copy() for n in ("actor", "gain", "omega0", "omega1", "barrier_weight",
                                                         "obstacle")))
    return ln, ctx, p


RECORDS = [(r["case"], r["k"]) for r in INDEX["records"] if CASES[r["case"]]["config"].get("learner") != "paper"]


@pytest.mark.parametrize("case, k", RECORDS)
def test_rollout_and_gradients_match_the_recorded_numpy_outputs(case, k):
    ln, ctx, p = _setup(case, k)
    ro = ln.rollout(ctx, record=True)
    _close(ro.cost, REF[p + "ro_cost"], "cost")
    _close(ro.margins, REF[p + "ro_margins"], "margins")
    for name in ("q", "x", "u", "pre", "sig"):
        _close(getattr(ro, name), REF[p + "ro_" + name], name)
    bars = {"value": 0, "grad_x": 1, "min_s": 2, "grad_pos": 3, "grad_theta": 4, "grad_speed": 5, "features": 7}
    for name, i in bars.items():
        _close(ro.barrier[i], REF[p + "ro_bar_" + name], "barrier " + name)
    _close(ln.gradient(ctx, ro), REF[p + "grad_open"], "open-loop gradient")
    _close(ln.gradient(ctx, ro, closed_loop=True), REF[p + "grad_closed"], "closed-loop gradient")


@pytest.mark.parametrize("case, k", [(r["case"], r["k"]) for r in INDEX["records"]
                                     if CASES[r["case"]]["config"].get("learner") == "paper"])
def test_paper_learner_sweep_matches_the_recorded_numpy_outputs(case, k):
    ln, ctx, p = _setup(case, k)
    j = ln.sweep(ctx)
    _close(j, REF[p + "sweep_j"], "sweep values")
    for name in ("actor", "gain", "omega0", "omega1", "barrier_weight"):
        _close(getattr(ln.w, name), REF[p + "sweep_w_" + name], "swept " + name)


def test_every_recorded_case_is_replayed():
    """The recorded index covers all six cases (a case dropped from the file would silently pass)."""
    assert {r["case"] for r in INDEX["records"]} == set(CASES) and len(INDEX["records"]) == 19


def test_the_kernels_run_as_plain_python_with_numba_disabled():
    """``NUMBA_DISABLE_JIT=1`` (debugging, coverage) runs the same kernels as Python functions: two recorded
    contexts (paper_sim near the first obstacle; the semi-implicit prediction with speed limits) give the recorded
    numbers there too."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    sel = "paper_sim-150 or semi_implicit-60"
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__, "-k", sel],
                         env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "2 passed" in out.stdout
