"""The diagnostic scripts of benchmarks/ that docs/results.md quotes: their statistics on cases with known answers."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_env, masked_actions

from compass_sb3.evaluation import RESULT_COLUMNS, append_row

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


def test_critic_fit_returns_stop_at_each_episode_and_leave_cut_episodes_out():
    critic_fit = load_script("critic_fit")
    rewards = np.array([[1.0], [2.0], [3.0], [4.0], [5.0]])
    starts = np.array([[1], [0], [1], [0], [0]])
    returns = critic_fit.monte_carlo_returns(rewards, starts, gamma=0.5)
    np.testing.assert_allclose(returns[:2, 0], [1 + 0.5 * 2, 2])  # the first episode ends before step 2
    assert np.isnan(returns[2:, 0]).all()  # the second runs past the rollouts' end


def test_critic_fit_takes_out_each_level_mean_of_the_fitted_entries():
    critic_fit = load_script("critic_fit")
    values = np.array([1.0, 3.0, 10.0, 20.0, 5.0])
    levels = np.array([0, 0, 1, 1, 0])
    fitted = np.array([True, True, True, False, False])
    np.testing.assert_allclose(critic_fit.within_level(values, levels, fitted), [-1, 1, 0, 10, 3])


def test_critic_fit_reads_target_to_agent_distances_from_the_state_layout():
    critic_fit = load_script("critic_fit")
    env = make_env(n_agents=2, n_targets=3)
    env.reset(seed=5)
    state = env.state()[None]
    targets = env.routes.positions(env.time)
    agents = env.graph.positions[env.agent_nodes]
    expected = np.sort(np.linalg.norm(targets[:, None] - agents[None], axis=-1).min(1))
    np.testing.assert_allclose(critic_fit.nearest_agent_distances(state, 3, 2)[0], expected, rtol=1e-5)


def write_runs(folder: Path, deltas: dict[str, list[float]], first_seed: int = 100_000) -> None:
    """A runs.csv with COMPASS at 0.5 on every metric and each other method at 0.5 + its Δ of each run."""
    folder.mkdir()
    for method, per_run in {"compass": [0.0] * len(next(iter(deltas.values()))), **deltas}.items():
        for run, delta in enumerate(per_run):
            row = dict.fromkeys(("avg_unc", "jsd", "rmse", "min_visits", "avg_visits"), 0.5 + delta)
            row.update(method=method, n_nodes=200, n_agents=3, n_targets=8, budget=2, run=run, seed=first_seed + run,
                       team_return=1.0, inference_ms=1.0, unc_over_time="1 0.9 0.8")  # fmt: skip
            append_row(folder / "runs.csv", row, RESULT_COLUMNS)


def test_pooled_delta_averages_the_folders_run_by_run(tmp_path, capsys):
    pooled_delta = load_script("pooled_delta")
    write_runs(tmp_path / "a", {"no_presence": [0.1, 0.2, 0.3]})
    write_runs(tmp_path / "b", {"no_presence:seed11": [0.3, 0.0, 0.3]})
    pooled_delta.main([str(tmp_path / "a"), str(tmp_path / "b"), "--methods", "no_presence", "no_presence:seed11"])
    avg_unc = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| Avg Unc"))
    pooled = np.array([0.2, 0.1, 0.3])  # the two folders' Δ averaged per run
    se = pooled.std(ddof=1) / np.sqrt(3)
    assert avg_unc.split(" | ")[1:] == ["+0.200 ± 0.058", "+0.200 ± 0.100", f"+0.200 ± {se:.3f} |"]


def test_pooled_delta_refuses_name_counts_missing_methods_and_folders_of_other_episodes(tmp_path):
    pooled_delta = load_script("pooled_delta")
    write_runs(tmp_path / "a", {"no_presence": [0.1, 0.2]})
    with pytest.raises(SystemExit, match="--methods: give one name, or one per folder"):
        pooled_delta.main([str(tmp_path / "a"), str(tmp_path / "a"), "--methods", "a", "b", "c"])
    with pytest.raises(SystemExit, match="no runs of 'no_spatial_attention'"):
        pooled_delta.main([str(tmp_path / "a"), "--methods", "no_spatial_attention"])
    write_runs(tmp_path / "b", {"no_presence": [0.1, 0.2]}, first_seed=300_000)
    with pytest.raises(SystemExit, match="share no episode seed"):
        pooled_delta.main([str(tmp_path / "a"), str(tmp_path / "b"), "--methods", "no_presence"])
