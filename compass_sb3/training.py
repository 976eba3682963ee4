"""Train an :class:`~compass_sb3.experiment.Experiment`: the library behind ``compass train`` and the demo.

::

    from compass_sb3.experiment import Experiment
    from compass_sb3.training import train

    folder = train(Experiment.from_config("zoo_configs/compass.yml", "PersistentMonitoringTiny-v0", seed=0),
                   tensorboard_log="runs", eval_freq=2_000)

writes the zoo's layout to ``logs/compass_ppo/PersistentMonitoringTiny-v0_<n>/``: ``PersistentMonitoringTiny-v0.zip``
(the final model), ``best_model.zip`` (best evaluation), ``rl_model_<steps>_steps.zip`` (checkpoints),
``PersistentMonitoringTiny-v0/config.yml`` and ``args.yml``. Every save is atomic. Frequencies count agent steps,
SB3's ``num_timesteps``: one team decision of M agents is M agent steps.
"""

from __future__ import annotations

import sys
from pathlib import Path

from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import configure_logger

from compass_sb3.callbacks import close_eval_envs, make_callbacks, tensorboard_run_of
from compass_sb3.experiment import Experiment
from compass_sb3.model_files import load_model
from compass_sb3.process import first_interrupt_only
from compass_sb3.zoo import algorithm


def train(
    experiment: Experiment,
    tensorboard_log: str | None = None,
    eval_freq: int = 25_000,
    eval_episodes: int = 5,
    save_freq: int = -1,
    trained_agent: Path | None = None,
    num_cpus: int = 0,
    ray_workers: int | None = None,
    ray_address: str | None = None,
    progress: bool = False,
    verbose: int = 1,
) -> Path:
    """Build the env and the model, train, save; returns the run folder.

    The run folder appears only once the env and the model are built, so a refused run leaves none; a run
    interrupted (Ctrl-C) during training saves the model trained so far.

    :param experiment: what to train
    :param tensorboard_log: TensorBoard log folder (None: none)
    :param eval_freq: evaluate every this many agent steps (<= 0: never)
    :param eval_episodes: team episodes per evaluation
    :param save_freq: checkpoint every this many agent steps (<= 0: never)
    :param trained_agent: a model file to continue training (its architecture stays as trained; checked and loaded
        by :func:`compass_sb3.model_files.load_model`, which runs no pickled code of the file)
    :param num_cpus: env worker processes (0 or 1: in this process)
    :param ray_workers: step the env copies in this many Ray actors (None: the block's ``ray_workers``, if any)
    :param ray_address: their Ray cluster (None: the block's ``ray_address``, or a Ray started on this machine)
    :param progress: show a progress bar
    :param verbose: verbosity (0, 1, 2)
    """
    algo = algorithm(experiment.algo)
    config = experiment.hyperparameters
    if trained_agent is not None and not Path(trained_agent).is_file():
        raise ValueError(f"-i: no such model file {trained_agent}")
    ray_workers = config.ray_workers if ray_workers is None else ray_workers
    ray_address = config.ray_address if ray_address is None else ray_address
    vec_env = experiment.make_vec_env(num_cpus=num_cpus, ray_workers=ray_workers, ray_address=ray_address)
    try:
        if trained_agent is not None:
            # As the zoo: the config's hyperparameters and the seed apply to the loaded model (without seed, SB3's
            # load would reseed the env copies with the saved seed); its architecture stays as trained.
            continued = {key: value for key, value in config.algo_kwargs.items() if key != "policy_kwargs"}
            model = load_model(trained_agent, env=vec_env, tensorboard_log=tensorboard_log, verbose=verbose,
                               seed=experiment.seed, **continued)  # fmt: skip
            if tensorboard_log:
                # The events go on in the resumed run's own folder when it is under this -tb (or, when its -tb has
                # gone, moved with the logs, in the folder of its name here); else in a new run: SB3 alone would go
                # on in the newest run there, which may be another experiment's.
                resumed = tensorboard_run_of(Path(trained_agent), experiment.env_id)
                root = Path(tensorboard_log)
                if resumed is not None and not resumed.parent.exists():
                    resumed = root / resumed.name
                if resumed is not None and resumed.parent.resolve() == root.resolve() and resumed.is_dir():
                    outputs = ["stdout", "tensorboard"] if verbose else ["tensorboard"]
                    model.set_logger(configure(str(resumed), outputs))
                else:  # a new run, named and set up as SB3 does for a fresh learn()
                    model.set_logger(configure_logger(verbose, tensorboard_log, experiment.env_id))
        else:
            model = algo(config.policy, vec_env, tensorboard_log=tensorboard_log, seed=experiment.seed,
                         verbose=verbose, **config.algo_kwargs)  # fmt: skip
        save_path = experiment.next_run_folder()
        options = dict(tensorboard_log=tensorboard_log, eval_freq=eval_freq, eval_episodes=eval_episodes,
                       save_freq=save_freq, trained_agent=trained_agent, num_cpus=num_cpus, ray_workers=ray_workers,
                       ray_address=ray_address)  # fmt: skip
        experiment.write_record(save_path, {**options, "verbose": verbose})
        callbacks = make_callbacks(
            experiment, save_path, vec_env.num_envs, eval_freq, eval_episodes, save_freq, verbose
        )
    except BaseException:
        vec_env.close()
        raise
    if verbose:
        print(f"Saving to {save_path}")
    start = model.num_timesteps
    with first_interrupt_only("saving the model"):
        try:
            model.learn(experiment.n_timesteps, callback=callbacks, progress_bar=progress,
                        tb_log_name=experiment.env_id, reset_num_timesteps=trained_agent is None)  # fmt: skip
        except KeyboardInterrupt:
            print("Interrupted: saving the model", file=sys.stderr)
        except BaseException:
            if model.num_timesteps > start:  # keep what was trained; a run that failed in its set-up saves nothing
                model.save(save_path / f"{experiment.env_id}.zip")
            raise
        finally:
            vec_env.close()
            close_eval_envs(callbacks)
        model.save(save_path / f"{experiment.env_id}.zip")
    return save_path
