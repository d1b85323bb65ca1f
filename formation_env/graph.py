"""The directed communication graph of the followers (spec §1.4).

``c_ij = 1`` iff robot i receives robot j's state (edge j -> i); ``pinning[i] = s_i = 1`` iff robot i receives
the leader's position. Indices are 0-based here (robot_1 is index 0).

The graph is stored as edge arrays (``edge_src`` j, ``edge_dst`` i, sorted by (i, j)) and sparse operators, so
memory and every operation are O(M + E); the dense ``adjacency`` and ``laplacian`` are built on demand for
small teams only (tests, plots, policy headers of a few robots).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .constraints import _DENSE_MAX  # (the package's one dense-vs-sparse size threshold)

__all__ = ["DENSE_VIEW_MAX", "Graph"]

DENSE_VIEW_MAX = 4096
"""Largest M for which :attr:`Graph.adjacency` / :attr:`Graph.laplacian` build an M x M array (128 MiB)."""

# Up to _DENSE_MAX robots a dense matmul beats scipy.sparse's per-call overhead (the env calls these
# sums several times per step; the results are bitwise identical for 0/1 matrices).


class Graph:
    """Edge arrays, pinning and the neighbour sets derived from them.

    ``Graph(adjacency, pinning)`` takes a dense (M, M) 0/1 matrix (small teams);
    :meth:`Graph.from_edges` takes edge arrays and never builds an M x M object.

    Attributes:
        pinning: (M,) float array of s_i (read-only).
        edge_dst: (E,) receiver i of each edge, sorted by (i, j).
        edge_src: (E,) sender j of each edge.
    """

    def __init__(self, adjacency: np.ndarray, pinning: np.ndarray) -> None:
        a = np.asarray(adjacency, dtype=float)
        if a.ndim != 2 or a.shape[0] != a.shape[1]:
            raise ValueError(f"adjacency must be a square (M, M) array, got shape {a.shape}")
        dst, src = np.nonzero(a)
        self._init(a.shape[0], src, dst, pinning)

    @classmethod
    def from_edges(cls, num_robots: int, edge_src: np.ndarray, edge_dst: np.ndarray,
                   pinning: np.ndarray) -> "Graph":
        """A graph of ``num_robots`` robots with edges ``edge_src[e] -> edge_dst[e]`` (dst receives src).

        The edges may come in any order (they are sorted by (dst, src)); they must be unique, in range and
        without self-loops (:class:`formation_env.scenario.Formation` validates a scenario's graph).
        """
        g = cls.__new__(cls)
        src = np.asarray(edge_src, dtype=np.int64).reshape(-1)
        dst = np.asarray(edge_dst, dtype=np.int64).reshape(-1)
        order = np.lexsort((src, dst))
        g._init(int(num_robots), src[order], dst[order], pinning)
        return g

    def _init(self, m: int, src: np.ndarray, dst: np.ndarray, pinning: np.ndarray) -> None:
        s = np.array(pinning, dtype=float).reshape(-1)
        if s.shape != (m,):
            raise ValueError(f"pinning must have {m} entries, got {s.shape[0]}")
        src = np.ascontiguousarray(src, dtype=np.intp)
        dst = np.ascontiguousarray(dst, dtype=np.intp)
        for arr in (s, src, dst):
            arr.setflags(write=False)
        self._m = m
        self.pinning, self.edge_src, self.edge_dst = s, src, dst
        ne = len(dst)
        ones = np.ones(ne)
        self._csr = sp.csr_matrix((ones, (dst, src)), shape=(m, m))
        # Receiver incidence (M, E): sums per-edge values onto receivers in one sparse product.
        inc = sp.csr_matrix((ones, (dst, np.arange(ne))), shape=(m, ne))
        self._incidence = inc
        dense = m <= _DENSE_MAX
        self._adj_op = self._csr.toarray() if dense else self._csr
        self._inc_op = inc.toarray() if dense else inc
        self._in_degree = np.bincount(dst, minlength=m).astype(float)
        self._out_degree = np.bincount(src, minlength=m).astype(float)
        self._in_ptr = np.concatenate(([0], np.cumsum(self._in_degree.astype(np.intp))))
        # slot of each edge among its receiver's in-edges (edges are sorted by receiver, then sender)
        slot = np.arange(ne) - self._in_ptr[dst]
        slot.setflags(write=False)
        self._edge_slot = slot
        self._out_order = np.lexsort((dst, src))                # edges by (src, dst): the reverse links
        self._out_ptr = np.concatenate(([0], np.cumsum(self._out_degree.astype(np.intp))))
        # cached eta_i (the property returns it read-only) for the hot paths of formation.py
        eta = self._in_degree + s
        eta.setflags(write=False)
        self._eta = eta
        self._eta_col = eta[:, None]
        self._pin_col = s[:, None]

    def __repr__(self) -> str:
        return f"Graph(num_robots={self._m}, num_edges={self.num_edges}, pinned={int(self.pinning.sum())})"

    @property
    def num_robots(self) -> int:
        return self._m

    @property
    def num_edges(self) -> int:
        return len(self.edge_dst)

    @property
    def edge_slot(self) -> np.ndarray:
        """(E,) position of each edge among its receiver's in-edges (0 for the lowest sender), read-only."""
        return self._edge_slot

    @property
    def edges(self) -> np.ndarray:
        """(E, 2) int array of ``[j, i]`` (i receives j), sorted by (i, j): the scenario's ``edges`` form."""
        return np.stack((self.edge_src, self.edge_dst), axis=1)

    @property
    def adjacency(self) -> np.ndarray:
        """(M, M) float array of c_ij, built on demand; only for M <= :data:`DENSE_VIEW_MAX`."""
        if self._m > DENSE_VIEW_MAX:
            raise ValueError(f"Graph.adjacency is an M x M array, refused for M = {self._m} > {DENSE_VIEW_MAX}; "
                             "use edge_src/edge_dst, in_neighbors() or neighbor_sum()")
        a = self._csr.toarray()
        a.setflags(write=False)
        return a

    @property
    def sparse_adjacency(self) -> sp.csr_matrix:
        """c_ij as a (M, M) CSR matrix (a copy)."""
        return self._csr.copy()

    @property
    def in_degree(self) -> np.ndarray:
        """h_i = sum_j c_ij, shape (M,)."""
        return self._in_degree.copy()

    @property
    def eta(self) -> np.ndarray:
        """eta_i = h_i + s_i (>= 1 for every robot of a valid scenario), shape (M,), read-only."""
        return self._eta

    @property
    def max_in_degree(self) -> int:
        return int(self._in_degree.max()) if self._m else 0

    def in_neighbors(self, i: int) -> tuple[int, ...]:
        """j with c_ij = 1 (robots i listens to), ascending."""
        return tuple(self.edge_src[self._in_ptr[i]:self._in_ptr[i + 1]].tolist())

    def out_neighbors(self, i: int) -> tuple[int, ...]:
        """j with c_ji = 1 (robots that listen to i), ascending."""
        return tuple(self.edge_dst[self._out_order[self._out_ptr[i]:self._out_ptr[i + 1]]].tolist())

    def neighborhood(self, i: int) -> tuple[int, ...]:
        """N_i = (i, in-neighbours ascending): the states f_i and the stage cost r_i depend on."""
        return (i, *self.in_neighbors(i))

    def users(self, i: int) -> tuple[int, ...]:
        """N̄_i = (i, out-neighbours ascending): the agents whose cost depends on x_i."""
        return (i, *self.out_neighbors(i))

    @property
    def num_users(self) -> np.ndarray:
        """|N̄_i|, shape (M,)."""
        return 1.0 + self._out_degree

    @property
    def laplacian(self) -> np.ndarray:
        """L with L_ii = h_i and L_ij = -c_ij (dense; only for M <= :data:`DENSE_VIEW_MAX`)."""
        return np.diag(self._in_degree) - self.adjacency

    def neighbor_sum(self, values: np.ndarray) -> np.ndarray:
        """sum_j c_ij values_j for every i; ``values`` of shape (M, ...) -> (M, ...). O(E) (a dense O(M^2)
        product up to 64 robots, where it is the faster one)."""
        if values.ndim == 1:
            return np.asarray(self._adj_op @ values)
        flat = values.reshape(values.shape[0], -1)
        return np.asarray(self._adj_op @ flat).reshape(values.shape)

    def edge_sum(self, edge_values: np.ndarray) -> np.ndarray:
        """Sum per-edge values (E, ...) onto receivers: (M, ...)."""
        # explicit trailing size: reshape(0, -1) is ambiguous when there are no edges
        flat = edge_values.reshape(edge_values.shape[0], int(np.prod(edge_values.shape[1:])))
        return np.asarray(self._inc_op @ flat).reshape((self.num_robots,) + edge_values.shape[1:])
