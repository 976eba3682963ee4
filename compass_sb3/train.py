"""``compass train``: train from an rl-baselines3-zoo hyperparameter file, with the zoo's flags and output layout.

::

    compass train --algo compass_ppo --env PersistentMonitoringTiny-v0 -conf zoo_configs/compass.yml -tb runs

writes ``logs/compass_ppo/PersistentMonitoringTiny-v0_<n>/`` with ``PersistentMonitoringTiny-v0.zip`` (the final
model), ``best_model.zip`` (best evaluation), ``rl_model_<steps>_steps.zip`` (checkpoints) and
``PersistentMonitoringTiny-v0/config.yml`` and ``args.yml``, as the zoo does. Every save is atomic. Frequencies
(``--eval-freq``, ``--save-freq``) and ``-n`` count agent steps, SB3's ``num_timesteps``: one team decision of M
agents is M agent steps. ``--eval-episodes`` counts team episodes.
"""

from __future__ import annotations

import argparse
import importlib.resources
import sys
from pathlib import Path
from typing import Any, cast

import numpy as np
import yaml
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import HParam, Image
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from compass_sb3.curriculum import TeamRewardWrapper
from compass_sb3.envs.persistent_monitoring_v0 import PAPER_FINAL_REWARD_WEIGHTS
from compass_sb3.files import atomic_path
from compass_sb3.ppo import CompassPPO
from compass_sb3.process import keep_freed_memory, limit_blas_threads
from compass_sb3.registration import env_constructor
from compass_sb3.tuning import NoTrialCompletedError, optimize
from compass_sb3.arguments import positive_int
from compass_sb3.vec_env import make_vec_env
from compass_sb3.zoo import ConfigError, Hyperparameters, algorithm, load_hyperparameters, parse_override

# Evaluation episodes and the belief picture use seeds this far from the training seed (whose copies use seed + e).
EVAL_SEED_OFFSET = 10_000
IMAGE_SEED_OFFSET = 20_000
# The packaged copy of zoo_configs/compass.yml (envs/, policies/ and zoo_configs/ install inside compass_sb3).
DEFAULT_CONFIG = Path(str(importlib.resources.files("compass_sb3.zoo_configs") / "compass.yml"))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="compass train", description="Train from a zoo-style hyperparameter file.")
    parser.add_argument("--algo", default="compass_ppo", help="algorithm (compass_ppo)")
    parser.add_argument("--env", default="PersistentMonitoring-v0", help="env id: selects the config block")
    parser.add_argument("-conf", "--conf-file", type=Path, default=DEFAULT_CONFIG,
                        help="hyperparameter YAML file (default: the packaged zoo_configs/compass.yml)")  # fmt: skip
    parser.add_argument("-tb", "--tensorboard-log", default="", help="TensorBoard log folder ('' for none)")
    parser.add_argument("-n", "--n-timesteps", type=int, default=-1, help="agent steps to train (-1: the config's)")
    parser.add_argument("--seed", type=int, default=-1, help="random seed (-1: drawn)")
    parser.add_argument("--eval-freq", type=int, default=25_000,
                        help="evaluate every this many agent steps (-1: never)")  # fmt: skip
    parser.add_argument("--eval-episodes", type=positive_int, default=5, help="team episodes per evaluation")
    parser.add_argument("--save-freq", type=int, default=-1, help="checkpoint every this many agent steps (-1: never)")
    parser.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE", help="env keywords")
    parser.add_argument("-params", "--hyperparams", nargs="+", default=None, metavar="KEY:VALUE",
                        help="override config keys (values as YAML)")  # fmt: skip
    parser.add_argument("-f", "--log-folder", type=Path, default=Path("logs"), help="log folder")
    parser.add_argument("-i", "--trained-agent", type=Path, default=None, help="model .zip to continue training")
    parser.add_argument("--num-cpus", type=int, default=0, help="env worker processes (0 or 1: in this process)")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    parser.add_argument("--verbose", type=int, default=1, help="verbosity (0, 1, 2)")
    parser.add_argument("-optimize", "--optimize-hyperparameters", action="store_true",
                        help="tune hyperparameters with Optuna instead of training")  # fmt: skip
    parser.add_argument("--n-trials", type=positive_int, default=10, help="Optuna trials")
    parser.add_argument("--n-jobs", type=positive_int, default=1, help="Optuna trials run in parallel")
    parser.add_argument("--sampler", choices=("random", "tpe"), default="tpe", help="Optuna sampler")
    parser.add_argument("--pruner", choices=("halving", "median", "none"), default="median", help="Optuna pruner")
    parser.add_argument("--n-evaluations", type=positive_int, default=2, help="evaluations per trial (pruning points)")
    parser.add_argument("--storage", default=None, help="Optuna storage URL, e.g. sqlite:///study.db")
    parser.add_argument("--study-name", default=None, help="Optuna study name")
    return parser


