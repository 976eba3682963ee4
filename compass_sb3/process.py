"""Process-wide settings for training and evaluating on a few CPU cores: BLAS threads, glibc's malloc, orphans, Ctrl-C.

``compass train`` applies the first two at start; the worker processes of ``compass eval`` and of ``make_vec_env``
limit BLAS threads and end with the main process (:func:`end_with_process`), so a main process killed with SIGKILL
leaves no orphans. A training script of your own can call them first. The first two leave the setting alone where
the user has set the matching environment variables. :func:`first_interrupt_only` keeps a second Ctrl-C from
breaking the save or report that the first one starts.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import select
import signal
import sys
import threading
from collections.abc import Iterator

from threadpoolctl import threadpool_limits

# Variables that set BLAS threads; when the user sets one, the BLAS threads are left to it.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
# glibc's mallopt parameters (malloc.h), and the free top of the heap kept before it is returned to the kernel: more
# than one update's activations (tens of MiB each at the default setting).
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
KEPT_FREE_HEAP_BYTES = 256 * 2**20


def limit_blas_threads() -> None:
    """One BLAS thread in this process (where env copies compute their GPs), unless a BLAS thread variable is set.

    Measured with ``OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1`` (docs/benchmarks.md): two runs side by side on 2 cores
    made 60-65 agent-steps/s each against 41-43 with numpy's default threads, and a run alone lost nothing.
    """
    if not any(name in os.environ for name in BLAS_THREAD_VARIABLES):
        import numpy  # noqa: F401  (threadpoolctl limits the BLAS libraries loaded so far: numpy's)

        # Only BLAS: touching OpenMP (torch's) in a forked child can deadlock.
        threadpool_limits(1, user_api="blas")


def keep_freed_memory() -> None:
    """Serve large allocations from glibc's heap and keep freed memory there, unless a glibc malloc setting is given.

    By default glibc maps each allocation over its mmap threshold (at most 32 MiB) afresh and unmaps it when freed, so
    every minibatch of the update faults its activations' pages in again. Measured alone on 2 cores
    (docs/benchmarks.md): one 4 800-step iteration of positions-only training took 86-90 s with 6.7M page faults and
    19 s of kernel time, and 65-76 s with 0.4-0.7M and 2-3 s this way, for 0.26-0.40 GiB more resident memory.

    Process-wide and not undone; a no-op outside Linux.
    """
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    user_set = "glibc.malloc." in tunables or any(name.startswith("MALLOC_") for name in os.environ)
    if user_set or not sys.platform.startswith("linux"):
        return
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is not None:
        mallopt(M_MMAP_MAX, 0)
        mallopt(M_TRIM_THRESHOLD, KEPT_FREE_HEAP_BYTES)


def end_with_process(pid: int) -> None:
    """End this process as soon as process ``pid`` ends, even by SIGKILL (Linux: a daemon thread waits on its pidfd).

    A pool worker blocked on its task queue never learns that the main process died, and a forkserver's workers keep
    the forkserver (their parent) alive, so the parent-death signal would never come: the worker watches the main
    process itself. A no-op where ``os.pidfd_open`` is missing.
    """
    if not hasattr(os, "pidfd_open"):
        return
    try:
        descriptor = os.pidfd_open(pid)
    except ProcessLookupError:  # it ended already
        os._exit(1)
    threading.Thread(target=_exit_when_readable, args=(descriptor,), name="end-with-main", daemon=True).start()


def _exit_when_readable(descriptor: int) -> None:
    select.select([descriptor], [], [])  # a pidfd turns readable when its process ends
    os._exit(1)


def init_worker(main_pid: int) -> None:
    """What every worker process of compass_sb3 runs first: one BLAS thread, and an end with the main process.

    :param main_pid: the process whose end ends this one (the one that made the pool)
    """
    end_with_process(main_pid)
    limit_blas_threads()


@contextlib.contextmanager
def first_interrupt_only(finishing: str) -> Iterator[None]:
    """Within, the first Ctrl-C (SIGINT) raises ``KeyboardInterrupt`` as usual; later ones print one line and are
    ignored, so that the wind-up the first one starts (a save, a report) is not broken by a second.

    Outside the main thread, or where SIGINT has a handler other than Python's default (ignored, say), nothing changes.

    :param finishing: what the wind-up does, for that line ("saving the model")
    """
    if threading.current_thread() is not threading.main_thread() or (
        signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return

    def later(signum: int, frame: object) -> None:
        print(f"Ctrl-C again: ignored while {finishing}", file=sys.stderr)

    def first(signum: int, frame: object) -> None:
        signal.signal(signal.SIGINT, later)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, first)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
