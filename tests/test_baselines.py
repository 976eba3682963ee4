"""The heuristic baselines: valid moves, the observed graph, the coverage tour and segments, the auction, seeding."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from compass_sb3 import baselines
from compass_sb3.baselines import (
    AUCTION_DISTANCE_SCALE,
    HEURISTICS,
    AuctionPolicy,
    CoveragePolicy,
    ObservedGraph,
    RandomPolicy,
    coverage_tour,
)
from compass_sb3.envs import persistent_monitoring_v0

# (n_nodes, k_neighbors, n_agents, n_targets): one agent, a usual team, more agents than targets, the default k.
SETTINGS = [(30, 6, 1, 2), (40, 6, 3, 2), (30, 6, 5, 2), (60, 10, 2, 2)]
SETTING_IDS = ["K30-M1", "K40-M3", "K30-M5>N2", "K60-k10-M2"]


def make_env(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=10, **kwargs):
    return persistent_monitoring_v0.parallel_env(
        n_nodes=n_nodes, k_neighbors=k_neighbors, n_agents=n_agents, n_targets=n_targets, budget=budget, **kwargs
    )


def closed_length(tour: np.ndarray, distances: np.ndarray) -> float:
    return float(distances[tour, np.roll(tour, -1)].sum())


def newest_features(obs: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    """(mean now, std now, mean ahead, std ahead), each (K, N), from the newest pooled history slot."""
    newest = obs["node_history"][:, -1, :].astype(np.float64)
    n = (newest.shape[1] - 1) // 4
    return tuple(newest[:, i * n : (i + 1) * n] for i in range(4))


# ------------------------------------------------------------------------------------------- valid moves
@pytest.mark.parametrize("method", sorted(HEURISTICS))
@pytest.mark.parametrize("n_nodes, k_neighbors, n_agents, n_targets", SETTINGS, ids=SETTING_IDS)
def test_baselines_make_only_valid_moves_over_whole_episodes(method, n_nodes, k_neighbors, n_agents, n_targets):
    env = make_env(n_nodes, k_neighbors, n_agents, n_targets, budget=12)
    for seed in (0, 1):
        policy = HEURISTICS[method]()
        observations, _ = env.reset(seed=seed)
        policy.reset(observations, seed=seed)
        steps = 0
        while env.agents:
            actions = policy.act(observations)
            assert set(actions) == set(env.agents)
            for agent, action in actions.items():
                assert isinstance(action, int)
                mask = observations[agent]["action_mask"]
                assert 0 <= action < len(mask) and mask[action] == 1, (method, agent, action, mask)
            before = env.agent_nodes.copy()
            observations, *_ = env.step(actions)
            for m, agent in enumerate(env.possible_agents):
                assert env.agent_nodes[m] == env.graph.neighbors[before[m], actions[agent]]
            steps += 1
        assert steps == 12


# ---------------------------------------------------------------------------------------- observed graph
@pytest.mark.parametrize("n_nodes, k_neighbors, seed", [(30, 6, 0), (45, 6, 1), (60, 10, 2)])
def test_observed_graph_rebuilds_the_env_graph(n_nodes, k_neighbors, seed):
    env = make_env(n_nodes, k_neighbors)
    observations, _ = env.reset(seed=seed)
    graph = ObservedGraph.from_observation(observations["agent_1"])
    np.testing.assert_array_equal(graph.neighbor_mask, env.graph.neighbor_mask)
    np.testing.assert_array_equal(graph.neighbors, env.graph.neighbors)
    np.testing.assert_allclose(graph.positions, env.graph.positions, atol=1e-3)  # float16 coordinates
    np.testing.assert_allclose(graph.distances, env.graph.distances, atol=1e-2)
    assert np.isfinite(graph.distances).all() and (np.diag(graph.distances) == 0).all()


@pytest.mark.parametrize("n_nodes, k_neighbors, seed", [(30, 6, 3), (50, 8, 4)])
def test_next_hop_moves_one_edge_along_a_shortest_path(n_nodes, k_neighbors, seed):
    env = make_env(n_nodes, k_neighbors)
    observations, _ = env.reset(seed=seed)
    graph = ObservedGraph.from_observation(observations["agent_0"])
    d = graph.distances
    for node in range(n_nodes):
        for goal in range(n_nodes):
            action = graph.next_hop(node, goal)
            assert graph.neighbor_mask[node, action]
            hop = graph.neighbors[node, action]
            if goal == node:
                continue
            edge = np.linalg.norm(graph.positions[hop] - graph.positions[node])
            assert d[hop, goal] < d[node, goal]
            assert edge + d[hop, goal] == pytest.approx(d[node, goal], abs=1e-9)
    # Following next_hop reaches the goal, in at most as many hops as the path's length over the shortest edge.
    shortest_edge = np.linalg.norm(graph.positions[graph.neighbors] - graph.positions[:, None], axis=-1)
    shortest_edge = shortest_edge[graph.neighbor_mask].min()
    node, goal, hops = 0, int(np.argmax(d[0])), 0
    while node != goal:
        node = int(graph.neighbors[node, graph.next_hop(node, goal)])
        hops += 1
        assert hops <= d[0, goal] / shortest_edge + 1


# --------------------------------------------------------------------------------------------- coverage
@pytest.mark.parametrize("n_nodes, seed", [(30, 0), (45, 1), (60, 2)])
def test_coverage_tour_visits_every_node_once_and_two_opt_never_lengthens_it(n_nodes, seed, monkeypatch):
    env = make_env(n_nodes, 6)
    observations, _ = env.reset(seed=seed)
    d = ObservedGraph.from_observation(observations["agent_0"]).distances
    tour = coverage_tour(d)
    assert sorted(tour.tolist()) == list(range(n_nodes))
    monkeypatch.setattr(baselines, "TWO_OPT_PASSES", 0)
    nearest_neighbour = coverage_tour(d)
    assert sorted(nearest_neighbour.tolist()) == list(range(n_nodes))
    # Without 2-opt the tour is the greedy nearest-neighbour tour from node 0.
    assert nearest_neighbour[0] == 0
    for i in range(1, n_nodes):
        unvisited = np.setdiff1d(np.arange(n_nodes), nearest_neighbour[:i])
        assert d[nearest_neighbour[i - 1], nearest_neighbour[i]] == d[nearest_neighbour[i - 1], unvisited].min()
    assert closed_length(tour, d) <= closed_length(nearest_neighbour, d) + 1e-9


def test_two_opt_shortens_some_nearest_neighbour_tours(monkeypatch):
    rng = np.random.default_rng(0)
    gains = []
    for _ in range(5):
        points = rng.random((40, 2))
        d = np.linalg.norm(points[:, None] - points[None], axis=-1)
        improved = coverage_tour(d)
        with monkeypatch.context() as patch:
            patch.setattr(baselines, "TWO_OPT_PASSES", 0)
            plain = coverage_tour(d)
        assert sorted(improved.tolist()) == list(range(40))
        gains.append(closed_length(plain, d) - closed_length(improved, d))
    assert min(gains) >= -1e-9 and max(gains) > 1e-3


@pytest.mark.parametrize("n_agents", [1, 2, 3, 5])
def test_coverage_segments_partition_the_tour_one_per_agent(n_agents):
    env = make_env(40, 6, n_agents)
    observations, _ = env.reset(seed=n_agents)
    policy = CoveragePolicy()
    policy.reset(observations)
    tour = coverage_tour(policy.graph.distances)
    pieces = [tuple(piece) for piece in np.array_split(tour, n_agents)]
    segments = [tuple(policy.segments[agent].tolist()) for agent in env.agents]
    assert sorted(segments) == sorted(pieces)  # contiguous pieces of the tour, each agent its own
    assert len(set(segments)) == n_agents
    nodes = np.concatenate([policy.segments[agent] for agent in env.agents])
    assert sorted(nodes.tolist()) == list(range(40))  # every node in exactly one segment


@pytest.mark.parametrize("n_nodes, n_agents, seed", [(30, 2, 0), (40, 3, 1), (30, 1, 2)])
def test_coverage_agents_sweep_every_node_of_their_segment(n_nodes, n_agents, seed):
    probe = make_env(n_nodes, 6, n_agents)
    observations, _ = probe.reset(seed=seed)
    policy = CoveragePolicy()
    policy.reset(observations)
    graph = policy.graph
    d = graph.distances
    edges = np.linalg.norm(graph.positions[graph.neighbors] - graph.positions[:, None], axis=-1)
    shortest_edge = edges[graph.neighbor_mask].min()
    # Every step shortens the path to the current waypoint by at least one edge; the sweep runs from the start to
    # the nearest segment node, on to the segment's end, then back to its beginning.
    bounds = {}
    for m, agent in enumerate(probe.agents):
        segment = policy.segments[agent]
        start = int(probe.agent_nodes[m])
        first = int(np.argmin(d[start, segment]))
        legs = [d[start, segment[first]]]
        legs += [d[segment[i], segment[i + 1]] for i in range(first, len(segment) - 1)]
        legs += [d[segment[i], segment[i - 1]] for i in range(len(segment) - 1, 0, -1)]
        bounds[agent] = int(sum(np.floor(leg / shortest_edge + 1e-9) for leg in legs))
    budget = max(bounds.values()) + 1

    env = make_env(n_nodes, 6, n_agents, budget=budget)
    observations, _ = env.reset(seed=seed)
    policy.reset(observations)
    while env.agents:
        observations, *_ = env.step(policy.act(observations))
    for m, agent in enumerate(env.possible_agents):
        trajectory = env.trajectories[m]
        first_visit = {node: trajectory.index(node) for node in policy.segments[agent].tolist() if node in trajectory}
        assert set(first_visit) == set(policy.segments[agent].tolist()), agent
        assert max(first_visit.values()) <= bounds[agent], (agent, max(first_visit.values()), bounds[agent])


def test_coverage_ignores_the_belief():
    envs = [make_env(40, 6, 3, budget=15, time_length_scale=scale) for scale in (0.4, 0.1)]
    first = [env.reset(seed=7)[0] for env in envs]
    # The seed fixes the graph, the targets and the starts; the GP length scale only changes the belief features.
    np.testing.assert_array_equal(envs[0].graph.positions, envs[1].graph.positions)
    np.testing.assert_array_equal(envs[0].agent_nodes, envs[1].agent_nodes)
    np.testing.assert_array_equal(first[0]["agent_0"]["state"], first[1]["agent_0"]["state"])
    policies = [CoveragePolicy(), CoveragePolicy()]
    for policy, observations in zip(policies, first, strict=True):
        policy.reset(observations)
    observations = first
    beliefs_differ = False
    while envs[0].agents:
        beliefs_differ |= not np.array_equal(
            observations[0]["agent_0"]["node_history"], observations[1]["agent_0"]["node_history"]
        )
        actions = [policy.act(obs) for policy, obs in zip(policies, observations, strict=True)]
        assert actions[0] == actions[1]
        observations = [env.step(a)[0] for env, a in zip(envs, actions, strict=True)]
    assert beliefs_differ
    assert envs[0].trajectories == envs[1].trajectories


# ---------------------------------------------------------------------------------------------- auction
@pytest.mark.parametrize("n_nodes, k_neighbors, n_agents, n_targets", SETTINGS, ids=SETTING_IDS)
def test_auction_goals_are_distinct_and_agents_step_toward_them(n_nodes, k_neighbors, n_agents, n_targets):
    env = make_env(n_nodes, k_neighbors, n_agents, n_targets, budget=15)
    observations, _ = env.reset(seed=11)
    policy = AuctionPolicy()
    policy.reset(observations)
    d = policy.graph.distances
    while env.agents:
        actions = policy.act(observations)
        goals = policy.goals
        assert set(goals) == set(env.agents)
        assert len(set(goals.values())) == n_agents  # distinct goals, also with more agents than targets
        assert all(0 <= goal < n_nodes for goal in goals.values())
        # Every target's goal (its belief peak one horizon ahead) is taken when there are agents enough.
        _, std_now, mean_ahead, std_ahead = newest_features(observations["agent_0"])
        target_goals = set(np.argmax(mean_ahead + std_ahead, axis=0).tolist())
        if n_agents >= n_targets:
            assert target_goals <= set(goals.values())
        for agent, obs in observations.items():
            node = int(obs["agent_node"][0])
            hop = int(obs["neighbors"][actions[agent]])
            goal = goals[agent]
            if goal != node:  # one hop along a shortest path to the goal
                edge = np.linalg.norm(policy.graph.positions[hop] - policy.graph.positions[node])
                assert d[hop, goal] < d[node, goal]
                assert edge + d[hop, goal] == pytest.approx(d[node, goal], abs=1e-9)
            else:  # at the goal: the most uncertain neighbour
                valid = np.flatnonzero(obs["action_mask"])
                uncertainty = std_now[obs["neighbors"][valid]].sum(1)
                assert uncertainty[list(valid).index(actions[agent])] == uncertainty.max()
        observations, *_ = env.step(actions)


def test_auction_sends_the_nearest_agent_to_a_detected_target():
    # One target: every agent bids the same uncertainty, discounted by its distance, so the nearest agent wins.
    env = make_env(40, 6, n_agents=3, n_targets=1, budget=30)
    policy = AuctionPolicy()
    detected_steps = 0
    for seed in range(4):
        observations, _ = env.reset(seed=seed)
        policy.reset(observations)
        d = policy.graph.distances
        while env.agents:
            actions = policy.act(observations)
            _, _, mean_ahead, std_ahead = newest_features(observations["agent_0"])
            goal = int(np.argmax(mean_ahead[:, 0] + std_ahead[:, 0]))
            nodes = {agent: int(obs["agent_node"][0]) for agent, obs in observations.items()}
            ranked = sorted(observations, key=lambda agent: d[nodes[agent], goal])
            if d[nodes[ranked[1]], goal] - d[nodes[ranked[0]], goal] > 1e-9:
                assert policy.goals[ranked[0]] == goal
                detected_steps += mean_ahead.max() > 0.5
            observations, *_ = env.step(actions)
    assert detected_steps > 0  # the rule was checked while the target was detected, not only on the prior


def test_auction_gives_the_highest_bid_its_target():
    env = make_env(40, 6, n_agents=2, n_targets=2, budget=30)
    checked = 0
    for seed in range(3):
        observations, _ = env.reset(seed=seed)
        policy = AuctionPolicy()
        policy.reset(observations)
        d = policy.graph.distances
        while env.agents:
            actions = policy.act(observations)
            _, std_now, mean_ahead, std_ahead = newest_features(observations["agent_0"])
            goal_of_target = np.argmax(mean_ahead + std_ahead, axis=0)
            value = std_now[goal_of_target, np.arange(2)]
            agents = list(observations)
            nodes = [int(observations[a]["agent_node"][0]) for a in agents]
            bids = value[None, :] * np.exp(-d[nodes][:, goal_of_target] / AUCTION_DISTANCE_SCALE)
            order = np.sort(bids.ravel())
            if goal_of_target[0] != goal_of_target[1] and order[-1] - order[-2] > 1e-9:
                m, j = np.unravel_index(np.argmax(bids), bids.shape)
                assert policy.goals[agents[m]] == goal_of_target[j]
                checked += 1
            observations, *_ = env.step(actions)
    assert checked >= 10  # steps where the targets are believed at two nodes (after detections)


# ----------------------------------------------------------------------------------------------- random
def random_actions(seed_at_init, seed_at_reset, env_seed=5):
    env = make_env(30, 6, 3, budget=15)
    observations, _ = env.reset(seed=env_seed)
    policy = RandomPolicy(seed_at_init)
    policy.reset(observations, seed=seed_at_reset)
    actions = []
    while env.agents:
        actions.append(policy.act(observations))
        observations, *_ = env.step(actions[-1])
    return actions


def test_random_is_reproducible_with_a_seed_and_differs_with_another():
    assert random_actions(3, None) == random_actions(3, None)
    assert random_actions(None, 4) == random_actions(None, 4) == random_actions(99, 4)  # reset's seed wins
    assert random_actions(3, None) != random_actions(4, None)
    assert random_actions(None, 4) != random_actions(None, 5)


def test_random_draws_every_valid_move_uniformly():
    env = make_env(30, 6, 1)
    observations, _ = env.reset(seed=0)
    policy = RandomPolicy(0)
    valid = np.flatnonzero(observations["agent_0"]["action_mask"])
    draws = np.array([policy.act(observations)["agent_0"] for _ in range(3000)])
    counts = np.array([(draws == a).sum() for a in valid])
    assert counts.sum() == len(draws)  # nothing outside the mask
    assert scipy.stats.chisquare(counts).pvalue > 1e-3  # uniform over the valid moves


def test_random_baseline_does_not_reuse_the_env_numbers():
    seed = 123
    policy = RandomPolicy()
    env = make_env()
    observations, _ = env.reset(seed=seed)
    policy.reset(observations, seed=seed)
    assert policy.rng.random() != np.random.default_rng(seed).random()


def test_bad_calls_get_one_line_naming_what_to_do():
    observations, _ = make_env().reset(seed=0)
    other, _ = make_env(n_nodes=40).reset(seed=0)
    for seed in (-1, 1.5, "x", True):
        with pytest.raises(ValueError, match=r"^seed must be None or an integer in \[0, 2147483646\]"):
            RandomPolicy(seed)
    for policy in (CoveragePolicy(), AuctionPolicy()):
        name = type(policy).__name__
        with pytest.raises(RuntimeError, match=rf"^{name}.act\(\) before reset\(\)"):
            policy.act(observations)
        with pytest.raises(ValueError, match="^observations holds no agent"):
            policy.reset({})
        policy.reset(observations)
        with pytest.raises(ValueError, match=rf"^{name}.act: the observations' graph \(40 nodes\) is not the one"):
            policy.act(other)
        same_size, _ = make_env().reset(seed=1)  # another graph of as many nodes
        with pytest.raises(ValueError, match=rf"^{name}.act: the observations' graph \(30 nodes\) is not the one"):
            policy.act(same_size)
        assert set(policy.act(observations)) == set(observations)  # still playing its own episode
    from compass_sb3.evaluation import make_team_policy

    for method in ("bogus", "random:x"):
        with pytest.raises(ValueError, match=rf"^method must be a heuristic .* or a learned method, got '{method}'"):
            make_team_policy(method, None)
