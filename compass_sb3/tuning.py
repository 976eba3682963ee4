"""``compass train -optimize``: hyperparameter search with Optuna, as the zoo's ``-optimize``.

Each trial samples hyperparameters, trains for ``-n`` agent steps with ``--n-evaluations`` evaluations (the pruning
points), and scores the mean team return of ``--eval-episodes`` team episodes. The best trial is written as a ready
zoo block, ``best_hyperparameters.yml``, keyed by the env id, together with every trial's values in ``trials.csv``.
"""

from __future__ import annotations

import csv
import inspect
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.vec_env import VecEnv

from compass_sb3.experiment import Experiment, write_yaml
from compass_sb3.files import atomic_path
from compass_sb3.ppo import check_keywords
from compass_sb3.process import first_interrupt_only
from compass_sb3.zoo import algorithm, format_policy_kwargs, parse_block

# d_model values tried.
D_MODEL_CHOICES = (32, 64, 128)
# The median pruner compares a trial with the others only after this many trials and evaluations (Optuna's
# defaults are 5 and 0; these suit studies of 10-20 short trials with --n-evaluations 2).
MEDIAN_PRUNER_STARTUP_TRIALS = 2
MEDIAN_PRUNER_WARMUP_EVALUATIONS = 1


class NoTrialCompletedError(RuntimeError):
    """A study in which every trial was pruned or failed: there is no block to write."""


def default_n_heads() -> int:
    """The heads of a block that names none: ``CompassPolicy``'s default."""
    from compass_sb3.policies import CompassPolicy

    return inspect.signature(CompassPolicy.__init__).parameters["n_heads"].default


def d_model_choices(policy_kwargs: dict[str, Any]) -> list[int]:
    """The ``d_model`` values of :data:`D_MODEL_CHOICES` that the block's ``n_heads`` divides; none is an error."""
    n_heads = policy_kwargs.get("n_heads", default_n_heads())
    choices = [d for d in D_MODEL_CHOICES if d % n_heads == 0]
    if not choices:
        raise ValueError(f"-optimize: the block's n_heads ({n_heads}) divides none of the d_model values tried, "
                         f"{list(D_MODEL_CHOICES)}; use a power of two up to {max(D_MODEL_CHOICES)}")  # fmt: skip
    return choices


# The keywords sample_compass_ppo_params sets in every trial: the trial's value replaces the block's (for
# policy_kwargs only d_model is replaced, the block's other policy keywords stay).
SEARCHED_KEYWORDS = ("learning_rate", "n_epochs", "batch_size", "ent_coef", "clip_range", "gae_lambda", "policy_kwargs")


