"""How a team's moves are drawn from its agents' move probabilities at test time.

The paper's agents act on their own: each draws its move from its own distribution, and two of them may move to the
same node (they then sense the same disc). With **distinct destinations** (ours, not in the paper) the agents draw
in turn, agent 0 first, each from its distribution restricted to the moves that do not end on a node an earlier
agent of the step moves to (renormalised); an agent whose moves all end on such nodes keeps its own distribution.
It needs each agent to know its teammates' moves of the step, so it belongs to teams that communicate. Training is
unchanged: PPO's log-probabilities are those of the independent draws.
"""

from __future__ import annotations

import numpy as np
import torch

# Below this total probability on its allowed moves an agent keeps its own distribution (its allowed moves are then
# masked as invalid or nearly so, and renormalising would blow up rounding noise).
MIN_ALLOWED_PROBABILITY = 1e-8


def draw_team_moves(
    probabilities: torch.Tensor, destinations: np.ndarray, distinct: bool, deterministic: bool = False
) -> list[int]:
    """One move per agent, drawn (or the most likely, with ``deterministic``) in agent order.

    :param probabilities: (M, A) each agent's move probabilities
    :param destinations: (M, A) the node each agent's move ends on (the observations' ``neighbors``)
    :param distinct: restrict each agent to the moves whose destination no agent before it has taken
    :param deterministic: take each agent's most likely (allowed) move instead of sampling it
    :return: the M moves, as indices into each agent's neighbours
    """
    taken: set[int] = set()
    moves = []
    for agent, row in enumerate(probabilities):
        if distinct:
            allowed = torch.tensor([int(node) not in taken for node in destinations[agent]], dtype=row.dtype)
            if float((row * allowed).sum()) >= MIN_ALLOWED_PROBABILITY:
                row = row * allowed
        move = int(row.argmax()) if deterministic else int(torch.multinomial(row / row.sum(), 1))
        moves.append(move)
        taken.add(int(destinations[agent][move]))
    return moves
