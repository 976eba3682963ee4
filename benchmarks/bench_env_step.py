"""Wall-clock cost of ``persistent_monitoring_v0`` steps, against per-step scikit-learn GP refits.

For each graph size K (default 100, 200, 400; M = 3 agents, N = 8 targets, training mode ``track_metrics=False``)
and each regime (the defaults: the authors' GP and sensing, calibrated in docs/calibration.md; and
``SHORT_MEMORY_REGIME``, the defaults before them: temporal length scale 0.4, one sample per step end) this
runs full episodes with random valid actions (sampled from each agent's ``action_mask``, outside the timed regions)
and reports

- the median time of one ``env.step(actions)`` over whole episodes (the env's batched, incremental GP belief),
- the median over the last five steps of every episode (the belief holds the most rows there),
- the median time of ``env.reset()``,
- the amortised cost per step including reset: (all reset time + all step time) / number of steps,
- the median time of a reference step: ``env.step`` followed by what the authors' code does every step, a fresh
  scikit-learn ``GaussianProcessRegressor`` per target fitted on that target's window rows and asked for mean and
  std at every node at t and t + horizon (:class:`SklearnRefitReference`).

The reference runs on its own env instance, reset with the same seeds and driven by the same actions, so both see
identical dynamics and windows; the two are stepped alternately so that they share machine conditions, and the
regimes' episodes alternate too (episode e of every regime, then episode e + 1), so that a change of the machine's
load affects both regimes alike. At the last step of every episode (outside the timed regions) the reference's
predictions are compared with the env's belief, and the largest differences are printed. Every process is held to
one BLAS/OpenMP thread.

With ``--against REV`` it also times, in the same process, the env of git revision ``REV`` (``envs/`` as committed
there, loaded as a package of its own, given today's env's keywords) beside today's, stepped alternately with the
same seeds and actions, in each regime; their predictions at every episode's end are compared.

Run from the repository root::

    python benchmarks/bench_env_step.py
    python benchmarks/bench_env_step.py --nodes 100 200 400 --episodes 20 --seed 0
    python benchmarks/bench_env_step.py --nodes 200 --episodes 20 --against 52f7396 --skip-reference
"""

from __future__ import annotations

import os

# One thread per process; this must happen before numpy (or anything importing it) is loaded.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import atexit  # noqa: E402
import importlib  # noqa: E402
import inspect  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import sklearn  # noqa: E402
from machine import cpu_model  # noqa: E402  (benchmarks/machine.py, beside this script)
from sklearn.gaussian_process import GaussianProcessRegressor  # noqa: E402
from sklearn.gaussian_process.kernels import Matern  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from compass_sb3.envs import persistent_monitoring_v0  # noqa: E402
from compass_sb3.envs.belief import GP_JITTER  # noqa: E402
from compass_sb3.envs.persistent_monitoring_v0 import SHORT_MEMORY_REGIME, PersistentMonitoringEnv  # noqa: E402
from compass_sb3.registration import PAPER_SETTING  # noqa: E402

DEFAULT_NODES = (100, 200, 400)
N_AGENTS, N_TARGETS = PAPER_SETTING["n_agents"], PAPER_SETTING["n_targets"]
# 20 episodes of 30 steps give 600 timed steps and 20 resets per K and regime (the reference's refits dominate the
# run's time).
DEFAULT_EPISODES = 20
REGIMES: dict[str, dict[str, Any]] = {"short_memory": SHORT_MEMORY_REGIME, "default": {}}
LAST_STEPS = 5
DEFAULT_SEED = 0
# Untimed episodes per K before measuring (imports, allocator and cache warm-up).
WARMUP_EPISODES = 1
# Warm-up episodes use seeds from here on, away from the measured ones.
WARMUP_SEED_OFFSET = 1_000_000
MATERN_NU = 1.5
NS_PER_MS = 1e6
REPOSITORY = Path(__file__).resolve().parent.parent
ENVS_PATH = "envs"


