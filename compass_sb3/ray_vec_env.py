"""The per-agent SB3 ``VecEnv`` of :mod:`compass_sb3.vec_env` with its env copies in Ray actors (docs/scaling.md).

:class:`RayVecEnv` splits the copies into ``num_workers`` contiguous chunks; each chunk lives in one Ray actor as an
in-process :class:`~compass_sb3.vec_env.CompassVecEnv`, so the index layout (agent ``j`` of copy ``e`` at
``e * M + j``), the seeding (copy ``e`` gets ``seed + e``), ``TimeLimit.truncated``, the infos and ``reset_infos``
are those of the in-process vec env. Every step is one remote call per actor with the chunk's actions; the actors
step in parallel, and the driver joins their numpy arrays.

**Faults.** A remote call that fails because its actor died (or that has not answered within ``timeout`` seconds:
the actor is then killed) makes the vec env start a new actor for that chunk, reset its copies (unseeded) and warn
once, naming the copies. The step that was lost is reported as the end of those copies' episodes by truncation:
``dones`` True, reward 0, ``info["TimeLimit.truncated"] = True`` with ``info["terminal_observation"]`` the last
observation the driver had (the one the lost actions were chosen at), the numeric infos (the env's reward terms) 0,
and ``info["ray_actor_restarted"] = True``. SB3 then bootstraps ``V(terminal_observation)`` as for a time limit, so
the lost step reads as "nothing happened, then time ran out"; the observation of the index is the new episode's
first, and ``reset_infos`` holds its reset infos. ``VecMonitor`` counts the cut episode as a short one. A failure
raised by the env's own code is not a fault of the actor and is raised as it is.

Ray is imported on first use (:func:`compass_sb3.ray_cluster.import_ray` names the extra when it is missing).
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from compass_sb3.process import limit_blas_threads
from compass_sb3.ray_cluster import connect, import_ray, release
from compass_sb3.validation import is_integer, is_real, require
from compass_sb3.vec_env import CompassVecEnv, NextResetSettings, ParallelEnvFactory, checked_actions

# Seconds a remote call may take before its actor counts as lost: far above a step or reset of the paper's setting
# (16 copies at K = 200 step in tens of milliseconds), so that only a hung or unreachable actor reaches it.
DEFAULT_TIMEOUT_S = 120.0
# Seconds at least for a new actor's first answer: its process starts and imports SB3 and torch (seconds on a loaded
# machine), and a cluster may first have to find a CPU for it.
ACTOR_START_TIMEOUT_S = 300.0
RESTART_INFO_KEY = "ray_actor_restarted"


# Observation arrays by key, and the keys whose array holds one row per group of M rows (see pack_rows).
PackedRows = tuple[dict[str, np.ndarray], frozenset[str]]


def pack_rows(observations: dict[str, np.ndarray], m: int) -> PackedRows:
    """The observations with each array whose rows are bitwise equal in every group of ``m`` sent once per group.

    The M agents of a copy share their belief (``communication="shared"``), so ``node_history``, ``node_graph`` and
    ``graph_neighbors``, most of an observation's bytes, are the same for each; sending them once cuts what travels
    from an actor to the driver threefold at M = 3. :func:`unpack_rows` restores the arrays exactly.
    """
    arrays, grouped = {}, set()
    for key, array in observations.items():
        rows = array.reshape(len(array), -1).view(np.uint8)  # bitwise: a NaN equals itself, -0.0 is not 0.0
        groups = rows.reshape(len(array) // m, m, -1) if m > 1 and len(array) % m == 0 else None
        if groups is not None and (groups[:, 1:] == groups[:, :1]).all():
            arrays[key] = np.ascontiguousarray(array[::m])
            grouped.add(key)
        else:
            arrays[key] = array
    return arrays, frozenset(grouped)


def unpack_rows(chunks: Sequence[PackedRows], m: int) -> dict[str, np.ndarray]:
    """The observations of :func:`pack_rows` of several chunks, joined in order into fresh (writable) arrays."""
    first = chunks[0][0]
    out: dict[str, np.ndarray] = {}
    for key, array in first.items():
        counts = [len(arrays[key]) * (m if key in grouped else 1) for arrays, grouped in chunks]
        out[key] = np.empty((sum(counts), *array.shape[1:]), dtype=array.dtype)
        start = 0
        for (arrays, grouped), count in zip(chunks, counts, strict=True):
            target = out[key][start : start + count]
            if key in grouped:
                target.reshape(count // m, m, *array.shape[1:])[:] = arrays[key][:, None]
            else:
                target[:] = arrays[key]
            start += count
    return out


class _ChunkWorker:
    """The body of one Ray actor: an in-process ``CompassVecEnv`` over a chunk of the env copies."""

    def __init__(self, env_fns: Sequence[ParallelEnvFactory]) -> None:
        # Actors share the machine's cores; several BLAS threads each only stall one another (docs/design_notes.md).
        limit_blas_threads()
        self.vec_env = CompassVecEnv(env_fns)

    def describe(self) -> tuple[Any, Any, int, str | None]:
        vec_env = self.vec_env
        return vec_env.observation_space, vec_env.action_space, vec_env.agents_per_env, vec_env.render_mode

    def process_id(self) -> int:
        return os.getpid()

    def reset(self, seed: int | None, options: dict | None) -> tuple[PackedRows, list[dict]]:
        if seed is not None:
            self.vec_env.seed(seed)
        self.vec_env.set_options(options)
        observations = self.vec_env.reset()
        assert isinstance(observations, dict)  # RayVecEnv takes Dict observation spaces only
        return pack_rows(observations, self.vec_env.agents_per_env), self.vec_env.reset_infos

    def step(self, actions: np.ndarray) -> tuple[PackedRows, np.ndarray, np.ndarray, list[dict], list, PackedRows]:
        """One step of the chunk.

        :return: the observations (packed), rewards, dones, infos without their ``terminal_observation``, and for the
            indices whose episode ended, in index order, their ``reset_infos`` and terminal observations (packed)
        """
        observations, rewards, dones, infos = self.vec_env.step(actions)
        assert isinstance(observations, dict)
        ended = np.flatnonzero(dones)
        reset_infos = [self.vec_env.reset_infos[i] for i in ended]
        terminal = [infos[i].pop("terminal_observation") for i in ended]
        m = self.vec_env.agents_per_env
        terminal_rows = (
            pack_rows({key: np.stack([obs[key] for obs in terminal]) for key in terminal[0]}, m)
            if terminal
            else ({}, frozenset())
        )
        return pack_rows(observations, m), rewards, dones, infos, reset_infos, terminal_rows

    def render(self) -> np.ndarray | None:
        return self.vec_env.render()

    def get_attr(self, attr_name: str, indices: list[int]) -> list[Any]:
        return self.vec_env.get_attr(attr_name, indices)

    def set_attr(self, attr_name: str, value: Any, indices: list[int]) -> None:
        self.vec_env.set_attr(attr_name, value, indices)

    def env_method(self, method_name: str, args: tuple, kwargs: dict, indices: list[int]) -> list[Any]:
        return self.vec_env.env_method(method_name, *args, indices=indices, **kwargs)

    def close(self) -> None:
        self.vec_env.close()


class RayVecEnv(NextResetSettings, VecEnv):
    """Per-agent SB3 vector env over env copies built by ``env_fns``, stepped in Ray actors (see the module docstring).

    :param env_fns: one constructor per env copy, each returning a PettingZoo ParallelEnv with a fixed agent set and
        a ``Dict`` observation space; picklable (they travel to the actors)
    :param num_workers: Ray actors, 1 to ``len(env_fns)``; actor ``w`` holds the ``w``-th of ``num_workers``
        contiguous chunks (``numpy.array_split``), reserves one CPU, and Ray spreads the actors over the cluster
    :param ray_address: the cluster to connect to (``"auto"``, ``"HOST:6379"``, ``"ray://HOST:10001"``); None starts a
        local Ray with ``max(num_workers, cpu count)`` CPUs, unless this process has initialised Ray already
    :param timeout: seconds a remote call may take before its actor counts as lost and is replaced (a new actor's
        first answer may take ``ACTOR_START_TIMEOUT_S`` if that is longer)
    """

    def __init__(
        self,
        env_fns: Sequence[ParallelEnvFactory],
        num_workers: int = 1,
        ray_address: str | None = None,
        timeout: float = DEFAULT_TIMEOUT_S,
    ) -> None:
        if len(env_fns) < 1:
            raise ValueError(f"env_fns must hold at least one constructor, got {len(env_fns)}")
        require("num_workers", num_workers, is_integer(num_workers) and 1 <= num_workers <= len(env_fns),
                f"an integer from 1 to the number of env copies ({len(env_fns)})")  # fmt: skip
        require("timeout", timeout, is_real(timeout) and timeout > 0, "a number of seconds > 0")
        self.num_workers = int(num_workers)
        self.ray_address = ray_address
        self.timeout = float(timeout)
        self._start_timeout = max(self.timeout, ACTOR_START_TIMEOUT_S)
        self.n_env_copies = len(env_fns)
        self._ray = import_ray()
        self._owns_session = connect(ray_address, num_cpus=max(self.num_workers, os.cpu_count() or 1))
        self._closed = False
        self._chunks = np.array_split(np.arange(self.n_env_copies), self.num_workers)
        self._env_fns = list(env_fns)
        self._actor_class = self._ray.remote(num_cpus=1, scheduling_strategy="SPREAD")(_ChunkWorker)
        self.actors: list[Any] = [self._start_actor(w) for w in range(self.num_workers)]
        try:
            descriptions = self._ray.get(
                [actor.describe.remote() for actor in self.actors], timeout=self._start_timeout
            )
        except self._ray.exceptions.GetTimeoutError:
            self._kill_actors()
            raise TimeoutError(
                f"the {self.num_workers} Ray actors (one CPU each) did not start within {self._start_timeout:g} s; "
                f"the cluster has {self._ray.available_resources().get('CPU', 0):g} CPUs free"
            ) from None
        observation_space, action_space, self.agents_per_env, self._render_mode = descriptions[0]
        if not isinstance(observation_space, spaces.Dict):
            self._kill_actors()
            raise ValueError(f"the Ray vec env takes Dict observation spaces only, got {observation_space}")
        m = self.agents_per_env
        # Index range [start, stop) of each actor's chunk.
        self._bounds = [(int(chunk[0]) * m, (int(chunk[-1]) + 1) * m) for chunk in self._chunks]
        self._next_seed: int | None = None
        self._next_options: dict | None = None
        self._pending: list[Any] | None = None
        self._last_obs: dict[str, np.ndarray] | None = None
        self._zero_step_info: dict[str, float] = {}
        super().__init__(self.n_env_copies * m, observation_space, action_space)

    def _start_actor(self, worker: int) -> Any:
        return self._actor_class.remote([self._env_fns[e] for e in self._chunks[worker]])

    def process_ids(self) -> list[int]:
        """The process id of each actor (for watching them; they may run on other machines)."""
        return self._ray.get([actor.process_id.remote() for actor in self.actors], timeout=self.timeout)

    # ------------------------------------------------------------------------------------------ stepping
    def reset(self) -> VecEnvObs:
        seed, options = self._next_seed, self._next_options
        refs = [
            actor.reset.remote(None if seed is None else seed + int(chunk[0]), options)
            for actor, chunk in zip(self.actors, self._chunks, strict=True)
        ]
        results = self._collect(refs)
        lost = [w for w, result in enumerate(results) if result is None]
        for w, result in zip(lost, self._restart(lost, seed, options), strict=True):
            results[w] = result
        self._next_seed = None
        self._next_options = None
        self._pending = None
        observations = unpack_rows([result[0] for result in results], self.agents_per_env)
        self.reset_infos = [dict(info) for result in results for info in result[1]]
        self._last_obs = observations
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        actions = checked_actions(actions, self._last_obs, self.num_envs)
        self._pending = [
            actor.step.remote(actions[start:stop])
            for actor, (start, stop) in zip(self.actors, self._bounds, strict=True)
        ]

    def step_wait(self) -> VecEnvStepReturn:
        if self._pending is None:
            raise RuntimeError("step_wait() without step_async()")
        results = self._collect(self._pending)
        self._pending = None
        lost = [w for w, result in enumerate(results) if result is None]
        if not self._zero_step_info:
            self._zero_step_info = self._zeroed_numbers(results)
        for w, (observations, reset_infos) in zip(lost, self._restart(lost, None, None), strict=True):
            results[w] = self._truncated_by_restart(w, observations, reset_infos)
        m = self.agents_per_env
        observations = unpack_rows([result[0] for result in results], m)
        rewards = np.concatenate([result[1] for result in results])
        dones = np.concatenate([result[2] for result in results])
        infos: list[dict] = [info for result in results for info in result[3]]
        reset_infos = [info for result in results for info in result[4]]
        ended = np.flatnonzero(dones)
        if len(ended):
            terminal = unpack_rows([result[5] for result in results if result[5][0]], m)
            for n, i in enumerate(ended):
                self.reset_infos[i] = reset_infos[n]
                infos[i]["terminal_observation"] = {key: value[n] for key, value in terminal.items()}
        self._last_obs = observations
        return observations, rewards, dones, infos

    @staticmethod
    def _zeroed_numbers(results: list) -> dict[str, float]:
        """The numeric entries of a step info (the env's reward terms), set to 0, for the steps lost to a fault."""
        for result in results:
            if result is not None and result[3]:
                info = result[3][0]
                return {k: 0.0 for k, v in info.items() if is_real(v) and k not in ("TimeLimit.truncated",)}
        return {}

    def _truncated_by_restart(self, worker: int, observations: PackedRows, reset_infos: list[dict]) -> tuple:
        """The step result of a restarted chunk: each of its episodes cut by truncation (module docstring)."""
        start, stop = self._bounds[worker]
        assert self._last_obs is not None  # a step follows a reset
        n = stop - start
        infos = [{**self._zero_step_info, "TimeLimit.truncated": True, RESTART_INFO_KEY: True} for _ in range(n)]
        terminal: PackedRows = ({key: value[start:stop] for key, value in self._last_obs.items()}, frozenset())
        return observations, np.zeros(n, dtype=np.float32), np.ones(n, dtype=bool), infos, reset_infos, terminal

    # ------------------------------------------------------------------------------------- faults
    def _collect(self, refs: list[Any], timeout: float | None = None) -> list[Any]:
        """The result of each actor's call, None where the actor died or did not answer in time (``self.timeout``)."""
        ray = self._ray
        timeout = self.timeout if timeout is None else timeout
        lost = (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError)
        try:
            return ray.get(refs, timeout=timeout)  # one call in the common case
        except lost:
            pass
        deadline = time.monotonic() + timeout
        results: list[Any] = []
        for w, ref in enumerate(refs):
            try:
                results.append(ray.get(ref, timeout=max(deadline - time.monotonic(), 0.0)))
            except lost:
                ray.kill(self.actors[w])  # a hung actor must not answer later
                results.append(None)
        return results

    def _restart(self, workers: list[int], seed: int | None, options: dict | None) -> list[tuple]:
        """New actors for ``workers``, reset (with ``seed`` as at a reset, unseeded mid-rollout); their reset output."""
        if not workers:
            return []
        for w in workers:
            self.actors[w] = self._start_actor(w)
        refs = [
            self.actors[w].reset.remote(None if seed is None else seed + int(self._chunks[w][0]), options)
            for w in workers
        ]
        results = self._collect(refs, self._start_timeout)
        copies = [int(e) for w in workers for e in self._chunks[w]]
        if any(result is None for result in results):
            raise RuntimeError(f"the Ray actors of env copies {copies} died again right after a restart")
        warnings.warn(
            f"the Ray actor(s) of env copies {copies} died or stopped answering; restarted, their episodes start "
            "again from a reset (the lost step is reported as a truncation)",
            RuntimeWarning,
            stacklevel=3,
        )
        return results

    def close(self) -> None:
        """Close the env copies and end the actors; a Ray that this vec env started goes down with its last user."""
        if self._closed:
            return
        self._closed = True
        if not self._ray.is_initialized():  # shut down by the user already: the actors have gone with it
            return
        try:
            refs = [actor.close.remote() for actor in self.actors]
            self._ray.wait(refs, num_returns=len(refs), timeout=self.timeout)
        finally:
            self._kill_actors()

    def _kill_actors(self) -> None:
        for actor in self.actors:
            self._ray.kill(actor)
        if self._owns_session:
            self._owns_session = False
            release()

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """The first env copy's picture, drawn in its actor (``"human"`` opens the window on the actor's machine)."""
        return self._ray.get(self.actors[0].render.remote(), timeout=self.timeout)

    # ------------------------------------------------------------------------------------- attributes
    def _by_worker(self, indices: VecEnvIndices) -> list[tuple[int, list[int]]]:
        """The actors behind ``indices`` with the chunk-local indices of each, in index order."""
        groups: list[tuple[int, list[int]]] = []
        for i in self._get_indices(indices):
            w = next(w for w, (start, stop) in enumerate(self._bounds) if start <= i < stop)
            if not groups or groups[-1][0] != w:
                groups.append((w, []))
            groups[-1][1].append(i - self._bounds[w][0])
        return groups

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the PettingZoo env behind each index, fetched from its actor."""
        if attr_name == "render_mode":  # asked by VecEnv.__init__, before the index layout is set
            return [self._render_mode for _ in self._get_indices(indices)]
        refs = [self.actors[w].get_attr.remote(attr_name, local) for w, local in self._by_worker(indices)]
        return [value for values in self._ray.get(refs, timeout=self.timeout) for value in values]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        refs = [self.actors[w].set_attr.remote(attr_name, value, local) for w, local in self._by_worker(indices)]
        self._ray.get(refs, timeout=self.timeout)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        refs = [
            self.actors[w].env_method.remote(method_name, method_args, method_kwargs, local)
            for w, local in self._by_worker(indices)
        ]
        return [value for values in self._ray.get(refs, timeout=self.timeout) for value in values]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """PettingZoo envs carry no gymnasium wrappers."""
        return [False for _ in self._get_indices(indices)]
