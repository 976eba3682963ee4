"""``CompassPPO``: SB3's PPO extended for COMPASS (paper, Section IV-D).

What it adds to ``stable_baselines3.PPO``:

- the paper's reward curriculum: the env reports its reward terms, and a :class:`TeamRewardWrapper` recombines
  them with weights that move with rho = min(num_timesteps / curriculum_steps, 1); ``num_timesteps`` counts agent
  steps, as everywhere in SB3 (one team decision of M agents is M of them);
- an exponentially decayed learning rate, ``learning_rate * lr_decay ** (1 - progress_remaining)``;
- minibatches of whole teams (:class:`TeamDictRolloutBuffer`), so that ``CompassPolicy`` encodes each team
  decision once in training as in rollouts;
- team-level TensorBoard statistics under ``compass/``: the team's episode return (once per team, not M times),
  the reward terms, the curriculum weights, and the paper's metrics from the episodes' last infos;
- :meth:`CompassPPO.act`, which acts for every agent of a PettingZoo env in one call (optionally with distinct
  destinations, :mod:`compass_sb3.team_moves`);
- one torch thread per process on CPU by default (small networks run 3-10x slower on two threads here).
"""

from __future__ import annotations

import inspect
import io
import os
import pathlib
import warnings
from collections import deque
from collections.abc import Iterable, Mapping
from typing import Any, cast

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import obs_as_tensor, safe_mean
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, is_vecenv_wrapped

from compass_sb3.buffers import TeamDictRolloutBuffer
from compass_sb3.curriculum import REWARD_TERMS, LinearCurriculum, TeamRewardWrapper
from compass_sb3.envs.persistent_monitoring_v0 import EPISODE_METRICS, MAX_REWARD_WEIGHT, PAPER_FINAL_REWARD_WEIGHTS
from compass_sb3.files import atomic_path
from compass_sb3.model_files import check_shipped, rebuilt_entries
from compass_sb3.policies import CompassPolicy, ObservationLayout
from compass_sb3.policies.layout import fit_problem, targets_from_node_features
from compass_sb3.team_moves import draw_team_moves
from compass_sb3.validation import MAX_SEED, is_bool, is_integer, is_real, is_seed, require

# Team episodes whose statistics are averaged in the logs (SB3's ep_info_buffer keeps 100 too).
STATS_WINDOW = 100


class ExponentialSchedule:
    """``initial * decay ** (1 - progress_remaining)``: from ``initial`` to ``initial * decay`` over training.

    :param initial: the value at the start of training
    :param decay: the factor reached at the end of training
    """

    def __init__(self, initial: float, decay: float) -> None:
        self.initial = initial
        self.decay = decay

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * self.decay ** (1.0 - progress_remaining)

    def __repr__(self) -> str:
        return f"ExponentialSchedule(initial={self.initial}, decay={self.decay})"


# The keywords check_hyperparameters checks: SB3's own fail late (an assertion, a first rollout) or not at all.
CHECKED_HYPERPARAMETERS = (
    "learning_rate", "clip_range", "n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "ent_coef", "vf_coef",
    "max_grad_norm", "lr_decay", "curriculum", "curriculum_steps", "reward_weights", "reward_scale", "torch_threads",
)  # fmt: skip


# SB3's keywords (of ``**kwargs``) that check_hyperparameters checks when they are given: SB3 takes any value of them
# (or fails late, naming none).
CHECKED_SB3_KEYWORDS = ("target_kl", "normalize_advantage", "seed", "clip_range_vf", "verbose", "tensorboard_log",
                        "stats_window_size")  # fmt: skip
# Constructor keywords that SB3 reads only while building (no attribute of that name): load cannot change them.
CONSTRUCTION_ONLY_KEYWORDS = ("monitor_wrapper", "stats_window_size", "support_multi_env", "supported_action_spaces")
# With the env's cap on each reward weight, rewards stay far inside float32 (the env's MAX_REWARD_WEIGHT).
MAX_REWARD_SCALE = 1e6


