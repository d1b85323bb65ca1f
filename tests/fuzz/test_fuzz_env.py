"""Fuzzing FormationEnv.step actions and reset arguments (and the Gymnasium adapter's).

Documented behaviour: a complete dict of finite real (2,) actions steps (out-of-range values clipped) and gives
finite observations and rewards; anything else raises ``ValueError`` naming the agent, with the state and the
random generator unchanged. ``reset(seed, options)``: seed None or a non-negative integer, options None or a
dict; otherwise ``TypeError`` / ``ValueError`` naming ``seed`` or ``options``.
"""

from __future__ import annotations

import datetime
import re

import numpy as np
from hypothesis import event, given
from hypothesis import strategies as st

import formation_env
from formation_env.gym_adapter import CentralizedFormationEnv

SCN = formation_env.make_scenario(3, obstacles=[(2.0, 1.0, 0.3)], duration=100.0,
                                  imperfections={"delay_max": 1, "drop_prob": 0.2, "noise_std": [0.01, 0.01, 0.01]})
ENV = formation_env.FormationEnv(SCN)          # noise and drops: step() draws from the env's generator
AGENTS = ENV.possible_agents

reals = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10**400, 10**400)
bad_scalars = (st.booleans() | st.complex_numbers() | st.text(max_size=5) | st.none()
               | st.just(datetime.datetime(2020, 1, 1)) | st.just(np.datetime64("2020-01-01")))


def _as_array(xs: list, dtype: str):
    if dtype.startswith("datetime64") or dtype[0] in "iu":
        return np.array([int(x) for x in xs], dtype="int64").astype(dtype)   # (wraps, as a user's cast would)
    return np.array(xs, dtype=dtype)


one_action = st.one_of(
    st.lists(st.floats(-1e6, 1e6), min_size=2, max_size=2).map(np.array),           # valid
    st.lists(st.floats(-1e6, 1e6), min_size=2, max_size=2),                          # valid list
    st.lists(reals, min_size=2, max_size=2),
    st.lists(reals | bad_scalars, min_size=0, max_size=3),
    st.lists(st.floats(-5, 5), min_size=2, max_size=2).flatmap(
        lambda xs: st.sampled_from(["float32", "float16", "int8", "uint16", "bool", "complex128", "U3", "O",
                                    "datetime64[s]"]).map(lambda d: _as_array(xs, d))),
    st.lists(st.floats(-5, 5), min_size=1, max_size=6).map(lambda xs: np.array(xs).reshape(-1, 1)),
    bad_scalars | reals,
)


@st.composite
def action_dicts(draw):
    mode = draw(st.integers(0, 2))
    if mode == 0:                 # every action valid (arrays or lists, in and out of the bounds)
        acts = {a: draw(st.lists(st.floats(-1e6, 1e6), min_size=2, max_size=2).map(
            lambda xs: draw(st.sampled_from([np.array, list, tuple]))(xs))) for a in AGENTS}
    elif mode == 1:               # one bad agent among good ones
        acts = {a: np.zeros(2) for a in AGENTS} | {draw(st.sampled_from(AGENTS)): draw(one_action)}
    else:
        acts = {a: draw(one_action) for a in AGENTS}
    if draw(st.integers(0, 9)) == 0:
        acts.pop(draw(st.sampled_from(AGENTS)))
    if draw(st.integers(0, 9)) == 0:
        acts[draw(st.sampled_from(["robot_0", "robot_4", "leader", 3, None]))] = np.zeros(2)
    return acts


def _documented_valid(acts: dict) -> bool:
    if set(acts) != set(AGENTS):
        return False
    for v in acts.values():
        items = list(v) if isinstance(v, (list, tuple)) else None
        if items is not None:
            if len(items) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in items):
                return False
            try:
                if not all(np.isfinite(float(x)) for x in items):
                    return False
            except OverflowError:
                return False
        elif not (isinstance(v, np.ndarray) and v.dtype.kind in "fiu" and v.shape == (2,)
                  and np.isfinite(v.astype(float)).all()):
            return False
    return True


