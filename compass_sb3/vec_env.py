"""A per-agent Stable-Baselines3 ``VecEnv`` over copies of a PettingZoo ParallelEnv, built from SuperSuit's vectors.

Each env copy becomes ``M`` SB3 "envs", one per agent: agent ``j`` of env copy ``e`` sits at index ``e * M + j``.
The copies are stepped by SuperSuit's ``MarkovVectorEnv`` (agents to vector) inside ``ConcatVecEnv`` (one process)
or ``ProcConcatVec`` (``num_cpus`` worker processes). :class:`CompassVecEnv` is the thin SB3 adapter on top, and it
fixes what SuperSuit 3.11's own ``concat_vec_envs_v1`` + ``SB3VecEnvWrapper`` get wrong (docs/design_notes.md):

- **distinct copies**: SuperSuit cloudpickles one env instance; here every copy is built by its own constructor.
- **distinct seeds**: ``seed(s)`` makes the next ``reset()`` seed copy ``e`` with ``s + e`` (SB3's convention), with
  ``num_cpus`` 0 or > 1 alike (SuperSuit's processes would reuse seeds: process ``p`` adds ``p``, then its copies
  add their local index).
- **truncation**: an episode that ends by truncation sets ``info["TimeLimit.truncated"] = True`` so that SB3
  bootstraps the value of the last state (SuperSuit never sets it).
- **info dicts**: one fresh dict per index (SuperSuit's processes return one shared empty dict for many indices).
- **reset infos**: ``reset_infos`` holds one flat dict per index (SuperSuit's processes nest them per process),
  and, as in SB3's own vec envs, an automatic reset at an episode's end writes its infos there instead of into the
  last step's infos (SuperSuit merges them, so that a key both share, such as ``metrics``, showed the new episode).
- **worker processes at exit**: SuperSuit's workers are not daemons, so a script that ends (or crashes) without
  ``close()`` hung at exit while ``multiprocessing`` waited for them; the env copies still open are closed first.
- **observations joined in one copy** per key at each level (SuperSuit fills zeroed buffers, iterating over every
  index's observation): the same arrays, bit for bit.
- **render_mode** and ``get_attr``/``set_attr``/``env_method``: answered here (in one process they reach the
  PettingZoo env of each index; across processes only ``render_mode`` can be answered).

``make_vec_env(..., backend="ray")`` puts the copies in Ray actors instead (:mod:`compass_sb3.ray_vec_env`, each
actor holds a :class:`CompassVecEnv` of its chunk); this module does not import Ray.
"""

from __future__ import annotations

import atexit
import functools
import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn
from supersuit.vector import ConcatVecEnv, MarkovVectorEnv, ProcConcatVec

from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.process import limit_blas_threads
from compass_sb3.validation import is_choice, is_integer, require

if TYPE_CHECKING:
    from compass_sb3.ray_vec_env import RayVecEnv

ParallelEnvFactory = Callable[[], ParallelEnv]
# Where make_vec_env steps the copies: SuperSuit's vectors here or in worker processes, or Ray actors.
VEC_ENV_BACKENDS = ("local", "ray")
# Vec envs with worker processes not closed yet; closed at exit, before multiprocessing joins their workers (atexit
# runs its handlers last-registered first, and multiprocessing registered its own when SuperSuit imported it).
_OPEN_WITH_WORKERS: weakref.WeakSet[CompassVecEnv] = weakref.WeakSet()


@atexit.register
def _close_open_vec_envs() -> None:
    for vec_env in list(_OPEN_WITH_WORKERS):
        vec_env.close()


# Carries an automatic reset's infos inside the last step's infos from the copies up to CompassVecEnv.
AUTO_RESET_INFO_KEY = "_compass_auto_reset_info"


def checked_seed(seed: int | None) -> int:
    """The base seed of the next reset: ``seed`` checked, or one drawn from numpy's global RNG when None."""
    if seed is None:
        seed = int(np.random.randint(0, 2**31 - 1))  # noqa: NPY002 - as SB3, so that its global seeding applies
    # Checked here, not at reset (gymnasium's error there would not say which seed): int() would cut 2.7 to 2.
    require("seed", seed, is_integer(seed) and seed >= 0, "None or an integer >= 0")
    return int(seed)


def one_options(options: list[dict] | dict | None) -> dict | None:
    """The one options dict of every copy (SuperSuit passes one dict down); a list must repeat the same dict."""
    if isinstance(options, list):
        if any(opt != options[0] for opt in options):
            raise ValueError("options must be the same for every index (SuperSuit passes one dict to all copies)")
        options = options[0]
    return options