def check_hyperparameters(values: dict[str, Any]) -> None:
    """Raise ``ValueError`` naming the first of ``values`` (keywords of :class:`CompassPPO`) out of its range."""
    for name in ("learning_rate", "clip_range"):
        value = values[name]
        require(name, value, callable(value) or (is_real(value) and value > 0), "a number > 0 or a schedule")
    for name, smallest in (("n_steps", 1), ("batch_size", 2), ("n_epochs", 1)):
        require(name, values[name], is_integer(values[name]) and values[name] >= smallest, f"an integer >= {smallest}")
    for name in ("gamma", "gae_lambda"):
        require(name, values[name], is_real(values[name]) and 0 <= values[name] <= 1, "a number in [0, 1]")
    for name in ("ent_coef", "vf_coef"):
        require(name, values[name], is_real(values[name]) and values[name] >= 0, "a number >= 0")
    max_grad_norm = values["max_grad_norm"]
    require("max_grad_norm", max_grad_norm, (is_real(max_grad_norm) or max_grad_norm == float("inf"))
            and max_grad_norm > 0, "a number > 0 (inf: no clipping)")  # fmt: skip
    lr_decay = values["lr_decay"]
    require("lr_decay", lr_decay, is_real(lr_decay) and 0 < lr_decay <= 1, "a number in (0, 1]")
    require("curriculum", values["curriculum"], isinstance(values["curriculum"], bool), "True or False")
    curriculum_steps = values["curriculum_steps"]
    require("curriculum_steps", curriculum_steps, is_integer(curriculum_steps) and curriculum_steps >= 1,
            "an integer >= 1")  # fmt: skip
    weights = values["reward_weights"]
    require("reward_weights", weights,
            isinstance(weights, (list, tuple)) and len(weights) == 3
            and all(is_real(w) and 0 <= w <= MAX_REWARD_WEIGHT for w in weights),
            f"three numbers in [0, {MAX_REWARD_WEIGHT:g}]")  # fmt: skip
    reward_scale = values["reward_scale"]
    require("reward_scale", reward_scale, is_real(reward_scale) and 0 < reward_scale <= MAX_REWARD_SCALE,
            f"a number in (0, {MAX_REWARD_SCALE:g}]")  # fmt: skip
    threads = values["torch_threads"]
    require("torch_threads", threads, threads is None or (is_integer(threads) and threads >= 1),
            "None or an integer >= 1")  # fmt: skip
    if "target_kl" in values:
        target_kl = values["target_kl"]
        require("target_kl", target_kl, target_kl is None or (is_real(target_kl) and target_kl > 0),
                "None or a number > 0")  # fmt: skip
    if "normalize_advantage" in values:
        normalize = values["normalize_advantage"]
        require("normalize_advantage", normalize, isinstance(normalize, bool), "True or False")
    if "seed" in values:
        seed = values["seed"]
        require("seed", seed, seed is None or is_seed(seed),
                f"None or an integer in [0, {MAX_SEED}]")  # fmt: skip
    if "clip_range_vf" in values:
        clip_vf = values["clip_range_vf"]
        require("clip_range_vf", clip_vf, clip_vf is None or callable(clip_vf) or (is_real(clip_vf) and clip_vf > 0),
                "None, a number > 0 or a schedule")  # fmt: skip
    if "verbose" in values:
        verbose = values["verbose"]
        require("verbose", verbose, (is_integer(verbose) or is_bool(verbose)) and verbose in (0, 1, 2), "0, 1 or 2")
    if "tensorboard_log" in values:
        folder = values["tensorboard_log"]
        require("tensorboard_log", folder, folder is None or isinstance(folder, (str, os.PathLike)), "None or a folder")
    if "stats_window_size" in values:
        window = values["stats_window_size"]
        require("stats_window_size", window, is_integer(window) and window >= 1, "an integer >= 1")


