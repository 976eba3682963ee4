"""The k-NN graph (sampling, shortest paths, Laplacian encoding) and the evaluation metrics, on hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import jensenshannon as scipy_jensenshannon

from compass_sb3.envs.graph import LAPLACIAN_ENCODING_DIM, laplacian_encoding, max_degree, sample_knn_graph
from compass_sb3.envs.metrics import (
    GRID_SIZE,
    belief_metrics,
    ground_truth,
    jensen_shannon,
    metric_grid,
)


# ------------------------------------------------------------------------------------------------------- graph
def adjacency_of(graph) -> np.ndarray:
    n = graph.n_nodes
    adjacency = np.zeros((n, n), dtype=bool)
    rows = np.repeat(np.arange(n), graph.neighbor_mask.sum(1))
    adjacency[rows, graph.neighbors[graph.neighbor_mask]] = True
    return adjacency


def floyd_warshall(weights: np.ndarray) -> np.ndarray:
    distances = weights.copy()
    for k in range(len(distances)):
        distances = np.minimum(distances, distances[:, k : k + 1] + distances[k : k + 1, :])
    return distances


@pytest.fixture(scope="module", params=[(60, 10, 0), (30, 3, 1), (45, 5, 2)], ids=lambda p: f"K{p[0]}-k{p[1]}")
def graph_case(request):
    n_nodes, k, seed = request.param
    return sample_knn_graph(np.random.default_rng(seed), n_nodes, k), n_nodes, k


def test_graph_shapes_and_positions(graph_case):
    graph, n_nodes, k = graph_case
    n_actions = max_degree(n_nodes, k)
    assert graph.n_nodes == n_nodes
    assert graph.positions.shape == (n_nodes, 2)
    assert np.all((graph.positions >= 0) & (graph.positions <= 1))
    assert graph.neighbors.shape == graph.neighbor_mask.shape == graph.edge_lengths.shape == (n_nodes, n_actions)
    assert graph.distances.shape == (n_nodes, n_nodes)
    assert graph.laplacian_encoding.shape == (n_nodes, LAPLACIAN_ENCODING_DIM)


def test_graph_is_connected_with_symmetric_shortest_paths(graph_case):
    graph, n_nodes, _ = graph_case
    assert np.all(np.isfinite(graph.distances))
    np.testing.assert_allclose(graph.distances, graph.distances.T, rtol=1e-12)  # path sums differ by an ulp
    np.testing.assert_array_equal(np.diag(graph.distances), 0.0)
    # The distances are the shortest paths over the edges, weighted by their Euclidean lengths.
    adjacency = adjacency_of(graph)
    euclid = np.linalg.norm(graph.positions[:, None] - graph.positions[None], axis=-1)
    weights = np.where(adjacency, euclid, np.inf)
    np.fill_diagonal(weights, 0.0)
    np.testing.assert_allclose(graph.distances, floyd_warshall(weights), rtol=1e-12)
    # Never shorter than the straight line.
    assert np.all(graph.distances >= euclid - 1e-12)


def test_graph_neighbours_sorted_masked_and_symmetric(graph_case):
    graph, n_nodes, k = graph_case
    n_actions = max_degree(n_nodes, k)
    degree = graph.neighbor_mask.sum(1)
    assert np.all(degree >= k) and np.all(degree <= n_actions)
    adjacency = adjacency_of(graph)
    np.testing.assert_array_equal(adjacency, adjacency.T)
    assert not adjacency.diagonal().any()
    euclid = np.linalg.norm(graph.positions[:, None] - graph.positions[None], axis=-1)
    for v in range(n_nodes):
        mask = graph.neighbor_mask[v]
        d = degree[v]
        assert mask[:d].all() and not mask[d:].any()  # real neighbours first
        np.testing.assert_array_equal(graph.neighbors[v, d:], v)  # padding is the node itself
        np.testing.assert_array_equal(graph.edge_lengths[v, d:], 0.0)
        lengths = graph.edge_lengths[v, :d]
        assert np.all(np.diff(lengths) >= 0)  # nearest first
        np.testing.assert_allclose(lengths, euclid[v, graph.neighbors[v, :d]], rtol=1e-12)
        assert len(set(graph.neighbors[v, :d].tolist())) == d
        # Each node is joined to its k nearest nodes.
        nearest = np.argsort(euclid[v])[1 : k + 1]
        assert set(nearest.tolist()) <= set(graph.neighbors[v, :d].tolist())
    assert graph.max_edge_length == pytest.approx(graph.edge_lengths.max())


def test_same_generator_seed_gives_the_same_graph():
    a = sample_knn_graph(np.random.default_rng(5), 50, 6)
    b = sample_knn_graph(np.random.default_rng(5), 50, 6)
    c = sample_knn_graph(np.random.default_rng(6), 50, 6)
    for field in ("positions", "neighbors", "neighbor_mask", "edge_lengths", "distances", "laplacian_encoding"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.allclose(a.positions, c.positions)


def normalised_laplacian(adjacency: np.ndarray) -> np.ndarray:
    degree = adjacency.sum(1)
    return np.eye(len(adjacency)) - adjacency / np.sqrt(np.outer(degree, degree))


def test_laplacian_encoding_is_deterministic_scaled_orthogonal_eigenvectors(graph_case):
    graph, n_nodes, _ = graph_case
    adjacency = adjacency_of(graph).astype(float)
    encoding = laplacian_encoding(adjacency)
    np.testing.assert_array_equal(encoding, graph.laplacian_encoding)
    np.testing.assert_array_equal(laplacian_encoding(adjacency.copy()), encoding)
    n_vectors = min(LAPLACIAN_ENCODING_DIM, n_nodes - 1)
    used = encoding[:, :n_vectors]
    # Orthogonal columns of squared norm K (unit eigenvectors times sqrt(K)).
    np.testing.assert_allclose(used.T @ used, n_nodes * np.eye(n_vectors), atol=1e-8 * n_nodes)
    # Eigenvectors 2.. of the normalised Laplacian, in ascending eigenvalue order; the trivial one is excluded.
    laplacian = normalised_laplacian(adjacency)
    eigenvalues = np.linalg.eigvalsh(laplacian)
    rayleigh = np.einsum("ij,ij->j", used, laplacian @ used) / n_nodes
    np.testing.assert_allclose(laplacian @ used, used * rayleigh, atol=1e-8)
    np.testing.assert_allclose(rayleigh, eigenvalues[1 : n_vectors + 1], atol=1e-8)
    trivial = np.sqrt(adjacency.sum(1))
    np.testing.assert_allclose(trivial @ used, 0.0, atol=1e-8)
    # Sign convention: the largest-magnitude entry of each column is positive.
    assert np.all(used[np.abs(used).argmax(0), np.arange(n_vectors)] > 0)


def test_laplacian_encoding_of_a_small_graph_is_zero_padded():
    graph = sample_knn_graph(np.random.default_rng(3), 20, 5)
    encoding = graph.laplacian_encoding
    assert encoding.shape == (20, LAPLACIAN_ENCODING_DIM)
    np.testing.assert_array_equal(encoding[:, 19:], 0.0)  # K - 1 = 19 non-trivial eigenvectors
    np.testing.assert_allclose(np.sum(encoding[:, :19] ** 2, axis=0), 20.0, rtol=1e-10)
    # A cycle: the graph and its encoding are known in closed form up to the degenerate pairs.
    n = 6
    cycle = np.zeros((n, n))
    cycle[np.arange(n), (np.arange(n) + 1) % n] = 1
    cycle += cycle.T
    encoding = laplacian_encoding(cycle)
    np.testing.assert_array_equal(encoding[:, n - 1 :], 0.0)
    used = encoding[:, : n - 1]
    np.testing.assert_allclose(used.T @ used, n * np.eye(n - 1), atol=1e-10)
    eigenvalues = np.einsum("ij,ij->j", used, normalised_laplacian(cycle) @ used) / n
    np.testing.assert_allclose(eigenvalues, 1 - np.cos(2 * np.pi * np.array([1, 1, 2, 2, 3]) / n), atol=1e-10)


def test_max_degree():
    assert max_degree(200, 10) == 20
    assert max_degree(15, 10) == 14
    assert max_degree(3, 1) == 2


def test_env_graph_fits_the_action_space():
    from compass_sb3.envs import persistent_monitoring_v0

    env = persistent_monitoring_v0.parallel_env(n_nodes=50, k_neighbors=8)
    env.reset(seed=0)
    assert env.graph.neighbor_mask.shape[1] == env.n_actions == env.action_space("agent_0").n == 16
    assert env.graph.neighbor_mask.sum(1).max() <= env.n_actions


# ----------------------------------------------------------------------------------------------------- metrics
def test_metric_grid_is_the_cell_centres():
    grid = metric_grid()
    assert grid.shape == (GRID_SIZE**2, 2)
    step = 1.0 / GRID_SIZE
    np.testing.assert_allclose(np.unique(grid[:, 0]), (np.arange(GRID_SIZE) + 0.5) * step)
    np.testing.assert_allclose(np.unique(grid[:, 1]), (np.arange(GRID_SIZE) + 0.5) * step)
    assert len(np.unique(grid, axis=0)) == GRID_SIZE**2
    np.testing.assert_allclose(metric_grid(2), [[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])


def test_ground_truth_is_a_unit_peak_gaussian_bump():
    grid = np.array([[0.5, 0.5], [0.6, 0.5], [0.5, 0.3]])
    truth = ground_truth(grid, np.array([[0.5, 0.5]]))
    np.testing.assert_allclose(truth, [[1.0, np.exp(-0.5), np.exp(-2.0)]])


def test_jsd_of_identical_distributions_is_zero():
    p = np.array([0.1, 0.2, 0.3, 0.4])
    assert jensen_shannon(p, p) == pytest.approx(0.0, abs=1e-15)
    batch = np.random.default_rng(0).dirichlet(np.ones(10), size=5)
    np.testing.assert_allclose(jensen_shannon(batch, batch), 0.0, atol=1e-15)


def test_jsd_of_disjoint_supports_is_ln2():
    p = np.array([0.5, 0.5, 0.0, 0.0])
    q = np.array([0.0, 0.0, 0.25, 0.75])
    assert jensen_shannon(p, q) == pytest.approx(np.log(2), abs=1e-12)
    assert jensen_shannon(np.array([1.0, 0.0]), np.array([0.0, 1.0])) == pytest.approx(np.log(2), abs=1e-12)


def test_jsd_is_symmetric_bounded_and_matches_scipy():
    rng = np.random.default_rng(1)
    p = rng.dirichlet(np.ones(12), size=20)
    q = rng.dirichlet(np.ones(12), size=20)
    q[:5, :3] = 0.0  # some zero entries
    q[:5] /= q[:5].sum(1, keepdims=True)
    forward, backward = jensen_shannon(p, q), jensen_shannon(q, p)
    np.testing.assert_allclose(forward, backward, atol=1e-15)
    assert np.all((forward >= 0) & (forward <= np.log(2)))
    np.testing.assert_allclose(forward, scipy_jensenshannon(p, q, axis=1) ** 2, atol=1e-12)
    # Hand-computed: p = (1, 0), q = (1/2, 1/2): m = (3/4, 1/4).
    expected = 0.5 * np.log(4 / 3) + 0.5 * (0.5 * np.log(2 / 3) + 0.5 * np.log(2))
    assert jensen_shannon(np.array([1.0, 0.0]), np.array([0.5, 0.5])) == pytest.approx(expected, abs=1e-12)


def test_belief_equal_to_the_ground_truth_scores_perfectly():
    grid = metric_grid()
    targets = np.array([[0.3, 0.4], [0.8, 0.2], [0.5, 0.9]])
    truth = ground_truth(grid, targets)
    metrics = belief_metrics(grid, targets, truth, np.full(truth.shape, 0.3))
    assert set(metrics) == {"avg_unc", "jsd", "rmse"}
    assert metrics["rmse"] == pytest.approx(0.0, abs=1e-15)
    assert metrics["jsd"] == pytest.approx(0.0, abs=1e-15)
    assert metrics["avg_unc"] == pytest.approx(0.3, abs=1e-12)


def test_avg_unc_averages_std_near_the_target_only():
    grid = metric_grid()
    targets = np.array([[0.5, 0.5], [0.2, 0.2]])
    near = np.linalg.norm(grid[None] - targets[:, None], axis=-1) <= 0.1
    std = np.where(near, 0.2, 0.9)
    std[1] = np.where(near[1], 0.6, 0.0)
    metrics = belief_metrics(grid, targets, np.zeros((2, len(grid))), std)
    assert metrics["avg_unc"] == pytest.approx(0.5 * (0.2 + 0.6), abs=1e-12)


def test_zero_mean_belief_counts_as_uniform():
    grid = metric_grid()
    targets = np.array([[0.4, 0.6]])
    truth = ground_truth(grid, targets)
    metrics = belief_metrics(grid, targets, np.zeros((1, len(grid))), np.ones((1, len(grid))))
    uniform = np.full(len(grid), 1.0 / len(grid))
    expected_jsd = jensen_shannon(truth[0] / truth[0].sum(), uniform)
    assert metrics["jsd"] == pytest.approx(expected_jsd, abs=1e-12)
    assert 0 < metrics["jsd"] < np.log(2)
    assert metrics["rmse"] == pytest.approx(np.sqrt(np.mean(truth**2)), abs=1e-12)
    assert metrics["avg_unc"] == pytest.approx(1.0)
    # Negative means are clipped for the JSD (a distribution) but count in the RMSE.
    negative = belief_metrics(grid, targets, -np.ones((1, len(grid))), np.ones((1, len(grid))))
    assert negative["jsd"] == pytest.approx(expected_jsd, abs=1e-12)
    assert negative["rmse"] == pytest.approx(np.sqrt(np.mean((truth + 1) ** 2)), abs=1e-12)


def test_metrics_average_over_targets():
    grid = metric_grid()
    targets = np.array([[0.3, 0.3], [0.7, 0.7]])
    truth = ground_truth(grid, targets)
    mean = truth.copy()
    mean[1] = 0.0
    both = belief_metrics(grid, targets, mean, np.full(truth.shape, 0.5))
    second = belief_metrics(grid, targets[1:], mean[1:], np.full(truth[1:].shape, 0.5))
    assert both["rmse"] == pytest.approx(0.5 * second["rmse"], abs=1e-12)
    assert both["jsd"] == pytest.approx(0.5 * second["jsd"], abs=1e-12)
