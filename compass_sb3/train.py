"""``compass train``: train from an rl-baselines3-zoo hyperparameter file, with the zoo's flags and output layout.

::

    compass train --algo compass_ppo --env PersistentMonitoringTiny-v0 -conf zoo_configs/compass.yml -tb runs

The flags become an :class:`~compass_sb3.experiment.Experiment`, then :func:`compass_sb3.training.train` (or, with
``-optimize``, :func:`compass_sb3.tuning.optimize`) runs it; the output layout is in :mod:`compass_sb3.training`.
``-n``, ``--eval-freq`` and ``--save-freq`` count agent steps (one team decision of M agents is M agent steps);
``--eval-episodes`` counts team episodes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from compass_sb3.arguments import positive_int
from compass_sb3.config_files import parse_override
from compass_sb3.experiment import DEFAULT_CONFIG, Experiment
from compass_sb3.process import keep_freed_memory, limit_blas_threads
from compass_sb3.ray_cluster import LOCAL_RAY


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="compass train", description="Train from a zoo-style hyperparameter file.")
    parser.add_argument("--algo", default="compass_ppo", help="algorithm (compass_ppo)")
    parser.add_argument("--env", default="PersistentMonitoring-v0", help="env id: selects the config block")
    parser.add_argument("-conf", "--conf-file", type=Path, default=DEFAULT_CONFIG,
                        help="hyperparameter YAML file (default: the packaged zoo_configs/compass.yml)")  # fmt: skip
    parser.add_argument("-tb", "--tensorboard-log", default="", help="TensorBoard log folder ('' for none)")
    parser.add_argument("-n", "--n-timesteps", type=positive_int, default=None,
                        help="agent steps to train (default: the config's)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=None, help="random seed, 0 or more (default: drawn, and recorded)")
    parser.add_argument("--eval-freq", type=int, default=25_000,
                        help="evaluate every this many agent steps (-1: never)")  # fmt: skip
    parser.add_argument("--eval-episodes", type=positive_int, default=5, help="team episodes per evaluation")
    parser.add_argument("--save-freq", type=int, default=-1, help="checkpoint every this many agent steps (-1: never)")
    parser.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE", help="env keywords")
    parser.add_argument("-params", "--hyperparams", nargs="+", default=None, metavar="KEY:VALUE",
                        help="override config keys (values as YAML)")  # fmt: skip
    parser.add_argument("--trust-config", action="store_true",
                        help="the config may name any callable in callback and the wrappers (it is code)")  # fmt: skip
    parser.add_argument("-f", "--log-folder", type=Path, default=Path("logs"), help="log folder")
    parser.add_argument("-i", "--trained-agent", type=Path, default=None, help="model .zip to continue training")
    parser.add_argument("--num-cpus", type=int, default=0, help="env worker processes (0 or 1: in this process)")
    parser.add_argument("--ray", nargs="?", const=LOCAL_RAY, default=None, metavar="ADDRESS",
                        help="step the env copies in Ray actors: on the cluster at ADDRESS, or without one on a Ray "
                             "started here (docs/scaling.md)")  # fmt: skip
    parser.add_argument("--ray-workers", type=positive_int, default=None, metavar="W",
                        help="Ray actors with --ray (default: the block's ray_workers, else 1)")  # fmt: skip
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    parser.add_argument("--verbose", type=int, choices=(0, 1, 2), default=1, help="verbosity (0, 1, 2)")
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


def run(argv: list[str] | None = None) -> Path:
    """Train (or tune) as the flags say; returns the run folder."""
    args = build_parser().parse_args(argv)
    experiment = Experiment.from_config(
        args.conf_file,
        args.env,
        args.algo,
        hyperparams=parse_override(args.hyperparams, "-params"),
        env_kwargs=parse_override(args.env_kwargs, "--env-kwargs"),
        seed=args.seed,
        n_timesteps=args.n_timesteps,
        log_folder=args.log_folder,
        trust_config=args.trust_config,
    )
    if args.ray_workers is not None and args.ray is None:
        raise ValueError("--ray-workers: give --ray [ADDRESS] too")
    if args.optimize_hyperparameters:
        if args.ray is not None:
            raise ValueError("--ray: -optimize runs its trials' env copies in this process (or --num-cpus)")
        from compass_sb3.tuning import optimize

        return optimize(
            experiment, n_trials=args.n_trials, n_jobs=args.n_jobs, sampler=args.sampler, pruner=args.pruner,
            n_evaluations=args.n_evaluations, eval_episodes=args.eval_episodes, storage=args.storage,
            study_name=args.study_name, num_cpus=args.num_cpus,
        )  # fmt: skip
    from compass_sb3.training import train

    ray_workers, ray_address = None, None
    if args.ray is not None:
        ray_workers = args.ray_workers or experiment.hyperparameters.ray_workers or 1
        ray_address = None if args.ray == LOCAL_RAY else args.ray
    return train(
        experiment, tensorboard_log=args.tensorboard_log or None, eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes, save_freq=args.save_freq, trained_agent=args.trained_agent,
        num_cpus=args.num_cpus, ray_workers=ray_workers, ray_address=ray_address, progress=args.progress,
        verbose=args.verbose,
    )  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    limit_blas_threads()
    keep_freed_memory()
    from compass_sb3.tuning import NoTrialCompletedError

    try:
        run(argv)
    # ConfigError, the bad values the env, policy or algorithm refuse, and an -optimize study with no result
    except (ValueError, NoTrialCompletedError) as error:
        raise SystemExit(f"compass train: error: {error}") from None


if __name__ == "__main__":
    main()