def constructor_keywords(algo: type[CompassPPO]) -> set[str]:
    """The keywords ``algo(...)`` takes: its own and those its ``**kwargs`` hands to SB3's constructors.

    :param algo: CompassPPO or a subclass
    """
    names: set[str] = set()
    for klass in algo.__mro__:
        if "__init__" in vars(klass) and klass is not object:
            parameters = inspect.signature(vars(klass)["__init__"]).parameters.values()
            names |= {p.name for p in parameters if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
    return names - {"self", "policy", "env", "_init_setup_model"}


def check_keywords(algo: type[CompassPPO], keywords: dict[str, Any]) -> None:
    """:func:`check_hyperparameters` of ``algo(**keywords)`` before any env exists: the constructor's defaults stand
    for the checked keywords not given (``compass train -optimize`` checks a block's fixed values so, once).

    :param algo: CompassPPO or a subclass
    :param keywords: constructor keywords (others than the checked ones are passed over)
    """
    parameters = inspect.signature(algo.__init__).parameters
    defaults = {name: parameters[name].default for name in CHECKED_HYPERPARAMETERS}
    checked = (*CHECKED_HYPERPARAMETERS, *CHECKED_SB3_KEYWORDS)
    check_hyperparameters({**defaults, **{name: value for name, value in keywords.items() if name in checked}})


class CompassPPO(PPO):
    """PPO with the COMPASS reward curriculum, team statistics and team-grouped minibatches.

    :param policy: "CompassPolicy" (or any SB3 policy for Dict observations)
    :param env: a per-agent vector env from :func:`compass_sb3.make_vec_env` (wrapped in ``VecMonitor`` if not yet)
    :param learning_rate: initial learning rate (paper: 1e-4), or a schedule of progress_remaining
    :param lr_decay: with a float learning rate, the factor it decays to by the end of training (1 = constant)
    :param n_steps: rollout length per env index (paper: T = 100)
    :param batch_size: minibatch size in agent samples; a multiple of M
    :param n_epochs: epochs over each rollout
    :param gamma: discount (paper: 0.99)
    :param gae_lambda: GAE lambda (paper: 0.95)
    :param clip_range: PPO clip (paper: 0.2)
    :param ent_coef: entropy coefficient
    :param vf_coef: value loss coefficient
    :param max_grad_norm: gradient clipping norm
    :param curriculum: apply the paper's reward curriculum (False: fixed ``reward_weights``)
    :param curriculum_steps: agent steps over which rho goes from 0 to 1
    :param reward_weights: fixed (alpha_info, alpha_cov, alpha_path) when ``curriculum`` is False
    :param reward_scale: factor on the team rewards the learner sees; returns of tens make the value loss swamp
        the policy gradient under gradient clipping (the logged returns stay unscaled)
    :param torch_threads: torch threads of this process on CPU (None leaves torch's setting)
    :param rollout_buffer_class: the rollout buffer (default: minibatches of whole teams, ``TeamDictRolloutBuffer``)
    :param rollout_buffer_kwargs: its keywords (``team_size`` is set from the env)
    :param kwargs: the other keywords of ``stable_baselines3.PPO`` (tensorboard_log, policy_kwargs, seed, ...)
    """

    policy_aliases = {**PPO.policy_aliases, "CompassPolicy": CompassPolicy}

    def __init__(
        self,
        policy: str | type[CompassPolicy],
        env: GymEnv | None,
        learning_rate: float | Schedule = 1e-4,
        lr_decay: float = 0.1,
        n_steps: int = 100,
        batch_size: int = 240,
        n_epochs: int = 3,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        ent_coef: float = 0.01,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        curriculum: bool = True,
        curriculum_steps: int = 1_800_000,
        reward_weights: tuple[float, float, float] = PAPER_FINAL_REWARD_WEIGHTS,
        reward_scale: float = 0.1,
        torch_threads: int | None = 1,
        rollout_buffer_class: type[RolloutBuffer] | None = TeamDictRolloutBuffer,
        rollout_buffer_kwargs: dict[str, Any] | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if isinstance(kwargs.get("tensorboard_log"), os.PathLike):  # a Path would be pickled into the model file
            kwargs["tensorboard_log"] = os.fspath(kwargs["tensorboard_log"])
        given = locals()
        check_hyperparameters({**{name: given[name] for name in CHECKED_HYPERPARAMETERS},
                               **{name: kwargs[name] for name in CHECKED_SB3_KEYWORDS if name in kwargs}})  # fmt: skip
        require("env", env, env is not None or not _init_setup_model,
                "a VecEnv from compass_sb3.make_vec_env (None only while CompassPPO.load builds a model)")  # fmt: skip
        self.lr_decay = lr_decay
        self.curriculum = curriculum
        self.curriculum_steps = curriculum_steps
        w_info, w_cov, w_path = reward_weights  # a list from a config file, too
        self.reward_weights = (w_info, w_cov, w_path)
        self.reward_scale = float(reward_scale)
        self.torch_threads = torch_threads
        self.schedule = LinearCurriculum()
        self.team_size = 1
        if env is not None:
            env = self._wrap_team_env(env)
            self.team_size = env.agents_per_env
        if rollout_buffer_class is TeamDictRolloutBuffer:
            rollout_buffer_kwargs = {"team_size": self.team_size, **(rollout_buffer_kwargs or {})}
        with warnings.catch_warnings():
            if not _init_setup_model:  # SB3's load: its batch-size check would read this constructor's defaults
                warnings.filterwarnings("ignore", message="You have specified a mini-batch size", category=UserWarning)
            super().__init__(
                policy,
                # SB3's load passes env=None (BaseAlgorithm's hint allows it, PPO's omits it)
                env,  # type: ignore[arg-type]
                learning_rate=learning_rate,
                n_steps=n_steps,
                batch_size=batch_size,
                n_epochs=n_epochs,
                gamma=gamma,
                gae_lambda=gae_lambda,
                clip_range=clip_range,
                ent_coef=ent_coef,
                vf_coef=vf_coef,
                max_grad_norm=max_grad_norm,
                rollout_buffer_class=rollout_buffer_class,
                rollout_buffer_kwargs=rollout_buffer_kwargs,
                _init_setup_model=_init_setup_model,
                **kwargs,
            )
        self.team_episodes: deque[dict[str, float]] = deque(maxlen=STATS_WINDOW)

    def _setup_model(self) -> None:
        # Here too, not only in __init__: ``load`` sets the saved values and its overrides after construction.
        checked = (*CHECKED_HYPERPARAMETERS, *CHECKED_SB3_KEYWORDS)
        check_hyperparameters({name: getattr(self, name) for name in checked if hasattr(self, name)})
        if self.batch_size % self.team_size:
            raise ValueError(f"batch_size ({self.batch_size}) must be a multiple of M = {self.team_size}")
        if self.torch_threads is not None:
            torch.set_num_threads(self.torch_threads)
        super()._setup_model()

    def _setup_lr_schedule(self) -> None:
        """A number ``learning_rate`` decays exponentially by ``lr_decay`` (also when set on ``load``)."""
        if isinstance(self.learning_rate, (int, float)) and self.lr_decay != 1:
            self.lr_schedule = ExponentialSchedule(float(self.learning_rate), self.lr_decay)
        else:
            super()._setup_lr_schedule()

    def _wrap_team_env(self, env: GymEnv) -> TeamRewardWrapper:
        """``env`` in the team wrapper (its ``team_size`` read from the observation space); the model is unchanged."""
        if not isinstance(env, VecEnv):
            raise ValueError("env must be a VecEnv from compass_sb3.make_vec_env (one index per agent)")
        team_size = ObservationLayout.from_space(env.observation_space).n_agents
        if not is_vecenv_wrapped(env, VecMonitor):
            env = VecMonitor(env)
        return TeamRewardWrapper(env, team_size, self._weights_at(0.0), self.reward_scale)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        if not isinstance(env, TeamRewardWrapper):
            env = self._wrap_team_env(env)
        super().set_env(env, force_reset=force_reset)  # a refused env leaves the model as it was
        self.team_size = env.agents_per_env

    def save(
        self,
        path: str | os.PathLike | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """SB3's ``save``, atomic for paths: a crash mid-save leaves the previous file, never half of a new one."""
        if not isinstance(path, (str, os.PathLike)):
            return super().save(path, exclude, include)
        path = pathlib.Path(path)
        if not path.suffix:
            path = path.with_suffix(".zip")  # as SB3 does
        with atomic_path(path) as tmp:
            super().save(tmp, exclude, include)

    def _excluded_save_params(self) -> list[str]:
        # The last observations of 48 agents are megabytes of node tensors; SB3 resets the env when they are
        # missing, so a model file without them is ten times smaller and continues training all the same.
        return [*super()._excluded_save_params(), "team_episodes", "_last_obs", "_last_original_obs",
                "_last_episode_starts"]  # fmt: skip

    # ----------------------------------------------------------------------------------------- curriculum
    @property
    def progress(self) -> float:
        """rho: training progress of the curriculum, in [0, 1]."""
        return min(self.num_timesteps / self.curriculum_steps, 1.0)

    def _weights_at(self, rho: float) -> tuple[float, float, float]:
        return self.schedule.weights(rho) if self.curriculum else self.reward_weights

    def current_reward_weights(self) -> tuple[float, float, float]:
        """(alpha_info, alpha_cov, alpha_path) in force now."""
        return self._weights_at(self.progress)

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, n_rollout_steps: int
    ) -> bool:
        """SB3's rollout loop, with the curriculum's weights set first and the values of truncated episodes' last
        observations computed in one batch per step (SB3 runs the policy once per agent for them, each time without
        the team grouping: a few percent of a rollout here, where every env copy ends its episodes at the same step).
        """
        team_env = cast(TeamRewardWrapper, env)  # SB3 passes self.env, wrapped by __init__ and set_env
        team_env.set_weights(self.current_reward_weights())
        team_env.reward_scale = self.reward_scale  # (a loaded model's own value, not the constructor default)
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        n_steps = 0
        rollout_buffer.reset()
        callback.on_rollout_start()
        while n_steps < n_rollout_steps:
            with torch.no_grad():
                actions, values, log_probs = self.policy(obs_as_tensor(self._last_obs, self.device))  # type: ignore[arg-type]
            actions = actions.cpu().numpy()
            new_obs, rewards, dones, infos = team_env.step(actions)
            self.num_timesteps += team_env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            actions = actions.reshape(-1, 1)  # a Discrete action space: SB3 stores (n_envs, 1)
            self._bootstrap_truncated(rewards, dones, infos)
            rollout_buffer.add(self._last_obs, actions, rewards, self._last_episode_starts, values, log_probs)  # type: ignore[arg-type]
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones
        with torch.no_grad():
            values = self.policy.predict_values(obs_as_tensor(new_obs, self.device))  # type: ignore[arg-type]
        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _bootstrap_truncated(self, rewards: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        """Add ``gamma * V(last observation)`` to the rewards of episodes cut by a time limit (SB3's bootstrapping)."""
        truncated = [index for index, done in enumerate(dones) if done
                     and infos[index].get("terminal_observation") is not None
                     and infos[index].get("TimeLimit.truncated", False)]  # fmt: skip
        if not truncated:
            return
        last = [infos[index]["terminal_observation"] for index in truncated]
        stacked = {key: np.stack([observation[key] for observation in last]) for key in last[0]}
        with torch.no_grad():
            terminal_values = self.policy.predict_values(obs_as_tensor(stacked, self.device))
        rewards[truncated] += self.gamma * terminal_values.cpu().numpy().reshape(-1)

    # ---------------------------------------------------------------------------------------- statistics
    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: np.ndarray | None = None) -> None:
        super()._update_info_buffer(infos, dones)
        for info in infos[:: self.team_size]:
            if "team_episode" in info:
                self.team_episodes.append({**info["team_episode"], **info.get("episode_metrics", {})})

    def dump_logs(self, iteration: int = 0) -> None:
        if self.team_episodes:
            episodes = list(self.team_episodes)
            self.logger.record("compass/team_return", safe_mean([e["return"] for e in episodes]))
            for name in REWARD_TERMS:
                self.logger.record(f"compass/{name}", safe_mean([e[name] for e in episodes]))
            for name in EPISODE_METRICS:
                values = [e[name] for e in episodes if name in e]
                if values:
                    self.logger.record(f"compass/{name}", safe_mean(values))
        for name, weight in zip(("alpha_info", "alpha_cov", "alpha_path"), self.current_reward_weights(), strict=True):
            self.logger.record(f"compass/{name}", weight)
        self.logger.record("compass/curriculum_progress", self.progress)
        super().dump_logs(iteration)

    def learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "CompassPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> CompassPPO:
        """SB3's ``learn``; TensorBoard runs are named ``CompassPPO_<n>``."""
        whole = is_integer(total_timesteps) or (is_real(total_timesteps) and float(total_timesteps).is_integer())
        require("total_timesteps", total_timesteps, whole and total_timesteps >= 0, "a whole number >= 0 (1e6 too)")
        require("log_interval", log_interval, log_interval is None or (is_integer(log_interval) and log_interval >= 1),
                "None or an integer >= 1")  # fmt: skip
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)

    @classmethod
    def load(  # type: ignore[override]  # SB3's load, with trusted
        cls,
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: torch.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        trusted: bool = False,
        **kwargs: Any,
    ) -> CompassPPO:
        """SB3's ``load``, the file checked first: its pickled entries are rebuilt from their text, never unpickled
        (:mod:`compass_sb3.model_files`), so that a file from others runs no code; a file in ``models/`` must match
        ``models/manifest.json``.

        :param path: the ``.zip`` model file (".zip" may be left out, as in SB3), or a binary file object of it
        :param env: the env to attach (SB3's)
        :param device: torch device (SB3's)
        :param custom_objects: values that replace the file's entries (SB3's)
        :param print_system_info: print the system info saved with the model (SB3's)
        :param force_reset: reset the env before the next ``learn`` (SB3's)
        :param trusted: the file is trusted: SB3's own load, which unpickles its entries (and can run code)
        :param kwargs: constructor keywords to set on the loaded model (a name that is none, or one SB3 reads only
            at construction, is refused)
        """
        require("trusted", trusted, is_bool(trusted), "True or False")
        unknown = sorted(set(kwargs) - constructor_keywords(cls))
        if unknown:
            raise ValueError(f"load: {unknown} are not keywords of {cls.__name__} (see docs/policy.md)")
        fixed = sorted(set(kwargs) & set(CONSTRUCTION_ONLY_KEYWORDS))
        if fixed:
            raise ValueError(f"load: {fixed} take effect at construction only; they cannot be changed on load")
        if not trusted:
            if isinstance(path, (str, os.PathLike)):
                path = pathlib.Path(path)
                if not path.is_file() and path.with_name(path.name + ".zip").is_file():
                    path = path.with_name(path.name + ".zip")
                check_shipped(path)
            custom_objects = {**rebuilt_entries(path, replaced=custom_objects or {}), **(custom_objects or {})}
        return super().load(path, env=env, device=device, custom_objects=custom_objects,
                            print_system_info=print_system_info, force_reset=force_reset, **kwargs)  # fmt: skip

    # ---------------------------------------------------------------------------------------- deployment
    def act(
        self,
        observations: dict[str, dict[str, np.ndarray]],
        deterministic: bool = True,
        distinct_destinations: bool = False,
    ) -> dict[str, int]:
        """Actions for every agent of a PettingZoo env from its per-agent observations, in one call.

        Unlike ``predict``, this does not hold the observations to the training env's shapes: the actor works on
        graphs and teams of other sizes (same number of targets), as the paper's evaluation grid needs.

        :param observations: the env's observations, one entry per agent
        :param deterministic: take each agent's most likely move instead of sampling it
        :param distinct_destinations: the agents choose in turn, each avoiding the nodes its predecessors move to
            (ours, not in the paper; see :mod:`compass_sb3.team_moves`)
        :return: each agent's move
        """
        require("deterministic", deterministic, is_bool(deterministic), "True or False")
        require("distinct_destinations", distinct_destinations, is_bool(distinct_destinations), "True or False")
        self._check_act_observations(observations)
        agents = list(observations)
        stacked = {key: np.stack([observations[agent][key] for agent in agents]) for key in observations[agents[0]]}
        batch = {key: torch.as_tensor(value, device=self.device) for key, value in stacked.items()}
        self.policy.set_training_mode(False)
        with torch.no_grad():
            distribution = self.policy.get_distribution(batch)
            actions: list[int] | np.ndarray
            if distinct_destinations:
                # the env's moves are a Discrete space, whose SB3 distribution is one torch Categorical
                categorical = cast(CategoricalDistribution, distribution).distribution
                probabilities, destinations = categorical.probs.cpu(), stacked["neighbors"]
                actions = draw_team_moves(probabilities, destinations, distinct=True, deterministic=deterministic)
            else:
                actions = distribution.get_actions(deterministic=deterministic).cpu().numpy()
        return {agent: int(action) for agent, action in zip(agents, actions, strict=True)}

    def _check_act_observations(self, observations: dict[str, dict[str, np.ndarray]]) -> None:
        """Refuse observations the network cannot read: none, not the env's dict of observation dicts, arrays of
        other ranks or of different shapes between agents, an agent with no allowed move, or a target count or
        history the model was not trained on (the graph and the team may differ from training, these two may not)."""
        if not isinstance(observations, Mapping):
            raise ValueError("act: observations must be the env's dict of one observation dict per agent, got "
                             f"{type(observations).__name__}")  # fmt: skip
        if not observations:
            raise ValueError("act: observations holds no agent (the episode is over once env.agents is empty)")
        assert isinstance(self.observation_space, spaces.Dict)  # CompassPPO's envs give Dict observations
        first = next(iter(observations))
        for agent, observation in observations.items():
            if not isinstance(observation, Mapping):
                raise ValueError(f"act: observations must map each agent to its observation dict (the env's), but "
                                 f"{agent!r} maps to a {type(observation).__name__}")  # fmt: skip
            for key, space in self.observation_space.spaces.items():
                value, rank = observation.get(key), len(space.shape or ())
                if not isinstance(value, np.ndarray) or value.ndim != rank:
                    got = f"shape {value.shape}" if isinstance(value, np.ndarray) else type(value).__name__
                    raise ValueError(f"act: {key} of {agent} must be an array of {rank} dimensions (the env's), "
                                     f"got {got}")  # fmt: skip
                first_shape = observations[first][key].shape
                if value.shape != first_shape:
                    raise ValueError(f"act: {key} of {agent} is {value.shape}, of {first} {first_shape} (the agents of "
                                     "one env have equal shapes)")  # fmt: skip
            if not observation["action_mask"].any():
                raise ValueError(f"act: the action_mask of {agent} allows no move")
        if not isinstance(self.policy, CompassPolicy):
            return  # SB3's own policies read fixed shapes and check them themselves
        history = observations[first]["node_history"]
        layout = self.policy.layout
        given = (targets_from_node_features(history.shape[-1]), history.shape[-2])
        problem = fit_problem((layout.n_targets, layout.n_slots), given, "env")
        if problem is not None:
            raise ValueError(f"act: {problem}")
