"""Fuzzing scenario dicts (from_dict / replace) and scenario TOML text (load_scenario).

Documented behaviour: a scenario is built and validated, or ``ScenarioError`` (a ``ValueError``) is raised whose
message names the field (``scenario field '<path>': ...``) or the file; no other exception escapes, and
whatever is accepted stays within the documented caps (so an env can be built and stepped quickly).
"""

from __future__ import annotations

import copy
import tempfile
import time
from pathlib import Path

import numpy as np
from hypothesis import event, given
from hypothesis import strategies as st

import formation_env
from formation_env.scenario import (MAX_OBSERVED, MAX_ROBOTS, MAX_STEPS, SCENARIO_DIR, Scenario, ScenarioError,
                                    from_dict, load_scenario, to_dict)

BASE = to_dict(load_scenario("paper_sim"))
TEXT = (SCENARIO_DIR / "paper_sim.toml").read_text()
TMP = Path(tempfile.mkdtemp(prefix="fuzz_scenario_"))

leaf = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**400, 10**400), st.booleans(),
    st.text(max_size=8), st.none(), st.sampled_from([1e308, -1e308, 1e-320, 10**9, 2**63, -1, 0, 0.5, 1e9, 1e6]),
    st.sampled_from(["line", "arc", "waypoints", "fixed", "random", "euler", "rk4", "paper", "star"]),
)
value = st.recursive(leaf, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                                         max_size=3), max_leaves=8)


def _paths(obj, prefix=()):
    """Every path into the nested dict/list scenario data."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list) and len(obj) <= 8:
        for i, v in enumerate(obj):
            yield from _paths(v, (*prefix, i))


PATHS = [p for p in _paths(BASE) if p]
KEYS = sorted({p[-1] for p in PATHS if isinstance(p[-1], str)}) + ["graph", "bogus"]


@st.composite
def mutated(draw):
    data = copy.deepcopy(BASE)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS))
        parent = data
        try:
            for k in path[:-1]:
                parent = parent[k]
            if draw(st.integers(0, 5)) == 0 and isinstance(parent, dict):
                parent[draw(st.sampled_from(KEYS))] = draw(value)             # a new (maybe unknown) key
            elif draw(st.integers(0, 5)) == 0 and isinstance(parent, dict):
                parent.pop(path[-1], None)
            elif isinstance(parent[path[-1]], (int, float)) and draw(st.booleans()):
                parent[path[-1]] *= draw(st.sampled_from([-1.0, 0.0, 0.5, 2.0, 10.0, 1e3, 1e6, 1e300]))
            else:
                parent[path[-1]] = draw(value)
        except (KeyError, IndexError, TypeError):
            pass                                                              # an earlier mutation moved it
    return data


def _check_accepted(scn: Scenario) -> None:
    assert isinstance(scn, Scenario)
    assert 1 <= scn.num_robots <= MAX_ROBOTS and 1 <= scn.num_steps <= MAX_STEPS
    assert scn.max_observed_robots <= MAX_OBSERVED and scn.max_observed_obstacles <= MAX_OBSERVED
    if scn.num_steps <= 20_000 and scn.num_robots <= 64:
        t0 = time.perf_counter()
        try:
            env = formation_env.FormationEnv(scn)
            obs, _ = env.reset(seed=0)
        except ScenarioError as err:          # a random start that cannot be placed is a documented error
            assert str(err).startswith("scenario field 'initial'"), err
            return
        _, rew, *_ = env.step({a: np.zeros(2) for a in env.possible_agents})
        assert all(np.isfinite(o).all() for o in obs.values()) and np.isfinite(list(rew.values())).all()
        assert time.perf_counter() - t0 < 10.0


def _check_error(err: ScenarioError) -> None:
    msg = str(err)
    assert "\n" not in msg and len(msg) < 2000, msg
    assert msg.startswith(("scenario field '", "a scenario must be", "scenario file ")), msg


def _build_or_documented_error(build) -> None:
    """``build()`` gives a working scenario or raises the documented ScenarioError; nothing else escapes."""
    try:
        scn = build()
    except ScenarioError as err:
        event("rejected")
        _check_error(err)
        return
    event("accepted")
    _check_accepted(scn)


@given(data=mutated())
def test_scenario_dicts(data):
    _build_or_documented_error(lambda: from_dict(data))


@given(field=st.sampled_from(["dt", "duration", "horizon", "rk4_substeps", "max_observed_robots",
                              "max_observed_obstacles", "imperfections", "initial", "obstacles", "cost", "limits",
                              "reference", "safety", "name", "terminate_on_collision"]), val=value)
def test_replace_one_field(field, val):
    try:
        scn = load_scenario("paper_sim").replace(**{field: val})
    except ScenarioError as err:
        _check_error(err)
        assert field in str(err) or str(err).startswith("scenario field 'initial"), err
        return
    _check_accepted(scn)


@st.composite
def toml_texts(draw):
    raw = bytearray(TEXT.encode())
    kind = draw(st.integers(0, 3))
    if kind == 0:                                       # byte-level damage: replace, delete, insert
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(raw) - 1))
            op = draw(st.integers(0, 2))
            if op == 0:
                raw[i] = draw(st.integers(0, 255))
            elif op == 1:
                del raw[i: i + draw(st.integers(1, 20))]
            else:
                raw[i:i] = draw(st.binary(max_size=10))
        return bytes(raw)
    if kind == 1:                                       # a field's value replaced by TOML-looking text
        key = draw(st.sampled_from(["dt", "horizon", "duration", "radius", "offsets", "center", "speed", "q",
                                    "poses", "integrator", "graph", "kind", "start"]))
        lines = TEXT.splitlines()
        idx = [i for i, ln in enumerate(lines) if ln.startswith(f"{key} =")]
        junk = draw(st.sampled_from(["nan", "inf", "-inf", "1e308", "1e-320", "10000000000000000000000000000000",
                                     "true", '"x"', "[]", "[1, 2]", "[[1e308, 0]]", "{a = 1}", "[nan, 1]", "0",
                                     "-1", "1979-05-27T07:32:00Z", "2.0", "[" * 50 + "]" * 50]))
        if idx:
            lines[idx[0]] = f"{key} = {junk}"
        return "\n".join(lines).encode()
    if kind == 2:                                       # deep nesting
        depth = draw(st.integers(100, 5000))
        return (f"name = 'deep'\ndt = {'[' * depth}{']' * depth}\n").encode()
    return draw(st.binary(max_size=200))


@given(raw=toml_texts())
def test_scenario_toml_text(raw):
    path = TMP / "fuzz.toml"
    path.write_bytes(raw)
    _build_or_documented_error(lambda: load_scenario(path))
