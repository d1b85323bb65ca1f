"""The env's step outputs against the stored reference of the numpy implementation (issue 24).

``tests/env/data/env_reference.npz`` was written by ``tests/env/record_env_reference.py`` on the revision
before the Numba kernels: observations, rewards, costs and every info array over fixed random actions on
scenarios that cover each per-step code path (euler / semi_implicit / rk4, delays, drops and noise, the slot
reference, the dense and both KD-tree sensing paths). The kernels must reproduce it to 1e-12 of each array's
scale per step, with the discrete outputs (collision flags, validity flags of the sensing slots, violation
counts, episode ends) exact; and the PettingZoo dict API must give bitwise the numbers of the array API.
"""

from __future__ import annotations

import numpy as np
import pytest

from formation_env import FormationEnv

from .record_env_reference import DATA, INFO_KEYS, actions, cases, run, run_vector

RTOL = 1e-12
_CASES = cases()
_STORED = np.load(DATA)


def _close(name: str, key: str, got: np.ndarray, ref: np.ndarray) -> None:
    assert got.shape == ref.shape, f"{name}/{key}: shape {got.shape} != stored {ref.shape}"
    if ref.dtype.kind in "bi":
        np.testing.assert_array_equal(got, ref, err_msg=f"{name}/{key}")
        return
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(ref), err_msg=f"{name}/{key}: inf pattern")
    fin = np.isfinite(ref)
    np.testing.assert_array_equal(got[~fin], ref[~fin], err_msg=f"{name}/{key}")
    # per step, relative to that step's largest magnitude (errors near zero are judged against their scale)
    axes = tuple(range(1, ref.ndim))
    scale = np.max(np.where(fin, np.abs(ref), 0.0), axis=axes, keepdims=True) if axes else np.abs(ref)
    err = np.abs(np.where(fin, got, 0.0) - np.where(fin, ref, 0.0))
    bad = err > RTOL * np.maximum(scale, 1e-300)
    assert not bad.any(), (f"{name}/{key}: {int(bad.sum())} entries differ by more than {RTOL} relative, "
                           f"worst {float(err.max()):.3g} at {np.unravel_index(np.argmax(err), err.shape)}")


@pytest.mark.parametrize("name", list(_CASES))
def test_step_outputs_match_the_stored_reference(name):
    scn, steps, seed = _CASES[name]
    rec = run(scn, steps, seed)
    for key, got in rec.items():
        _close(name, key, got, _STORED[f"{name}/{key}"])
    # the discrete parts of the observation are exact: the validity flags of sensing and neighbour slots
    lay = FormationEnv(scn).model.observation
    obs, ref = rec["obs"], _STORED[f"{name}/obs"]
    for part, width in (("robots", 3), ("obstacles", 4), ("neighbors", 5)):
        sl = lay.slices[part]
        flags = obs[..., sl].reshape(*obs.shape[:2], -1, width)[..., 0]
        np.testing.assert_array_equal(flags, ref[..., sl].reshape(flags.shape + (width,))[..., 0],
                                      err_msg=f"{name}: {part} validity flags")


def test_vector_env_matches_the_stored_reference():
    """The native vector env (4 copies of paper_sim from random starts, then fixed random actions)."""
    for key, got in run_vector().items():
        _close("vector", key, got, _STORED[f"vector/{key}"])


@pytest.mark.parametrize("name", ["paper_sim", "real_drops", "arc_slot", "knn64"])
def test_dict_api_is_bitwise_the_array_api(name):
    scn, steps, seed = _CASES[name]
    a_env, d_env = FormationEnv(scn), FormationEnv(scn)
    acts = actions(a_env, min(steps, 15), seed)
    obs_a, info_a = a_env.reset_arrays(seed=seed)
    obs_d, info_d = d_env.reset(seed=seed)
    agents = d_env.possible_agents
    for t, u in enumerate(acts):
        if t:
            obs_a, rew_a, cost_a, term_a, trunc_a, info_a = a_env.step_arrays(u)
            obs_d, rew_d, term_d, trunc_d, info_d = d_env.step({a: u[i] for i, a in enumerate(agents)})
            assert [rew_d[a] for a in agents] == rew_a.tolist()
            assert all(term_d[a] == term_a and trunc_d[a] == trunc_a for a in agents)
            assert [info_d[a]["cost"] for a in agents] == cost_a.tolist()
        assert np.array_equal(np.array([obs_d[a] for a in agents]), obs_a)
        for key in INFO_KEYS:
            got = np.array([info_d[a][key] for a in agents])
            assert np.array_equal(got, info_a[key]), f"{name} step {t}: info {key!r}"
        assert all(info_d[a]["step"] == info_a["step"] for a in agents)
