"""Fuzzing the RL-facing APIs: ``gymnasium.make(...)`` and its actions, ``RLParallelEnv`` actions,
``FormationEnv.step_arrays``, and teams of up to a few thousand robots.

Documented behaviour: only the documented action shapes pass ((2 M,) for the Gymnasium env, (2,) per agent for
RLParallelEnv, (M, 2) for ``step_arrays``), with real, finite values; anything else raises ``ValueError``
naming ``action``/the agent and the expected shape, with the state unchanged. Bad ``gymnasium.make`` keyword
arguments raise ``ScenarioError`` (a ``ValueError``) naming the field, or ``ValueError`` naming the argument.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from hypothesis import event, given, settings
from hypothesis import strategies as st

import formation_env
from formation_env.rl import RLParallelEnv

SCN = formation_env.make_scenario(4, obstacles=[(3.0, 1.0, 0.3)], duration=100.0)
M = SCN.num_robots
GYM = gymnasium.make(formation_env.ENV_ID, scenario=SCN)
GYM.reset(seed=0)
RL = RLParallelEnv(SCN)
RL.reset(seed=0)
RAW = formation_env.FormationEnv(SCN)
RAW.reset_arrays(seed=0)

DTYPES = ["float64", "float32", "float16", "int8", "int64", "uint8", "bool", "complex64", "U3", "O"]
values = st.sampled_from(["zeros", "random", "nan", "inf", "huge"])


def _array(shape: tuple[int, ...], dtype: str, fill: str, seed: int) -> np.ndarray:
    base = {"zeros": np.zeros(shape), "random": np.random.default_rng(seed).uniform(-3, 3, shape),
            "nan": np.full(shape, np.nan), "inf": np.full(shape, np.inf), "huge": np.full(shape, 1e300)}[fill]
    with np.errstate(all="ignore"):
        return base.astype(dtype) if dtype != "O" else base.astype(object)


def shapes_like(n: int, m: int = 2) -> st.SearchStrategy:
    """The documented shape and its near misses: transposed, flattened, padded, scalars."""
    return st.sampled_from([(n * m,), (n, m), (m, n), (n * m, 1), (1, n * m), (n * m + 1,), (n * m - 1,), (), (0,),
                            (n, m, 1)])


@st.composite
def arrays(draw, n: int, m: int = 2) -> np.ndarray:
    return _array(draw(shapes_like(n, m)), draw(st.sampled_from(DTYPES)), draw(values), draw(st.integers(0, 99)))


def _valid(a: np.ndarray, shape: tuple[int, ...]) -> bool:
    return a.shape == shape and a.dtype.kind in "fiu" and bool(np.isfinite(a.astype(float)).all())


@given(action=arrays(M).map(lambda a: a.reshape(-1) if a.shape == (M, 2) else a) | arrays(M))
def test_gymnasium_make_actions(action):
    GYM.reset(seed=1)
    state = GYM.unwrapped.parallel_env.state()
    try:
        obs, reward, *_ = GYM.step(action)
    except ValueError as err:
        event("refused")
        assert "action" in str(err) and not _valid(action, (2 * M,)), err
        if action.size == 2 * M and action.dtype.kind in "fiu" and action.shape != (2 * M,):
            assert f"({2 * M},)" in str(err), err                       # names the expected shape
        np.testing.assert_array_equal(GYM.unwrapped.parallel_env.state(), state)
        return
    event("accepted")
    assert _valid(action, (2 * M,)), action.shape
    assert np.isfinite(obs).all() and np.isfinite(reward)


@given(action=arrays(1), agent=st.sampled_from([*RL.possible_agents, "robot_0", "leader"]))
def test_rl_parallel_env_actions(action, agent):
    RL.reset(seed=2)
    state = RL.env.state()
    acts = {a: np.zeros(2, dtype=np.float32) for a in RL.possible_agents} | {agent: action}
    try:
        obs, rewards, *_ = RL.step(acts)
    except ValueError as err:
        event("refused")
        assert "agent" in str(err), err
        assert not (_valid(action, (2,)) and agent in RL.possible_agents), err
        np.testing.assert_array_equal(RL.env.state(), state)
        return
    event("accepted")
    assert agent in RL.possible_agents and _valid(action, (2,))
    assert all(np.isfinite(o).all() for o in obs.values())


@given(actions=arrays(M), row=st.integers(0, M - 1))
def test_step_arrays(actions, row):
    RAW.reset_arrays(seed=3)
    state = RAW.state()
    try:
        obs, rew, cost, *_ = RAW.step_arrays(actions)
    except ValueError as err:
        event("refused")
        assert not _valid(actions, (M, 2)), err
        assert "actions" in str(err) or "agent 'robot_" in str(err), err
        np.testing.assert_array_equal(RAW.state(), state)
        return
    event("accepted")
    assert _valid(actions, (M, 2)) and np.isfinite(obs).all() and np.isfinite(rew).all() and np.isfinite(cost).all()


@settings(max_examples=12, deadline=None)
@given(m=st.integers(1, 3000), graph=st.sampled_from(["paper", "chain", "star", "knn"]), bad=st.integers(-1, 2999),
       seed=st.integers(0, 2**32 - 1))
def test_large_teams(m, graph, bad, seed):
    """Large M: build, reset and step with arrays; a bad row is named by its agent, the state kept."""
    env = formation_env.FormationEnv(formation_env.make_scenario(m, graph=graph, duration=1.0))
    obs, _ = env.reset_arrays(seed=seed)
    assert obs.shape[0] == m and np.isfinite(obs).all()
    u = np.random.default_rng(seed).uniform(-5, 5, (m, 2))
    if 0 <= bad < m:
        u[bad, 1] = np.nan
        state = env.state()
        try:
            env.step_arrays(u)
        except ValueError as err:
            assert f"robot_{bad + 1}'" in str(err), err
            np.testing.assert_array_equal(env.state(), state)
            return
        raise AssertionError("a NaN row was accepted")
    obs, rew, *_ = env.step_arrays(u)
    assert np.isfinite(obs).all() and np.isfinite(rew).all()


make_kwargs = st.fixed_dictionaries({}, optional={
    "scenario": st.sampled_from(["paper_sim", "paper_real", "nope", 3, None, SCN, b"paper_sim"]),
    # (a render_mode that is not a string breaks inside gymnasium.make itself, before the env is built:
    # test_render_mode_of_the_env checks the env's own refusal)
    "render_mode": st.sampled_from([None, "rgb_array", "human", "x", ""]),
    "dt": st.sampled_from([0.05, 0.1, -1.0, 0.0, float("nan"), "x", True, 10**400]),
    "duration": st.sampled_from([1.0, 0.0, -5.0, 1e12, float("inf"), [1.0]]),
    "bogus": st.integers(),
    "imperfections": st.sampled_from([{}, {"delay_max": 2}, {"delay_max": -1}, {"drop_prob": 2.0}, "x", 5]),
    "initial": st.sampled_from([{"kind": "random"}, {"kind": "x"}, "random", 7, {"max_tries": 0}]),
    "rl": st.sampled_from([None, "x", 3]),
})


@settings(max_examples=60)
@given(kwargs=make_kwargs)
def test_gymnasium_make_arguments(kwargs):
    """``gymnasium.make`` with fuzzed keyword arguments: an env or a ValueError naming what was wrong."""
    if kwargs.get("render_mode") == "human":
        kwargs["render_mode"] = "rgb_array"          # a window is not what is being tested
    try:
        env = gymnasium.make(formation_env.ENV_ID, **kwargs)
    except ValueError as err:                       # ScenarioError is a ValueError
        event("refused")
        text = str(err)
        assert text and "\n" not in text.strip(), text
        assert any(k in text for k in ("scenario", "render_mode", "rl ")), text
        return
    event("built")
    obs, _ = env.reset(seed=0)
    assert np.isfinite(obs).all()
    env.close()


@given(mode=st.one_of(st.sampled_from([None, "rgb_array", "x", "", "RGB_ARRAY"]), st.integers(), st.binary(max_size=3)))
def test_render_mode_of_the_env(mode):
    from formation_env.gym_adapter import CentralizedFormationEnv

    try:
        env = CentralizedFormationEnv(SCN, render_mode=mode)
    except ValueError as err:
        assert "render_mode" in str(err) and mode not in (None, "rgb_array"), err
        return
    assert mode in (None, "rgb_array")
    env.close()