def sample_compass_ppo_params(trial: Any, n_agents: int, policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The search space: PPO's usual knobs and the network's size (batch sizes stay multiples of M).

    The block's other policy keywords (an ablation's switch, say) and its ``n_heads`` are kept; ``d_model`` is
    tried among the values of :data:`D_MODEL_CHOICES` that ``n_heads`` divides.
    """
    n_heads = policy_kwargs.get("n_heads", default_n_heads())
    d_model = trial.suggest_categorical("d_model", d_model_choices(policy_kwargs))
    return {
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 1e-3, log=True),
        "n_epochs": trial.suggest_int("n_epochs", 2, 6),
        "batch_size": n_agents * trial.suggest_categorical("teams_per_batch", [20, 40, 80]),
        "ent_coef": trial.suggest_float("ent_coef", 1e-4, 5e-2, log=True),
        "clip_range": trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3]),
        "gae_lambda": trial.suggest_categorical("gae_lambda", [0.9, 0.95, 0.98]),
        "policy_kwargs": format_policy_kwargs({**policy_kwargs, "d_model": d_model, "n_heads": n_heads}),
    }


class TrialEvalCallback(EvalCallback):
    """Evaluate, report to the trial, and stop a trial the pruner gives up on."""

    def __init__(self, eval_env: VecEnv, trial: Any, n_eval_episodes: int, eval_freq: int) -> None:
        super().__init__(eval_env, n_eval_episodes=n_eval_episodes, eval_freq=eval_freq, deterministic=False, verbose=0)
        self.trial = trial
        self.evaluations_done = 0
        self.pruned = False

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            super()._on_step()
            self.evaluations_done += 1
            self.trial.report(self.last_mean_reward, self.evaluations_done)
            if self.trial.should_prune():
                self.pruned = True
                return False
        return True


def write_trials_csv(path: Path, trials: list[Any]) -> None:
    """One row per trial: number, state, value and the sampled parameters (written atomically)."""
    names = sorted({name for trial in trials for name in trial.params})
    with atomic_path(path) as tmp, tmp.open("w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["number", "state", "value", *names])
        for trial in trials:
            writer.writerow([trial.number, trial.state.name, trial.value, *(trial.params.get(n) for n in names)])


def optimize(
    experiment: Experiment,
    n_trials: int = 10,
    n_jobs: int = 1,
    sampler: str = "tpe",
    pruner: str = "median",
    n_evaluations: int = 2,
    eval_episodes: int = 5,
    storage: str | None = None,
    study_name: str | None = None,
    num_cpus: int = 0,
) -> Path:
    """Run the study; returns the folder with ``best_hyperparameters.yml`` and ``trials.csv``.

    :param experiment: the block to tune (its ``n_timesteps`` is each trial's length, its seed the study's)
    :param n_trials: trials to run
    :param n_jobs: trials run in parallel
    :param sampler: Optuna sampler, "random" or "tpe"
    :param pruner: Optuna pruner, "halving", "median" or "none"
    :param n_evaluations: evaluations per trial (the pruning points)
    :param eval_episodes: team episodes per evaluation
    :param storage: Optuna storage URL, e.g. sqlite:///study.db (None: in memory)
    :param study_name: Optuna study name
    :param num_cpus: env worker processes of each trial
    """
    import optuna

    algo = algorithm(experiment.algo)
    config = experiment.hyperparameters
    n_timesteps, seed = experiment.n_timesteps, experiment.seed
    d_model_choices(config.algo_kwargs.get("policy_kwargs", {}))  # before any env exists
    # A fixed value out of range would fail every trial, each with Optuna's traceback: refused once, before the study.
    check_keywords(algo, {name: v for name, v in config.algo_kwargs.items() if name not in SEARCHED_KEYWORDS})
    samplers: dict[str, Callable[..., Any]] = {
        "random": optuna.samplers.RandomSampler,
        "tpe": optuna.samplers.TPESampler,
    }
    pruners: dict[str, Callable[[], Any]] = {
        "halving": optuna.pruners.SuccessiveHalvingPruner,
        "median": lambda: optuna.pruners.MedianPruner(
            n_startup_trials=MEDIAN_PRUNER_STARTUP_TRIALS, n_warmup_steps=MEDIAN_PRUNER_WARMUP_EVALUATIONS
        ),
        "none": optuna.pruners.NopPruner,
    }
    if sampler not in samplers or pruner not in pruners:
        raise ValueError(f"--sampler must be one of {sorted(samplers)} and --pruner one of {sorted(pruners)}")

    def objective(trial: Any) -> float:
        vec_env = experiment.make_vec_env(seed=seed + trial.number, num_cpus=num_cpus)
        eval_env = experiment.make_eval_env()
        try:
            n_agents = vec_env.num_envs // config.n_envs
            sampled = sample_compass_ppo_params(trial, n_agents, config.algo_kwargs.get("policy_kwargs", {}))
            block = {**config.raw, **sampled}
            trial_config = parse_block(block, config.env_id, algo, f"trial {trial.number}", experiment.trust_config)
            trial.set_user_attr("block", {k: v for k, v in block.items() if k != "n_timesteps"})
            model = algo(trial_config.policy, vec_env, seed=seed + trial.number, verbose=0, **trial_config.algo_kwargs)
            eval_freq = max(n_timesteps // n_evaluations // vec_env.num_envs, 1)
            callback = TrialEvalCallback(eval_env, trial, eval_episodes * eval_env.num_envs, eval_freq)
            try:
                model.learn(n_timesteps, callback=callback)
            except (AssertionError, ValueError, FloatingPointError) as error:  # a diverged trial
                raise optuna.TrialPruned(str(error)) from error
        finally:
            vec_env.close()
            eval_env.close()
        if callback.pruned:
            raise optuna.TrialPruned()
        if not np.isfinite(callback.last_mean_reward):
            raise optuna.TrialPruned("no evaluation result")
        return float(callback.last_mean_reward)

    study = optuna.create_study(
        sampler=samplers[sampler](seed=seed), pruner=pruners[pruner](), direction="maximize", storage=storage,
        study_name=study_name, load_if_exists=storage is not None,
    )  # fmt: skip
    if study.trials:  # a resumed study: a sampler seeded as at its start would suggest its first trials again
        study.sampler = samplers[sampler](seed=seed + len(study.trials))
    save_path: Path | None = None
    with first_interrupt_only("Optuna records the stopped trial and the trials are reported"):
        try:
            study.optimize(objective, n_trials=n_trials, n_jobs=n_jobs)
        except KeyboardInterrupt:  # as the zoo: stop the study and report the trials finished so far
            print("Interrupted: reporting the trials finished so far", file=sys.stderr)
        finally:
            # The folder appears once a trial has finished: a block refused in trial 0 (an env keyword out of its
            # range) leaves none, and a study that fails later keeps the trials it finished.
            finished = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
            if any(trial.state in finished for trial in study.trials):
                save_path = experiment.next_run_folder()
                save_path.mkdir(parents=True, exist_ok=True)
                write_trials_csv(save_path / "trials.csv", study.trials)
        completed = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
        if save_path is None or not completed:
            listed = f"; see {save_path / 'trials.csv'}" if save_path is not None else ""
            raise NoTrialCompletedError(f"-optimize: no trial of {len(study.trials)} completed{listed}")
        best = study.best_trial
        block = {"n_timesteps": config.raw["n_timesteps"], **best.user_attrs["block"]}
        write_yaml(save_path / "best_hyperparameters.yml", {config.env_id: block})
        print(f"Best trial {best.number}: mean team return {best.value:.3f}; block written to "
              f"{save_path / 'best_hyperparameters.yml'}")  # fmt: skip
    return save_path
