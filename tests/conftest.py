"""Shared helpers for the persistent-monitoring tests: small environments, masked random actions, comparisons."""

from __future__ import annotations

from typing import Any

import numpy as np

from compass_sb3.envs import persistent_monitoring_v0

# Small environments: the graph size does not matter for most checks, and small graphs keep the suite fast.
SMALL_ENV = {"n_nodes": 40, "k_neighbors": 6, "n_agents": 3, "n_targets": 4, "budget": 12}


def make_env(**kwargs: Any) -> persistent_monitoring_v0.PersistentMonitoringEnv:
    """A small parallel environment; keywords override :data:`SMALL_ENV`."""
    return persistent_monitoring_v0.parallel_env(**{**SMALL_ENV, **kwargs})


def masked_actions(rng: np.random.Generator, observations: dict[str, dict[str, np.ndarray]]) -> dict[str, int]:
    """One uniformly random valid action per agent, drawn from its ``action_mask``."""
    return {agent: int(rng.choice(np.flatnonzero(obs["action_mask"]))) for agent, obs in observations.items()}


def run_episode(env, seed: int | None, action_seed: int = 0, reset_seed: bool = True) -> list[tuple]:
    """Play one episode with masked random actions; returns the reset output followed by every step's output."""
    rng = np.random.default_rng(action_seed)
    observations, infos = env.reset(seed=seed) if reset_seed else env.reset()
    transcript = [(observations, infos)]
    while env.agents:
        actions = masked_actions(rng, observations)
        result = env.step(actions)
        transcript.append((actions, *result))
        observations = result[0]
    return transcript


def assert_tree_equal(a: Any, b: Any, path: str = "") -> None:
    """Exact equality of nested dicts / lists / tuples of arrays and scalars (dtypes included for arrays)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{path}: keys {a.keys()} != {b.keys()}"
        for key in a:
            assert_tree_equal(a[key], b[key], f"{path}/{key}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), f"{path}: lengths differ"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_tree_equal(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, f"{path}: {type(b)} / dtype differs"
        np.testing.assert_array_equal(a, b, err_msg=path)
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def trees_equal(a: Any, b: Any) -> bool:
    try:
        assert_tree_equal(a, b)
    except AssertionError:
        return False
    return True
