"""``compass enjoy``: watch a trained model: episodes rendered to a GIF, with each episode's metrics.

::

    compass enjoy --algo compass_ppo --env PersistentMonitoringTiny-v0 -f logs            # latest experiment
    compass enjoy --algo compass_ppo --env PersistentMonitoringTiny-v0 -f logs --exp-id 2 --load-best
    compass enjoy -i models/compass_k200_m3.zip --env PersistentMonitoring-v0 -o videos

A model in an experiment folder of ``compass train`` plays in the env it was trained in: the env keywords of the
experiment's ``<env>/config.yml`` (as the zoo's enjoy reads its saved ``env_kwargs``), with ``--env-kwargs`` over them.

Writes ``<output>/<env>_seed<seed>.gif`` (one frame per step: trajectories over the GP std map, true targets) and
``<output>/<env>_seed<seed>.json`` (the episode's metrics), and prints the metrics.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from compass_sb3.files import atomic_path, write_text_atomic
from compass_sb3.registration import env_constructor
from compass_sb3.train import experiment_folders
from compass_sb3.arguments import positive_int
from compass_sb3.zoo import ConfigError, algorithm, parse_override

GIF_FRAME_MS = 250
# Env keywords that the GIF and the metrics need; --render-target sets the third that --env-kwargs may not.
ENJOY_ENV_KWARGS = {"render_mode": "rgb_array", "track_metrics": True}


def find_model(args: argparse.Namespace) -> Path:
    """The model file the flags name: ``-i``, or the final/best/checkpoint model of an experiment folder."""
    if args.trained_agent is not None:
        if not args.trained_agent.is_file():
            raise ConfigError(f"-i: no such model file {args.trained_agent}")
        return args.trained_agent
    root = args.log_folder / args.algo
    runs = experiment_folders(args.log_folder, args.algo, args.env)
    if not runs:
        raise ConfigError(f"no experiment of {args.env} under {root}")
    folder = runs[-1] if args.exp_id == 0 else root / f"{args.env}_{args.exp_id}"
    name = "best_model.zip" if args.load_best else f"{args.env}.zip"
    if args.load_checkpoint is not None:
        name = f"rl_model_{args.load_checkpoint}_steps.zip"
    if not (folder / name).is_file():
        raise ConfigError(f"no model {folder / name}")
    return folder / name


def experiment_env_kwargs(model_path: Path, env_id: str) -> dict[str, Any]:
    """The env keywords a model's experiment was trained with (``<its folder>/<env>/config.yml``), or none for a model
    outside an experiment folder."""
    config = model_path.parent / env_id / "config.yml"
    if not config.is_file():
        return {}
    return dict((yaml.safe_load(config.read_text()) or {}).get("env_kwargs") or {})


def write_gif(path: Path, frames: list[np.ndarray]) -> None:
    """Frames as an animated GIF, written atomically."""
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    with atomic_path(path) as tmp:
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=GIF_FRAME_MS, loop=0)


def run(args: argparse.Namespace) -> list[dict[str, float]]:
    """Play ``-n`` episodes of the selected model, writing a GIF and a metrics JSON each; returns the metrics."""
    env_kwargs = parse_override(args.env_kwargs, "--env-kwargs")
    reserved = sorted(set(env_kwargs) & {*ENJOY_ENV_KWARGS, "render_target"})
    if reserved:
        raise ConfigError(f"--env-kwargs: {reserved} are set by compass enjoy (the picture: --render-target)")
    model_path = find_model(args)
    # the saved keywords, then the command line's, then the picture's (a run may have saved track_metrics, say)
    saved = experiment_env_kwargs(model_path, args.env)
    env_kwargs = {**saved, **env_kwargs, **ENJOY_ENV_KWARGS, "render_target": args.render_target}
    model = algorithm(args.algo).load(model_path, device="cpu")
    output = args.output_folder or model_path.parent / "videos"
    env_fn = env_constructor(args.env, **env_kwargs)
    results = []
    for episode in range(args.n_episodes):
        seed = args.seed + episode
        env = env_fn()
        observations, _ = env.reset(seed=seed)
        frames = [env.render()]
        team_return = 0.0
        while env.agents:
            observations, rewards, _, _, infos = env.step(model.act(observations, deterministic=args.deterministic))
            team_return += next(iter(rewards.values()))
            frames.append(env.render())
        metrics = {"seed": seed, "team_return": team_return, **next(iter(infos.values()))["episode_metrics"]}
        stem = output / f"{args.env}_seed{seed}"
        write_gif(stem.with_suffix(".gif"), frames)
        write_text_atomic(stem.with_suffix(".json"), json.dumps(metrics, indent=2))
        summary = ", ".join(f"{key} {value:.3f}" for key, value in metrics.items() if key != "seed")
        print(f"episode {episode} (seed {seed}): {summary}")
        results.append(metrics)
        env.close()
    print(f"GIFs and metrics written to {output}/")
    return results


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="compass enjoy", description="Render episodes of a trained model.")
    parser.add_argument("--algo", default="compass_ppo", help="algorithm (compass_ppo)")
    parser.add_argument("--env", default="PersistentMonitoring-v0", help="env id")
    parser.add_argument("-f", "--log-folder", type=Path, default=Path("logs"), help="log folder of compass train")
    parser.add_argument("--exp-id", type=int, default=0, help="experiment number (0: the latest)")
    parser.add_argument("-i", "--trained-agent", type=Path, default=None, help="a model .zip (instead of -f)")
    parser.add_argument("--load-best", action="store_true", help="the best evaluated model, not the final one")
    parser.add_argument("--load-checkpoint", type=int, default=None, metavar="STEPS", help="a checkpoint")
    parser.add_argument("-n", "--n-episodes", type=positive_int, default=1, help="episodes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    parser.add_argument("--deterministic", action="store_true", help="greedy actions (default: sampled)")
    parser.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE", help="env keywords")
    parser.add_argument("--render-target", type=int, default=None, help="target whose GP std is drawn (default all)")
    parser.add_argument("-o", "--output-folder", type=Path, default=None, help="where to write (default: videos/)")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        run(args)
    except ValueError as error:  # ConfigError, the bad values the env refuses, a model the env does not fit
        raise SystemExit(f"compass enjoy: error: {error}") from None


if __name__ == "__main__":
    main()
