"""Large formations (issue 12): sparse graphs in scenarios and in the Graph, the named generators, O(M + E)
validation with errors naming the field, the batched array API (bitwise the dict API), the batched rollout,
the start-state sampler, the deduplicated LQR and the crowd rendering view."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

import formation_env
from formation_env import FormationModel, ScenarioError, make_scenario
from formation_env.evaluation import rollout
from formation_env.graph import DENSE_VIEW_MAX, Graph
from formation_env.scenario import column_edges, from_dict, knn_edges, load_scenario

PAPER_OFFSETS = [[0, 1], [0, -1], [-1, 1], [-1, -1], [-2, 1], [-2, -1], [-3, 1], [-3, -1]]


def _column_adjacency_by_loops(m: int, kind: str, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """The spec §2.1 graphs written out entry by entry (the former column_graph), as the oracle."""
    adj = np.zeros((m, m), dtype=int)
    pin = np.zeros(m, dtype=int)
    for i in range(m):
        row, _ = divmod(i, columns)
        if kind == "star" or row == 0:
            pin[i] = 1
        if kind == "star":
            continue
        if row > 0:
            adj[i, i - columns] = 1
        if kind == "paper":
            for c in range(columns):
                j = row * columns + c
                if j != i and j < m:
                    adj[i, j] = 1
    return adj, pin


def _random_graph(rng: np.random.Generator, m: int) -> Graph:
    adj = (rng.random((m, m)) < min(1.0, 3.0 / m)).astype(float)
    np.fill_diagonal(adj, 0.0)
    return Graph(adj, (rng.random(m) < 0.3).astype(float))


# ---------------------------------------------------------------------------------------------- generators

@pytest.mark.parametrize("seed", range(6))
def test_column_edges_match_the_entry_by_entry_graphs(seed):
    rng = np.random.default_rng(seed)
    m, columns = int(rng.integers(1, 60)), int(rng.integers(1, 6))
    for kind in ("paper", "chain", "star"):
        edges, pin = column_edges(m, kind, columns)
        adj, want_pin = _column_adjacency_by_loops(m, kind, columns)
        got = np.zeros((m, m), dtype=int)
        got[edges[:, 1], edges[:, 0]] = 1
        np.testing.assert_array_equal(got, adj)
        np.testing.assert_array_equal(pin, want_pin)
        assert len(edges) == adj.sum()                                   # no duplicates
        assert np.all(np.diff(edges[:, 1] * m + edges[:, 0]) > 0)        # sorted by (i, j)


@pytest.mark.parametrize("seed", range(6))
def test_knn_graph_is_the_k_nearest_slots_and_reaches_everyone(seed):
    rng = np.random.default_rng(seed)
    m, k = int(rng.integers(2, 80)), int(rng.integers(1, 6))
    pts = np.unique(np.round(rng.uniform(-10, 10, (m, 2)), 3), axis=0)
    m = len(pts)
    edges, pin = knn_edges(pts, k)
    kk = min(k, m - 1)
    d = np.hypot(*(pts[:, None] - pts[None]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    for i in range(m):
        src = edges[edges[:, 1] == i, 0]
        assert len(src) == kk
        # the kk nearest by distance (a tie at the k-th distance may pick either robot)
        assert d[i, src].max() <= np.sort(d[i])[kk - 1] + 1e-12
    reach = formation_env.scenario.reachable_from_leader(m, edges[:, 0], edges[:, 1], pin)
    assert reach.all() and pin[np.argmax(pts[:, 0])] == 1


def test_knn_and_named_graphs_from_toml_text():
    base = {"name": "x", "formation": {"offsets": PAPER_OFFSETS, "graph": "knn", "k": 2}}
    scn = from_dict(base)
    g = FormationModel.from_scenario(scn).graph
    assert g.max_in_degree == 2 and scn.formation.adjacency is None
    scn = from_dict({"name": "x", "formation": {"offsets": PAPER_OFFSETS, "graph": "chain", "columns": 2}})
    assert FormationModel.from_scenario(scn).graph.num_edges == 6


# ---------------------------------------------------------------------------------------------- edge lists

def test_edge_list_and_pinned_indices_give_the_dense_graph():
    dense = load_scenario("paper_sim")
    g_dense = FormationModel.from_scenario(dense).graph
    edges = g_dense.edges.tolist()
    rng = np.random.default_rng(0)
    shuffled = [edges[i] for i in rng.permutation(len(edges))]          # any order is accepted
    data = formation_env.scenario.to_dict(dense)
    data["formation"] = {"offsets": PAPER_OFFSETS, "edges": shuffled, "pinned": [0, 1]}
    scn = from_dict(data)
    g = FormationModel.from_scenario(scn).graph
    np.testing.assert_array_equal(g.adjacency, g_dense.adjacency)
    np.testing.assert_array_equal(g.pinning, g_dense.pinning)
    np.testing.assert_array_equal(g.edges, g_dense.edges)
    # TOML round trip of the edge form keeps the scenario
    assert from_dict(formation_env.scenario.to_dict(scn)) == scn


@pytest.mark.parametrize("formation, field, says", [
    ({"edges": [[0, 8]], "pinned": [0]}, "formation.edges[0]", "in [0, 7]"),
    ({"edges": [[-1, 2]], "pinned": [0]}, "formation.edges[0]", "in [0, 7]"),
    ({"edges": [[3, 3]], "pinned": [0]}, "formation.edges[0]", "itself"),
    ({"edges": [[0, 1], [2, 3], [0, 1]], "pinned": [0, 2]}, "formation.edges[2]", "duplicate of edges[0]"),
    ({"edges": [[0, 1, 2]], "pinned": [0]}, "formation.edges[0]", "pair"),
    ({"edges": [[0, True]], "pinned": [0]}, "formation.edges[0][1]", "integer"),
    ({"edges": [[0, 1.0]], "pinned": [0]}, "formation.edges[0][1]", "integer"),
    ({"edges": [[0, 1]], "pinned": [0]}, "formation.edges", "disconnected: robot_3"),
    ({"edges": [], "pinned": [0, 9]}, "formation.pinned[1]", "(0-based robot index)"),
    ({"edges": [], "pinned": [0, 0]}, "formation.pinned", "twice"),
    ({"edges": [], "pinned": [0], "pinning": [1] * 8}, "formation.pinned", "one of"),
    ({"edges": [], "adjacency": [[0] * 8] * 8, "pinning": [1] * 8}, "formation.adjacency", "exactly one"),
    ({"graph": "knn", "k": 0}, "formation.k", "[1, 64]"),
    ({"graph": "paper", "k": 2}, "formation.k", "not used"),
    ({"graph": "knn", "columns": 2}, "formation.columns", "not used"),
    ({"graph": "ring"}, "formation.graph", "'knn'"),
    ({"graph": "paper", "edges": []}, "formation.graph", "not both"),
    ({"columns": 3, "edges": [], "pinning": [1] * 8}, "formation.columns", "only used with 'graph'"),
])
def test_bad_graphs_name_the_field(formation, field, says):
    with pytest.raises(ScenarioError) as err:
        from_dict({"name": "x", "formation": {"offsets": PAPER_OFFSETS, **formation}})
    msg = str(err.value)
    assert msg.startswith(f"scenario field '{field}") and says in msg, msg


def test_large_formations_never_build_a_dense_graph():
    m = DENSE_VIEW_MAX + 904
    scn = make_scenario(m, columns=50, graph="knn")
    assert scn.formation.adjacency is None and len(scn.formation.edges) == 3 * m
    g = FormationModel.from_scenario(scn).graph
    with pytest.raises(ValueError, match="M x M"):
        g.adjacency
    assert g.in_neighbors(m - 1) == tuple(sorted(g.edge_src[g.edge_dst == m - 1].tolist()))
    with pytest.raises(ScenarioError, match="'num_robots'"):
        formation_env.scenario.column_graph(2000)                   # the dense lists: small teams only


# ---------------------------------------------------------------------------------------------- Graph

@pytest.mark.parametrize("m", [5, 64, 65, 200])
def test_graph_from_edges_is_the_dense_graph(m):
    rng = np.random.default_rng(m)
    dense = _random_graph(rng, m)
    order = rng.permutation(dense.num_edges)
    sparse = Graph.from_edges(m, dense.edge_src[order], dense.edge_dst[order], dense.pinning)
    np.testing.assert_array_equal(sparse.edge_src, dense.edge_src)
    np.testing.assert_array_equal(sparse.edge_dst, dense.edge_dst)
    np.testing.assert_array_equal(sparse.edge_slot, [dense.in_neighbors(i).index(j)
                                                     for i, j in zip(dense.edge_dst, dense.edge_src)])
    v = rng.normal(size=(m, 3))
    np.testing.assert_allclose(sparse.neighbor_sum(v), dense.adjacency @ v, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(sparse.neighbor_sum(v), dense.neighbor_sum(v))
    np.testing.assert_array_equal(sparse.num_users, 1 + dense.adjacency.sum(axis=0))
    for i in rng.choice(m, 5):
        assert sparse.in_neighbors(i) == tuple(np.flatnonzero(dense.adjacency[i]).tolist())
        assert sparse.out_neighbors(i) == tuple(np.flatnonzero(dense.adjacency[:, i]).tolist())


def test_lqr_solves_each_distinct_dare_once_with_the_same_gains():
    model = formation_env.parallel_env(make_scenario(40, columns=3, graph="knn", k=2)).model
    a, _, b = model.linearization()
    p, k = model.lqr()
    for i in range(model.num_robots):
        q = model.graph.num_users[i] * np.diag(model.q_weights)
        p_i = scipy.linalg.solve_discrete_are(a[i], b[i], q, model.input_weight)
        np.testing.assert_array_equal(p[i], p_i)


# ---------------------------------------------------------------------------------------------- array API

def _dict_and_array_envs(m: int, **kw):
    scn = make_scenario(m, columns=max(2, int(math.sqrt(m))), obstacles=[(3.0, 0.5, 0.4), (6.0, -2.0, 0.6)],
                        duration=2.0, **kw)
    return formation_env.parallel_env(scn), formation_env.parallel_env(scn)


@pytest.mark.parametrize("m, imperfect", [(8, False), (8, True), (100, False), (100, True)])
def test_array_api_is_bitwise_the_dict_api(m, imperfect):
    imp = {"delay_max": 2, "drop_prob": 0.2, "noise_std": [0.02, 0.01, 0.02]} if imperfect else {}
    env_d, env_a = _dict_and_array_envs(m, imperfections=imp)
    obs_d, inf_d = env_d.reset(seed=3)
    obs_a, inf_a = env_a.reset_arrays(seed=3)
    agents = env_d.possible_agents
    rng = np.random.default_rng(m)
    for k in range(25):
        np.testing.assert_array_equal(np.stack([obs_d[a] for a in agents]), obs_a)
        for key in ("cost", "collision", "obstacle_clearance", "robot_distance", "formation_error", "error"):
            np.testing.assert_array_equal(np.array([inf_d[a][key] for a in agents]), inf_a[key], err_msg=key)
        assert inf_a["step"] == inf_d[agents[0]]["step"] == k
        u = rng.uniform(-4, 4, (m, 2))                                  # some beyond the bounds: clipped alike
        obs_d, rew_d, term_d, trunc_d, inf_d = env_d.step(dict(zip(agents, u)))
        obs_a, rew_a, cost_a, term_a, trunc_a, inf_a = env_a.step_arrays(u)
        np.testing.assert_array_equal(np.array([rew_d[a] for a in agents]), rew_a)
        np.testing.assert_array_equal(np.array([inf_d[a]["cost"] for a in agents]), cost_a)
        assert term_a == term_d[agents[0]] and trunc_a == trunc_d[agents[0]]
    np.testing.assert_array_equal(env_d.world.poses, env_a.world.poses)


def test_array_actions_are_checked_and_leave_the_state_unchanged():
    env, _ = _dict_and_array_envs(8)
    env.reset_arrays(seed=0)
    before = env.world.poses
    u = np.zeros((8, 2))
    u[5, 1] = np.nan
    with pytest.raises(ValueError, match="'robot_6'.*not finite"):
        env.step_arrays(u)
    with pytest.raises(ValueError, match=r"shape \(8, 2\)"):
        env.step_arrays(np.zeros((7, 2)))
    with pytest.raises(ValueError, match="real numbers"):
        env.step_arrays(np.zeros((8, 2), dtype=complex))
    with pytest.raises(ValueError, match="real numbers"):
        env.step_arrays([[True, False]] * 8)
    np.testing.assert_array_equal(env.world.poses, before)
    assert env.world.step == 0
    obs, *_ = env.step_arrays(np.zeros((8, 2)))
    assert obs.shape == (8, env.model.observation.size)


def test_infos_arrays_are_copies_of_the_env_state():
    env, _ = _dict_and_array_envs(8)
    _, infos = env.reset_arrays(seed=0)
    infos["error"][:] = 1e9                                            # must not leak into the rewards
    _, rew, *_ = env.step_arrays(np.zeros((8, 2)))
    assert np.all(np.abs(rew) < 1e6)


class _DictOnly:
    """A controller with only the dict API (rollout must take the dict path)."""

    def __init__(self, inner):
        self.inner, self.name = inner, inner.name

    def reset(self, seed=None):
        self.inner.reset(seed)

    def act(self, observations):
        return self.inner.act(observations)


@pytest.mark.parametrize("which", ["lqr", "sldmpc-deployed", "sldmpc", "cbf"])
def test_batched_rollout_records_the_same_trajectory(which):
    from formation_env import registry
    from sldmpc_agents.controller import SLDMPC
    scn = make_scenario(12, columns=3, obstacles=[(2.0, 0.5, 0.3)], duration=0.6 if which == "sldmpc" else 1.5)
    runs = []
    for wrap in (False, True):
        env = formation_env.parallel_env(scn)
        ctrl = (SLDMPC.from_env(env, mode="offline") if which == "sldmpc-deployed"
                else registry.build(which, env, {}).controller)
        assert hasattr(ctrl, "act_arrays")
        runs.append(rollout(env, _DictOnly(ctrl) if wrap else ctrl, seed=4))
    a, b = runs
    for key in ("poses", "reference", "actions", "errors", "rewards", "costs"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)


# ---------------------------------------------------------------------------------------------- start state

def _start_by_all_pairs(env, seed):
    """The sequential rejection sampler checking every placed robot (the former O(M^2) loop), as the oracle."""
    rng = np.random.default_rng(seed)
    ic, model = env.scenario.initial, env.model
    qr = model.reference(0)
    c, s = np.cos(qr[2]), np.sin(qr[2])
    obst = model.constraints.obstacle_centers
    out = np.zeros((model.num_robots, 4))
    for i in range(model.num_robots):
        for _ in range(ic.max_tries):
            dx = ic.lag + rng.uniform(-ic.lag_spread, ic.lag_spread)
            dy = rng.uniform(-ic.lateral_spread, ic.lateral_spread)
            d = model.offsets[i] + (dx, dy)
            p = qr[:2] + (c * d[0] - s * d[1], s * d[0] + c * d[1])
            if i and np.min(np.hypot(*(out[:i, :2] - p).T)) < ic.min_robot_distance:
                continue
            if len(obst) and np.min(np.hypot(*(obst - p).T)) < ic.min_obstacle_distance:
                continue
            th = qr[2] + rng.uniform(-ic.heading_spread, ic.heading_spread)
            out[i] = (p[0], p[1], formation_env.kinematics.wrap_angle(th), rng.uniform(*ic.speed_range))
            break
    return out


@pytest.mark.parametrize("seed", range(5))
def test_start_sampler_is_the_all_pairs_sampler(seed):
    rng = np.random.default_rng(100 + seed)
    m = int(rng.integers(2, 150))
    initial = {"lag_spread": float(rng.uniform(0, 3)), "lateral_spread": float(rng.uniform(0, 3)),
               "min_robot_distance": float(rng.choice([0.0, rng.uniform(0.3, 1.6)])),
               "min_obstacle_distance": float(rng.uniform(0, 3))}
    env = formation_env.parallel_env(make_scenario(m, columns=int(rng.integers(1, 8)), initial=initial,
                                                   obstacles=[(-2.0, 0.0, 0.5)]))
    env.reset_arrays(seed=seed)
    np.testing.assert_array_equal(env.world.poses, _start_by_all_pairs(env, seed))


# ---------------------------------------------------------------------------------------------- rendering

def test_crowd_view_draws_density_and_conflicts():
    m = 600
    poses = [(-float(i // 30), float(i % 30), 0.0, 1.0) for i in range(m)]
    poses[1] = (0.0, 0.45, 0.0, 1.0)                                    # 0.45 m from robot_1: closer than r_c
    scn = make_scenario(m, columns=30, initial={"kind": "fixed", "poses": poses})
    env = formation_env.parallel_env(scn, render_mode="rgb_array")
    env.reset_arrays(seed=0)
    frame = env.render()
    assert frame.shape == (700, 700, 3)
    r = env._renderer
    assert r.crowd and r._labels == []
    red = np.all(frame == np.array((200, 40, 30), np.uint8), axis=-1)
    blue = (frame[..., 2] > 150) & (frame[..., 0] < 120)
    assert red.sum() >= 9 and blue.sum() > m
    assert r.stats(env.world)["min_robot_distance"] == pytest.approx(0.45)
    small = formation_env.parallel_env(make_scenario(8), render_mode="rgb_array")
    small.reset(seed=0)
    small.render()
    assert not small._renderer.crowd


@pytest.mark.parametrize("m, fixed", [(100, True), (300, False), (1500, True), (1500, False)])
def test_sensed_robot_slots_are_the_nearest_ties_by_index(m, fixed):
    """Both large-M orderings (one lexsort for few pairs, grouped per robot for many) against brute force,
    on an exact grid (many equal distances; none exactly at the sensing radius, where the dense and the
    KD-tree paths differ: < vs <=) and on a random start."""
    cols = 30
    kw = {"initial": {"kind": "fixed", "poses": [(-0.9 * float(i // cols), 1.5 * float(i % cols), 0.0, 1.0)
                                                 for i in range(m)]}} if fixed else {}
    env = formation_env.parallel_env(make_scenario(m, columns=cols, **kw))
    obs, _ = env.reset_arrays(seed=1)
    q = env.world.poses
    kr = env.scenario.max_observed_robots
    rs = env.scenario.safety.sensing_radius
    rel = q[None, :, :2] - q[:, None, :2]                             # p_j - p_i
    d = np.hypot(rel[..., 0], rel[..., 1])
    np.fill_diagonal(d, np.inf)
    idx = np.arange(m)
    c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
    for i in np.random.default_rng(m).choice(m, 40, replace=False):
        near = np.lexsort((idx, d[i]))[:kr]
        near = near[d[i, near] < rs]
        want = np.zeros((kr, 3))
        want[:len(near), 0] = 1.0
        want[:len(near), 1] = c[i] * rel[i, near, 0] + s[i] * rel[i, near, 1]
        want[:len(near), 2] = c[i] * rel[i, near, 1] - s[i] * rel[i, near, 0]
        np.testing.assert_array_equal(obs[i, env.model.observation.slices["robots"]].reshape(kr, 3), want)
