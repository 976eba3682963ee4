"""The paper's reward curriculum and the vector-env wrapper that applies it during training.

The env reports its reward terms (IG, CP, PP) in every step's info; training recombines them with weights that
move linearly with the training progress rho (paper, Section IV-B):
``alpha_info = 3.0 - 1.5 rho``, ``alpha_cov = 0.1 + 0.3 rho``, ``alpha_path = 0.05 + 0.05 rho``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

REWARD_TERMS = ("info_gain", "coverage_penalty", "path_penalty")
# R = alpha_info * IG - alpha_cov * CP - alpha_path * PP.
REWARD_SIGNS = np.array([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class LinearCurriculum:
    """Reward weights ``start + slope * rho`` for (info, cov, path); the defaults are the paper's."""

    start: tuple[float, float, float] = (3.0, 0.1, 0.05)
    slope: tuple[float, float, float] = (-1.5, 0.3, 0.05)

    def weights(self, rho: float) -> tuple[float, float, float]:
        """(alpha_info, alpha_cov, alpha_path) at progress ``rho`` (rho is clipped to [0, 1])."""
        rho = min(max(rho, 0.0), 1.0)
        return tuple(a + b * rho for a, b in zip(self.start, self.slope, strict=True))  # type: ignore[return-value]


class TeamRewardWrapper(VecEnvWrapper):
    """Rewards recombined from the env's reward terms with the current weights, and team episode statistics.

    When the episode of env copy ``e`` ends, the info of its first agent (index ``e * M``) gets ``team_episode``:
    the team's return under the weights of this wrapper, the summed reward terms, and the length.

    :param venv: the per-agent vector env (agents of copy ``e`` at ``e * M .. e * M + M - 1``)
    :param agents_per_env: M
    :param weights: initial (alpha_info, alpha_cov, alpha_path)
    :param reward_scale: factor on the rewards the learner sees (``team_episode`` reports unscaled returns)
    """

    def __init__(
        self, venv: VecEnv, agents_per_env: int, weights: tuple[float, float, float], reward_scale: float = 1.0
    ) -> None:
        super().__init__(venv)
        self.reward_scale = reward_scale
        if venv.num_envs % agents_per_env:
            raise ValueError(f"num_envs ({venv.num_envs}) must be a multiple of agents_per_env ({agents_per_env})")
        self.agents_per_env = agents_per_env
        self.weights = np.asarray(weights, dtype=np.float64)
        n_copies = venv.num_envs // agents_per_env
        self._returns = np.zeros(n_copies)
        self._terms = np.zeros((n_copies, len(REWARD_TERMS)))
        self._lengths = np.zeros(n_copies, dtype=np.int64)

    def set_weights(self, weights: tuple[float, float, float]) -> None:
        """The reward weights (w_info, w_cov, w_path) of the following steps."""
        self.weights = np.asarray(weights, dtype=np.float64)

    def reset(self) -> VecEnvObs:
        """Reset the envs and the team-episode statistics."""
        self._returns[:] = 0.0
        self._terms[:] = 0.0
        self._lengths[:] = 0
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        observations, _, dones, infos = self.venv.step_wait()
        firsts = range(0, self.num_envs, self.agents_per_env)
        terms = np.array([[infos[i][name] for name in REWARD_TERMS] for i in firsts])
        team_rewards = terms @ (self.weights * REWARD_SIGNS)
        self._returns += team_rewards
        self._terms += terms
        self._lengths += 1
        for e, i in enumerate(firsts):
            if dones[i]:
                infos[i]["team_episode"] = {
                    "return": float(self._returns[e]),
                    "length": int(self._lengths[e]),
                    **{name: float(total) for name, total in zip(REWARD_TERMS, self._terms[e], strict=True)},
                }
                self._returns[e] = 0.0
                self._terms[e] = 0.0
                self._lengths[e] = 0
        rewards = np.repeat(self.reward_scale * team_rewards, self.agents_per_env).astype(np.float32)
        return observations, rewards, dones, infos
