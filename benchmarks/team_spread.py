"""How far apart a team's agents stay: the share of steps with agents on one node, and their mean distance.

Plays each method as ``compass eval`` does (learned models sample their moves, torch seeded per episode, the method's
own env keywords) on episodes of the paper's setting (``--seed``, away from the evaluation seeds) and prints, as mean
± SE over episodes:

- the share of steps on which two or more agents stand on the same node (they sense the same disc);
- the mean shortest-path distance between two agents (along the graph's edges, in the unit square's lengths).

    python benchmarks/team_spread.py --models compass=models/compass_k200_m3.zip \\
        no_spatial_attention=models/no_spatial_attention_k200_m3.zip --methods compass no_spatial_attention auction
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
import torch

from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.evaluation import (
    HEURISTIC_METHODS,
    RunSpec,
    is_method_name,
    make_team_policy,
    mean_se,
    parse_models,
)
from compass_sb3.registration import PAPER_SETTING
from compass_sb3.arguments import positive_int


def team_spread(method: str, model_path: str | None, episodes: int, seed: int) -> np.ndarray:
    """(episodes, 2): each episode's share of steps with a shared node and mean distance between two agents."""
    policy = make_team_policy(method, model_path)
    env = persistent_monitoring_v0.parallel_env(**RunSpec(method, **PAPER_SETTING, run=0, seed=seed).env_kwargs())
    per_episode = []
    for episode in range(episodes):
        shared, distances = [], []
        torch.manual_seed(seed + episode)
        observations, _ = env.reset(seed=seed + episode)
        policy.reset(observations, seed=seed + episode)
        while env.agents:
            nodes = [int(observations[agent]["agent_node"][0]) for agent in env.agents]
            shared.append(len(set(nodes)) < len(nodes))
            distances.extend(env.unwrapped.graph.distances[a, b] for a, b in itertools.combinations(nodes, 2))
            observations, *_ = env.step(policy.act(observations))
        per_episode.append((np.mean(shared), np.mean(distances)))
    env.close()
    return np.array(per_episode)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="*", default=[], metavar="METHOD=PATH", help="model files of learned methods")
    parser.add_argument("--methods", nargs="+", required=True, help="methods to play (heuristics need no model)")
    parser.add_argument("--episodes", type=positive_int, default=20, help="episodes per method")
    parser.add_argument("--seed", type=int, default=300_000, help="seed of the first episode")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    models = parse_models(args.models)
    for method in args.methods:
        if not is_method_name(method) or (method not in HEURISTIC_METHODS and method not in models):
            parser.error(f"--methods: {method!r} is neither a heuristic {list(HEURISTIC_METHODS)} nor in --models")
    setting = f"K={PAPER_SETTING['n_nodes']}, M={PAPER_SETTING['n_agents']}"
    print(f"{setting}: {args.episodes} episodes per method from seed {args.seed}")
    print("method | steps with agents on one node | mean distance between two agents")
    for method in args.methods:
        spread = team_spread(method, models.get(method), args.episodes, args.seed)
        print(f"{method} | {mean_se(spread[:, 0])} | {mean_se(spread[:, 1])}")


if __name__ == "__main__":
    main()
