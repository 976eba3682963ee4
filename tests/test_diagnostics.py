"""The diagnostic scripts of benchmarks/ that docs/results.md quotes: their statistics on cases with known answers."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_env, masked_actions

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_attention_statistics_of_uniform_and_one_hot_rows():
    spatial_attention = load_script("spatial_attention")
    n_nodes = 20
    local = torch.zeros(n_nodes, n_nodes)
    local[:, :4] = 1.0  # every row's "neighbourhood": the first 4 nodes
    occupied = torch.zeros(n_nodes)
    occupied[[5, 6]] = 1.0
    uniform = torch.full((1, n_nodes, n_nodes), 1.0 / n_nodes)
    one_hot = torch.zeros(1, n_nodes, n_nodes)
    one_hot[..., 5] = 1.0

    spread, local_mass, occupied_mass, top_mass = spatial_attention.row_statistics(uniform, local, occupied)[0, 0]
    assert spread == pytest.approx(1.0)
    assert local_mass == pytest.approx(4 / n_nodes)
    assert occupied_mass == pytest.approx(2 / n_nodes)
    assert top_mass == pytest.approx(spatial_attention.TOP_NODES / n_nodes)

    spread, local_mass, occupied_mass, top_mass = spatial_attention.row_statistics(one_hot, local, occupied)[0, 0]
    assert spread == pytest.approx(0.0, abs=1e-6)
    assert (local_mass, occupied_mass, top_mass) == pytest.approx((0.0, 1.0, 1.0))


def test_team_spread_of_random_moves_is_a_share_and_a_graph_distance():
    team_spread = load_script("team_spread")
    spread = team_spread.team_spread("random", None, episodes=2, seed=300_000)
    assert spread.shape == (2, 2)
    shares, distances = spread.T
    assert np.all((shares >= 0) & (shares <= 1))
    # Random agents wander apart: their mean distance is positive and below the extent of the unit square's graph.
    assert np.all((distances > 0) & (distances < 2))


def test_team_spread_refuses_a_learned_method_without_a_model(capsys):
    team_spread = load_script("team_spread")
    with pytest.raises(SystemExit):
        team_spread.main(["--methods", "compass"])
    assert "'compass' is neither a heuristic" in capsys.readouterr().err


def test_distinct_destinations_play_leaves_no_step_ending_on_a_shared_node():
    distinct_destinations = load_script("distinct_destinations")
    model = Path(__file__).resolve().parents[1] / "models" / "compass_k200_m3.zip"
    rows = distinct_destinations.play(str(model), "compass", episodes=1, seed=300_000, distinct=True)
    assert rows.shape == (1, 6)
    assert rows[0, -1] == 0.0  # the share of steps ending with two agents on one node
    assert 0.0 < rows[0, 0] <= 1.0  # Avg Unc


def test_true_target_auction_aims_each_target_at_the_node_nearest_its_true_position():
    headroom = load_script("headroom")
    env = make_env(n_targets=6)
    rng = np.random.default_rng(0)
    observations, _ = env.reset(seed=7)
    policy = headroom.TrueTargetAuction()
    policy.reset(observations)
    for _ in range(env.budget):
        first = observations["agent_0"]
        goals = policy.target_goals(first, first["node_history"][:, -1, :].astype(np.float64))
        # Against the env's own (float64) graph and routes: each goal is a nearest node, up to float16 coordinates.
        gaps = np.linalg.norm(env.graph.positions[:, None] - env.routes.positions(env.time)[None], axis=-1)
        np.testing.assert_allclose(gaps[goals, np.arange(env.n_targets)], gaps.min(0), atol=1e-3)
        assigned = policy.assign(observations)
        assert len(set(assigned.values())) == env.n_agents
        observations, *_ = env.step(masked_actions(rng, observations))


def test_headroom_plays_every_method_on_the_same_episodes(capsys):
    headroom = load_script("headroom")
    metrics = headroom.play(headroom.TRUE_TARGET_AUCTION, None, episodes=2, seed=300_000)
    assert metrics.shape == (2, 5)
    assert np.all((metrics[:, 0] > 0) & (metrics[:, 0] <= 1))  # Avg Unc: a mean std under a unit prior
    headroom.main(["--methods", "auction", "auction", "--episodes", "2"])
    rows = capsys.readouterr().out.splitlines()[2:]
    assert [row.split(" | ")[0] for row in rows] == ["auction", "auction"]
    assert not any("(Δ" in row for row in rows)  # the same method on the same episodes: no difference to print