@given(acts=action_dicts(), seed=st.integers(0, 2**32))
def test_step_accepts_documented_actions_and_names_the_agent_otherwise(acts, seed):
    ENV.reset(seed=seed)
    ENV.step({a: np.zeros(2) for a in AGENTS})
    state, rng = ENV.state(), ENV._rng.bit_generator.state
    try:
        obs, rew, *_ = ENV.step(acts)
    except ValueError as err:
        event("rejected")
        assert not _documented_valid(acts), f"a valid action was refused: {err}"
        assert re.search(r"agent '?robot_\d|agent [^ ]+ in actions|agent \w+ in actions|unknown agent", str(err)), err
        np.testing.assert_array_equal(ENV.state(), state)           # rejected: state and RNG untouched
        assert ENV._rng.bit_generator.state == rng
        return
    event("accepted")
    assert _documented_valid(acts), f"accepted an undocumented action: {acts!r}"
    assert all(np.isfinite(o).all() for o in obs.values()) and np.isfinite(list(rew.values())).all()


seeds = st.one_of(st.none(), st.integers(-2**70, 2**70), st.booleans(), st.floats(), st.text(max_size=4),
                  st.integers(0, 2**62).map(np.int64), st.integers(-5, 5).map(np.int8), st.just(np.array(3)),
                  st.just([1, 2]), st.just(np.uint64(2**63)), st.just(1.5), st.just("3"))
options = st.one_of(st.none(), st.dictionaries(st.text(max_size=4), st.integers(), max_size=3), st.integers(),
                    st.text(max_size=4), st.lists(st.integers(), max_size=2), st.just(()))


def _seed_ok(seed) -> bool:
    return seed is None or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0)


@given(seed=seeds, opts=options)
def test_reset_arguments(seed, opts):
    for env, name in ((ENV, "FormationEnv"), (ADAPTER, "adapter")):
        ok = _seed_ok(seed) and (opts is None or isinstance(opts, dict))
        try:
            env.reset(seed=seed, options=opts)
        except (TypeError, ValueError) as err:
            assert not ok, f"{name}: a documented reset was refused: {err}"
            assert ("seed" in str(err)) if not _seed_ok(seed) else ("options" in str(err)), err
            continue
        assert ok, f"{name}: accepted seed={seed!r}, options={opts!r}"


ADAPTER = CentralizedFormationEnv(SCN)
ADAPTER.reset(seed=0)

joint = st.one_of(
    st.lists(st.floats(-10, 10), min_size=6, max_size=6).map(np.array),
    st.lists(reals | bad_scalars, min_size=0, max_size=7),
    st.lists(st.floats(-5, 5), min_size=6, max_size=6).flatmap(
        lambda xs: st.sampled_from(["float32", "int16", "bool", "complex64", "U4", "O"]).map(
            lambda d: _as_array(xs, d))),
    # six entries in another shape: refused, never reshaped
    st.lists(st.floats(-5, 5), min_size=6, max_size=6).flatmap(
        lambda xs: st.sampled_from([(3, 2), (2, 3), (6, 1), (1, 6)]).map(lambda s: np.array(xs).reshape(s))),
)


@given(action=joint)
def test_adapter_step(action):
    ADAPTER.reset(seed=1)
    state = ADAPTER.parallel_env.state()
    try:
        obs, rew, *_ = ADAPTER.step(action)
    except ValueError as err:
        assert "action" in str(err), err
        np.testing.assert_array_equal(ADAPTER.parallel_env.state(), state)
        return
    arr = np.asarray(action)
    assert arr.dtype.kind in "fiu" and arr.shape == (6,) and np.isfinite(arr.astype(float)).all()
    assert np.isfinite(obs).all() and np.isfinite(rew)
