"""The k-nearest-neighbour graph that discretises the unit square: sampling, shortest paths, Laplacian encoding."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, shortest_path
from scipy.spatial import cKDTree

# Number of Laplacian eigenvectors in the positional encoding (the authors' code; docs/design_notes.md).
LAPLACIAN_ENCODING_DIM = 32
# Resampling gives up after this many graphs that are disconnected or have too high a degree. With K >= 30 and
# k = 10 fewer than a quarter of the graphs are rejected (measured), so reaching this bound means bad parameters.
MAX_GRAPH_TRIES = 1000
# Graphs an env draws at construction to check that k_neighbors can connect n_nodes at all (below about log K it
# cannot), so that the error comes at construction rather than at the first reset.
FEASIBILITY_TRIES = 20


@dataclass(frozen=True)
class Graph:
    """A sampled graph. Node ``v``'s moves are ``neighbors[v, :degree[v]]``, nearest first.

    :param positions: (K, 2) node coordinates in the unit square
    :param neighbors: (K, A) neighbour indices, padded with the node's own index past its degree
    :param neighbor_mask: (K, A) True on real neighbours
    :param edge_lengths: (K, A) Euclidean length of each move, 0 on padding
    :param distances: (K, K) shortest-path distances along the edges
    :param laplacian_encoding: (K, 32) eigenvectors of the normalised Laplacian, zero-padded for small graphs
    """

    positions: np.ndarray
    neighbors: np.ndarray
    neighbor_mask: np.ndarray
    edge_lengths: np.ndarray
    distances: np.ndarray
    laplacian_encoding: np.ndarray

    @property
    def n_nodes(self) -> int:
        return len(self.positions)

    @property
    def max_edge_length(self) -> float:
        return float(self.edge_lengths.max())


def max_degree(n_nodes: int, k_neighbors: int) -> int:
    """Size A of the action space: the highest node degree a sampled graph may have.

    A k-NN graph made symmetric has degree k or more; 2k bounds it for all but a few percent of the graphs
    (measured: the 99th percentile of the maximum degree is 20 for k = 10 and K >= 100), which are resampled.
    """
    return min(n_nodes - 1, 2 * k_neighbors)


def laplacian_encoding(adjacency: np.ndarray, dim: int = LAPLACIAN_ENCODING_DIM) -> np.ndarray:
    """Eigenvectors 2..dim+1 of the normalised Laplacian ``I - D^-1/2 A D^-1/2``, scaled by sqrt(K).

    The sign of each eigenvector is fixed by making its largest-magnitude entry positive, so that the encoding is
    a deterministic function of the graph. The sqrt(K) scale keeps entries of order one at every graph size.
    """
    n = len(adjacency)
    inv_sqrt_degree = 1.0 / np.sqrt(adjacency.sum(1))
    laplacian = np.eye(n) - inv_sqrt_degree[:, None] * adjacency * inv_sqrt_degree[None, :]
    n_vectors = min(dim, n - 1)
    _, vectors = scipy.linalg.eigh(laplacian, subset_by_index=[1, n_vectors])
    signs = np.sign(vectors[np.abs(vectors).argmax(0), np.arange(n_vectors)])
    encoding = np.zeros((n, dim))
    encoding[:, :n_vectors] = vectors * signs * np.sqrt(n)
    return encoding


def sample_knn_graph(
    rng: np.random.Generator, n_nodes: int, k_neighbors: int, max_tries: int = MAX_GRAPH_TRIES
) -> Graph:
    """Sample ``n_nodes`` uniform nodes and join each to its ``k_neighbors`` nearest (edges made symmetric).

    Graphs that are disconnected, or whose maximum degree exceeds :func:`max_degree`, are resampled, at most
    ``max_tries`` times (then ``RuntimeError``).

    :param rng: the random generator
    :param n_nodes: K
    :param k_neighbors: neighbours joined to each node
    :param max_tries: graphs sampled at most
    """
    cap = max_degree(n_nodes, k_neighbors)
    for _ in range(max_tries):
        positions = rng.random((n_nodes, 2))
        _, nearest = cKDTree(positions).query(positions, k_neighbors + 1)
        adjacency = np.zeros((n_nodes, n_nodes), dtype=bool)
        adjacency[np.repeat(np.arange(n_nodes), k_neighbors), nearest[:, 1:].ravel()] = True
        adjacency |= adjacency.T
        if adjacency.sum(1).max() > cap:
            continue
        rows, cols = np.nonzero(adjacency)
        lengths = np.linalg.norm(positions[rows] - positions[cols], axis=1)
        weights = csr_matrix((lengths, (rows, cols)), shape=(n_nodes, n_nodes))
        if connected_components(weights, directed=False)[0] != 1:
            continue
        distances = shortest_path(weights, method="D", directed=False)
        return _build_graph(positions, adjacency, distances, cap)
    raise RuntimeError(
        f"no connected graph with maximum degree <= {cap} in {max_tries} samples "
        f"(n_nodes={n_nodes}, k_neighbors={k_neighbors})"
    )


def graph_is_feasible(n_nodes: int, k_neighbors: int, tries: int = FEASIBILITY_TRIES) -> bool:
    """Whether a connected graph of this size turns up within ``tries`` samples (a fixed seed, so repeatable)."""
    try:
        sample_knn_graph(np.random.default_rng(0), n_nodes, k_neighbors, max_tries=tries)
    except RuntimeError:
        return False
    return True


def _build_graph(positions: np.ndarray, adjacency: np.ndarray, distances: np.ndarray, cap: int) -> Graph:
    n_nodes = len(positions)
    # Along an edge the shortest path is the edge itself (Euclidean weights), so ``distances`` holds edge lengths.
    lengths = np.where(adjacency, distances, np.inf)
    order = np.argsort(lengths, axis=1, kind="stable")[:, :cap]
    neighbor_mask = np.take_along_axis(adjacency, order, axis=1)
    own = np.broadcast_to(np.arange(n_nodes)[:, None], order.shape)
    neighbors = np.where(neighbor_mask, order, own)
    edge_lengths = np.where(neighbor_mask, np.take_along_axis(lengths, order, axis=1), 0.0)
    return Graph(
        positions=positions,
        neighbors=neighbors,
        neighbor_mask=neighbor_mask,
        edge_lengths=edge_lengths,
        distances=distances,
        laplacian_encoding=laplacian_encoding(adjacency.astype(float)),
    )
