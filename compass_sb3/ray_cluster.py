"""Joining a Ray cluster (or starting a local one), and a ``concurrent.futures.Executor`` over Ray tasks.

The Ray vec env (:mod:`compass_sb3.ray_vec_env`) and :class:`RayExecutor` share one Ray session per process: the
first user connects (to ``ray_address``, or to a Ray started on this machine when it is None), later users join it,
and a Ray that this module started is shut down when its last user closes (Ray's own exit hook shuts it down when a
script ends without closing). A Ray that the caller initialised itself is used as is and left running.

Ray is an extra (``pip install -e ".[ray]"``); it is imported on first use, never on import of this module.
"""

from __future__ import annotations

import concurrent.futures
import logging
import os
from collections.abc import Callable
from types import ModuleType
from typing import Any

RAY_EXTRA_HINT = 'pip install -e ".[ray]"'
# What ``--ray`` without an address stands for (compass train and compass eval): a Ray started on this machine.
LOCAL_RAY = "local"
# Largest object that a Ray started here returns inside the call's reply rather than through the object store (Ray's
# default is 100 KiB): a step's observations (1.2 MB for 16 copies at K = 200) then skip the store, which halved the
# CPU time that Ray adds per step (benchmarks/bench_ray_rollout.py, docs/scaling.md). A cluster started by
# `ray start` keeps its own setting (RAY_max_direct_call_object_size on every machine).
INLINE_RETURN_BYTES = 8 * 2**20


def import_ray() -> ModuleType:
    """The ``ray`` module, or an ImportError that names the extra to install."""
    try:
        import ray
    except ImportError as error:
        raise ImportError(
            f"the Ray backend needs the ray package, compass_sb3's ray extra: {RAY_EXTRA_HINT}"
        ) from error
    return ray


class _LocalSession:
    """Whether this module started the process's Ray, and how many vec envs and executors use it."""

    started = False
    users = 0


def connect(ray_address: str | None, num_cpus: int | None = None) -> bool:
    """Join the process's Ray session, initialising Ray first if nobody has.

    :param ray_address: the cluster to connect to (``"auto"``, ``"HOST:6379"``, ``"ray://HOST:10001"``); None starts
        a Ray on this machine
    :param num_cpus: CPUs of a Ray started here (None: this machine's count); ignored when connecting
    :return: whether the caller must :func:`release` the session when done (True when this module started it)
    """
    ray = import_ray()
    if not ray.is_initialized():
        if ray_address is None:
            ray.init(
                num_cpus=num_cpus or os.cpu_count(),
                include_dashboard=False,
                logging_level=logging.WARNING,
                _system_config={"max_direct_call_object_size": INLINE_RETURN_BYTES},
            )
        else:
            ray.init(address=ray_address, logging_level=logging.WARNING)
        _LocalSession.started = True
    if not _LocalSession.started:
        return False
    _LocalSession.users += 1
    return True


def release() -> None:
    """Leave the session joined by :func:`connect`; the last user of a Ray started here shuts it down."""
    _LocalSession.users -= 1
    if _LocalSession.users == 0 and _LocalSession.started:
        _LocalSession.started = False
        import_ray().shutdown()


class RayExecutor(concurrent.futures.Executor):
    """A ``concurrent.futures.Executor`` whose calls run as Ray tasks, anywhere on the cluster.

    ``submit(fn, *args, **kwargs)`` runs ``ray.remote(fn)`` and returns the task's ``concurrent.futures.Future``; an
    exception raised by ``fn`` is raised by ``future.result()`` as its own type. ``fn`` and its arguments travel by
    pickle, so ``fn`` should be a module-level function that the workers can import.

    :param ray_address: the cluster to connect to; None starts a local Ray (or joins the one this process runs)
    :param num_cpus: CPUs that each task reserves (Ray's scheduling unit; Ray also sets ``OMP_NUM_THREADS`` to it)
    """

    def __init__(self, ray_address: str | None = None, num_cpus: float = 1) -> None:
        self.ray_address = ray_address
        self.num_cpus = num_cpus
        self._ray = import_ray()
        self._owns_session = connect(ray_address)
        self._remote_functions: dict[Callable[..., Any], Any] = {}
        self._pending: dict[concurrent.futures.Future, Any] = {}  # future -> its task's ObjectRef
        self._shut_down = False

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future:
        if self._shut_down:
            raise RuntimeError("cannot submit to a RayExecutor after shutdown()")
        if fn not in self._remote_functions:  # exported to the cluster once per function
            self._remote_functions[fn] = self._ray.remote(num_cpus=self.num_cpus)(fn)
        ref = self._remote_functions[fn].remote(*args, **kwargs)
        future = ref.future()
        self._pending[future] = ref
        future.add_done_callback(lambda done: self._pending.pop(done, None))
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Stop taking calls; ``cancel_futures`` cancels the calls not finished (``ray.cancel``), ``wait`` waits."""
        if self._shut_down:
            return
        self._shut_down = True
        if cancel_futures:
            for future, ref in list(self._pending.items()):
                if future.cancel():
                    self._ray.cancel(ref)
        if wait:
            concurrent.futures.wait(list(self._pending))
        if self._owns_session:
            release()
