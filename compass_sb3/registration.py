"""The env ids of compass_sb3: the project's own registry, read by ``compass train --env`` and the zoo configs.

An id names a PettingZoo ``ParallelEnv`` setting, not a gymnasium ``Env``, so it lives here and not in gymnasium's
registry (whose ``gymnasium.make`` would refuse it). Each id is also a block name of the zoo configs: the same env
can appear under several ids with different hyperparameters. Resolve an id with :func:`env_constructor`, or with
:func:`resolve_env_kwargs` for every keyword the env is built with.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping
from typing import Any

# The paper's default setting (Section V-A): K, M, N, B.
PAPER_SETTING: dict[str, Any] = dict(n_nodes=200, n_agents=3, n_targets=8, budget=30)
ENV_IDS: dict[str, dict[str, Any]] = {
    "PersistentMonitoring-v0": PAPER_SETTING,
    # The paper's setting again, with hyperparameters sized for CPU training (zoo_configs/).
    "PersistentMonitoringCPU-v0": PAPER_SETTING,
    # A small setting for smoke runs and tests.
    "PersistentMonitoringTiny-v0": dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=10),
}


def _env_constructor() -> Callable[..., Any]:
    from compass_sb3.envs.persistent_monitoring_v0 import PersistentMonitoringEnv

    return PersistentMonitoringEnv


def check_env_id(env_id: str) -> None:
    """Refuse an id that is not in :data:`ENV_IDS`, naming the known ones."""
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown env id {env_id!r}; compass_sb3 registers {sorted(ENV_IDS)}")


def env_keywords() -> dict[str, Any]:
    """Every keyword of ``persistent_monitoring_v0.parallel_env`` with its default."""
    parameters = inspect.signature(_env_constructor()).parameters
    return {name: p.default for name, p in parameters.items()}


def check_env_kwargs(env_kwargs: Mapping[str, Any], where: str = "env_kwargs") -> None:
    """Refuse keywords the env does not take, in one line naming them and ``where`` they came from."""
    unknown = sorted(set(env_kwargs) - set(env_keywords()))
    if unknown:
        raise ValueError(f"{where}: {unknown} are not keywords of persistent_monitoring_v0 (docs/environment.md)")


def resolve_env_kwargs(env_id: str, **env_kwargs: Any) -> dict[str, Any]:
    """Every keyword of the env that ``env_id`` builds: the env's defaults, the id's setting, then ``env_kwargs``."""
    check_env_id(env_id)
    check_env_kwargs(env_kwargs)
    return {**env_keywords(), **ENV_IDS[env_id], **env_kwargs}


def env_constructor(env_id: str, **env_kwargs: Any) -> Callable[[], Any]:
    """A constructor of the ParallelEnv of ``env_id``, its setting updated by ``env_kwargs``."""
    check_env_id(env_id)
    check_env_kwargs(env_kwargs)
    from compass_sb3.envs import persistent_monitoring_v0

    return functools.partial(persistent_monitoring_v0.parallel_env, **{**ENV_IDS[env_id], **env_kwargs})