def experiment_folders(log_folder: Path, algo: str, env_id: str) -> list[Path]:
    """The experiment folders ``<log_folder>/<algo>/<env_id>_<n>`` that exist, by ``n`` (the zoo's layout)."""
    runs = [p for p in (log_folder / algo).glob(f"{env_id}_*") if p.name.rsplit("_", 1)[1].isdigit()]
    return sorted(runs, key=_experiment_number)


def _experiment_number(folder: Path) -> int:
    return int(folder.name.rsplit("_", 1)[1])


def next_experiment_folder(log_folder: Path, algo: str, env_id: str) -> Path:
    """``<log_folder>/<algo>/<env_id>_<n>`` with the next free ``n``."""
    runs = experiment_folders(log_folder, algo, env_id)
    n = _experiment_number(runs[-1]) + 1 if runs else 1
    return log_folder / algo / f"{env_id}_{n}"


def write_yaml(path: Path, data: Any) -> None:
    """Write YAML atomically."""
    with atomic_path(path) as tmp, tmp.open("w") as stream:
        yaml.safe_dump(data, stream, sort_keys=False)


def plain_args(args: argparse.Namespace) -> dict[str, Any]:
    """The flags as YAML-friendly values (paths as strings), for ``args.yml``."""
    return {key: str(value) if isinstance(value, Path) else value for key, value in vars(args).items()}


def build_vec_env(config: Hyperparameters, n_envs: int, seed: int | None, num_cpus: int = 0) -> VecEnv:
    """The per-agent vector env of a config block: registered env, env_kwargs, env and vec-env wrappers.

    :param config: the parsed config block
    :param n_envs: env copies
    :param seed: seed of the first reset (copy ``e`` gets ``seed + e``)
    :param num_cpus: worker processes (0 or 1: all copies in this process)
    """
    constructor = env_constructor(config.env_id, **config.env_kwargs)

    def env_fn():
        env = constructor()
        for wrap in config.env_wrappers:
            env = wrap(env)
        return env

    vec_env: VecEnv = make_vec_env(n_envs, seed=seed, num_cpus=num_cpus, env_fn=env_fn)
    for wrap in config.vec_env_wrappers:
        vec_env = wrap(vec_env)
    return vec_env


def build_eval_env(config: Hyperparameters, seed: int) -> TeamRewardWrapper:
    """One env copy (so ``num_envs`` = M), wrapped as the training env is, with the paper's final weights.

    ``eval/mean_reward`` is VecMonitor's episode return, the env's own reward below the wrapper.

    :param config: the parsed config block
    :param seed: seed of the first evaluation episode
    """
    monitored = VecMonitor(build_vec_env(config, 1, seed))
    return TeamRewardWrapper(monitored, monitored.num_envs, PAPER_FINAL_REWARD_WEIGHTS)


