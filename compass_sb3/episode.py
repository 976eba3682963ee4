"""One team episode, played the same way everywhere: evaluation, ``compass enjoy``, training callbacks, benchmarks.

A team policy is any object with ``act(observations) -> {agent: action}``; :class:`TeamPolicy` adds ``reset``, called
once per episode with the first observations and the episode's seed. The loop needs neither torch nor SB3: a
learned model enters through :class:`ModelTeamPolicy`, which only calls the model's ``act``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

Observations = dict[str, dict[str, np.ndarray]]
Actions = dict[str, int]


class TeamPolicy:
    """A policy for all agents of a team: ``reset`` at the start of an episode, then ``act`` every step."""

    def reset(self, observations: Observations, seed: int | None = None) -> None:
        """Start an episode (the default keeps nothing)."""

    def act(self, observations: Observations) -> Actions:
        """One action index per agent (into its ``neighbors`` row) for this step's observations."""
        raise NotImplementedError


class ActingModel(Protocol):
    """What :class:`ModelTeamPolicy` needs of a model: ``CompassPPO.act``."""

    def act(self, observations: Observations, deterministic: bool = ..., distinct_destinations: bool = ...) -> Actions:
        """Actions of every agent."""
        ...


class ModelTeamPolicy(TeamPolicy):
    """A trained model (``CompassPPO``) as a team policy.

    :param model: the model; its ``act`` draws the team's moves
    :param deterministic: take each agent's most likely move instead of sampling
    :param distinct_destinations: draw the agents' moves in turn, each avoiding its teammates' destinations
    """

    def __init__(self, model: ActingModel, deterministic: bool = False, distinct_destinations: bool = False) -> None:
        self.model = model
        self.deterministic = deterministic
        self.distinct_destinations = distinct_destinations

    def act(self, observations: Observations) -> Actions:
        """The model's moves for this step."""
        return self.model.act(
            observations, deterministic=self.deterministic, distinct_destinations=self.distinct_destinations
        )


@dataclass
class EpisodeResult:
    """What one episode gave.

    :param team_return: sum of the team reward over the episode
    :param episode_metrics: the env's ``info["episode_metrics"]`` at the end
    :param step_metrics: the env's ``info["metrics"]`` after the reset and after every step (when it reports them:
        ``track_metrics=True``)
    :param decision_seconds: wall time of each call of the policy's ``act``
    """

    team_return: float = 0.0
    episode_metrics: dict[str, float] = field(default_factory=dict)
    step_metrics: list[dict[str, float]] = field(default_factory=list)
    decision_seconds: list[float] = field(default_factory=list)

    @property
    def steps(self) -> int:
        """Decision steps played."""
        return len(self.decision_seconds)


def play_episode(
    env: Any, policy: TeamPolicy | Any, seed: int | None, on_step: Callable[[Any], None] | None = None
) -> EpisodeResult:
    """Reset ``env`` with ``seed`` and play ``policy`` until no agent is left.

    :param env: a PettingZoo ``ParallelEnv`` of ``persistent_monitoring_v0`` (reports the team reward to every agent)
    :param policy: a :class:`TeamPolicy`, or any object with ``act(observations)``
    :param seed: seed of the reset, and of the policy's ``reset`` (None: drawn by the env)
    :param on_step: called with the env after the reset and after every step (a frame of ``env.render()``, say)
    :return: the episode's return, metrics and decision times
    """
    observations, infos = env.reset(seed=seed)
    reporter = env.possible_agents[0]  # every agent gets the same team reward and metrics
    if hasattr(policy, "reset"):
        policy.reset(observations, seed=seed)
    result = EpisodeResult()
    _record_step(result, infos[reporter])
    if on_step is not None:
        on_step(env)
    while env.agents:
        start = time.perf_counter()
        actions = policy.act(observations)
        result.decision_seconds.append(time.perf_counter() - start)
        observations, rewards, _, _, infos = env.step(actions)
        result.team_return += float(rewards[reporter])
        _record_step(result, infos[reporter])
        if on_step is not None:
            on_step(env)
    result.episode_metrics = dict(infos[reporter].get("episode_metrics", {}))
    return result


def _record_step(result: EpisodeResult, info: dict[str, Any]) -> None:
    if "metrics" in info:
        result.step_metrics.append(dict(info["metrics"]))
