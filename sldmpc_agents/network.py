"""Message passing between the robots' learners, only along the links the information pattern allows.

Links (spec §4.8):

* ``graph``: j -> i when c_ij = 1 (i listens to j): poses and errors.
* ``reverse``: i -> j along the same edges, backwards (Assumption 1): the costates λ_{j->i}.
* ``collision``: j -> i when j is within the sensing radius of i at the current step: positions.
* ``leader``: the leader -> pinned robots.

The learners of all robots run in one vectorised pass for speed, but every quantity a robot uses comes
either from its own state or through :meth:`Network.gather` / :meth:`Network.scatter_sum`, which move data
only along these links and count every message. :class:`Mailbox` gives the per-robot view: reading a
sender that has no link to the receiver raises :class:`InformationPatternError`.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from .kernels.sensing import nearest_partners

__all__ = ["InformationPatternError", "Mailbox", "Network"]


class InformationPatternError(RuntimeError):
    """A robot tried to read data it has no link to."""


class Network:
    """Delivers messages along allowed links and audits them.

    Args:
        graph: the published :class:`formation_env.Graph`.
        max_partners: collision-set slots per robot (padding).
    """

    def __init__(self, graph, max_partners: int) -> None:
        self.graph = graph
        m = graph.num_robots
        self.num_robots = m
        h = max(graph.max_in_degree, 0)
        self.max_neighbors = h
        # (M, H) in-neighbour index per slot (ascending), -1 where padded.
        self.neighbor_index = np.full((m, h), -1, dtype=int)
        slot = graph.edge_slot
        self.edge_slot = slot
        self.neighbor_index[graph.edge_dst, slot] = graph.edge_src
        self.neighbor_mask = (self.neighbor_index >= 0).astype(float)
        self._nbr_safe = np.where(self.neighbor_index >= 0, self.neighbor_index, 0)
        import scipy.sparse as sp
        inc = sp.csr_matrix(
            (np.ones(graph.num_edges), (graph.edge_src, np.arange(graph.num_edges))), shape=(m, graph.num_edges))
        # a dense product beats scipy.sparse's per-call overhead for small teams (same result for 0/1 entries)
        self._src_incidence = inc.toarray() if m <= 64 else inc
        self._adjacency = graph.adjacency if m <= 64 else graph.sparse_adjacency
        self.max_partners = max_partners
        self.partner_index = np.full((m, max_partners), -1, dtype=np.int64)     # (the kernels' dtype)
        self.partner_mask = np.zeros((m, max_partners))
        self._partner_safe = np.zeros((m, max_partners), dtype=int)
        self._num_partner_links = 0
        self.messages: Counter = Counter()
        self.floats: Counter = Counter()

    # ---------------------------------------------------------------- links
    def links(self, kind: str, receiver: int) -> set[int]:
        """Senders allowed to reach ``receiver`` over links of ``kind``."""
        if kind == "graph":
            return set(int(j) for j in self.neighbor_index[receiver] if j >= 0)
        if kind == "reverse":
            return set(self.graph.out_neighbors(receiver))
        if kind == "collision":
            return set(int(j) for j in self.partner_index[receiver] if j >= 0)
        raise ValueError(f"unknown link kind {kind!r}")

    def connect_collision_sets(self, positions: np.ndarray) -> None:
        """Link each robot to the robots within the sensing radius (at most ``max_partners``, nearest first).

        ``positions`` (M, 2) are the positions the robots broadcast (each its own measurement): the link is a
        physical radio/sensing range, not knowledge of the others' states.
        """
        m = self.num_robots
        self.partner_index.fill(-1)
        if m < 2 or self.max_partners == 0:
            self.partner_mask = np.zeros((m, self.max_partners))
            self._partner_safe = np.zeros((m, self.max_partners), dtype=int)
            self._num_partner_links = 0
            return
        kk = min(self.max_partners, m - 1)
        if m <= 256:        # compiled nearest-first selection (O(M² C)); bigger teams: a KD-tree, O(M log M)
            nearest_partners(np.ascontiguousarray(positions, dtype=float), float(self._sensing_radius), kk,
                             self.partner_index)
        else:
            from scipy.spatial import cKDTree
            dist, idx = cKDTree(positions).query(positions, k=kk + 1, distance_upper_bound=self._sensing_radius)
            idx, dist = idx[:, 1:], dist[:, 1:]
            self.partner_index[:, :kk] = np.where(np.isfinite(dist), idx, -1)
        self._partners_changed()
        self._count("collision_link", self._num_partner_links, 2)

    def set_partners(self, partner_index: np.ndarray) -> None:
        """Set the collision sets directly: (M, max_partners) robot indices, −1 where padded (a recorded step)."""
        index = np.asarray(partner_index)
        if index.shape != self.partner_index.shape:
            raise ValueError(f"partner_index must have shape {self.partner_index.shape}, got {index.shape}")
        self.partner_index[:] = index
        self._partners_changed()

    def _partners_changed(self) -> None:
        valid = self.partner_index >= 0
        self.partner_mask = valid.astype(float)
        self._partner_safe = np.where(valid, self.partner_index, 0)
        self._num_partner_links = int(np.count_nonzero(valid))

    _sensing_radius = 2.0

    def set_sensing_radius(self, radius: float) -> None:
        self._sensing_radius = float(radius)

    # ---------------------------------------------------------------- delivery
    def _count(self, kind: str, n: int, size: int) -> None:
        self.messages[kind] += n
        self.floats[kind] += n * size

    def gather(self, kind: str, values: np.ndarray) -> np.ndarray:
        """Each robot's received copies of the senders' ``values`` (M, ...) over links of ``kind``.

        Returns:
            (M, H, ...) for ``"graph"`` (in-neighbour slots) or (M, C, ...) for ``"collision"``; padded slots
            are zero.
        """
        if kind == "graph":
            idx, mask, n = self._nbr_safe, self.neighbor_mask, self.graph.num_edges
        elif kind == "collision":
            idx, mask, n = self._partner_safe, self.partner_mask, self._num_partner_links
        else:
            raise ValueError(f"gather supports 'graph' and 'collision' links, got {kind!r}")
        out = values[idx]
        out *= mask.reshape(mask.shape + (1,) * (values.ndim - 1))
        self._count(kind, n, math.prod(values.shape[1:]))
        return out

    def neighbor_sum(self, values: np.ndarray) -> np.ndarray:
        """sum_j c_ij values_j at every receiver i: the senders' ``values`` (M, k) delivered along the graph
        links and summed on arrival, (M, k)."""
        self._count("graph", self.graph.num_edges, math.prod(values.shape[1:]))
        return self._adjacency @ values

    def gather_edges(self, values: np.ndarray) -> np.ndarray:
        """Senders' ``values`` (M, ...) delivered along each graph edge: (E, ...) ordered like
        ``graph.edge_src -> graph.edge_dst``."""
        self._count("graph", self.graph.num_edges, math.prod(values.shape[1:]))
        return values[self.graph.edge_src]

    def scatter_sum(self, blocks: np.ndarray) -> np.ndarray:
        """Reverse-edge messages summed at their receivers.

        Args:
            blocks: (M, H, ...) where ``blocks[j, h]`` is what robot j sends back to its h-th in-neighbour.

        Returns:
            (M, ...) where row i is the sum of the messages robot i received.
        """
        g = self.graph
        msgs = blocks[g.edge_dst, self.edge_slot]                   # one message per edge, j -> i
        self._count("reverse", g.num_edges, math.prod(blocks.shape[2:]))
        flat = msgs.reshape(len(msgs), -1)
        return np.asarray(self._src_incidence @ flat).reshape((self.num_robots,) + msgs.shape[1:])

    def reverse_sum(self, values: np.ndarray) -> np.ndarray:
        """sum_j c_ji values_j at every i: each robot j sends its ``values`` (M, k) back along its graph links to
        the robots it listens to (Assumption 1's reverse direction), summed on arrival, (M, k)."""
        self._count("reverse", self.graph.num_edges, math.prod(values.shape[1:]))
        return np.asarray(self._adjacency.T @ values)

    def collision_reverse_sum(self, blocks: np.ndarray) -> np.ndarray:
        """Messages back along the collision links, summed at their receivers.

        Args:
            blocks: (M, C, k) where ``blocks[j, c]`` is what robot j sends to the robot in its collision slot c.

        Returns:
            (M, k): row i sums what the robots that sense i sent it (padded slots send nothing).
        """
        k = blocks.shape[-1]
        valid = self.partner_index >= 0
        out = np.zeros((self.num_robots, k))
        if self._num_partner_links:
            idx = self.partner_index[valid]
            vals = blocks[valid]
            for c in range(k):
                out[:, c] = np.bincount(idx, weights=vals[:, c], minlength=self.num_robots)
        self._count("collision_reverse", self._num_partner_links, k)
        return out

    def mailbox(self, receiver: int) -> "Mailbox":
        return Mailbox(self, receiver)

    def reset_counts(self) -> None:
        self.messages.clear()
        self.floats.clear()


class Mailbox:
    """One robot's view of the network: it may read only senders it has a link to."""

    def __init__(self, network: Network, receiver: int) -> None:
        self.network = network
        self.receiver = receiver

    def read(self, kind: str, sender: int, values: np.ndarray) -> np.ndarray:
        """The message of ``sender`` among the broadcast ``values`` (M, ...), if a link of ``kind`` exists.

        Raises:
            InformationPatternError: no such link (e.g. reading a robot that is neither an in-neighbour nor
                in the collision set).
        """
        if sender not in self.network.links(kind, self.receiver):
            raise InformationPatternError(
                f"robot_{self.receiver + 1} has no {kind!r} link from robot_{sender + 1}; it cannot read its message")
        self.network._count(kind, 1, math.prod(values.shape[1:]))
        return values[sender]
