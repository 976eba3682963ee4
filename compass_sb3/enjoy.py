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
import functools
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from compass_sb3.arguments import positive_int
from compass_sb3.config_files import ConfigError, parse_override, read_run_file
from compass_sb3.episode import ModelTeamPolicy, play_episode
from compass_sb3.experiment import CHECKPOINT_PREFIX, run_folders
from compass_sb3.files import atomic_path, write_text_atomic
from compass_sb3.manifest import file_sha256
from compass_sb3.model_files import load_model
from compass_sb3.registration import env_constructor
from compass_sb3.zoo import algorithm

GIF_FRAME_MS = 250
CHECKPOINT_NAME = re.compile(rf"{CHECKPOINT_PREFIX}_(\d+)_steps\.zip")
# Env keywords that the GIF and the metrics need; --render-target sets the third that --env-kwargs may not.
ENJOY_ENV_KWARGS = {"render_mode": "rgb_array", "track_metrics": True}


def find_model(
    log_folder: Path = Path("logs"),
    algo: str = "compass_ppo",
    env_id: str = "PersistentMonitoring-v0",
    exp_id: int = 0,
    load_best: bool = False,
    load_checkpoint: int | None = None,
    trained_agent: Path | None = None,
) -> Path:
    """The model file to play: ``trained_agent``, or the final/best/checkpoint model of a run folder.

    :param log_folder: the log folder of ``compass train``
    :param algo: the algorithm's name
    :param env_id: the env id
    :param exp_id: the run number (0: the latest run that holds the model)
    :param load_best: the best evaluated model, not the final one
    :param load_checkpoint: the checkpoint of this many agent steps
    :param trained_agent: a model file outside the log folder (``-i``)
    """
    if trained_agent is not None:
        if not trained_agent.is_file():
            raise ConfigError(f"-i: no such model file {trained_agent}")
        return trained_agent
    if log_folder.exists() and not log_folder.is_dir():
        raise ConfigError(f"-f/--log-folder: {log_folder} is a file, not a folder")
    root = log_folder / algo
    runs = run_folders(log_folder, algo, env_id)
    if not runs:
        raise ConfigError(f"no experiment of {env_id} under {root}")
    name = "best_model.zip" if load_best else f"{env_id}.zip"
    if load_checkpoint is not None:
        name = f"{CHECKPOINT_PREFIX}_{load_checkpoint}_steps.zip"
    # the newest run that holds the model (a tuning study's folder, or a run still going, holds none)
    with_model = [run for run in runs if (run / name).is_file()]
    folder = (with_model or runs)[-1] if exp_id == 0 else root / f"{env_id}_{exp_id}"
    if not (folder / name).is_file():
        steps = sorted(int(match[1]) for path in folder.glob(f"{CHECKPOINT_PREFIX}_*_steps.zip")
                       if (match := CHECKPOINT_NAME.fullmatch(path.name)))  # fmt: skip
        there = f" (its checkpoints: --load-checkpoint {', '.join(map(str, steps))})" if steps else ""
        raise ConfigError(f"no model {folder / name}{there}")
    return folder / name


def experiment_env_kwargs(model_path: Path, env_id: str) -> dict[str, Any]:
    """The env keywords a model's experiment was trained with (``<its folder>/<env>/config.yml``), or none for a model
    outside an experiment folder."""
    config = model_path.parent / env_id / "config.yml"
    if not config.is_file():
        return {}
    env_kwargs = read_run_file(config).get("env_kwargs") or {}
    if not isinstance(env_kwargs, dict):
        raise ConfigError(f"{config}: env_kwargs must be a mapping of keywords, got {type(env_kwargs).__name__}")
    return dict(env_kwargs)


def write_gif(path: Path, frames: list[np.ndarray]) -> None:
    """Frames as an animated GIF, written atomically."""
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    with atomic_path(path) as tmp:
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=GIF_FRAME_MS, loop=0)


