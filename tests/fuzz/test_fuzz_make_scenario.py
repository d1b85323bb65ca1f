"""Fuzzing ``make_scenario``'s keyword arguments.

Documented behaviour (docs/errors.md): a :class:`Scenario`, or ``ScenarioError`` naming the field; nothing
else escapes. A scenario that loads resets (its random start area is not blocked), or at worst refuses the
reset with ``ScenarioError`` naming ``initial`` (an area blocked but for slivers).
"""

from __future__ import annotations

import numpy as np
from hypothesis import event, given, settings
from hypothesis import strategies as st

import formation_env
from formation_env import ScenarioError, make_scenario
from formation_env.scenario import InitialCondition, Limits, Reference

from .strategies import json_values

anything = json_values(st.just(np.array(5)), st.just(np.zeros((2, 2))), st.just(np.nan), st.just(Limits()),
                       st.just(object()), st.just(b"x"), st.just(2 + 1j))
numbers = st.one_of(st.integers(-5, 30), st.floats(-1e6, 1e6), st.sampled_from([0, -1, 1e400, np.inf, np.nan, True]),
                    st.integers(-3, 30).map(np.int64), anything)
triples = st.lists(st.floats(-20, 20) | st.sampled_from([np.nan, 1e308, "x", None]), min_size=0, max_size=4)
parts = {
    "reference": st.one_of(st.builds(Reference, kind=st.sampled_from(["line", "arc"]), yaw_rate=st.floats(-0.5, 0.5)),
                           st.dictionaries(st.sampled_from(["kind", "start", "speed", "yaw_rate", "waypoints",
                                                            "bogus"]), anything | numbers, max_size=3), anything),
    "initial": st.one_of(st.builds(InitialCondition, lag=st.floats(-3, 0), lateral_spread=st.floats(0, 2)),
                         st.dictionaries(st.sampled_from(["kind", "poses", "lag", "lag_spread", "lateral_spread",
                                                          "min_robot_distance", "min_obstacle_distance",
                                                          "max_tries"]), numbers, max_size=3),
                         st.sampled_from(["random", "fixed", 5, None, [], {"kind": "fixed"}])),
}
kwargs = st.fixed_dictionaries({}, optional={
    "name": st.one_of(st.text(max_size=8), anything),
    "graph": st.one_of(st.sampled_from(["paper", "chain", "star", "knn", "ring", ""]), anything),
    "columns": numbers, "k": numbers, "lateral_spacing": numbers, "longitudinal_spacing": numbers,
    "obstacles": st.one_of(st.lists(triples, max_size=3), anything, st.just(np.zeros((2, 3))),
                           st.just([(0.0, 0.0, 1.0)] * 3)),
    "path_obstacles": st.one_of(st.lists(triples.map(lambda t: [abs(x) if isinstance(x, float) else x for x in t]),
                                         max_size=2), anything),
    "formation_reference": st.one_of(st.sampled_from(["slot", "leader", "x", None]), anything),
    "dt": numbers, "duration": numbers, "horizon": numbers,
    "imperfections": st.one_of(st.dictionaries(st.sampled_from(["delay_max", "drop_prob", "noise_std", "delay"]),
                                               numbers, max_size=2), anything),
    "limits": st.one_of(st.builds(Limits), st.dictionaries(st.sampled_from(["accel_max", "yaw_rate_max"]), numbers,
                                                           max_size=2), anything),
    "bogus": anything,
    **parts,
})


@settings(max_examples=200)
@given(m=st.one_of(st.integers(1, 40), numbers, st.sampled_from([10**6, 10**30, 100_001])), kw=kwargs)
def test_make_scenario_keywords(m, kw):
    try:
        scn = make_scenario(m, **kw)
    except ScenarioError as err:
        event("refused")
        assert str(err).startswith(("scenario field '", "scenario ")), err
        return
    event("built")
    assert scn.num_robots == m
    env = formation_env.FormationEnv(scn)
    try:
        obs, _ = env.reset(seed=0)
    except ScenarioError as err:
        event("start refused at reset")
        assert "'initial'" in str(err) and "could not place" in str(err), err
        return
    assert all(np.isfinite(o).all() for o in obs.values())
