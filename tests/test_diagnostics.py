"""The diagnostic scripts of benchmarks/ that docs/results.md quotes: their statistics on cases with known answers."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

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