class SklearnRefitReference:
    """Stand-in for the authors' per-step GP refits: one scikit-learn GP per target, fitted from scratch.

    After every env step it builds, for each target ``j``, a new ``GaussianProcessRegressor`` with the env's kernel
    (``Matern(length_scale=[l_s, l_s, l_t], nu=1.5)``, prior variance 1, ``alpha=GP_JITTER``, no hyper-parameter
    optimisation), fits it on target ``j``'s current window rows and predicts mean and std at all K nodes at t and
    t + horizon (one ``predict`` call on the 2K stacked query points, ``return_std=True``).

    The rows are taken from the env's belief (``rows[member[j]]``, ``values[j][member[j]]``), so the reference sees
    exactly the window the env's incremental GP holds; only the GP arithmetic differs.

    :param env: the env whose belief window the reference refits after each of its steps
    """

    def __init__(self, env: PersistentMonitoringEnv) -> None:
        self.env = env
        self.kernel = Matern(
            length_scale=[env.space_length_scale, env.space_length_scale, env.time_length_scale], nu=MATERN_NU
        )

    def query_points(self) -> np.ndarray:
        """(2K, 3) query inputs: every node at t, then every node at t + horizon."""
        env = self.env
        xy = env.graph.positions
        times = np.repeat([env.time, env.time + env.horizon], len(xy))[:, None]
        return np.hstack([np.vstack([xy, xy]), times])

    def refit_predict(self) -> tuple[np.ndarray, np.ndarray]:
        """Fit one GP per target on its window rows and predict at the query points.

        :return: mean (N, 2K) and std (N, 2K), time-major like the env's belief
        """
        belief = self.env._belief
        queries = self.query_points()
        means = np.zeros((belief.n_targets, len(queries)))
        stds = np.ones((belief.n_targets, len(queries)))  # a target without rows keeps the prior
        for j in range(belief.n_targets):
            member = belief.member[j]
            if not member.any():
                continue
            gp = GaussianProcessRegressor(kernel=self.kernel, alpha=GP_JITTER, optimizer=None)
            gp.fit(belief.rows[member], belief.values[j][member])
            means[j], stds[j] = gp.predict(queries, return_std=True)
        return means, stds

    def step(self, actions: dict[str, Any]) -> tuple[Any, ...]:
        """One reference step: ``env.step(actions)``, then the per-target refits and predictions."""
        result = self.env.step(actions)
        self.refit_predict()
        return result


@dataclass
class Timings:
    """Raw timings (nanoseconds) of one graph size, and the reference's largest deviation from the env's belief."""

    n_nodes: int
    regime: str
    step_ns: list[int] = field(default_factory=list)
    last_steps_ns: list[int] = field(default_factory=list)
    reset_ns: list[int] = field(default_factory=list)
    reference_step_ns: list[int] = field(default_factory=list)
    max_mean_diff: float = 0.0
    max_std_diff: float = 0.0

    def median_step_ms(self) -> float:
        """Median env step time (ms)."""
        return float(np.median(self.step_ns)) / NS_PER_MS

    def median_last_steps_ms(self) -> float:
        """Median env step time over the last ``LAST_STEPS`` steps of every episode (ms)."""
        return float(np.median(self.last_steps_ns)) / NS_PER_MS

    def median_reset_ms(self) -> float:
        """Median env reset time (ms)."""
        return float(np.median(self.reset_ns)) / NS_PER_MS

    def amortised_step_ms(self) -> float:
        """Total reset plus step time divided by the number of steps (ms per step)."""
        return (sum(self.reset_ns) + sum(self.step_ns)) / len(self.step_ns) / NS_PER_MS

    def median_reference_step_ms(self) -> float:
        """Median reference step time, env step plus refits (ms)."""
        return float(np.median(self.reference_step_ns)) / NS_PER_MS

    def speedup(self) -> float:
        """Median reference step over median env step."""
        return self.median_reference_step_ms() / self.median_step_ms()


@dataclass
class VersionTimings:
    """Step times (nanoseconds) of today's belief and of an earlier revision's, in lockstep, at one K and regime."""

    n_nodes: int
    regime: str
    revision: str
    step_ns: list[int] = field(default_factory=list)
    earlier_step_ns: list[int] = field(default_factory=list)
    last_steps_ns: list[int] = field(default_factory=list)
    earlier_last_steps_ns: list[int] = field(default_factory=list)
    max_diff: float = 0.0