class AtomicCheckpointCallback(CheckpointCallback):
    """SB3's checkpoints, written atomically by ``CompassPPO.save``; ``save_freq`` given in agent steps."""

    def __init__(self, save_freq_agent_steps: int, save_path: Path, num_envs: int) -> None:
        super().__init__(max(save_freq_agent_steps // num_envs, 1), str(save_path), name_prefix="rl_model")
        self.save_freq_agent_steps = save_freq_agent_steps


class AtomicEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` with ``evaluations.npz`` written atomically (SB3 rewrites it in place with ``np.savez``
    after each evaluation, and a crash then would leave half a file)."""

    def _on_step(self) -> bool:
        # SB3's own test of whether this step evaluates (and so writes the file).
        evaluates = self.log_path is not None and self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        if not evaluates:
            return super()._on_step()
        log_path = self.log_path
        with atomic_path(f"{log_path}.npz") as tmp:  # np.savez adds .npz to log_path
            self.log_path = str(tmp)
            try:
                return super()._on_step()
            finally:
                self.log_path = log_path


class BeliefImageCallback(BaseCallback):
    """After each evaluation: a picture of one episode of the current policy (trajectories over the GP std map)."""

    def __init__(self, env_id: str, env_kwargs: dict[str, Any], seed: int) -> None:
        super().__init__()
        self.env_id = env_id
        self.env_kwargs = env_kwargs
        self.seed = seed
        self.env_fn = env_constructor(env_id, **{**env_kwargs, "render_mode": "rgb_array"})

    def _on_step(self) -> bool:
        model = cast(CompassPPO, self.model)  # train() attaches this callback to a CompassPPO only
        env = self.env_fn()
        observations, _ = env.reset(seed=self.seed)
        while env.agents:
            observations, *_ = env.step(model.act(observations, deterministic=False))
        self.logger.record("eval/belief_map", Image(env.render(), "HWC"), exclude=("stdout", "log", "json", "csv"))
        env.close()
        return True


class HParamsCallback(BaseCallback):
    """The run's hyperparameters in TensorBoard's HParams tab, with the metrics to compare runs by."""

    def __init__(self, hyperparameters: dict[str, Any]) -> None:
        super().__init__()
        self.hyperparameters = {
            key: value if isinstance(value, (int, float, str, bool)) else str(value)
            for key, value in hyperparameters.items()
        }

    def _on_training_start(self) -> None:
        metrics = {"compass/team_return": 0.0, "compass/avg_unc": 0.0, "eval/mean_reward": 0.0}
        self.logger.record("hparams", HParam(self.hyperparameters, metrics), exclude=("stdout", "log", "json", "csv"))

    def _on_step(self) -> bool:
        return True


def make_callbacks(
    args: argparse.Namespace, config: Hyperparameters, save_path: Path, num_envs: int, seed: int
) -> CallbackList:
    """Checkpoints, evaluation (best model and belief image), HParams and the config's own callbacks.

    :param args: the flags of ``compass train``
    :param config: the parsed config block
    :param save_path: the experiment folder
    :param num_envs: SB3 indices of the training env (copies x M), to turn agent-step frequencies into calls
    :param seed: the run's seed (evaluation and the picture use fixed offsets from it)
    """
    callbacks: list[BaseCallback] = [HParamsCallback({"env_id": config.env_id, **config.raw}), *config.callbacks]
    if args.save_freq > 0:
        callbacks.append(AtomicCheckpointCallback(args.save_freq, save_path, num_envs))
    if args.eval_freq > 0:
        eval_env = build_eval_env(config, seed + EVAL_SEED_OFFSET)
        callbacks.append(
            AtomicEvalCallback(
                eval_env,
                n_eval_episodes=args.eval_episodes * eval_env.num_envs,
                eval_freq=max(args.eval_freq // num_envs, 1),
                best_model_save_path=str(save_path),
                log_path=str(save_path),
                deterministic=False,
                callback_after_eval=BeliefImageCallback(config.env_id, config.env_kwargs, seed + IMAGE_SEED_OFFSET),
                verbose=args.verbose,
            )
        )
    return CallbackList(callbacks)


def run(args: argparse.Namespace) -> Path:
    """Train as the flags say; returns the experiment folder."""
    algo = algorithm(args.algo)
    overrides = parse_override(args.hyperparams, "-params")
    config = load_hyperparameters(args.conf_file, args.env, args.algo, overrides)
    config.env_kwargs.update(parse_override(args.env_kwargs, "--env-kwargs"))
    config.raw["env_kwargs"] = dict(config.env_kwargs)
    n_timesteps = args.n_timesteps if args.n_timesteps > 0 else config.n_timesteps
    seed = args.seed if args.seed >= 0 else int(np.random.default_rng().integers(2**31 - 1))
    if args.optimize_hyperparameters:
        return optimize(args, config, n_timesteps, seed)

    if args.trained_agent is not None and not args.trained_agent.is_file():
        raise ConfigError(f"-i: no such model file {args.trained_agent}")
    vec_env = build_vec_env(config, config.n_envs, seed, args.num_cpus)
    tensorboard_log = args.tensorboard_log or None
    if args.trained_agent is not None:
        # As the zoo: the config's hyperparameters and --seed apply to the loaded model (without seed, SB3's load
        # would reseed the env copies with the saved seed); its architecture stays as trained.
        continued = {key: value for key, value in config.algo_kwargs.items() if key != "policy_kwargs"}
        model = algo.load(args.trained_agent, env=vec_env, tensorboard_log=tensorboard_log, verbose=args.verbose,
                          seed=seed, **continued)  # fmt: skip
        reset_num_timesteps = False
    else:
        model = algo(config.policy, vec_env, tensorboard_log=tensorboard_log, seed=seed, verbose=args.verbose,
                     **config.algo_kwargs)  # fmt: skip
        reset_num_timesteps = True
    # The experiment folder appears only once the env and the model are built, so a refused run leaves none.
    save_path = next_experiment_folder(args.log_folder, args.algo, args.env)
    write_yaml(save_path / args.env / "config.yml", config.raw)
    write_yaml(save_path / args.env / "args.yml", plain_args(args))
    callbacks = make_callbacks(args, config, save_path, vec_env.num_envs, seed)
    if args.verbose:
        print(f"Saving to {save_path}")
    try:
        model.learn(n_timesteps, callback=callbacks, progress_bar=args.progress, tb_log_name=args.env,
                    reset_num_timesteps=reset_num_timesteps)  # fmt: skip
    except KeyboardInterrupt:
        print("Interrupted: saving the model", file=sys.stderr)
    finally:
        model.save(save_path / f"{args.env}.zip")
        vec_env.close()
        for callback in callbacks.callbacks:
            if isinstance(callback, EvalCallback):
                callback.eval_env.close()
    return save_path


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    limit_blas_threads()
    keep_freed_memory()
    try:
        run(args)
    # ConfigError, the bad values the env, policy or algorithm refuse, and an -optimize study with no result
    except (ValueError, NoTrialCompletedError) as error:
        raise SystemExit(f"compass train: error: {error}") from None


if __name__ == "__main__":
    main()