def enjoy(
    model_path: Path,
    env_id: str = "PersistentMonitoring-v0",
    algo: str = "compass_ppo",
    env_kwargs: dict[str, Any] | None = None,
    n_episodes: int = 1,
    seed: int = 0,
    deterministic: bool = False,
    render_target: int | None = None,
    output_folder: Path | None = None,
) -> list[dict[str, float]]:
    """Play ``n_episodes`` episodes of a model, writing a GIF and a metrics JSON each; returns the metrics.

    :param model_path: the model file
    :param env_id: the env id (its setting; a run folder's ``config.yml`` keywords go over it)
    :param algo: the algorithm's name
    :param env_kwargs: env keywords over the saved ones (``--env-kwargs``)
    :param n_episodes: episodes to play
    :param seed: seed of the first episode (episode ``i`` uses ``seed + i``)
    :param deterministic: greedy actions instead of sampled ones
    :param render_target: target whose GP std is drawn (None: the mean over all)
    :param output_folder: where to write (None: ``videos/`` beside the model)
    """
    if output_folder is not None and output_folder.exists() and not output_folder.is_dir():
        raise ConfigError(f"-o/--output-folder: {output_folder} is a file, not a folder")
    env_kwargs = dict(env_kwargs or {})
    reserved = sorted(set(env_kwargs) & {*ENJOY_ENV_KWARGS, "render_target"})
    if reserved:
        raise ConfigError(f"--env-kwargs: {reserved} are set by compass enjoy (the picture: --render-target)")
    # the saved keywords, then the command line's, then the picture's (a run may have saved track_metrics, say)
    saved = experiment_env_kwargs(model_path, env_id)
    env_kwargs = {**saved, **env_kwargs, **ENJOY_ENV_KWARGS, "render_target": render_target}
    env_fn = env_constructor(env_id, **env_kwargs)
    algorithm(algo)
    model = load_model(model_path)
    print(f"model {model_path} sha256 {file_sha256(model_path)}")
    policy = ModelTeamPolicy(model, deterministic=deterministic)
    output = output_folder or model_path.parent / "videos"
    results = []
    for episode in range(n_episodes):
        env = env_fn()
        frames: list[np.ndarray] = []
        played = play_episode(env, policy, seed + episode, on_step=functools.partial(_add_frame, frames))
        env.close()
        metrics = {"seed": seed + episode, "team_return": played.team_return, **played.episode_metrics}
        stem = output / f"{env_id}_seed{seed + episode}"
        write_gif(stem.with_suffix(".gif"), frames)
        write_text_atomic(stem.with_suffix(".json"), json.dumps(metrics, indent=2))
        summary = ", ".join(f"{key} {value:.3f}" for key, value in metrics.items() if key != "seed")
        print(f"episode {episode} (seed {seed + episode}): {summary}")
        results.append(metrics)
    print(f"GIFs and metrics written to {output}/")
    return results


def _add_frame(frames: list[np.ndarray], env: Any) -> None:
    frames.append(env.render())


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="compass enjoy", description="Render episodes of a trained model.")
    parser.add_argument("--algo", default="compass_ppo", help="algorithm (compass_ppo)")
    parser.add_argument("--env", default="PersistentMonitoring-v0", help="env id")
    parser.add_argument("-f", "--log-folder", type=Path, default=Path("logs"), help="log folder of compass train")
    parser.add_argument("--exp-id", type=int, default=0, help="experiment number (0: the latest that holds the model)")
    parser.add_argument("-i", "--trained-agent", type=Path, default=None, help="a model .zip (instead of -f)")
    parser.add_argument("--load-best", action="store_true", help="the best evaluated model, not the final one")
    parser.add_argument("--load-checkpoint", type=int, default=None, metavar="STEPS", help="a checkpoint")
    parser.add_argument("-n", "--n-episodes", type=positive_int, default=1, help="episodes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    parser.add_argument("--deterministic", action="store_true", help="greedy actions (default: sampled)")
    parser.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE", help="env keywords")
    parser.add_argument("--render-target", type=int, default=None, help="target whose GP std is drawn (default all)")
    parser.add_argument("-o", "--output-folder", type=Path, default=None,
                        help="where to write (default: videos/ beside the model)")  # fmt: skip
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        model_path = find_model(
            args.log_folder, args.algo, args.env, args.exp_id, args.load_best, args.load_checkpoint, args.trained_agent
        )
        enjoy(
            model_path, args.env, args.algo, parse_override(args.env_kwargs, "--env-kwargs"), args.n_episodes,
            args.seed, args.deterministic, args.render_target, args.output_folder,
        )  # fmt: skip
    except ValueError as error:  # ConfigError, the bad values the env refuses, a model the env does not fit
        raise SystemExit(f"compass enjoy: error: {error}") from None


if __name__ == "__main__":
    main()