def make_env(n_nodes: int, regime: str) -> PersistentMonitoringEnv:
    """The benchmarked configuration: K nodes, M agents, N targets, the regime's keywords, training mode."""
    return persistent_monitoring_v0.parallel_env(
        n_nodes=n_nodes, n_agents=N_AGENTS, n_targets=N_TARGETS, track_metrics=False, **REGIMES[regime]
    )


def random_actions(observations: dict[str, dict[str, np.ndarray]], rng: np.random.Generator) -> dict[str, int]:
    """One valid action per agent, uniform over the entries its ``action_mask`` allows."""
    return {agent: int(rng.choice(np.flatnonzero(obs["action_mask"]))) for agent, obs in observations.items()}


def reference_deviation(env: PersistentMonitoringEnv, reference: SklearnRefitReference) -> tuple[float, float]:
    """Largest |mean| and |std| differences between the reference's refit and the env's belief, now."""
    mean, var = env._belief.predict_at_query_points([env.time, env.time + env.horizon])
    ref_mean, ref_std = reference.refit_predict()
    return float(np.abs(ref_mean - mean).max()), float(np.abs(ref_std - np.sqrt(var)).max())


def run_episode(
    env: PersistentMonitoringEnv,
    reference: SklearnRefitReference | None,
    seed: int,
    rng: np.random.Generator,
    timings: Timings | None,
) -> None:
    """One episode of the env and, in lockstep, of the reference (if any); records into ``timings`` unless None."""
    start = time.perf_counter_ns()
    observations, _ = env.reset(seed=seed)
    reset_ns = time.perf_counter_ns() - start
    if reference is not None:
        reference.env.reset(seed=seed)
    if timings is not None:
        timings.reset_ns.append(reset_ns)
    episode_ns = []
    while env.agents:
        actions = random_actions(observations, rng)
        start = time.perf_counter_ns()
        observations, *_ = env.step(actions)
        step_ns = time.perf_counter_ns() - start
        episode_ns.append(step_ns)
        if timings is not None:
            timings.step_ns.append(step_ns)
        if reference is None:
            continue
        start = time.perf_counter_ns()
        reference.step(actions)
        reference_ns = time.perf_counter_ns() - start
        if not np.array_equal(env.agent_nodes, reference.env.agent_nodes):
            raise RuntimeError("the reference env diverged from the benchmarked env")
        if timings is not None:
            timings.reference_step_ns.append(reference_ns)
    if timings is not None:
        timings.last_steps_ns.extend(episode_ns[-LAST_STEPS:])
    if timings is not None and reference is not None:
        mean_diff, std_diff = reference_deviation(reference.env, reference)
        timings.max_mean_diff = max(timings.max_mean_diff, mean_diff)
        timings.max_std_diff = max(timings.max_std_diff, std_diff)


def benchmark(n_nodes: int, regimes: list[str], episodes: int, seed: int, with_reference: bool) -> list[Timings]:
    """Time ``episodes`` episodes per regime at K = ``n_nodes``, regimes alternating, after untimed warm-ups."""
    envs = {regime: make_env(n_nodes, regime) for regime in regimes}
    references = {regime: SklearnRefitReference(make_env(n_nodes, regime)) if with_reference else None
                  for regime in regimes}  # fmt: skip
    rngs = {regime: np.random.default_rng([seed, n_nodes]) for regime in regimes}
    timings = {regime: Timings(n_nodes, regime) for regime in regimes}
    for episode in range(-WARMUP_EPISODES, episodes):
        for regime in regimes:
            warmup = episode < 0
            episode_seed = seed + (WARMUP_SEED_OFFSET - episode if warmup else episode)
            run_episode(envs[regime], references[regime], episode_seed, rngs[regime],
                        None if warmup else timings[regime])  # fmt: skip
    for regime in regimes:
        envs[regime].close()
        reference = references[regime]
        if reference is not None:
            reference.env.close()
    return [timings[regime] for regime in regimes]


