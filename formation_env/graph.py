"""The directed communication graph of the followers (spec §1.4).

``adjacency[i, j] = c_ij = 1`` iff robot i receives robot j's state (edge j -> i); ``pinning[i] = s_i = 1``
iff robot i receives the leader's position. Indices are 0-based here (robot_1 is index 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .constraints import _DENSE_MAX  # (the package's one dense-vs-sparse size threshold)

__all__ = ["Graph"]

# Up to _DENSE_MAX robots a dense matmul beats scipy.sparse's per-call overhead (the env calls these
# sums several times per step; the results are bitwise identical for 0/1 matrices).


@dataclass(frozen=True, eq=False)
class Graph:
    """Adjacency, pinning and the neighbour sets derived from them.

    Attributes:
        adjacency: (M, M) float array of c_ij.
        pinning: (M,) float array of s_i.
        edge_dst: (E,) receiver i of each edge, sorted by (i, j).
        edge_src: (E,) sender j of each edge.
    """

    adjacency: np.ndarray
    pinning: np.ndarray

    def __post_init__(self) -> None:
        a = np.asarray(self.adjacency, dtype=float)
        s = np.asarray(self.pinning, dtype=float)
        a.setflags(write=False)
        s.setflags(write=False)
        object.__setattr__(self, "adjacency", a)
        object.__setattr__(self, "pinning", s)
        dst, src = np.nonzero(a)
        object.__setattr__(self, "edge_dst", dst)
        object.__setattr__(self, "edge_src", src)
        object.__setattr__(self, "_csr", sp.csr_matrix(a))
        # Receiver incidence (M, E): sums per-edge values onto receivers in one sparse product.
        inc = sp.csr_matrix((np.ones(len(dst)), (dst, np.arange(len(dst)))), shape=(a.shape[0], len(dst)))
        object.__setattr__(self, "_incidence", inc)
        dense = a.shape[0] <= _DENSE_MAX
        object.__setattr__(self, "_adj_op", a if dense else self._csr)
        object.__setattr__(self, "_inc_op", inc.toarray() if dense else inc)
        # cached eta_i (the property returns a fresh copy) for the hot paths of formation.py
        eta = a.sum(axis=1) + s
        eta.setflags(write=False)
        object.__setattr__(self, "_eta", eta)
        object.__setattr__(self, "_eta_col", eta[:, None])
        object.__setattr__(self, "_pin_col", s[:, None])

    @property
    def num_robots(self) -> int:
        return self.adjacency.shape[0]

    @property
    def num_edges(self) -> int:
        return len(self.edge_dst)

    @property
    def in_degree(self) -> np.ndarray:
        """h_i = sum_j c_ij, shape (M,)."""
        return self.adjacency.sum(axis=1)

    @property
    def eta(self) -> np.ndarray:
        """eta_i = h_i + s_i (>= 1 for every robot of a valid scenario), shape (M,), read-only."""
        return self._eta

    @property
    def max_in_degree(self) -> int:
        return int(self.in_degree.max()) if self.num_robots else 0

    def in_neighbors(self, i: int) -> tuple[int, ...]:
        """j with c_ij = 1 (robots i listens to), ascending."""
        return tuple(int(j) for j in np.flatnonzero(self.adjacency[i]))

    def out_neighbors(self, i: int) -> tuple[int, ...]:
        """j with c_ji = 1 (robots that listen to i), ascending."""
        return tuple(int(j) for j in np.flatnonzero(self.adjacency[:, i]))

    def neighborhood(self, i: int) -> tuple[int, ...]:
        """N_i = (i, in-neighbours ascending): the states f_i and the stage cost r_i depend on."""
        return (i, *self.in_neighbors(i))

    def users(self, i: int) -> tuple[int, ...]:
        """N̄_i = (i, out-neighbours ascending): the agents whose cost depends on x_i."""
        return (i, *self.out_neighbors(i))

    @property
    def num_users(self) -> np.ndarray:
        """|N̄_i|, shape (M,)."""
        return 1.0 + self.adjacency.sum(axis=0)

    @property
    def laplacian(self) -> np.ndarray:
        """L with L_ii = h_i and L_ij = -c_ij."""
        return np.diag(self.in_degree) - self.adjacency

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
