"""Rollout throughput of the in-process vec env against the Ray vec env with 1 and with 2 workers.

Paper setting (K = 200, M = 3, N = 8, B = 30), 16 env copies, uniformly random valid actions drawn from the
``action_mask`` rows, automatic resets included, no policy. Every process runs one BLAS thread; one local Ray,
started as ``make_vec_env`` starts it (one CPU per actor), holds the actors of both Ray vec envs. All vec envs are
built and reset first and play one untimed episode; then the timed blocks (one episode, B steps, each) take turns,
in-process, Ray 1 worker, Ray 2 workers, and so on ``--blocks`` times, so that load from elsewhere on a shared
machine falls on all of them alike. The table gives agent steps (indices x steps) per second over all blocks and the
range over blocks; the overhead is one minus a Ray rate over the in-process rate. The last column is the CPU time
that the blocks cost this process and all its descendants (Ray's raylet, GCS and workers included) per vec-env
step: what the Ray backend adds in work, which load from elsewhere moves less than it moves the rates.

Run from the repository root::

    python benchmarks/bench_ray_rollout.py
    python benchmarks/bench_ray_rollout.py --copies 16 --blocks 10 --workers 1 2
"""

from __future__ import annotations

import os

# One thread per process; this must happen before numpy (or anything importing it) is loaded. Ray's workers inherit
# these variables.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import ray  # noqa: E402
from machine import cpu_model  # noqa: E402  (benchmarks/machine.py, beside this script)

from compass_sb3 import make_vec_env  # noqa: E402
from compass_sb3.ray_cluster import connect, release  # noqa: E402
from compass_sb3.registration import PAPER_SETTING  # noqa: E402

DEFAULT_COPIES = 16
# 10 blocks of B = 30 steps: 14 400 agent steps per vec env at 16 copies.
DEFAULT_BLOCKS = 10
DEFAULT_WORKERS = (1, 2)
SEED = 0
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def random_valid_actions(rng: np.random.Generator, action_mask: np.ndarray) -> np.ndarray:
    """One uniformly random valid action per row: the argmax of uniform draws over the valid entries."""
    return np.argmax(rng.random(action_mask.shape) * action_mask, axis=1)


def tree_cpu_seconds(root: int) -> float:
    """User + system CPU seconds of process ``root`` and all its descendants (Ray's raylet, GCS and workers), from
    /proc (Linux)."""
    parents, cpu = {}, {}
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
        except OSError:  # ended meanwhile
            continue
        parents[int(entry)] = int(fields[1])
        cpu[int(entry)] = (int(fields[11]) + int(fields[12])) / CLOCK_TICKS
    total, frontier = cpu.get(root, 0.0), [root]
    while frontier:
        parent = frontier.pop()
        children = [pid for pid, ppid in parents.items() if ppid == parent]
        total += sum(cpu[pid] for pid in children)
        frontier += children
    return total


class Stepper:
    """A vec env with its last observation and its own action RNG."""

    def __init__(self, vec_env) -> None:
        self.vec_env = vec_env
        self.rng = np.random.default_rng(SEED)
        self.obs = vec_env.reset()

    def run(self, steps: int) -> float:
        """Seconds for ``steps`` steps."""
        start = time.perf_counter()
        for _ in range(steps):
            self.obs, *_ = self.vec_env.step(random_valid_actions(self.rng, self.obs["action_mask"]))
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--copies", type=int, default=DEFAULT_COPIES, help="env copies")
    parser.add_argument("--blocks", type=int, default=DEFAULT_BLOCKS, help="timed episodes of each vec env")
    parser.add_argument("--workers", type=int, nargs="+", default=list(DEFAULT_WORKERS), help="Ray worker counts")
    args = parser.parse_args()
    budget = PAPER_SETTING["budget"]

    # The local Ray that make_vec_env would start, with one CPU for each actor: the vec envs take turns, so at most
    # one of them steps at a time.
    connect(None, num_cpus=sum(args.workers))
    variants = {"in-process": dict(backend="local")}
    variants |= {f"Ray, {w} worker{'s' if w > 1 else ''}": dict(backend="ray", num_workers=w) for w in args.workers}
    steppers = {
        name: Stepper(make_vec_env(args.copies, PAPER_SETTING, seed=SEED, **kw)) for name, kw in variants.items()
    }
    for stepper in steppers.values():
        stepper.run(budget)  # warm-up episode
    seconds: dict[str, list[float]] = {name: [] for name in steppers}
    cpu_seconds = dict.fromkeys(steppers, 0.0)
    for _ in range(args.blocks):
        for name, stepper in steppers.items():
            cpu_before = tree_cpu_seconds(os.getpid())
            seconds[name].append(stepper.run(budget))
            cpu_seconds[name] += tree_cpu_seconds(os.getpid()) - cpu_before
    for stepper in steppers.values():
        stepper.vec_env.close()
    release()

    print(f"{datetime.date.today()}, {platform.node()}, {cpu_model()}, {os.cpu_count()} cores, ray {ray.__version__}")
    print(
        f"K={PAPER_SETTING['n_nodes']} M={PAPER_SETTING['n_agents']} N={PAPER_SETTING['n_targets']}, {args.copies} "
        f"copies, {args.blocks} blocks of {budget} steps each, random valid actions, one thread per process"
    )
    n_indices = args.copies * PAPER_SETTING["n_agents"]
    rates = {name: n_indices * budget * len(times) / sum(times) for name, times in seconds.items()}
    reference = rates["in-process"]
    n_steps = budget * args.blocks
    print("| vec env | agent-steps/s | range over blocks | overhead vs in-process | CPU ms per step, all processes |")
    print("|---|---:|---:|---:|---:|")
    for name, times in seconds.items():
        low, high = n_indices * budget / max(times), n_indices * budget / min(times)
        overhead = 1 - rates[name] / reference
        cpu_ms = 1000 * cpu_seconds[name] / n_steps
        print(f"| {name} | {rates[name]:.0f} | {low:.0f}-{high:.0f} | {overhead:+.1%} | {cpu_ms:.1f} |")


if __name__ == "__main__":
    main()
