"""A rollout buffer whose minibatches keep the M agents of each team decision together."""

from __future__ import annotations

from collections.abc import Generator

import numpy as np
import torch
from stable_baselines3.common.buffers import DictRolloutBuffer
from stable_baselines3.common.type_aliases import DictRolloutBufferSamples
from stable_baselines3.common.vec_env import VecNormalize


class TeamDictRolloutBuffer(DictRolloutBuffer):
    """SB3's ``DictRolloutBuffer`` with minibatches made of whole teams.

    The buffer's arrays are (n_steps, n_envs, ...), and env index ``e * M + j`` is agent ``j`` of env copy ``e``. The
    minibatches shuffle whole team decisions ``(e, step)`` and lay out each as its M agents in consecutive rows, which
    lets ``CompassPolicy`` encode each team once. Samples are read from the arrays as they were filled: unlike SB3's,
    ``get`` does not first copy the whole buffer into an env-major order (hundreds of MB of node tensors per rollout),
    and each minibatch is copied once, by the indexing, not a second time into torch.

    :param team_size: M, agents per env copy; ``n_envs`` and the batch size must be multiples of it
    (other parameters as ``DictRolloutBuffer``)
    """

    def __init__(self, *args, team_size: int = 1, **kwargs) -> None:
        self.team_size = team_size
        super().__init__(*args, **kwargs)
        if self.n_envs % team_size:
            raise ValueError(f"n_envs ({self.n_envs}) must be a multiple of team_size ({team_size})")

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        episode_start: np.ndarray,
        value: torch.Tensor,
        log_prob: torch.Tensor,
    ) -> None:
        """SB3's ``add``, with each observation copied once, into the buffer (SB3 copies it first with ``np.array``:
        megabytes of node tensors per step)."""
        for key, stored in self.observations.items():
            stored[self.pos] = np.reshape(obs[key], stored.shape[1:])  # (a Discrete space's (n_envs,) too, as SB3's)
        self.actions[self.pos] = action.reshape((self.n_envs, self.action_dim))
        self.rewards[self.pos] = reward
        self.episode_starts[self.pos] = episode_start
        self.values[self.pos] = value.cpu().numpy().flatten()
        self.log_probs[self.pos] = log_prob.reshape(-1).cpu().numpy()
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True

    def get(self, batch_size: int | None = None) -> Generator[DictRolloutBufferSamples, None, None]:  # type: ignore[override]
        assert self.full, "the buffer is read only once it is full"
        n_samples = self.buffer_size * self.n_envs
        if batch_size is not None and batch_size % self.team_size:
            raise ValueError(f"batch_size ({batch_size}) must be a multiple of the team size ({self.team_size})")
        teams = np.random.permutation(n_samples // self.team_size)  # noqa: NPY002 - SB3 seeds the global RNG
        copy, step = np.divmod(teams, self.buffer_size)
        envs = (copy[:, None] * self.team_size + np.arange(self.team_size)).ravel()
        steps = np.repeat(step, self.team_size)
        batch_size = n_samples if batch_size is None else batch_size
        for start in range(0, n_samples, batch_size):
            yield self._get_samples(np.stack([steps[start : start + batch_size], envs[start : start + batch_size]]))

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> DictRolloutBufferSamples:
        """The samples at ``batch_inds``: (2, B) rows of steps and env indices."""
        at = (batch_inds[0], batch_inds[1])
        return DictRolloutBufferSamples(
            observations={key: self.to_torch(obs[at], copy=False) for key, obs in self.observations.items()},
            # float32 actions, as SB3's
            actions=self.to_torch(self.actions[at].astype(np.float32, copy=False), copy=False),
            old_values=self.to_torch(self.values[at], copy=False),
            old_log_prob=self.to_torch(self.log_probs[at], copy=False),
            advantages=self.to_torch(self.advantages[at], copy=False),
            returns=self.to_torch(self.returns[at], copy=False),
        )
