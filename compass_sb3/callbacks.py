"""The callbacks of ``compass train``: atomic checkpoints and evaluations, the belief picture, the HParams tab."""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import HParam, Image, TensorBoardOutputFormat

from compass_sb3.config_files import ConfigError, read_run_file
from compass_sb3.episode import ModelTeamPolicy, play_episode
from compass_sb3.experiment import CHECKPOINT_PREFIX, IMAGE_SEED_OFFSET, Experiment, write_yaml
from compass_sb3.files import atomic_path
from compass_sb3.ppo import CompassPPO


class AtomicCheckpointCallback(CheckpointCallback):
    """SB3's checkpoints, written atomically by ``CompassPPO.save``; ``save_freq`` given in agent steps."""

    def __init__(self, save_freq_agent_steps: int, save_path: Path, num_envs: int) -> None:
        super().__init__(max(save_freq_agent_steps // num_envs, 1), str(save_path), name_prefix=CHECKPOINT_PREFIX)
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
    """After each evaluation: a picture of one episode of the current policy (trajectories over the GP std map).

    :param env_fn: a constructor of one env copy with ``render_mode="rgb_array"``
    :param seed: seed of the pictured episode (the same one every time)
    """

    def __init__(self, env_fn: Any, seed: int) -> None:
        super().__init__()
        self.env_fn = env_fn
        self.seed = seed

    def _on_step(self) -> bool:
        model = cast(CompassPPO, self.model)  # make_callbacks attaches this callback to a CompassPPO only
        env = self.env_fn()
        play_episode(env, ModelTeamPolicy(model), self.seed)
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


class TensorBoardRunRecord(BaseCallback):
    """At the start of training: where the TensorBoard events go, printed and kept in the run's ``args.yml``
    (``tensorboard_run``: the folder's name under ``-tb``), so that ``-i`` of this run's model continues that folder.

    :param args_file: the run's ``args.yml``
    :param verbose: 1 prints where the events go
    """

    def __init__(self, args_file: Path, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.args_file = args_file

    def _on_training_start(self) -> None:
        folders = [f.writer.log_dir for f in self.logger.output_formats if isinstance(f, TensorBoardOutputFormat)]
        if not folders:
            return
        if self.verbose:
            print(f"TensorBoard events in {folders[0]}")
        arguments = read_run_file(self.args_file)
        write_yaml(self.args_file, {**arguments, "tensorboard_run": Path(folders[0]).name})

    def _on_step(self) -> bool:
        return True


def tensorboard_run_of(model_path: Path, env_id: str) -> Path | None:
    """The TensorBoard folder the run of ``model_path`` wrote to, ``<its -tb>/<its run>`` (None if not recorded)."""
    args_file = model_path.parent / env_id / "args.yml"
    if not args_file.is_file():
        return None
    arguments = read_run_file(args_file)
    run, root = arguments.get("tensorboard_run"), arguments.get("tensorboard_log")
    for key, value in (("tensorboard_run", run), ("tensorboard_log", root)):
        if value is not None and not isinstance(value, str):
            raise ConfigError(f"{args_file}: {key} must be a folder name, got {type(value).__name__}")
    return None if run is None or root is None else Path(root) / run


def make_callbacks(
    experiment: Experiment,
    save_path: Path,
    num_envs: int,
    eval_freq: int = -1,
    eval_episodes: int = 5,
    save_freq: int = -1,
    verbose: int = 1,
) -> CallbackList:
    """Checkpoints, evaluation (best model and belief image), HParams and the config's own callbacks.

    :param experiment: the run's experiment
    :param save_path: the run folder
    :param num_envs: SB3 indices of the training env (copies x M), to turn agent-step frequencies into calls
    :param eval_freq: evaluate every this many agent steps (<= 0: never)
    :param eval_episodes: team episodes per evaluation
    :param save_freq: checkpoint every this many agent steps (<= 0: never)
    :param verbose: verbosity of the evaluation
    """
    config = experiment.hyperparameters
    callbacks: list[BaseCallback] = [
        HParamsCallback({"env_id": experiment.env_id, **config.raw}),
        TensorBoardRunRecord(save_path / experiment.env_id / "args.yml", verbose),
        *config.callbacks,
    ]
    if save_freq > 0:
        callbacks.append(AtomicCheckpointCallback(save_freq, save_path, num_envs))
    if eval_freq > 0:
        eval_env = experiment.make_eval_env()
        picture = BeliefImageCallback(experiment.env_fn(render_mode="rgb_array"), experiment.seed + IMAGE_SEED_OFFSET)
        callbacks.append(
            AtomicEvalCallback(
                eval_env,
                n_eval_episodes=eval_episodes * eval_env.num_envs,
                eval_freq=max(eval_freq // num_envs, 1),
                best_model_save_path=str(save_path),
                log_path=str(save_path),
                deterministic=False,
                callback_after_eval=picture,
                verbose=verbose,
            )
        )
    return CallbackList(callbacks)


def close_eval_envs(callbacks: CallbackList) -> None:
    """Close the evaluation envs that :func:`make_callbacks` opened."""
    for callback in callbacks.callbacks:
        if isinstance(callback, EvalCallback):
            callback.eval_env.close()
