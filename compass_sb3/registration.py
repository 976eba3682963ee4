"""Environment ids of compass_sb3, registered in gymnasium's registry so that zoo-style configs and flags resolve.

The entry point builds a PettingZoo ``ParallelEnv``, not a gymnasium ``Env``: resolve an id with
:func:`env_constructor` (the ``compass`` command line does), not with ``gymnasium.make``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import gymnasium
from gymnasium.envs.registration import load_env_creator

ENTRY_POINT = "compass_sb3.envs.persistent_monitoring_v0:parallel_env"
PAPER_SETTING = dict(n_nodes=200, n_agents=3, n_targets=8, budget=30)
# Each id is a zoo config block: the same env can appear under several ids with different hyperparameters.
ENV_IDS: dict[str, dict[str, Any]] = {
    # The paper's default setting (Section V-A).
    "PersistentMonitoring-v0": PAPER_SETTING,
    # The paper's setting again, with hyperparameters sized for CPU training on this project's machines.
    "PersistentMonitoringCPU-v0": PAPER_SETTING,
    # A small setting for smoke runs and tests.
    "PersistentMonitoringTiny-v0": dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=10),
}


def register_envs() -> None:
    """Register every id of :data:`ENV_IDS` (idempotent)."""
    for env_id, kwargs in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=ENTRY_POINT, kwargs=dict(kwargs))


def env_constructor(env_id: str, **env_kwargs: Any) -> Callable[[], Any]:
    """A constructor of the ParallelEnv registered as ``env_id``, its registered keywords updated by ``env_kwargs``."""
    register_envs()
    if env_id not in gymnasium.registry:
        raise ValueError(f"unknown env id {env_id!r}; compass_sb3 registers {sorted(ENV_IDS)}")
    spec = gymnasium.spec(env_id)
    if not isinstance(spec.entry_point, str):  # ours are all "module:function"; another package's id may differ
        raise ValueError(f"env id {env_id!r} has no 'module:function' entry point: {spec.entry_point!r}")
    return functools.partial(load_env_creator(spec.entry_point), **{**spec.kwargs, **env_kwargs})
