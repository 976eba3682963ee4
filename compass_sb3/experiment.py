"""An experiment: one config block resolved in full, with its seed and its run folder.

:class:`Experiment` is built once, from a zoo-style config file, the block of an env id and overrides, and holds
everything a run depends on: the parsed hyperparameters, every env keyword (the env's defaults, the id's setting,
the block's ``env_kwargs`` and the overrides), the seed and the log folder. It builds the training vec env and the
evaluation env, picks the run folder and writes the record (``config.yml``, ``args.yml``). ``compass train``,
``compass train -optimize``, the demo and scripts of users all start from one::

    experiment = Experiment.from_config("zoo_configs/compass.yml", "PersistentMonitoringTiny-v0", seed=0)
    vec_env = experiment.make_vec_env()
"""

from __future__ import annotations

import importlib.resources
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from compass_sb3.curriculum import TeamRewardWrapper
from compass_sb3.envs.persistent_monitoring_v0 import PAPER_FINAL_REWARD_WEIGHTS
from compass_sb3.files import atomic_path
from compass_sb3.registration import ENV_IDS, check_env_kwargs, env_constructor, resolve_env_kwargs
from compass_sb3.validation import MAX_SEED, is_integer, is_seed
from compass_sb3.vec_env import make_vec_env
from compass_sb3.zoo import Hyperparameters, algorithm, load_hyperparameters

# The packaged copy of zoo_configs/compass.yml (envs/, policies/ and zoo_configs/ install inside compass_sb3).
DEFAULT_CONFIG = Path(str(importlib.resources.files("compass_sb3.zoo_configs") / "compass.yml"))
# Evaluation episodes and the belief picture use seeds this far from the training seed (whose copies use seed + e).
EVAL_SEED_OFFSET = 10_000
IMAGE_SEED_OFFSET = 20_000
# A run folder's checkpoints are <prefix>_<agent steps>_steps.zip (SB3's CheckpointCallback naming).
CHECKPOINT_PREFIX = "rl_model"


