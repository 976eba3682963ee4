"""A rollout buffer whose minibatches keep the M agents of each team decision together."""

from __future__ import annotations

from collections.abc import Generator

import numpy as np
from stable_baselines3.common.buffers import DictRolloutBuffer
from stable_baselines3.common.type_aliases import DictRolloutBufferSamples


class TeamDictRolloutBuffer(DictRolloutBuffer):
    """SB3's ``DictRolloutBuffer`` with minibatches made of whole teams.

    After SB3 flattens the buffer (env-major), sample ``(e * M + j) * n_steps + step`` is agent ``j`` of env copy
    ``e`` at ``step``. The minibatches shuffle whole team decisions ``(e, step)`` and lay out each as its M agents
    in consecutive rows, which lets ``CompassPolicy`` encode each team once.

    :param team_size: M, agents per env copy; ``n_envs`` and the batch size must be multiples of it
    (other parameters as ``DictRolloutBuffer``)
    """

    def __init__(self, *args, team_size: int = 1, **kwargs) -> None:
        self.team_size = team_size
        super().__init__(*args, **kwargs)
        if self.n_envs % team_size:
            raise ValueError(f"n_envs ({self.n_envs}) must be a multiple of team_size ({team_size})")

    def get(self, batch_size: int | None = None) -> Generator[DictRolloutBufferSamples, None, None]:  # type: ignore[override]
        assert self.full, "the buffer is read only once it is full"
        n_samples = self.buffer_size * self.n_envs
        if batch_size is not None and batch_size % self.team_size:
            raise ValueError(f"batch_size ({batch_size}) must be a multiple of the team size ({self.team_size})")
        teams = np.random.permutation(n_samples // self.team_size)  # noqa: NPY002 - SB3 seeds the global RNG
        copy, step = np.divmod(teams, self.buffer_size)
        first_agent = copy * self.team_size
        indices = ((first_agent[:, None] + np.arange(self.team_size)) * self.buffer_size + step[:, None]).ravel()
        if not self.generator_ready:
            for key, obs in self.observations.items():
                self.observations[key] = self.swap_and_flatten(obs)
            for name in ("actions", "values", "log_probs", "advantages", "returns"):
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
            self.generator_ready = True
        batch_size = n_samples if batch_size is None else batch_size
        for start in range(0, n_samples, batch_size):
            yield self._get_samples(indices[start : start + batch_size])
