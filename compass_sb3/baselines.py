"""The paper's heuristic baselines (Section V-A), acting through the PettingZoo API from observations alone.

Each baseline is a :class:`~compass_sb3.episode.TeamPolicy`: ``reset(observations)`` at the start of an episode, then
``act(observations) -> actions`` every step, like a trained model's ``act``. They read the graph (node coordinates
and the neighbour table) and the shared GP belief from the observation, as a learned policy does; none looks at
the env's hidden state.

- :class:`RandomPolicy`: a uniform valid neighbour each step.
- :class:`CoveragePolicy` (lawnmower): one global tour over the nodes (nearest-neighbour construction improved by
  2-opt on shortest-path distances), cut into M contiguous segments; each agent is sent to its own segment and
  sweeps it back and forth, blind to beliefs and targets.
- :class:`AuctionPolicy`: every step each target is offered as a goal (the node where its belief is highest,
  mean plus std one horizon ahead); an agent's bid is the target's uncertainty discounted by the agent's path
  distance to the goal; a greedy auction gives each agent a distinct goal (agents left over take the most
  uncertain free nodes); every agent moves one hop along its shortest path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from compass_sb3.episode import Observations, TeamPolicy
from compass_sb3.policies.layout import targets_from_node_features
from compass_sb3.validation import MAX_SEED, is_seed, require

# Bids decay with path distance on this scale (about two edges at K = 200): a near, fairly uncertain target beats
# a far, very uncertain one.
AUCTION_DISTANCE_SCALE = 0.25
MIN_EDGE_LENGTH = 1e-9
# Tells the random baseline's generator apart from the env's when both get the same seed.
RANDOM_POLICY_STREAM = 1
# 2-opt passes over the coverage tour (each pass is O(K^2) vectorised; the tour barely improves after a few).
TWO_OPT_PASSES = 8


@dataclass(frozen=True)
class ObservedGraph:
    """The graph as an agent observes it: coordinates, neighbour table and shortest paths computed from them."""

    positions: np.ndarray
    neighbors: np.ndarray
    neighbor_mask: np.ndarray
    distances: np.ndarray

    @classmethod
    def from_observation(cls, obs: dict[str, np.ndarray]) -> ObservedGraph:
        """The graph of one agent's observation (``node_graph`` coordinates, ``graph_neighbors``)."""
        positions = obs["node_graph"][:, :2].astype(np.float64)
        neighbors = obs["graph_neighbors"].astype(np.int64)
        own = np.arange(len(positions))[:, None]
        mask = neighbors != own  # padding repeats the node itself (no self-loops in the graph)
        rows = np.repeat(np.arange(len(positions)), mask.sum(1))
        cols = neighbors[mask]
        # Coordinates arrive in float16; two nodes that round to one point still get an edge of positive length.
        lengths = np.maximum(np.linalg.norm(positions[rows] - positions[cols], axis=1), MIN_EDGE_LENGTH)
        weights = csr_matrix((lengths, (rows, cols)), shape=(len(positions), len(positions)))
        return cls(positions, neighbors, mask, shortest_path(weights, method="D", directed=False))

    def next_hop(self, node: int, goal: int) -> int:
        """Action index of the first move on a shortest path from ``node`` to ``goal`` (any move if at the goal)."""
        candidates = np.flatnonzero(self.neighbor_mask[node])
        hops = self.neighbors[node, candidates]
        edge = np.linalg.norm(self.positions[hops] - self.positions[node], axis=1)
        return int(candidates[np.argmin(edge + self.distances[hops, goal])])


def episode_graph(observations: Observations) -> ObservedGraph:
    """The graph of an episode's first observations (``reset``); ``ValueError`` if they hold no agent.

    :param observations: the env's observations, one entry per agent
    """
    if not observations:
        raise ValueError("observations holds no agent (give the env's reset() or step() observations)")
    return ObservedGraph.from_observation(next(iter(observations.values())))