@dataclass
class Experiment:
    """One run's settings, resolved in full.

    :param env_id: the env id: the zoo block and the registered setting (:data:`compass_sb3.registration.ENV_IDS`)
    :param algo: the algorithm's name (``compass_ppo``)
    :param config_file: the zoo-style YAML file the block comes from
    :param hyperparameters: the parsed block, overrides applied
    :param env_kwargs: every keyword the env is built with
    :param seed: the run's seed (copy ``e`` of the training env gets ``seed + e``)
    :param n_timesteps: agent steps to train
    :param log_folder: where run folders ``<algo>/<env_id>_<n>`` go
    :param overrides: the ``hyperparams`` and ``env_kwargs`` given over the file's block (for the record)
    :param trust_config: the config file may name any callable (it is code)
    """

    env_id: str
    algo: str
    config_file: Path
    hyperparameters: Hyperparameters
    env_kwargs: dict[str, Any]
    seed: int
    n_timesteps: int
    log_folder: Path = Path("logs")
    overrides: dict[str, Any] = field(default_factory=dict)
    trust_config: bool = False

    @classmethod
    def from_config(
        cls,
        config_file: str | Path = DEFAULT_CONFIG,
        env_id: str = "PersistentMonitoring-v0",
        algo: str = "compass_ppo",
        hyperparams: dict[str, Any] | None = None,
        env_kwargs: dict[str, Any] | None = None,
        seed: int | None = None,
        n_timesteps: int | None = None,
        log_folder: str | Path = "logs",
        trust_config: bool = False,
    ) -> Experiment:
        """Read the block of ``env_id`` in ``config_file`` and resolve it.

        :param config_file: a zoo-format YAML file
        :param env_id: the block (and registered setting) to use
        :param algo: the algorithm's name
        :param hyperparams: keys that replace the block's (``-params``)
        :param env_kwargs: env keywords over the block's ``env_kwargs`` (``--env-kwargs``)
        :param seed: the run's seed, 0 to :data:`MAX_SEED`; None draws one (and the record keeps it)
        :param n_timesteps: agent steps to train (>= 1); None takes the block's
        :param log_folder: the log folder
        :param trust_config: let the file's ``callback``, ``env_wrapper`` and ``vec_env_wrapper`` name any callable
            (a trusted config is code); otherwise only :data:`compass_sb3.zoo.ALLOWED_CALLABLES`
        """
        algorithm(algo)
        if env_id not in ENV_IDS:
            raise ValueError(f"--env: unknown env id {env_id!r}; compass_sb3 registers {sorted(ENV_IDS)}")
        if seed is not None and not is_seed(seed):
            raise ValueError(f"--seed must be an integer from 0 to {MAX_SEED}, got {seed!r}")
        if n_timesteps is not None and not (is_integer(n_timesteps) and n_timesteps >= 1):
            raise ValueError(f"-n/--n-timesteps must be an integer >= 1, got {n_timesteps!r}")
        if Path(log_folder).exists() and not Path(log_folder).is_dir():
            raise ValueError(f"-f/--log-folder: {log_folder} is a file, not a folder")
        config = load_hyperparameters(config_file, env_id, algo, hyperparams, trusted=trust_config)
        where = f"{config_file}:{env_id}"
        check_env_kwargs(config.env_kwargs, f"{where}: env_kwargs")
        check_env_kwargs(env_kwargs or {}, "--env-kwargs")
        config.env_kwargs.update(env_kwargs or {})
        if seed is None:
            seed = int(np.random.default_rng().integers(MAX_SEED + 1))
        return cls(
            env_id=env_id,
            algo=algo,
            config_file=Path(config_file),
            hyperparameters=config,
            env_kwargs=resolve_env_kwargs(env_id, **config.env_kwargs),
            seed=int(seed),
            n_timesteps=int(n_timesteps) if n_timesteps is not None else config.n_timesteps,
            log_folder=Path(log_folder),
            overrides={"hyperparams": dict(hyperparams or {}), "env_kwargs": dict(env_kwargs or {})},
            trust_config=trust_config,
        )

    @property
    def n_envs(self) -> int:
        """Env copies of the training env (the block's ``n_envs``)."""
        return self.hyperparameters.n_envs

    def env_fn(self, **extra_kwargs: Any) -> Callable[[], Any]:
        """A constructor of one env copy with the experiment's keywords (and ``extra_kwargs``) and env wrappers."""
        constructor = env_constructor(self.env_id, **{**self.env_kwargs, **extra_kwargs})
        wrappers = list(self.hyperparameters.env_wrappers)

        def env_fn() -> Any:
            env = constructor()
            for wrap in wrappers:
                env = wrap(env)
            return env

        return env_fn

    def make_vec_env(
        self,
        n_envs: int | None = None,
        seed: int | None = None,
        num_cpus: int = 0,
        ray_workers: int | None = None,
        ray_address: str | None = None,
    ) -> VecEnv:
        """The per-agent vector env of the block: its env keywords, env and vec-env wrappers.

        :param n_envs: env copies (None: the block's ``n_envs``)
        :param seed: seed of the first reset, copy ``e`` gets ``seed + e`` (None: the experiment's seed)
        :param num_cpus: worker processes (0 or 1: all copies in this process)
        :param ray_workers: step the copies in this many Ray actors instead (docs/scaling.md)
        :param ray_address: the Ray cluster of ``ray_workers`` (None: a Ray started on this machine)
        """
        n_envs = self.n_envs if n_envs is None else n_envs
        seed = self.seed if seed is None else seed
        vec_env: VecEnv
        if ray_workers is None:
            vec_env = make_vec_env(n_envs, seed=seed, num_cpus=num_cpus, env_fn=self.env_fn())
        else:
            vec_env = make_vec_env(n_envs, seed=seed, env_fn=self.env_fn(), backend="ray", num_workers=ray_workers,
                                   ray_address=ray_address)  # fmt: skip
        for wrap in self.hyperparameters.vec_env_wrappers:
            vec_env = wrap(vec_env)
        return vec_env

    def make_eval_env(self) -> TeamRewardWrapper:
        """One env copy (so ``num_envs`` = M), wrapped as the training env is, with the paper's final weights.

        ``eval/mean_reward`` is VecMonitor's episode return, the env's own reward below the wrapper.
        """
        monitored = VecMonitor(self.make_vec_env(1, self.seed + EVAL_SEED_OFFSET))
        return TeamRewardWrapper(monitored, monitored.num_envs, PAPER_FINAL_REWARD_WEIGHTS)

    def config_record(self) -> dict[str, Any]:
        """``config.yml``: the block as written with its overrides, and every env keyword of the run."""
        return {**self.hyperparameters.raw, "env_kwargs": _plain(self.env_kwargs)}

    def next_run_folder(self) -> Path:
        """``<log_folder>/<algo>/<env_id>_<n>`` with the next free ``n``."""
        runs = run_folders(self.log_folder, self.algo, self.env_id)
        n = _run_number(runs[-1]) + 1 if runs else 1
        return self.log_folder / self.algo / f"{self.env_id}_{n}"

    def write_record(self, folder: Path, options: dict[str, Any] | None = None) -> None:
        """Write ``<folder>/<env_id>/config.yml`` and ``args.yml`` (the experiment and ``options`` of the run)."""
        arguments = {
            "algo": self.algo,
            "env": self.env_id,
            "conf_file": str(self.config_file),
            "seed": self.seed,
            "n_timesteps": self.n_timesteps,
            "log_folder": str(self.log_folder),
            "trust_config": self.trust_config,
            **_plain(self.overrides),
            **_plain(options or {}),
        }
        write_yaml(folder / self.env_id / "config.yml", self.config_record())
        write_yaml(folder / self.env_id / "args.yml", arguments)


def run_folders(log_folder: Path, algo: str, env_id: str) -> list[Path]:
    """The run folders ``<log_folder>/<algo>/<env_id>_<n>`` that exist, by ``n`` (the zoo's layout)."""
    runs = [p for p in (log_folder / algo).glob(f"{env_id}_*") if p.name.rsplit("_", 1)[1].isdigit()]
    return sorted(runs, key=_run_number)


def _run_number(folder: Path) -> int:
    return int(folder.name.rsplit("_", 1)[1])


def write_yaml(path: Path, data: Any) -> None:
    """Write YAML atomically."""
    with atomic_path(path) as tmp, tmp.open("w") as stream:
        yaml.safe_dump(data, stream, sort_keys=False)


def _plain(value: Any) -> Any:
    """``value`` as YAML-friendly data: paths as strings, tuples as lists, numpy scalars as numbers."""
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    return value
