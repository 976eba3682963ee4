"""How far a team that knows where the targets are gets: the auction with true target positions against the rest.

A reference, not a baseline: ``TrueTargetAuction`` is the Auction heuristic with one change, each target's goal is
the node nearest to its true position now (read from ``state``, which only a centralized critic sees; Auction's goal
is where the belief of the target is highest). Bids, the assignment and the moves are Auction's. Every method plays
the same episodes (``--seed``, away from the evaluation seeds) as ``compass eval`` plays them, and the script prints
the paper's metrics as mean ± SE over episodes and the paired difference from the first method.

    python benchmarks/headroom.py --models compass=models/compass_k200_m3.zip --methods true_target_auction \\
        compass auction
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from compass_sb3.baselines import AuctionPolicy
from compass_sb3.envs.persistent_monitoring_v0 import EPISODE_METRICS
from compass_sb3.evaluation import (
    HEURISTIC_METHODS,
    RunSpec,
    evaluate_run,
    is_method_name,
    mean_se,
    parse_models,
)
from compass_sb3.policies.layout import targets_from_node_features
from compass_sb3.registration import PAPER_SETTING
from compass_sb3.arguments import positive_int

TRUE_TARGET_AUCTION = "true_target_auction"


class TrueTargetAuction(AuctionPolicy):
    """Auction whose goal for each target is the node nearest to the target's true position (privileged)."""

    def target_goals(self, obs: dict[str, np.ndarray], newest: np.ndarray) -> np.ndarray:
        """(N,) the node nearest to each target's true position, the first 2N entries of ``state``."""
        n_targets = targets_from_node_features(newest.shape[1])
        target_xy = obs["state"][: 2 * n_targets].reshape(n_targets, 2).astype(np.float64)
        gaps = np.linalg.norm(self.graph.positions[:, None] - target_xy[None], axis=-1)  # (K, N)
        return np.argmin(gaps, axis=0)


def play(method: str, model_path: str | None, episodes: int, seed: int) -> np.ndarray:
    """(episodes, len(EPISODE_METRICS)): the paper's metrics of each episode."""
    rows = []
    for episode in range(episodes):
        spec = RunSpec("auction" if method == TRUE_TARGET_AUCTION else method, **PAPER_SETTING, run=episode,
                       seed=seed + episode)  # fmt: skip
        policy = TrueTargetAuction() if method == TRUE_TARGET_AUCTION else None
        row = evaluate_run(spec, model_path, policy)
        rows.append([row[name] for name in EPISODE_METRICS])
    return np.array(rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="*", default=[], metavar="METHOD=PATH", help="model files of learned methods")
    parser.add_argument(
        "--methods", nargs="+", required=True, help=f"{TRUE_TARGET_AUCTION}, heuristics, or learned ones of --models"
    )
    parser.add_argument("--episodes", type=positive_int, default=50, help="episodes per method")
    parser.add_argument("--seed", type=int, default=300_000, help="seed of the first episode")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    models = parse_models(args.models)
    for method in args.methods:
        known = method == TRUE_TARGET_AUCTION or method in HEURISTIC_METHODS or method in models
        if not known or (method != TRUE_TARGET_AUCTION and not is_method_name(method)):
            parser.error(f"--methods: {method!r} is not {TRUE_TARGET_AUCTION}, a heuristic {list(HEURISTIC_METHODS)} "
                         "or in --models")  # fmt: skip
    setting = f"K={PAPER_SETTING['n_nodes']}, M={PAPER_SETTING['n_agents']}"
    print(f"{setting}: {args.episodes} episodes per method from seed {args.seed}; mean ± SE, Δ = method - "
          f"{args.methods[0]} over the same episodes")  # fmt: skip
    print("method | " + " | ".join(EPISODE_METRICS))
    reference = None
    for method in args.methods:
        metrics = play(method, models.get(method), args.episodes, args.seed)
        reference = metrics if reference is None else reference
        cells = []
        for column in range(len(EPISODE_METRICS)):
            values, gaps = metrics[:, column], metrics[:, column] - reference[:, column]
            cells.append(mean_se(values) + (f" (Δ {mean_se(gaps, signed=True)})" if gaps.any() else ""))
        print(f"{method} | " + " | ".join(cells))


if __name__ == "__main__":
    main()