def check_graph(policy: TeamPolicy, observations: Observations) -> None:
    """Refuse, in one line, ``act`` before ``reset`` or on observations of another graph than ``reset`` read.

    :param policy: a baseline that read its graph at ``reset`` (its ``graph``)
    :param observations: the observations ``act`` was given
    """
    graph: ObservedGraph | None = getattr(policy, "graph", None)
    name = type(policy).__name__
    if graph is None:
        raise RuntimeError(f"{name}.act() before reset(); call reset(observations) at each episode's start")
    if not observations:
        raise ValueError(f"{name}.act: observations holds no agent (give the env's step() observations)")
    positions = next(iter(observations.values()))["node_graph"][:, :2].astype(np.float64)
    if not np.array_equal(positions, graph.positions):
        raise ValueError(
            f"{name}.act: the observations' graph ({len(positions)} nodes) is not the one reset() "
            f"read ({len(graph.positions)} nodes); call reset(observations) at each episode's start"
        )


class RandomPolicy(TeamPolicy):
    """A uniform valid neighbour for every agent, every step.

    Its generator is a stream of ``seed`` of its own (``SeedSequence([seed, RANDOM_POLICY_STREAM])``), so that an
    episode seeded with the same number as the env does not reuse the numbers that drew the graph.
    """

    def __init__(self, seed: int | None = None) -> None:
        self.seed = seed
        self.rng = self._generator(seed)

    @staticmethod
    def _generator(seed: int | None) -> np.random.Generator:
        require("seed", seed, seed is None or is_seed(seed),
                f"None or an integer in [0, {MAX_SEED}]")  # fmt: skip
        return np.random.default_rng(None if seed is None else [seed, RANDOM_POLICY_STREAM])

    def reset(self, observations: Observations, seed: int | None = None) -> None:
        """Restart the random stream from ``seed`` (None: keep the current one)."""
        if seed is not None:
            self.rng = self._generator(seed)

    def act(self, observations: Observations) -> dict[str, int]:
        """A uniform draw among each agent's valid moves."""
        return {agent: int(self.rng.choice(np.flatnonzero(obs["action_mask"]))) for agent, obs in observations.items()}


def coverage_tour(distances: np.ndarray) -> np.ndarray:
    """A closed tour through every node: nearest-neighbour construction, then 2-opt on ``distances``."""
    n = len(distances)
    tour = [0]
    unvisited = np.ones(n, dtype=bool)
    unvisited[0] = False
    for _ in range(n - 1):
        here = tour[-1]
        candidates = np.flatnonzero(unvisited)
        nxt = int(candidates[np.argmin(distances[here, candidates])])
        tour.append(nxt)
        unvisited[nxt] = False
    order = np.array(tour)
    for _ in range(TWO_OPT_PASSES):
        improved = False
        for i in range(1, n - 1):
            a, b = order[i - 1], order[i]
            c, d = order[i:], np.roll(order, -1)[i:]
            gain = distances[a, b] + distances[c, d] - distances[a, c] - distances[b, d]
            j = int(np.argmax(gain))
            if gain[j] > 1e-9:
                order[i : i + j + 1] = order[i : i + j + 1][::-1]
                improved = True
        if not improved:
            break
    return order


class CoveragePolicy(TeamPolicy):
    """Lawnmower coverage: agent m sweeps segment m of one global tour back and forth (blind to the belief)."""

    def reset(self, observations: Observations, seed: int | None = None) -> None:
        """Build the tour of the episode's graph and give each agent the segment it reaches fastest."""
        self.graph = episode_graph(observations)
        agents = list(observations)
        tour = coverage_tour(self.graph.distances)
        segments = np.array_split(tour, len(agents))
        starts = np.array([int(obs["agent_node"][0]) for obs in observations.values()])
        # Send each agent to the segment it reaches fastest (one segment each).
        cost = np.array([[self.graph.distances[s, segment].min() for segment in segments] for s in starts])
        rows, cols = linear_sum_assignment(cost)
        self.segments = {agents[r]: segments[c] for r, c in zip(rows, cols, strict=True)}
        self.position = {}
        self.direction = {}
        for agent, start in zip(agents, starts, strict=True):
            segment = self.segments[agent]
            self.position[agent] = int(np.argmin(self.graph.distances[start, segment]))
            self.direction[agent] = 1

    def _advance(self, agent: str) -> None:
        """Move the agent's waypoint one step along its segment, turning round at either end."""
        last = len(self.segments[agent]) - 1
        if last == 0:
            return
        nxt = self.position[agent] + self.direction[agent]
        if not 0 <= nxt <= last:
            self.direction[agent] *= -1
            nxt = self.position[agent] + self.direction[agent]
        self.position[agent] = nxt

    def waypoint(self, agent: str) -> int:
        """The node the agent is heading to."""
        return int(self.segments[agent][self.position[agent]])

    def act(self, observations: Observations) -> dict[str, int]:
        """One hop of each agent towards its next waypoint on its segment."""
        check_graph(self, observations)
        actions = {}
        for agent, obs in observations.items():
            node = int(obs["agent_node"][0])
            while self.waypoint(agent) == node:
                self._advance(agent)
                if len(self.segments[agent]) == 1:
                    break
            actions[agent] = self.graph.next_hop(node, self.waypoint(agent))
        return actions


