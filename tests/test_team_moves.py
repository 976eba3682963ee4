"""Drawing a team's moves: independent draws, and distinct destinations (compass_sb3.team_moves)."""

import numpy as np
import pytest
import torch

from compass_sb3.team_moves import draw_team_moves

# Agent 0 surely moves to node 7; agent 1 would go there half the time, else to node 8 or 9 (3 : 2).
PROBABILITIES = torch.tensor([[1.0, 0.0, 0.0], [0.5, 0.3, 0.2]])
DESTINATIONS = np.array([[7, 8, 9], [7, 8, 9]])
DRAWS = 2000


def draw_many(distinct: bool) -> np.ndarray:
    torch.manual_seed(0)
    return np.array([draw_team_moves(PROBABILITIES, DESTINATIONS, distinct) for _ in range(DRAWS)])


def test_independent_draws_follow_each_agents_own_distribution():
    draws = draw_many(distinct=False)
    assert np.all(draws[:, 0] == 0)
    assert [np.mean(draws[:, 1] == move) for move in range(3)] == pytest.approx([0.5, 0.3, 0.2], abs=0.04)


def test_distinct_destinations_avoid_earlier_agents_nodes_and_renormalise():
    draws = draw_many(distinct=True)
    assert np.all(draws[:, 0] == 0)
    assert [np.mean(draws[:, 1] == move) for move in range(3)] == pytest.approx([0.0, 0.6, 0.4], abs=0.04)


def test_deterministic_takes_the_most_likely_allowed_move():
    assert draw_team_moves(PROBABILITIES, DESTINATIONS, distinct=False, deterministic=True) == [0, 0]
    assert draw_team_moves(PROBABILITIES, DESTINATIONS, distinct=True, deterministic=True) == [0, 1]


def test_an_agent_whose_moves_all_end_on_taken_nodes_keeps_its_own_distribution():
    probabilities = torch.tensor([[1.0, 0.0], [0.3, 0.7]])
    destinations = np.array([[7, 7], [7, 7]])  # agent 1 can only end on node 7, where agent 0 goes
    torch.manual_seed(0)
    draws = np.array([draw_team_moves(probabilities, destinations, distinct=True) for _ in range(DRAWS)])
    assert np.all(draws[:, 0] == 0)
    assert [np.mean(draws[:, 1] == move) for move in range(2)] == pytest.approx([0.3, 0.7], abs=0.04)
