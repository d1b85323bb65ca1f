"""The distributed information pattern (spec §4.8, §8 test 10, AC14).

* Mailbox audit: a robot may read a sender only over an existing link (graph: in-neighbours; reverse: the robots
  that listen to it; collision: the robots within sensing range); anything else raises InformationPatternError.
* The vectorised deliveries (gather, gather_edges, scatter_sum) equal per-robot loops over the links.
* Message load per agent per step does not grow with the team size M.
* Behaviour: perturbing the observation of a robot that has no (multi-hop) link to robot i leaves robot i's
  action and weights bit-identical — exactly, not approximately.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

import formation_env
from formation_env import FormationModel, Graph, load_scenario, make_scenario
from formation_env.evaluation import rollout
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig
from sldmpc_agents.network import InformationPatternError, Network

WEIGHT_ARRAYS = ("actor", "gain", "omega0", "omega1", "barrier_weight")


# ---------------------------------------------------------------------------------------------- mailbox

def test_mailbox_reads_only_linked_senders():
    model = FormationModel.from_scenario(load_scenario("paper_sim"))
    g = model.graph
    m = model.num_robots
    net = Network(g, max_partners=4)
    rng = np.random.default_rng(0)
    positions = rng.uniform(-3.0, 3.0, (m, 2))
    net.connect_collision_sets(positions)
    values = np.arange(m * 3, dtype=float).reshape(m, 3)
    d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    allowed = {
        "graph": lambda i, j: g.adjacency[i, j] == 1,            # i listens to j
        "reverse": lambda i, j: g.adjacency[j, i] == 1,          # j listens to i (costates come back)
        "collision": lambda i, j: j in set(net.partner_index[i][net.partner_index[i] >= 0]),
    }
    for kind, ok in allowed.items():
        for i in range(m):
            box = net.mailbox(i)
            for j in range(m):
                before = net.messages[kind]
                if ok(i, j):
                    np.testing.assert_array_equal(box.read(kind, j, values), values[j])
                    assert net.messages[kind] == before + 1
                else:
                    with pytest.raises(InformationPatternError, match=f"robot_{i + 1} .*robot_{j + 1}"):
                        box.read(kind, j, values)
                    assert net.messages[kind] == before
    # the graph links are exactly the in-neighbours, and a robot never has a link to itself
    for i in range(m):
        assert net.links("graph", i) == set(g.in_neighbors(i))
        assert net.links("reverse", i) == set(g.out_neighbors(i))
        assert i not in net.links("collision", i)
        assert all(d[i, j] < 2.0 for j in net.links("collision", i))
    with pytest.raises(ValueError, match="link kind"):
        net.mailbox(0).read("broadcast", 1, values)


def test_a_non_neighbour_read_raises_even_for_the_formation_partner():
    """robot_1 and robot_3 are in the same column but robot_1 does not listen to robot_3 (robot_3 listens to it)."""
    model = FormationModel.from_scenario(load_scenario("paper_sim"))
    net = Network(model.graph, max_partners=4)
    values = np.zeros((8, 4))
    assert model.graph.adjacency[2, 0] == 1 and model.graph.adjacency[0, 2] == 0
    net.mailbox(2).read("graph", 0, values)
    with pytest.raises(InformationPatternError):
        net.mailbox(0).read("graph", 2, values)
    net.mailbox(0).read("reverse", 2, values)           # but robot_3 may send robot_1 its costate
    with pytest.raises(InformationPatternError):         # no collision links before the robots sense each other
        net.mailbox(0).read("collision", 1, values)


@pytest.mark.parametrize("m, radius", [(40, 2.0), (40, 1.2), (300, 2.0)])
def test_collision_links_only_within_the_sensing_radius(m, radius):
    """Nearest-first, at most max_partners, all strictly inside the radius (dense path; KD-tree above 256)."""
    rng = np.random.default_rng(m)
    side = 12.0 * np.sqrt(m / 40)
    positions = rng.uniform(0.0, side, (m, 2))
    graph = Graph(np.zeros((m, m)), np.ones(m))
    kmax = 4
    net = Network(graph, max_partners=kmax)
    net.set_sensing_radius(radius)
    net.connect_collision_sets(positions)
    d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    saw_cap = saw_fewer = False
    for i in range(m):
        in_range = np.flatnonzero(d[i] < radius)
        expected = set(in_range[np.argsort(d[i, in_range])][:kmax].tolist())
        assert net.links("collision", i) == expected
        saw_cap |= len(in_range) > kmax
        saw_fewer |= len(in_range) < kmax
    assert saw_fewer and (saw_cap or radius < 2.0)
    np.testing.assert_array_equal(net.partner_mask, net.partner_index >= 0)
    # the padded slots gather zeros
    got = net.gather("collision", positions)
    for i in range(m):
        for c in range(kmax):
            j = net.partner_index[i, c]
            np.testing.assert_array_equal(got[i, c], positions[j] if j >= 0 else 0.0)


def test_vectorised_deliveries_equal_per_robot_loops():
    for scn in (load_scenario("paper_sim"), make_scenario(9, graph="paper", columns=3)):
        model = FormationModel.from_scenario(scn)
        g = model.graph
        m = model.num_robots
        net = Network(g, max_partners=3)
        rng = np.random.default_rng(1)
        x = rng.standard_normal((m, 4))
        got = net.gather("graph", x)                         # (M, H, 4): in-neighbours ascending, zero padding
        for i in range(m):
            nb = g.in_neighbors(i)
            for h in range(net.max_neighbors):
                np.testing.assert_array_equal(got[i, h], x[nb[h]] if h < len(nb) else 0.0)
        np.testing.assert_array_equal(net.gather_edges(x), x[g.edge_src])
        blocks = rng.standard_normal((m, net.max_neighbors, 4))   # blocks[j, h]: what j sends to its h-th in-neighbour
        summed = net.scatter_sum(blocks)
        for i in range(m):
            expected = sum((blocks[j, g.in_neighbors(j).index(i)] for j in g.out_neighbors(i)), np.zeros(4))
            np.testing.assert_allclose(summed[i], expected, rtol=1e-14, atol=1e-14)


# ---------------------------------------------------------------------------------------------- message load

def _load(m: int, mode: str) -> tuple[float, float, float]:
    """(messages per agent per step — online: per predicted stage, since the descent learner's line search
    predicts the horizon a varying number of times per step —, mean in-degree, mean sensing-set size) of a short
    obstacle-free run. Every robot learns at every step (``learn_near_constraints=False``): the worst case, and
    the same mix of learning and deployed robots at every M. The neighbour release sends nothing, but on this
    5-step start transient it changes how many line-search rollouts the small team needs (M = 8: 32 against
    46), and so the mix of rollout and adjoint stages the per-stage count averages over; it is off here so
    that the count compares like with like."""
    env = formation_env.parallel_env(make_scenario(m, horizon=5, duration=0.25))
    ctrl = SLDMPC.from_env(env, SLDMPCConfig(learn_near_constraints=False, neighbor_release=None), mode=mode, seed=0)
    traj = rollout(env, ctrl, seed=0)
    stats = ctrl.stats()
    assert stats["guard_rejections"] == 0
    model = env.model
    kmax = model.observation.max_robots
    # links counted independently of the Network: in-neighbours plus the (capped) sensing set at each decision
    sensing = []
    for q in traj.poses[:-1]:
        ii, _ = model.constraints.collision_pairs(q[:, :2])
        sensing.append(np.minimum(np.bincount(ii, minlength=m), kmax).mean())
    key = "messages_per_agent_per_stage" if mode == "online" else "messages_per_agent_per_step"
    return stats[key], model.graph.num_edges / m, float(np.mean(sensing))


@pytest.mark.parametrize("mode", ["online", "offline"])
def test_messages_per_agent_per_step_do_not_grow_with_m(mode):
    """Per agent and step the load is O(|N_i| + |N̄_i| + |C_i|), independent of M (spec §4.8, AC14).

    Raw counts still differ a little between team sizes: robots in the front and back rows have fewer
    in-neighbours and fewer robots in sensing range, and at M = 8 half of the 4 rows are such boundary rows
    (measured: 16-20% fewer messages per agent than at M = 32; 7-15% between M = 32 and 128, online 15%: 6.10
    against 7.02 per stage, where the line search runs more often in the larger team's start). So the raw
    per-agent count is compared with a 25% tolerance for M = 8 -> 32 and 20% for M = 32 -> 128 (a centralised
    scheme would grow 4x), and the count per link, which removes the boundary effect up to the different
    message rates of graph and sensing links, within 6% over M = 8, 32, 128 (10% online).
    """
    load = {m: _load(m, mode) for m in (8, 32, 128)}
    per_agent = {m: v[0] for m, v in load.items()}
    per_link = {m: v[0] / (v[1] + v[2]) for m, v in load.items()}
    assert per_agent[32] == pytest.approx(per_agent[8], rel=0.25)
    assert per_agent[128] == pytest.approx(per_agent[32], rel=0.20)
    # online: the per-stage count mixes rollout stages and adjoint stages (whose messages use the links in
    # another proportion) in a ratio that depends on how often the line search ran: 10% there, 6% deployed
    tol = 0.10 if mode == "online" else 0.06
    for m in (32, 128):
        assert per_link[m] == pytest.approx(per_link[8], rel=tol)
    # the load is a non-negative mix of graph and sensing messages: it grows no faster than the faster of the two
    # per-agent link counts
    for a, b in ((8, 32), (32, 128)):
        growth = max(load[b][1] / load[a][1], load[b][2] / load[a][2])
        assert per_agent[b] / per_agent[a] <= growth * (1.0 + tol - 0.06) + 1e-9


# ---------------------------------------------------------------------------------------------- behaviour

def _chain16(horizon: int, graph: str = "chain", columns: int = 1):
    """16 robots in single file, each listening to the one ahead: graph distances up to 15 hops, 1 m apart
    (or, with ``graph``/``columns``, the paper's graph on a longer formation)."""
    return make_scenario(16, graph=graph, columns=columns, horizon=horizon, duration=1.0,
                         initial={"kind": "random", "lag": 0.0, "lag_spread": 0.3, "lateral_spread": 0.3,
                                  "heading_spread": 0.2, "speed_range": [0.8, 1.0], "min_robot_distance": 0.5})


def _perturbed(obs: dict, agent: str | None) -> dict:
    out = {a: v.copy() for a, v in obs.items()}
    if agent is not None:
        out[agent] = out[agent] + 1e-3 * np.random.default_rng(7).standard_normal(out[agent].shape)
    return out


def _act(env, obs, mode: str, agent: str | None, config: SLDMPCConfig | None = None):
    ctrl = SLDMPC.from_env(env, config, mode=mode, seed=0)
    acts = ctrl.act(_perturbed(obs, agent))
    return np.array([acts[a] for a in ctrl.agents]), ctrl


def _hops(adjacency: np.ndarray, partner_index: np.ndarray) -> np.ndarray:
    """All-pairs hop distances in the undirected union of graph links and sensing links."""
    m = len(adjacency)
    nbrs = [set(np.flatnonzero(adjacency[i] + adjacency[:, i])) for i in range(m)]
    for i in range(m):
        for j in partner_index[i][partner_index[i] >= 0]:
            nbrs[i].add(int(j))
            nbrs[int(j)].add(i)
    out = np.full((m, m), np.inf)
    for s in range(m):
        out[s, s] = 0
        todo = deque([s])
        while todo:
            a = todo.popleft()
            for b in nbrs[a]:
                if out[s, b] == np.inf:
                    out[s, b] = out[s, a] + 1
                    todo.append(b)
    return out


@pytest.mark.parametrize("scenario", ["chain16", "paper_sim"])
def test_deployed_action_ignores_robots_outside_the_neighbourhood_and_sensing_range(scenario):
    """Deploy mode: u_i depends on x_i, the in-neighbours' x_j and the positions of C_i — nothing else, exactly."""
    env = formation_env.parallel_env(_chain16(20) if scenario == "chain16" else "paper_sim")
    obs, _ = env.reset(seed=3)
    agents = list(env.possible_agents)
    base, ctrl = _act(env, obs, "offline", None)
    g = env.model.graph
    m = len(agents)
    checked = changed_by_neighbour = free_edges = 0
    for f in range(m):
        u, c2 = _act(env, obs, "offline", agents[f])
        for i in range(m):
            if i == f:
                continue
            linked = g.adjacency[i, f] == 1 or f in ctrl.network.links("collision", i) \
                or f in c2.network.links("collision", i)
            if not linked:
                np.testing.assert_array_equal(u[i], base[i], err_msg=f"{agents[i]} reacted to {agents[f]}")
                checked += 1
            elif g.adjacency[i, f] == 1 and np.any(np.abs(base[i]) < env.model.u_max):
                # (a robot saturated in both inputs cannot show a dependence)
                changed_by_neighbour += not np.array_equal(u[i], base[i])
                free_edges += 1
    assert checked >= m * (m - 1) // 2
    assert free_edges >= g.num_edges // 2 and changed_by_neighbour == free_edges   # a dependence shows when there is one


@pytest.mark.parametrize("horizon, graph, columns", [(2, "chain", 1), (3, "chain", 1), (2, "paper", 2)])
def test_online_step_ignores_robots_beyond_the_reach_of_one_sweep(horizon, graph, columns):
    """Online mode: one learning sweep over a horizon of N stages moves information at most 2N − 1 links.

    Per stage a robot receives the in-neighbours' predicted poses and then their errors (which already contain
    *their* in-neighbours' poses), the collision partners' positions, and the costates of the robots that listen
    to it (which contain the listeners' other in-neighbours). Following those dependencies through the sweep
    (stage 0 starts from the robots' own measurements; the last stage uses the own terminal cost only) bounds the
    reach of one control step by 2N − 1 hops of the undirected union of graph and sensing links (N + 1 = 3 for
    N = 2). A robot farther away than that — ahead or behind in the chain, and outside sensing range — leaves
    robot i's action and every row of its weights bit-identical. (The guard is the one global exception: its
    violation flag is flooded to all robots, so the test asserts that no sweep was rejected.) This is the paper
    learner's sweep; the descent learner's direction has the same reach (next test), but its line search accepts
    a step by one flooded bit (did J̄_N fall), the same kind of global exception as the guard's.

    Measured reach (the farthest robot whose perturbation changed anything of robot i): N hops on the chain
    (in-degree 1: no listener has another in-neighbour), and up to N + 1 on the paper graph, where for N = 2 it
    attains the bound 3; 2N − 1 is the bound that holds for any graph.
    """
    env = formation_env.parallel_env(_chain16(horizon, graph, columns))
    obs, _ = env.reset(seed=1)
    agents = list(env.possible_agents)
    m = len(agents)
    paper = SLDMPCConfig(learner="paper")
    base, ctrl = _act(env, obs, "online", None, paper)
    assert ctrl.stats()["guard_rejections"] == 0
    hops = _hops(env.model.graph.adjacency, ctrl.network.partner_index)
    reach = 2 * horizon - 1
    far_pairs = ahead = behind = changed_near = 0
    for f in range(m):
        u, c2 = _act(env, obs, "online", agents[f], paper)
        assert c2.stats()["guard_rejections"] == 0
        np.testing.assert_array_equal(c2.network.partner_index, ctrl.network.partner_index)
        for i in range(m):
            if hops[i, f] > reach:
                np.testing.assert_array_equal(u[i], base[i], err_msg=f"{agents[i]} action vs {agents[f]}")
                for name in WEIGHT_ARRAYS:
                    np.testing.assert_array_equal(getattr(c2.weights, name)[i], getattr(ctrl.weights, name)[i],
                                                  err_msg=f"{agents[i]} {name} vs {agents[f]}")
                far_pairs += 1
                ahead += f < i
                behind += f > i
            elif hops[i, f] == 1 and not np.array_equal(c2.weights.actor[i], ctrl.weights.actor[i]):
                changed_near += 1
    assert far_pairs > m * 2 and ahead > m // 2 and behind > m // 2
    assert changed_near >= m                            # direct neighbours do influence each other's learning


@pytest.mark.parametrize("horizon", [2, 3])
def test_descent_direction_ignores_robots_beyond_the_reach_of_one_prediction(horizon):
    """The descent learner's gradient of J̄_N for robot i (forward prediction, then the adjoint pass whose
    costates arrive along reverse graph and collision links) depends only on robots within 2N hops: a farther
    robot's perturbed observation leaves robot i's gradient bit-identical."""
    env = formation_env.parallel_env(_chain16(horizon))
    obs, _ = env.reset(seed=1)
    agents = list(env.possible_agents)

    def grad(agent):
        ctrl = SLDMPC.from_env(env, mode="online", seed=0)
        ob = ctrl.model.observation.unpack(np.stack([_perturbed(obs, agent)[a] for a in agents]))
        from sldmpc_agents.learner import StepContext
        ctx = StepContext(0, ob.pose, ob.error, ob.reference[:, :2], ctrl.model.reference_window(0)[0])
        ctrl.network.connect_collision_sets(ob.pose[:, :2])
        ro = ctrl.learner.rollout(ctx, record=True)
        return ctrl.learner.gradient(ctx, ro, closed_loop=True), ctrl

    base, ctrl = grad(None)
    hops = _hops(env.model.graph.adjacency, ctrl.network.partner_index)
    far = near_changed = 0
    for f, agent in enumerate(agents):
        g, _ = grad(agent)
        for i in range(len(agents)):
            if hops[i, f] > 2 * horizon:
                np.testing.assert_array_equal(g[:, i], base[:, i], err_msg=f"{agents[i]} gradient vs {agent}")
                far += 1
            elif hops[i, f] == 1:
                near_changed += not np.array_equal(g[:, i], base[:, i])
    assert far > len(agents) and near_changed >= len(agents)