class NextResetSettings:
    """``seed`` and ``set_options`` of both per-agent vec envs: kept for the next ``reset()`` (SB3's protocol).

    The class using it sets ``agents_per_env`` (M) and ``num_envs``, and starts ``_next_seed`` and ``_next_options``
    at None.
    """

    agents_per_env: int
    num_envs: int
    _next_seed: int | None
    _next_options: dict | None

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the next ``reset()``: env copy ``e`` gets ``seed + e``. Returns the seed of each index."""
        self._next_seed = checked_seed(seed)
        return [self._next_seed + i // self.agents_per_env for i in range(self.num_envs)]

    def set_options(self, options: list[dict] | dict | None = None) -> None:
        """Options for the next ``reset()``; the same for every copy (SuperSuit passes one options dict down)."""
        self._next_options = one_options(options)


class _SeededMarkovVectorEnv(MarkovVectorEnv):
    """SuperSuit's agents-to-vector wrapper of one env copy, seeded with ``base seed + copy index``.

    ``seed_offset`` undoes what the SuperSuit layers above add to the seed on their way down, so that the copy gets
    ``base + index`` whatever process it lives in.
    """

    def __init__(self, par_env: ParallelEnv, seed_offset: int) -> None:
        super().__init__(par_env)
        self.seed_offset = seed_offset
        self._stepping = False
        self._auto_reset_infos: list[dict] | None = None

    def concat_obs(self, obs_dict):
        """The agents' observations stacked per key, as SuperSuit stacks them, in one copy (SuperSuit first fills a
        zeroed buffer, iterating element by element)."""
        keys = array_keys(self.observation_space)
        if keys is None:
            return super().concat_obs(obs_dict)
        missing = [agent for agent in self.par_env.possible_agents if agent not in obs_dict]
        if missing:  # SuperSuit's check (agents may not leave an episode early)
            raise AssertionError(f"environment has agent death ({missing} missing), which SuperSuit does not allow")
        items = [obs_dict[agent] for agent in self.par_env.possible_agents]
        return {key: np.stack([item[key] for item in items], dtype=dtype) for key, dtype in keys.items()}

    def reset(self, seed: int | None = None, options: dict | None = None):
        observations, infos = super().reset(seed=None if seed is None else seed + self.seed_offset, options=options)
        if self._stepping:  # the automatic reset inside step(): keep its infos apart from the step's
            self._auto_reset_infos, infos = infos, [{} for _ in infos]
        return observations, infos

    def step(self, actions):
        self._stepping = True
        try:
            observations, rewards, terminations, truncations, infos = super().step(actions)
        finally:
            self._stepping = False
        if self._auto_reset_infos is not None:
            for info, reset_info in zip(infos, self._auto_reset_infos, strict=True):
                info[AUTO_RESET_INFO_KEY] = reset_info
            self._auto_reset_infos = None
        return observations, rewards, terminations, truncations, infos


def checked_actions(actions: Any, observations: Any, num_envs: int) -> np.ndarray:
    """``actions`` as SB3 passes them, ``(num_envs,)`` integers, each a move that the last observations'
    ``action_mask`` allows (when they hold one); else one ``ValueError`` line, before any env copy or worker process
    sees them (a worker that meets a bad action dies).

    :param actions: the actions given to ``step``
    :param observations: the vec env's last observations (None before the first reset: no mask to check)
    :param num_envs: the vec env's indices (one per agent of every copy)
    """
    array = np.asarray(actions)
    if array.shape != (num_envs,) or array.dtype.kind not in "iu":
        raise ValueError(f"actions must be {num_envs} integers (one per agent of every env copy), got an array of "
                         f"shape {array.shape} and dtype {array.dtype}")  # fmt: skip
    masks = observations.get("action_mask") if isinstance(observations, dict) else None
    if masks is not None:
        allowed = (array >= 0) & (array < masks.shape[1])
        allowed[allowed] = masks[np.flatnonzero(allowed), array[allowed]] == 1
        if not allowed.all():
            i = int(np.flatnonzero(~allowed)[0])
            raise ValueError(f"actions[{i}] = {int(array[i])} is not a move that agent's action_mask allows; "
                             f"allowed: {np.flatnonzero(masks[i]).tolist()}")  # fmt: skip
    return array


def array_keys(space: spaces.Space) -> dict[str, np.dtype] | None:
    """The keys and dtypes of a Dict space of arrays (Box spaces only), or None for any other space."""
    if not isinstance(space, spaces.Dict):
        return None
    dtypes: dict[str, np.dtype] = {}
    for key, sub in space.spaces.items():
        if not isinstance(sub, spaces.Box) or sub.dtype is None:
            return None
        dtypes[key] = sub.dtype
    return dtypes


class _ConcatCopies(ConcatVecEnv):
    """SuperSuit's ``ConcatVecEnv`` whose observations are joined per key in one copy (SuperSuit fills a zeroed
    buffer, iterating over every index's observation)."""

    def concat_obs(self, observations):
        keys = array_keys(self.observation_space)
        if keys is None:
            return super().concat_obs(observations)
        return {key: np.concatenate([obs[key] for obs in observations], dtype=dtype) for key, dtype in keys.items()}


