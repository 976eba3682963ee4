"""Does keeping teammates off one node help a trained model? A test-time probe of the clustering.

docs/results.md ("How the teams spread") finds that COMPASS's agents share a node in 11-12% of the steps. This script
plays a learned model on the same episodes (development seeds, the paper's setting) in two ways and prints the
paper's metrics of both and their paired difference, mean ± SE over episodes:

- as sampled: every agent draws its move from its own distribution, as ``compass eval`` does;
- distinct destinations (``compass_sb3.team_moves``): the agents draw in turn, each from its distribution restricted
  to the moves that do not end on a node an earlier agent of the step moves to.

Training is unchanged, so a gain here says how much the clustering costs the model as it is, not what a model
trained to spread out would reach.

    python benchmarks/distinct_destinations.py models/compass_k200_m3.zip --episodes 50
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.envs.persistent_monitoring_v0 import EPISODE_METRICS
from compass_sb3.evaluation import METHOD_ENV_KWARGS, METHOD_SWITCHES, RunSpec, mean_se
from compass_sb3.ppo import CompassPPO
from compass_sb3.registration import PAPER_SETTING
from compass_sb3.team_moves import draw_team_moves
from compass_sb3.arguments import positive_int


def play(model_path: str, method: str, episodes: int, seed: int, distinct: bool) -> np.ndarray:
    """(episodes, metrics + 1): each episode's ``EPISODE_METRICS`` and its share of steps ending on a shared node."""
    model = CompassPPO.load(model_path, device="cpu")
    model.policy.set_training_mode(False)
    env = persistent_monitoring_v0.parallel_env(
        **RunSpec(method, **PAPER_SETTING, run=0, seed=seed).env_kwargs(), track_metrics=True
    )
    rows = []
    for episode in range(episodes):
        torch.manual_seed(seed + episode)
        observations, infos = env.reset(seed=seed + episode)
        shared = []
        while env.agents:
            agents = list(observations)
            stacked = {key: np.stack([observations[a][key] for a in agents]) for key in observations[agents[0]]}
            batch = {key: torch.as_tensor(value) for key, value in stacked.items()}
            with torch.no_grad():
                probabilities = model.policy.get_distribution(batch).distribution.probs
            destinations = stacked["neighbors"]
            moves = draw_team_moves(probabilities, destinations, distinct)
            observations, _, _, _, infos = env.step(dict(zip(agents, moves, strict=True)))
            nodes = [int(destinations[j][move]) for j, move in enumerate(moves)]
            shared.append(len(set(nodes)) < len(nodes))
        metrics = infos["agent_0"]["episode_metrics"]
        rows.append([metrics[name] for name in EPISODE_METRICS] + [np.mean(shared)])
    env.close()
    return np.array(rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", help="a CompassPPO model file")
    # As compass eval: agents that do not communicate cannot know their teammates' destinations.
    communicating = sorted(m for m in METHOD_SWITCHES if METHOD_ENV_KWARGS.get(m, {}).get("communication") != "none")
    parser.add_argument("--method", default="compass", choices=communicating,
                        help="the model's learned method (it sets the env keywords, as in compass eval)")  # fmt: skip
    parser.add_argument("--episodes", type=positive_int, default=20, help="paired episodes")
    parser.add_argument("--seed", type=int, default=300_000, help="seed of the first episode")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    sampled = play(args.model, args.method, args.episodes, args.seed, distinct=False)
    distinct = play(args.model, args.method, args.episodes, args.seed, distinct=True)
    difference = distinct - sampled

    setting = f"K={PAPER_SETTING['n_nodes']}, M={PAPER_SETTING['n_agents']}"
    print(f"{args.model}, {setting}: {args.episodes} paired episodes from seed {args.seed}")
    print("metric | as sampled | distinct destinations | Δ (distinct - sampled)")
    for column, name in enumerate((*EPISODE_METRICS, "steps ending with agents on one node")):
        cells = mean_se(sampled[:, column]), mean_se(distinct[:, column]), mean_se(difference[:, column], signed=True)
        print(f"{name} | " + " | ".join(cells))


if __name__ == "__main__":
    main()
