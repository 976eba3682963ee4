"""One evaluation run: what it is (:class:`RunSpec`), its method's team policy, and the episode that gives its row.

:func:`evaluate_run` is what an Executor's workers run: module-level, its arguments picklable. The episode itself is
:func:`compass_sb3.episode.play_episode`, the loop every command plays.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from compass_sb3.envs.persistent_monitoring_v0 import EPISODE_METRICS, parallel_env
from compass_sb3.episode import ModelTeamPolicy, Observations, TeamPolicy, play_episode
from compass_sb3.evaluation.methods import is_learned, method_env_kwargs

# The columns of runs.csv: a run's keys, its seed, the env's EPISODE_METRICS, the team return, the time per team
# decision and Avg Unc at every step.
RESULT_COLUMNS = (
    "method", "n_nodes", "n_agents", "n_targets", "budget", "run", "seed",
    "avg_unc", "jsd", "rmse", "min_visits", "avg_visits", "team_return", "inference_ms", "unc_over_time",
)  # fmt: skip
# A run's identity in runs.csv: a resumed evaluation skips the runs whose keys are there.
KEY_COLUMNS = ("method", "n_nodes", "n_agents", "n_targets", "budget", "run")


@dataclass(frozen=True)
class RunSpec:
    """One evaluation episode.

    :param method: the method (or variant) that plays it
    :param n_nodes: graph size K
    :param n_agents: team size M
    :param n_targets: targets N
    :param budget: decision steps B
    :param run: the run's index in its setting
    :param seed: seed of the env, of a heuristic's and of a learned policy's draws
    :param extra_env_kwargs: the evaluation's own env keywords (``--env-kwargs``), the same for every run
    :param distinct_destinations: how a learned team draws its moves (see :mod:`compass_sb3.team_moves`)
    """

    method: str
    n_nodes: int
    n_agents: int
    n_targets: int
    budget: int
    run: int
    seed: int
    extra_env_kwargs: tuple[tuple[str, Any], ...] = ()
    distinct_destinations: bool = False

    def key(self) -> tuple:
        """The run's identity in ``runs.csv`` (the columns of :data:`KEY_COLUMNS`)."""
        return (self.method, self.n_nodes, self.n_agents, self.n_targets, self.budget, self.run)

    def env_kwargs(self) -> dict[str, Any]:
        """The keywords of the run's env: the evaluation's, the method's own and the setting's size."""
        size = dict(n_nodes=self.n_nodes, n_agents=self.n_agents, n_targets=self.n_targets, budget=self.budget)
        return {**dict(self.extra_env_kwargs), **method_env_kwargs(self.method), **size}


def spec_fields(spec: RunSpec) -> dict[str, Any]:
    """The columns a run spec fills in ``runs.csv`` and ``errors.csv`` (what all runs of a folder share is not one)."""
    fields = asdict(spec)
    del fields["extra_env_kwargs"], fields["distinct_destinations"]
    return fields


@functools.cache
def load_model(path: str) -> Any:
    """A ``CompassPPO`` per process, loaded once (by :func:`compass_sb3.model_files.load_model`: no pickled code of
    the file runs), on the CPU with one torch thread."""
    import torch

    from compass_sb3.model_files import load_model as load_checked_model

    torch.set_num_threads(1)
    return load_checked_model(path, device="cpu")


class SeededModelTeamPolicy(ModelTeamPolicy):
    """A model that samples its moves from torch's RNG, seeded with each episode's seed.

    Seeding per episode (after loading, which seeds torch too) makes a run's result independent of what its process
    ran before, so resumed or re-scheduled runs agree. The RNG is torch's global one: one learned episode at a time
    per process.
    """

    def reset(self, observations: Observations, seed: int | None = None) -> None:
        """Seed torch's RNG with the episode's seed (None: leave it)."""
        if seed is not None:
            import torch

            torch.manual_seed(seed)


def make_team_policy(method: str, model_path: str | None, distinct_destinations: bool = False) -> TeamPolicy:
    """The team policy of a method: a heuristic, or a learned method's model sampling its moves.

    :param method: a method or a variant of a learned one
    :param model_path: the model file of a learned method (unused for a heuristic)
    :param distinct_destinations: a learned team draws its moves in turn, each agent avoiding its teammates'
        destinations (heuristics choose as they do)
    """
    if not is_learned(method):
        from compass_sb3.baselines import HEURISTICS

        if method not in HEURISTICS:  # a heuristic has no variants (METHOD:TAG names another model of a learned one)
            raise ValueError(f"method must be a heuristic {sorted(HEURISTICS)} or a learned method, got {method!r}")
        return HEURISTICS[method]()
    if model_path is None:
        raise ValueError(f"{method} is a learned method: it needs a model file")
    return SeededModelTeamPolicy(load_model(model_path), distinct_destinations=distinct_destinations)


def evaluate_run(spec: RunSpec, model_path: str | None) -> dict[str, Any]:
    """Play one episode and return its row of ``runs.csv`` (``unc_over_time``: Avg Unc at every decision step).

    :param spec: the episode
    :param model_path: the model file of a learned method (None for a heuristic)
    """
    policy = make_team_policy(spec.method, model_path, spec.distinct_destinations)
    env = parallel_env(**spec.env_kwargs(), track_metrics=True)
    try:
        episode = play_episode(env, policy, spec.seed)
    finally:
        env.close()
    return {
        **spec_fields(spec),
        **{name: episode.episode_metrics[name] for name in EPISODE_METRICS},
        "team_return": episode.team_return,
        "inference_ms": 1e3 * float(np.mean(episode.decision_seconds)),
        "unc_over_time": " ".join(f"{step['avg_unc']:.5f}" for step in episode.step_metrics),
    }
