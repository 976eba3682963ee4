"""The README's main job on a small embedded default: a seeded random-policy rollout, pictured and measured.

``python -m compass_sb3.demo --out outputs/demo`` runs one episode of ``persistent_monitoring_v0`` with uniformly
random valid moves, writes the first and last frames as PNG files, and prints the episode's metrics.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from compass_sb3.envs import persistent_monitoring_v0

# The small default: the paper's team (M=3, N=8, B=30) on a 100-node graph.
DEMO_ENV_KWARGS = dict(n_nodes=100, n_agents=3, n_targets=8, budget=30)


def write_png(path: Path, image: np.ndarray) -> None:
    """Write an RGB image atomically (a crash never leaves a half-written file under ``path``)."""
    import matplotlib.image

    handle, tmp = tempfile.mkstemp(dir=path.parent, suffix=".png")
    os.close(handle)
    matplotlib.image.imsave(tmp, image)
    os.replace(tmp, path)


def random_rollout(out: Path, seed: int) -> dict[str, float]:
    """Run one random-policy episode, write ``first_frame.png``, ``last_frame.png`` and ``metrics.json``."""
    out.mkdir(parents=True, exist_ok=True)
    env = persistent_monitoring_v0.parallel_env(**DEMO_ENV_KWARGS, track_metrics=True, render_mode="rgb_array")
    rng = np.random.default_rng(seed)
    observations, _ = env.reset(seed=seed)
    write_png(out / "first_frame.png", env.render())
    team_return = 0.0
    while env.agents:
        actions = {agent: int(rng.choice(np.flatnonzero(obs["action_mask"]))) for agent, obs in observations.items()}
        observations, rewards, _, _, infos = env.step(actions)
        team_return += next(iter(rewards.values()))
    write_png(out / "last_frame.png", env.render())
    metrics = {"team_return": team_return, **next(iter(infos.values()))["episode_metrics"]}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    env.close()
    return metrics


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episode and of the random policy")
    args = parser.parse_args(argv)
    metrics = random_rollout(args.out, args.seed)
    print(f"random policy, {DEMO_ENV_KWARGS}, seed {args.seed}")
    for key, value in metrics.items():
        print(f"  {key:12s} {value:.3f}")
    print(f"frames and metrics written to {args.out}/")


if __name__ == "__main__":
    main()