class AuctionPolicy(TeamPolicy):
    """Greedy auction of targets (by belief and uncertainty) to agents (by path distance); one hop per step."""

    def reset(self, observations: Observations, seed: int | None = None) -> None:
        """Read the episode's graph; no goals yet."""
        self.graph = episode_graph(observations)
        self.goals: dict[str, int] = {}

    def target_goals(self, newest: np.ndarray) -> np.ndarray:
        """(N,) each target's goal node: where its belief is highest one horizon ahead (mean plus std).

        :param newest: (K, 4N + 1) the newest slot of an agent's ``node_history``, as float64
        """
        n_targets = targets_from_node_features(newest.shape[1])
        mean_ahead = newest[:, 2 * n_targets : 3 * n_targets]
        std_ahead = newest[:, 3 * n_targets : 4 * n_targets]
        return np.argmax(mean_ahead + std_ahead, axis=0)

    def assign(self, observations: Observations) -> dict[str, int]:
        """Distinct goal nodes of the agents for this step."""
        first = next(iter(observations.values()))
        newest = first["node_history"][:, -1, :].astype(np.float64)  # (K, 4N + 1)
        n_targets = targets_from_node_features(newest.shape[1])
        std_now = newest[:, n_targets : 2 * n_targets]
        goal_of_target = self.target_goals(newest)
        value_of_target = std_now[goal_of_target, np.arange(n_targets)]
        agents = list(observations)
        nodes = np.array([int(observations[a]["agent_node"][0]) for a in agents])
        bids = value_of_target[None, :] * np.exp(
            -self.graph.distances[nodes][:, goal_of_target] / AUCTION_DISTANCE_SCALE
        )
        goals: dict[str, int] = {}
        taken_targets: set[int] = set()
        taken_nodes: set[int] = set()
        while len(goals) < len(agents) and len(taken_targets) < n_targets:
            m, j = np.unravel_index(np.argmax(bids), bids.shape)
            goal = int(goal_of_target[j])
            if goal in taken_nodes:  # two targets believed at one node: one agent is enough
                bids[:, j] = -np.inf
                taken_targets.add(int(j))
                continue
            goals[agents[m]] = goal
            taken_targets.add(int(j))
            taken_nodes.add(goal)
            bids[m, :] = -np.inf
            bids[:, j] = -np.inf
        # Agents left over take the most uncertain free nodes (summed std), nearest first.
        uncertainty = std_now.sum(1)
        for i, agent in enumerate(agents):
            if agent in goals:
                continue
            score = uncertainty * np.exp(-self.graph.distances[nodes[i]] / AUCTION_DISTANCE_SCALE)
            score[list(taken_nodes)] = -np.inf
            goal = int(np.argmax(score))
            goals[agent] = goal
            taken_nodes.add(goal)
        return goals

    def act(self, observations: Observations) -> dict[str, int]:
        """Auction the goals again, then one hop of each agent towards its goal."""
        check_graph(self, observations)
        self.goals = self.assign(observations)
        actions = {}
        for agent, obs in observations.items():
            node = int(obs["agent_node"][0])
            goal = self.goals[agent]
            if goal == node:  # at the goal: step to the most uncertain neighbour
                candidates = np.flatnonzero(obs["action_mask"])
                hops = obs["neighbors"][candidates]
                std_now = obs["node_history"][hops, -1, :].astype(np.float64)
                n_targets = targets_from_node_features(std_now.shape[1])
                actions[agent] = int(candidates[np.argmax(std_now[:, n_targets : 2 * n_targets].sum(1))])
            else:
                actions[agent] = self.graph.next_hop(node, goal)
        return actions


HEURISTICS: dict[str, type[TeamPolicy]] = {
    "auction": AuctionPolicy,
    "coverage": CoveragePolicy,
    "random": RandomPolicy,
}