def env_module_at(revision: str) -> types.ModuleType:
    """``persistent_monitoring_v0`` as git ``revision`` defines it, with that revision's ``envs/`` modules: a package
    of its own in a temporary folder (its imports of ``compass_sb3.envs`` renamed to it), beside today's."""
    package = "envs_at_" + "".join(c if c.isalnum() else "_" for c in revision)
    folder = Path(tempfile.mkdtemp())
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    (folder / package).mkdir()
    names = subprocess.run(["git", "ls-tree", "--name-only", f"{revision}:{ENVS_PATH}"], cwd=REPOSITORY, check=True,
                           capture_output=True, text=True).stdout.split()  # fmt: skip
    for name in (n for n in names if n.endswith(".py")):
        source = subprocess.run(["git", "show", f"{revision}:{ENVS_PATH}/{name}"], cwd=REPOSITORY, check=True,
                                capture_output=True, text=True).stdout  # fmt: skip
        (folder / package / name).write_text(source.replace("compass_sb3.envs", package))
    sys.path.insert(0, str(folder))
    return importlib.import_module(f"{package}.persistent_monitoring_v0")


def earlier_env(env: PersistentMonitoringEnv, module: types.ModuleType) -> Any:
    """The env of an earlier revision's ``module``, given ``env``'s keywords (those it knows; its own defaults may
    differ from today's)."""
    known = inspect.signature(module.PersistentMonitoringEnv).parameters
    return module.parallel_env(**{key: value for key, value in env._ezpickle_kwargs.items() if key in known})


def timed_step(env: PersistentMonitoringEnv, actions: dict[str, int]) -> tuple[Any, int]:
    """``env.step(actions)``'s observations and its wall time (ns)."""
    start = time.perf_counter_ns()
    observations, *_ = env.step(actions)
    return observations, time.perf_counter_ns() - start


def benchmark_versions(
    n_nodes: int, regime: str, episodes: int, seed: int, revision: str, earlier_module: types.ModuleType
) -> VersionTimings:
    """Today's env against ``revision``'s: two envs in lockstep, stepped alternately, first one then the other."""
    env = make_env(n_nodes, regime)
    earlier = earlier_env(env, earlier_module)
    rng = np.random.default_rng([seed, n_nodes])
    timings = VersionTimings(n_nodes, regime, revision)
    for episode in range(-WARMUP_EPISODES, episodes):
        episode_seed = seed + (WARMUP_SEED_OFFSET - episode if episode < 0 else episode)
        observations, _ = env.reset(seed=episode_seed)
        earlier.reset(seed=episode_seed)
        ours, theirs = [], []
        while env.agents:
            actions = random_actions(observations, rng)
            if len(ours) % 2:  # alternate which version goes first
                _, earlier_ns = timed_step(earlier, actions)
                observations, step_ns = timed_step(env, actions)
            else:
                observations, step_ns = timed_step(env, actions)
                _, earlier_ns = timed_step(earlier, actions)
            ours.append(step_ns)
            theirs.append(earlier_ns)
        if episode < 0:
            continue
        times = [env.time, env.time + env.horizon]
        for got, want in zip(env._belief.predict_at_query_points(times),
                             earlier._belief.predict_at_query_points(times), strict=True):  # fmt: skip
            timings.max_diff = max(timings.max_diff, float(np.abs(got - want).max()))
        timings.step_ns += ours
        timings.earlier_step_ns += theirs
        timings.last_steps_ns += ours[-LAST_STEPS:]
        timings.earlier_last_steps_ns += theirs[-LAST_STEPS:]
    env.close()
    earlier.close()
    return timings


def version_lines(results: list[VersionTimings]) -> list[str]:
    """Today's env against the earlier revision's: medians over whole episodes and over the last five steps."""
    lines = []
    for r in results:
        median, earlier = np.median(r.step_ns) / NS_PER_MS, np.median(r.earlier_step_ns) / NS_PER_MS
        last, earlier_last = np.median(r.last_steps_ns) / NS_PER_MS, np.median(r.earlier_last_steps_ns) / NS_PER_MS
        lines.append(
            f"  K={r.n_nodes}, {r.regime}: median step {median:.3f} ms (env of {r.revision}: {earlier:.3f} ms, "
            f"{earlier / median:.2f}x), last five {last:.3f} ms ({earlier_last:.3f} ms, {earlier_last / last:.2f}x), "
            f"predictions differ by at most {r.max_diff:.1e} ({len(r.step_ns)} steps)"
        )
    return lines