class _CopyFactory:
    """Builds one env copy (picklable, so that it can travel to a worker process)."""

    def __init__(self, env_fn: ParallelEnvFactory, seed_offset: int, single_thread: bool) -> None:
        self.env_fn = env_fn
        self.seed_offset = seed_offset
        self.single_thread = single_thread

    def __call__(self) -> _SeededMarkovVectorEnv:
        if self.single_thread:
            # Worker processes share the cores; several BLAS threads each only stall one another (docs/design_notes.md),
            # unless the user has set a BLAS thread variable.
            limit_blas_threads()
        return _SeededMarkovVectorEnv(self.env_fn(), self.seed_offset)


class _ChunkFactory:
    """Builds the ``ConcatVecEnv`` of one worker process."""

    def __init__(self, copy_factories: list[_CopyFactory]) -> None:
        self.copy_factories = copy_factories

    def __call__(self) -> ConcatVecEnv:
        return _ConcatCopies(self.copy_factories)


class CompassVecEnv(NextResetSettings, VecEnv):
    """Per-agent SB3 vector env over env copies built by ``env_fns`` (see the module docstring).

    :param env_fns: one constructor per env copy, each returning a PettingZoo ParallelEnv with a fixed agent set
    :param num_cpus: worker processes; 0 or 1 steps every copy in this process
    """

    def __init__(self, env_fns: Sequence[ParallelEnvFactory], num_cpus: int = 0) -> None:
        if len(env_fns) < 1:
            raise ValueError(f"env_fns must hold at least one constructor, got {len(env_fns)}")
        require("num_cpus", num_cpus, is_integer(num_cpus) and num_cpus >= 0, "an integer >= 0")
        probe = env_fns[0]()
        if not isinstance(probe, ParallelEnv):
            probe.close()
            raise ValueError(f"env_fns must build PettingZoo ParallelEnvs (persistent_monitoring_v0.parallel_env), "
                             f"got a {type(probe).__name__}")  # fmt: skip
        self.n_env_copies = len(env_fns)
        self.agents_per_env = len(probe.possible_agents)
        self.num_cpus = min(num_cpus, self.n_env_copies)
        observation_space = probe.observation_space(probe.possible_agents[0])
        action_space = probe.action_space(probe.possible_agents[0])
        self._render_mode = probe.render_mode
        probe.close()

        if self.num_cpus <= 1:
            self.venv = _ConcatCopies([_CopyFactory(fn, 0, single_thread=False) for fn in env_fns])
            self._process_starts = None
        else:
            chunks = np.array_split(np.arange(self.n_env_copies), self.num_cpus)
            # ProcConcatVec seeds process p with base + p, whose ConcatVecEnv adds the local index j.
            factories = [
                _ChunkFactory([_CopyFactory(env_fns[e], int(chunk[0]) - p, single_thread=True) for e in chunk])
                for p, chunk in enumerate(chunks)
            ]
            self.venv = ProcConcatVec(
                factories, observation_space, action_space, self.n_env_copies * self.agents_per_env, probe.metadata
            )
            self._process_starts = [int(chunk[0]) * self.agents_per_env for chunk in chunks]
            _OPEN_WITH_WORKERS.add(self)
        self._next_seed: int | None = None
        self._next_options: dict | None = None
        self._last_obs: VecEnvObs | None = None  # their action masks check the next actions
        super().__init__(self.n_env_copies * self.agents_per_env, observation_space, action_space)

    # ------------------------------------------------------------------------------------------ stepping
    def reset(self) -> VecEnvObs:
        observations, infos = self.venv.reset(seed=self._next_seed, options=self._next_options)
        self._next_seed = None
        self._next_options = None
        self.reset_infos = self._flat_reset_infos(infos)
        self._last_obs = observations
        return observations

    def _flat_reset_infos(self, infos: list) -> list[dict[str, Any]]:
        if self._process_starts is None:
            return [dict(info) for info in infos]
        flat: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for start, compressed in zip(self._process_starts, infos, strict=True):
            for local_index, info in compressed:
                flat[start + local_index] = dict(info)
        return flat

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(checked_actions(actions, self._last_obs, self.num_envs))

    def step_wait(self) -> VecEnvStepReturn:
        observations, rewards, terminations, truncations, raw_infos = self.venv.step_wait()
        terminations = np.asarray(terminations, dtype=bool)
        truncations = np.asarray(truncations, dtype=bool)
        dones = terminations | truncations
        infos = [dict(info) for info in raw_infos]
        for i in np.flatnonzero(dones):
            infos[i]["TimeLimit.truncated"] = bool(truncations[i] and not terminations[i])
            self.reset_infos[i] = infos[i].pop(AUTO_RESET_INFO_KEY, {})
        self._last_obs = observations
        return observations, np.asarray(rewards, dtype=np.float32), dones, infos

    def close(self) -> None:
        _OPEN_WITH_WORKERS.discard(self)
        self.venv.close()

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """The first env copy's picture (its ``render_mode`` is fixed at construction, as in PettingZoo)."""
        return self.venv.render()

    # ------------------------------------------------------------------------------------- attributes
    def _par_envs(self, indices: VecEnvIndices) -> list[ParallelEnv]:
        if self._process_starts is not None:
            raise AttributeError(
                "env attributes cannot be reached across processes (num_cpus > 1); use num_cpus=0 to reach them"
            )
        return [self.venv.vec_envs[i // self.agents_per_env].par_env for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the PettingZoo env behind each index (``render_mode`` in any process layout)."""
        if attr_name == "render_mode":
            return [self._render_mode for _ in self._get_indices(indices)]
        return [getattr(env, attr_name) for env in self._par_envs(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for env in self._par_envs(indices):
            setattr(env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        return [getattr(env, method_name)(*method_args, **method_kwargs) for env in self._par_envs(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """PettingZoo envs carry no gymnasium wrappers."""
        return [False for _ in self._get_indices(indices)]


def make_vec_env(
    n_envs: int = 1,
    env_kwargs: dict[str, Any] | None = None,
    seed: int | None = None,
    num_cpus: int = 0,
    env_fn: Callable[..., ParallelEnv] = persistent_monitoring_v0.parallel_env,
    backend: str = "local",
    ray_address: str | None = None,
    num_workers: int = 1,
) -> CompassVecEnv | RayVecEnv:
    """The per-agent SB3 vector env of ``n_envs`` copies of the monitoring env (``n_envs * M`` indices).

    :param n_envs: number of env copies
    :param env_kwargs: keywords of every copy's constructor (see ``persistent_monitoring_v0``)
    :param seed: seed of the first reset (copy ``e`` gets ``seed + e``); None draws one
    :param num_cpus: worker processes of the "local" backend; 0 steps all copies in this process
    :param env_fn: the ParallelEnv constructor
    :param backend: "local" (a :class:`CompassVecEnv`: this process or ``num_cpus`` processes) or "ray" (a
        :class:`compass_sb3.ray_vec_env.RayVecEnv`: the copies in ``num_workers`` Ray actors; docs/scaling.md)
    :param ray_address: the Ray cluster to connect to (backend "ray"); None starts a local Ray on this machine
    :param num_workers: Ray actors (backend "ray"), 1 to ``n_envs``; each steps a contiguous chunk of copies
    """
    require("n_envs", n_envs, is_integer(n_envs) and n_envs >= 1, "an integer >= 1")
    require("backend", backend, is_choice(backend, VEC_ENV_BACKENDS), f"one of {VEC_ENV_BACKENDS}")
    require("env_kwargs", env_kwargs, env_kwargs is None or isinstance(env_kwargs, Mapping),
            "None or a dict of the env's keywords")  # fmt: skip
    require("env_fn", env_fn, callable(env_fn), "a constructor of a PettingZoo ParallelEnv")
    env_fns = [functools.partial(env_fn, **(env_kwargs or {})) for _ in range(n_envs)]
    vec_env: CompassVecEnv | RayVecEnv
    if backend == "ray":
        require("num_cpus", num_cpus, num_cpus == 0, "0 with backend 'ray' (its processes are num_workers Ray actors)")
        # Checked before the import, so that a bad count fails at once and without Ray.
        require("num_workers", num_workers, is_integer(num_workers) and 1 <= num_workers <= n_envs,
                f"an integer from 1 to n_envs ({n_envs})")  # fmt: skip
        probe = env_fns[0]()  # refused here, in one line, rather than inside a Ray actor
        probe.close()
        if not isinstance(probe, ParallelEnv):
            raise ValueError(f"env_fn must build PettingZoo ParallelEnvs (persistent_monitoring_v0.parallel_env), got "
                             f"a {type(probe).__name__}")  # fmt: skip
        from compass_sb3.ray_vec_env import RayVecEnv

        vec_env = RayVecEnv(env_fns, num_workers=num_workers, ray_address=ray_address)
    else:
        require("ray_address", ray_address, ray_address is None, "None with backend 'local'")
        require("num_workers", num_workers, num_workers == 1, "1 with backend 'local' (its processes are num_cpus)")
        vec_env = CompassVecEnv(env_fns, num_cpus=num_cpus)
    if seed is not None:
        vec_env.seed(seed)
    return vec_env