def header(args: argparse.Namespace) -> str:
    """One line with library versions, CPU and the run's settings."""
    return (
        f"numpy {np.__version__} | scipy {scipy.__version__} | scikit-learn {sklearn.__version__} | "
        f"Python {platform.python_version()} | CPU: {cpu_model()} ({os.cpu_count()} logical CPUs) | "
        f"1 thread | M={N_AGENTS}, N={N_TARGETS}, episodes={args.episodes}, seed={args.seed}"
    )


def markdown_table(results: list[Timings]) -> str:
    """The results as a Markdown table, one row per K and regime (reference columns empty without a reference)."""
    lines = [
        "| K | regime | ours median step (ms) | last-five median (ms) | ours reset (ms) "
        "| ours amortised incl. reset (ms/step) | sklearn-refit reference step (ms) "
        "| speed-up (reference / ours median) |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        reference = f"{r.median_reference_step_ms():.3f} | {r.speedup():.1f}x" if r.reference_step_ns else "- | -"
        lines.append(
            f"| {r.n_nodes} | {r.regime} | {r.median_step_ms():.3f} | {r.median_last_steps_ms():.3f} "
            f"| {r.median_reset_ms():.2f} | {r.amortised_step_ms():.3f} | {reference} |"
        )
    return "\n".join(lines)


def ratio_lines(results: list[Timings]) -> list[str]:
    """Speed-ups per K, and the reference's largest deviation from the env's belief."""
    lines = ["Ratios (median reference step / median ours step):"]
    for r in results:
        if not r.reference_step_ns:
            continue
        lines.append(
            f"  K={r.n_nodes}, {r.regime}: {r.median_reference_step_ms():.3f} / {r.median_step_ms():.3f} = "
            f"{r.speedup():.1f}x ({len(r.step_ns)} steps, {len(r.reset_ns)} resets)"
        )
    by_key = {(r.n_nodes, r.regime): r for r in results}
    lines.append("Default (calibrated) regime against the short-memory regime's median step, same run:")
    for n_nodes in sorted({r.n_nodes for r in results}):
        short_memory, calibrated = by_key.get((n_nodes, "short_memory")), by_key.get((n_nodes, "default"))
        if short_memory and calibrated:
            base = short_memory.median_step_ms()
            lines.append(
                f"  K={n_nodes}: median {calibrated.median_step_ms():.3f} / {base:.3f} = "
                f"{calibrated.median_step_ms() / base:.2f}x, last five {calibrated.median_last_steps_ms():.3f} / "
                f"{base:.3f} = {calibrated.median_last_steps_ms() / base:.2f}x"
            )
    lines.append("Reference vs env belief at each episode's last step (max abs difference):")
    for r in results:
        if not r.reference_step_ns:
            continue
        lines.append(f"  K={r.n_nodes}, {r.regime}: mean {r.max_mean_diff:.2e}, std {r.max_std_diff:.2e}")
    return lines


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line arguments."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, nargs="+", default=list(DEFAULT_NODES), help="graph sizes K")
    parser.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="timed episodes per K and regime")
    parser.add_argument("--regimes", nargs="+", choices=list(REGIMES), default=list(REGIMES), help="regimes timed")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="first episode seed; actions derive from it")
    parser.add_argument("--against", metavar="REV", help="also time the env of this git revision beside today's")
    parser.add_argument("--skip-reference", action="store_true", help="do not run the scikit-learn refit reference")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    return args


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print the header, the table and the ratios."""
    args = parse_args(argv)
    print(header(args))
    print(f"load average at the start: {os.getloadavg()[0]:.2f}")
    print()
    with threadpool_limits(limits=1):
        results = [
            timing
            for n in args.nodes
            for timing in benchmark(n, args.regimes, args.episodes, args.seed, not args.skip_reference)
        ]
        earlier_module = env_module_at(args.against) if args.against else None
        versions = [benchmark_versions(n, regime, args.episodes, args.seed, args.against, earlier_module)
                    for n in args.nodes for regime in args.regimes] if earlier_module else []  # fmt: skip
    print(markdown_table(results))
    print()
    print("\n".join(ratio_lines(results)))
    if versions:
        print(f"Today's env against the env of {args.against} (same process, stepped alternately):")
        print("\n".join(version_lines(versions)))
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (1 min), {os.getloadavg()[1]:.2f} (5 min)")


if __name__ == "__main__":
    main()
