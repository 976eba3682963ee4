"""``compass eval``: the paper's evaluation (Section V): methods x settings, Table I, Table II, Fig. 3, Fig. 1.

::

    compass eval --models compass=models/compass_k200_m3.zip stamp_star=PATH \\
        --nodes 100 200 400 --agents 2 3 5 --runs 10 --out results

Every method meets the same episodes (common random numbers: run ``r`` of a setting uses seed ``--seed + r`` for the
env and for the random baseline). Each finished run is appended at once to ``runs.csv`` (one line, flushed), so an
interrupted evaluation resumes where it stopped (``evaluation.json`` keeps a folder to one ``--seed``,
``--env-kwargs`` and model file per method); a run that crashes is written to ``errors.csv`` and the others go on.
Learned methods come from the model files given with ``--models``; a method without one is skipped, never replaced.
A learned method can run with more than one model file, as variants ``METHOD:TAG`` (``--models compass=a.zip
compass:seed11=b.zip --methods compass compass:seed11``). Outputs, all in ``--out``: ``runs.csv``, ``table1.md``
(the paper's Table I layout), ``table2.md`` (ablations), ``comparison.md`` (COMPASS, or the method of
``--reference``, against each method at the default setting: means, standard errors and paired differences),
``fig3_uncertainty.png`` (Avg Unc over mission time), ``fig1_episode.png`` (one episode), ``evaluation.json``.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import functools
import hashlib
import json
import multiprocessing
import os
import re
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from compass_sb3.envs.persistent_monitoring_v0 import EPISODE_METRICS
from compass_sb3.files import atomic_path, write_text_atomic
from compass_sb3.process import limit_blas_threads
from compass_sb3.arguments import positive_int
from compass_sb3.zoo import parse_override

if TYPE_CHECKING:
    from compass_sb3.baselines import TeamPolicy

LEARNED_METHODS = (
    "compass",
    "stamp_star",
    "stamp_star_no_comm",
    "no_presence",
    "no_presence_distance",
    "no_spatial_attention",
    "no_temporal_attention",
)
HEURISTIC_METHODS = ("auction", "coverage", "random")
METHODS = LEARNED_METHODS + HEURISTIC_METHODS
ABLATIONS = ("compass", "no_presence", "no_presence_distance", "no_spatial_attention", "no_temporal_attention")
# The policy switches that identify a learned method's architecture.
METHOD_SWITCHES = {
    "compass": dict(presence=True, nearest_agent_distance=True, spatial_attention=True, temporal_attention=True,
                    share_parameters=True, centralized_critic=True),
    "stamp_star": dict(share_parameters=False, centralized_critic=False),
    "stamp_star_no_comm": dict(share_parameters=False, centralized_critic=False),
    "no_presence": dict(presence=False, nearest_agent_distance=True),
    # Ours: No PresenceInfo without the distance to the nearest agent either (docs/policy.md).
    "no_presence_distance": dict(presence=False, nearest_agent_distance=False),
    "no_spatial_attention": dict(spatial_attention=False),
    "no_temporal_attention": dict(temporal_attention=False),
}  # fmt: skip
# The env keywords a method runs with on top of the shared ``--env-kwargs`` (the paper's STAMP* does not communicate).
METHOD_ENV_KWARGS = {"stamp_star_no_comm": {"communication": "none"}}
LABELS = {
    "compass": "COMPASS",
    "stamp_star": "STAMP*",
    "stamp_star_no_comm": "STAMP* (no comm.)",
    "no_presence": "No PresenceInfo",
    "no_presence_distance": "No PresenceInfo+Distance",
    "no_spatial_attention": "No SpatialAttn",
    "no_temporal_attention": "No TemporalAttn",
    "auction": "Auction",
    "coverage": "Coverage",
    "random": "Random",
}
# A learned method can be evaluated with several model files (training seeds, checkpoints) side by side: each extra
# one is a variant "METHOD:TAG" (e.g. compass:seed11), its own method in runs.csv and the tables.
VARIANT_SEPARATOR = ":"
VARIANT_TAG = re.compile(r"[A-Za-z0-9_.-]+")
# Table I's metrics: (column, label, True when lower is better).
TABLE1_METRICS = (
    ("avg_unc", "Avg Unc", True),
    ("jsd", "Avg JSD", True),
    ("min_visits", "Min Visits", False),
    ("avg_visits", "Avg Visits", False),
)
# comparison.md's metrics: Table I's with RMSE after JSD.
COMPARISON_METRICS = (*TABLE1_METRICS[:2], ("rmse", "RMSE", True), *TABLE1_METRICS[2:])
TABLE2_METRICS = (("avg_unc", "Uncertainty", True), ("rmse", "RMSE", True), ("avg_visits", "Visits", False))
RESULT_COLUMNS = (
    "method", "n_nodes", "n_agents", "n_targets", "budget", "run", "seed",
    "avg_unc", "jsd", "rmse", "min_visits", "avg_visits", "team_return", "inference_ms", "unc_over_time",
)  # fmt: skip
KEY_COLUMNS = ("method", "n_nodes", "n_agents", "n_targets", "budget", "run")
# What a folder's runs were made with besides their keys (see check_folder_record).
FOLDER_RECORD = "evaluation.json"


def base_method(name: str) -> str:
    """The method a name stands for: ``compass`` for ``compass`` and for its variant ``compass:seed11``."""
    return name.partition(VARIANT_SEPARATOR)[0]


def is_method_name(name: str) -> bool:
    """A method of ``METHODS``, or a variant ``METHOD:TAG`` of a learned one."""
    method, sep, tag = name.partition(VARIANT_SEPARATOR)
    if not sep:
        return method in METHODS
    return method in LEARNED_METHODS and VARIANT_TAG.fullmatch(tag) is not None


def method_label(name: str) -> str:
    """The name shown in tables and figures: the method's label, with a variant's tag in brackets."""
    method, sep, tag = name.partition(VARIANT_SEPARATOR)
    return LABELS[method] + (f" [{tag}]" if sep else "")


@dataclass(frozen=True)
class RunSpec:
    """One evaluation episode (``extra_env_kwargs``: the env keywords of ``--env-kwargs``, the same for all;
    ``distinct_destinations``: how a learned team draws its moves, see :mod:`compass_sb3.team_moves`)."""

    method: str
    n_nodes: int
    n_agents: int
    n_targets: int
    budget: int
    run: int
    seed: int
    extra_env_kwargs: tuple[tuple[str, Any], ...] = ()
    distinct_destinations: bool = False

    def key(self) -> tuple:
        """The run's identity in ``runs.csv`` (the columns of ``KEY_COLUMNS``)."""
        return (self.method, self.n_nodes, self.n_agents, self.n_targets, self.budget, self.run)

    def env_kwargs(self) -> dict[str, Any]:
        """The keywords of the run's env: the shared ``--env-kwargs``, the method's own and the setting's size."""
        size = dict(n_nodes=self.n_nodes, n_agents=self.n_agents, n_targets=self.n_targets, budget=self.budget)
        return {**dict(self.extra_env_kwargs), **METHOD_ENV_KWARGS.get(base_method(self.method), {}), **size}


@functools.cache
def _load_model(path: str):
    """A model per worker process, loaded once."""
    import torch

    from compass_sb3.ppo import CompassPPO

    torch.set_num_threads(1)
    return CompassPPO.load(path, device="cpu")


def make_team_policy(method: str, model_path: str | None, distinct_destinations: bool = False) -> TeamPolicy:
    """The method as an object with ``reset(observations, seed)`` and ``act(observations)``.

    Learned methods sample their moves, with distinct destinations if asked (heuristics choose as they do).
    """
    from compass_sb3.baselines import HEURISTICS, TeamPolicy

    if method in HEURISTICS:
        return HEURISTICS[method]()
    model = _load_model(model_path)

    class LearnedPolicy(TeamPolicy):
        def act(self, observations):
            return model.act(observations, deterministic=False, distinct_destinations=distinct_destinations)

    return LearnedPolicy()


def evaluate_run(spec: RunSpec, model_path: str | None, policy: TeamPolicy | None = None) -> dict[str, Any]:
    """Play one episode and return its result row (``unc_over_time``: Avg Unc at every decision step).

    :param spec: the episode
    :param model_path: the model file of a learned method (None for heuristics)
    :param policy: plays the episode instead of the spec's method (diagnostics; the row still names the method)
    """
    import torch

    from compass_sb3.envs import persistent_monitoring_v0

    torch.set_num_threads(1)
    if policy is None:
        policy = make_team_policy(spec.method, model_path, spec.distinct_destinations)
    # Learned methods sample their moves from torch's RNG: seeding it per run (after loading, which seeds it too)
    # makes a run's result independent of what its worker ran before, so resumed or re-scheduled runs agree.
    torch.manual_seed(spec.seed)
    env = persistent_monitoring_v0.parallel_env(**spec.env_kwargs(), track_metrics=True)
    observations, infos = env.reset(seed=spec.seed)
    policy.reset(observations, seed=spec.seed)
    uncertainty = [infos["agent_0"]["metrics"]["avg_unc"]]
    decision_seconds = []
    team_return = 0.0
    while env.agents:
        start = time.perf_counter()
        actions = policy.act(observations)
        decision_seconds.append(time.perf_counter() - start)
        observations, rewards, _, _, infos = env.step(actions)
        team_return += rewards["agent_0"]
        uncertainty.append(infos["agent_0"]["metrics"]["avg_unc"])
    metrics = infos["agent_0"]["episode_metrics"]
    env.close()
    return {
        **spec_fields(spec),
        **{name: metrics[name] for name in EPISODE_METRICS},
        "team_return": team_return,
        "inference_ms": 1e3 * float(np.mean(decision_seconds)),
        "unc_over_time": " ".join(f"{u:.5f}" for u in uncertainty),
    }


def spec_fields(spec: RunSpec) -> dict[str, Any]:
    """The columns a run spec fills in ``runs.csv`` and ``errors.csv`` (what all runs of a folder share is not one)."""
    fields = asdict(spec)
    del fields["extra_env_kwargs"], fields["distinct_destinations"]
    return fields


# ------------------------------------------------------------------------------------------- results file
def read_results(path: Path) -> list[dict[str, Any]]:
    """Rows of ``runs.csv``, one per run key; a line cut short by an interruption (or glued to one) is dropped,
    and so is a repeat of a run already read (two evaluations writing to one folder at once), which would otherwise
    count twice in the means and shrink the standard errors."""
    if not path.is_file():
        return []
    rows: dict[tuple[Any, ...], dict[str, Any]] = {}
    with path.open(newline="") as stream:
        for row in csv.DictReader(stream):
            parsed = _parse_row(row)
            if parsed is not None:
                rows.setdefault(tuple(parsed[c] for c in KEY_COLUMNS), parsed)
    return list(rows.values())


def _parse_row(row: dict[str, str | None]) -> dict[str, Any] | None:
    """A well-formed row with its numbers, or None: every field present, numeric, one Avg Unc per step."""
    if len(row) != len(RESULT_COLUMNS) or any(value in (None, "") for value in row.values()):
        return None
    fields = cast(dict[str, str], row)  # no value is None (checked above)
    parsed: dict[str, Any] = dict(fields)
    try:
        for name in ("n_nodes", "n_agents", "n_targets", "budget", "run", "seed"):
            parsed[name] = int(fields[name])
        for name in (*EPISODE_METRICS, "team_return", "inference_ms"):
            parsed[name] = float(fields[name])
        parsed["unc_over_time"] = np.array([float(u) for u in fields["unc_over_time"].split()])
    except ValueError:
        return None
    if not is_method_name(parsed["method"]) or len(parsed["unc_over_time"]) != parsed["budget"] + 1:
        return None
    return parsed


def append_row(path: Path, row: dict[str, Any], columns: tuple[str, ...]) -> None:
    """Append one line and flush it to disk, writing the header first for a new file.

    A last line cut by an interruption is first closed with a line end, so that the new row starts a line of its
    own (the cut line is then dropped by :func:`read_results`).
    """
    new = not path.is_file() or path.stat().st_size == 0
    if not new:
        with path.open("rb") as stream:
            stream.seek(-1, os.SEEK_END)
            unterminated = stream.read(1) != b"\n"
        if unterminated:
            with path.open("a", newline="") as stream:
                stream.write("\r\n")
    with path.open("a", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns)
        if new:
            writer.writeheader()
        writer.writerow({name: row[name] for name in columns})
        stream.flush()
        os.fsync(stream.fileno())


# ----------------------------------------------------------------------------------------------- checks
def parse_models(pairs: list[str] | None) -> dict[str, str]:
    """``--models METHOD=PATH ...`` as a dict; a method that is not a learned one is refused."""
    models = {}
    for pair in pairs or []:
        method, sep, path = pair.partition("=")
        if not sep:
            raise ValueError(f"--models takes METHOD=PATH, got {pair!r}")
        if not is_method_name(method) or base_method(method) not in LEARNED_METHODS:
            raise ValueError(
                f"--models: {method!r} is not a learned method; learned methods: {list(LEARNED_METHODS)}, or "
                f"METHOD{VARIANT_SEPARATOR}TAG with a TAG of letters, digits, '_', '.' or '-' for another model"
            )
        if method in models:
            raise ValueError(f"--models names {method!r} twice (give another model a variant name {method}:TAG)")
        models[method] = path
    return models


def check_no_repeats(args: argparse.Namespace) -> None:
    """Refuse a method or grid value given twice: its runs would share keys and count twice in every mean."""
    for flag, values in (("--methods", args.methods), ("--nodes", args.nodes), ("--agents", args.agents)):
        repeated = sorted({v for v in values if values.count(v) > 1}, key=values.index)
        if repeated:
            raise ValueError(f"{flag} gives {repeated} more than once")


def check_communication(methods: list[str], settings: list[RunSpec]) -> None:
    """Refuse distinct destinations for a learned method whose agents do not communicate (they cannot know where
    their teammates move); ``settings`` gives the shared env keywords, each method's own come from ``RunSpec``."""
    silent = [
        method
        for method in methods
        if is_method_name(method)
        and base_method(method) in LEARNED_METHODS
        and replace(settings[0], method=method).env_kwargs().get("communication") == "none"
    ]
    if silent:
        raise ValueError(
            f"--distinct-destinations: the agents of {silent} do not communicate (communication='none'), so they "
            "cannot avoid their teammates' destinations; evaluate them without it, in another --out"
        )


def check_plan(methods: list[str], models: dict[str, str], settings: list[RunSpec]) -> list[str]:
    """Fail before any run on an unknown method, an impossible setting or an unusable model; return what runs.

    :param methods: the methods of ``--methods``
    :param models: model file of each learned method (``--models``)
    :param settings: one run of each setting, whose env keywords are checked by building its env
    :return: the methods that run (a learned method without a model file is skipped, with a message)
    """
    from compass_sb3.envs import persistent_monitoring_v0
    from compass_sb3.policies import CompassPolicy

    unknown = [m for m in methods if not is_method_name(m)]
    if unknown:
        raise ValueError(
            f"unknown method(s) {unknown}; methods: {list(METHODS)}, or METHOD{VARIANT_SEPARATOR}TAG (a learned "
            "METHOD, a TAG of letters, digits, '_', '.' or '-') for another model of a learned method"
        )
    unused = sorted(set(models) - set(methods))
    if unused:
        raise ValueError(f"--models names {unused}, which --methods does not include")
    envs = {repr(s.env_kwargs()): persistent_monitoring_v0.parallel_env(**s.env_kwargs()) for s in settings}
    # (building each setting's env raised ValueError naming any impossible keyword)
    n_slots = {env.history // env.pool_stride for env in envs.values()}
    for env in envs.values():
        env.close()
    runnable = []
    for method in methods:
        if method in HEURISTIC_METHODS:
            runnable.append(method)
            continue
        if method not in models:
            print(f"skipping {method}: no model file (give --models {method}=PATH)")
            continue
        path = Path(models[method])
        if not path.is_file():
            raise ValueError(f"--models {method}: no such file {path}")
        model = _load_model(str(path))
        if not isinstance(model.policy, CompassPolicy):
            raise ValueError(f"--models {method}: {path} holds a {type(model.policy).__name__}, not a CompassPolicy")
        expected = METHOD_SWITCHES[base_method(method)]
        switches = {name: getattr(model.policy, name) for name in expected}
        if switches != expected:
            raise ValueError(f"--models {method}: {path} is a policy with {switches}, not {expected}")
        if {model.policy.layout.n_slots} != n_slots:
            raise ValueError(
                f"--models {method}: {path} reads {model.policy.layout.n_slots} history slots, the envs give "
                f"{sorted(n_slots)} (set history/pool_stride with --env-kwargs as in training)"
            )
        trained_targets = model.policy.layout.n_targets
        wrong = sorted({s.n_targets for s in settings if s.n_targets != trained_targets})
        if wrong:
            raise ValueError(
                f"--models {method}: {path} was trained with {trained_targets} targets (node features 4N + 1), "
                f"the settings ask for {wrong}"
            )
        runnable.append(method)
    return runnable


# ------------------------------------------------------------------------------------------------- run
def shared_env_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The env keywords of ``--env-kwargs``; the grid's own keywords are refused there."""
    env_kwargs = parse_override(args.env_kwargs, "--env-kwargs")
    reserved = sorted(set(env_kwargs) & {"n_nodes", "n_agents", "n_targets", "budget", "track_metrics", "render_mode"})
    if reserved:
        raise ValueError(f"--env-kwargs: {reserved} are set by the evaluation (--nodes, --agents, --targets, --budget)")
    return env_kwargs


def plan_runs(args: argparse.Namespace, methods: list[str]) -> list[RunSpec]:
    """Every run of the flags: settings x runs x methods (more runs at the default setting for Fig. 3)."""
    default = (args.default_setting[0], args.default_setting[1])
    extra = tuple(sorted(shared_env_kwargs(args).items()))
    specs = []
    for n_nodes in args.nodes:
        for n_agents in args.agents:
            n_runs = max(args.runs, args.fig3_runs) if (n_nodes, n_agents) == default else args.runs
            for run in range(n_runs):
                for method in methods:
                    specs.append(
                        RunSpec(
                            method, n_nodes, n_agents, args.targets, args.budget, run, args.seed + run, extra,
                            args.distinct_destinations,
                        )
                    )  # fmt: skip
    return specs


def worker_pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """Processes that run the episodes; they share the cores, so each runs one BLAS thread (compass_sb3/process.py).

    Measured with ``OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1`` (2026-12-18, docs/benchmarks.md): two workers on 2
    cores, under the same load, played 24 Auction and Random runs (and wrote the reports) in 33-35 s with numpy's
    default BLAS threads and in 18-23 s with one.
    """
    context = multiprocessing.get_context("forkserver")
    return concurrent.futures.ProcessPoolExecutor(workers, context, initializer=limit_blas_threads)


def run_all(specs: list[RunSpec], models: dict[str, str], out: Path, workers: int, progress: bool) -> int:
    """Run what ``runs.csv`` lacks; returns how many runs failed (written to ``errors.csv``).

    :param specs: every run of the evaluation (:func:`plan_runs`)
    :param models: model file of each learned method
    :param out: the output folder
    :param workers: worker processes
    :param progress: show a progress bar
    """
    done = {tuple(row[c] for c in KEY_COLUMNS) for row in read_results(out / "runs.csv")}
    todo = [spec for spec in specs if spec.key() not in done]
    print(f"{len(specs) - len(todo)} of {len(specs)} runs already in {out / 'runs.csv'}; running {len(todo)}")
    failures = 0
    with worker_pool(workers) as pool:
        futures = {pool.submit(evaluate_run, spec, models.get(spec.method)): spec for spec in todo}
        finished = concurrent.futures.as_completed(futures)
        if progress:
            from tqdm import tqdm

            finished = tqdm(finished, total=len(futures), desc="compass eval", unit="run")
        for future in finished:
            spec = futures[future]
            try:
                append_row(out / "runs.csv", future.result(), RESULT_COLUMNS)
            except Exception as error:  # one broken run must not lose the others
                failures += 1
                message = f"{type(error).__name__}: {error}"
                fields = spec_fields(spec)
                append_row(out / "errors.csv", {**fields, "error": message}, (*fields, "error"))
    return failures


# --------------------------------------------------------------------------------------------- reports
def _mean_std(rows: list[dict[str, Any]], name: str) -> tuple[float, float]:
    values = np.array([row[name] for row in rows])
    return float(values.mean()), float(values.std())


def standard_error(values: np.ndarray) -> float:
    """Standard error of the mean of per-run values (sample standard deviation / sqrt(runs)); NaN below two runs."""
    values = np.asarray(values, dtype=float)
    return float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else float("nan")


def mean_se(values: np.ndarray, signed: bool = False, digits: int = 3) -> str:
    """``mean ± SE`` to ``digits`` decimals, the mean alone for one run; ``signed`` writes a positive mean's sign."""
    mean = f"{np.mean(values):{'+' if signed else ''}.{digits}f}"
    return f"{mean} ± {standard_error(values):.{digits}f}" if len(values) > 1 else mean


def _select(rows, **where) -> list[dict[str, Any]]:
    return [row for row in rows if all(row[k] == v for k, v in where.items())]


def _cell(mean: float, std: float, with_std: bool, digits: int, bold: bool) -> str:
    text = f"{mean:.{digits}f}" + (f" ± {std:.{digits}f}" if with_std else "")
    return f"**{text}**" if bold else text


def table1(rows: list[dict[str, Any]], methods: list[str], nodes: list[int], agents: list[int], runs: int,
           default_nodes: int, with_std: bool) -> str:  # fmt: skip
    """The paper's Table I: metrics x K rows, method x M columns, the best of each column group in bold.

    :param rows: rows of ``runs.csv`` (:func:`read_results`)
    :param methods: the methods, in column order
    :param nodes: the graph sizes K, in row order
    :param agents: the team sizes M
    :param runs: runs per setting (the first ``runs`` of each; the default setting may hold more, for Fig. 3)
    :param default_nodes: K of the inference-time row
    :param with_std: cells show mean ± std instead of the mean
    """
    rows = [row for row in rows if row["run"] < runs]
    header = "| Metric | K | " + " | ".join(f"{method_label(m)} M={a}" for m in methods for a in agents) + " |"
    lines = [header, "|---|---|" + "---:|" * (len(methods) * len(agents))]
    for name, label, lower_is_better in (*TABLE1_METRICS, ("inference_ms", "Inference Time (ms)", True)):
        for n_nodes in nodes if name != "inference_ms" else [default_nodes]:
            stats = {(m, a): _select(rows, method=m, n_nodes=n_nodes, n_agents=a) for m in methods for a in agents}
            best = {}
            for a in agents:
                means = {m: _mean_std(stats[(m, a)], name)[0] for m in methods if stats[(m, a)]}
                if means:
                    best[a] = (min if lower_is_better else max)(means, key=means.__getitem__)
            cells = []
            for m in methods:
                for a in agents:
                    if not stats[(m, a)]:
                        cells.append("-")
                        continue
                    mean, std = _mean_std(stats[(m, a)], name)
                    cells.append(_cell(mean, std, with_std, 1 if "visits" in name else 2, best.get(a) == m))
            arrow = "↓" if lower_is_better else "↑"
            lines.append(f"| {label} {arrow} | {n_nodes} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table2(rows: list[dict[str, Any]], n_nodes: int, n_agents: int, runs: int, with_std: bool) -> str:
    """The paper's Table II: the full model and its ablations at the default setting.

    :param rows: rows of ``runs.csv`` (:func:`read_results`)
    :param n_nodes: K of the default setting
    :param n_agents: M of the default setting
    :param runs: runs per method (the first ``runs``)
    :param with_std: cells show mean ± std instead of the mean
    """
    rows = [row for row in rows if row["run"] < runs and row["n_nodes"] == n_nodes and row["n_agents"] == n_agents]
    in_rows = {row["method"] for row in rows}
    # the ablations in the paper's order, each followed by its variants
    present = sorted(
        (m for m in in_rows if base_method(m) in ABLATIONS), key=lambda m: (ABLATIONS.index(base_method(m)), m)
    )
    lines = [
        "| Variant | " + " | ".join(label for _, label, _ in TABLE2_METRICS) + " |",
        "|---|" + "---:|" * len(TABLE2_METRICS),
    ]
    best = {}
    for name, _, lower in TABLE2_METRICS:
        means = {m: _mean_std(_select(rows, method=m), name)[0] for m in present}
        if means:
            best[name] = (min if lower else max)(means, key=means.__getitem__)
    for m in present:
        selected = _select(rows, method=m)
        cells = [_cell(*_mean_std(selected, name), with_std, 1 if "visits" in name else 2, best.get(name) == m)
                 for name, _, _ in TABLE2_METRICS]  # fmt: skip
        variant = f"Full {method_label(m)}" if base_method(m) == "compass" else method_label(m)
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def comparison(
    rows: list[dict[str, Any]], methods: list[str], n_nodes: int, n_agents: int, reference: str = "compass"
) -> str:
    """One method (COMPASS by default) against every other at one setting: means ± SEs and paired differences.

    Runs are paired by their index (every method met the same episodes), so the standard error of a difference is
    that of the per-run differences. The last column says whether the reference is better by more than two standard
    errors of the difference, by more than one, or not.

    :param rows: rows of ``runs.csv`` (:func:`read_results`)
    :param methods: the methods to show (those without runs at the setting are left out)
    :param n_nodes: K of the setting
    :param n_agents: M of the setting
    :param reference: the method every other is compared against
    :return: the markdown table, or one line saying why there is none (the reference, or every other method, has no
        runs there)
    """
    rows = _select(rows, n_nodes=n_nodes, n_agents=n_agents)
    reference_runs = {row["run"]: row for row in _select(rows, method=reference)}
    others = [m for m in methods if m != reference and _select(rows, method=m)]
    if not reference_runs:
        return f"No runs of {reference} at K={n_nodes}, M={n_agents} to compare against: choose one with --reference.\n"
    if not others:
        return f"Only {reference} has runs at K={n_nodes}, M={n_agents}: nothing to compare it with.\n"
    name_shown = method_label(reference)
    lines = [f"K={n_nodes}, M={n_agents}: mean ± standard error; Δ = method - {name_shown} over the paired runs", ""]
    lines += [
        f"| Metric | Method | runs | mean ± SE | Δ ± SE | {name_shown} better |",
        "|---|---|---:|---:|---:|---|",
    ]
    for name, label, lower_is_better in COMPARISON_METRICS:
        for method in (reference, *others):
            selected = _select(rows, method=method)
            values = np.array([row[name] for row in selected])
            cell = mean_se(values)
            if method == reference:
                lines.append(f"| {label} | {method_label(method)} | {len(values)} | {cell} | | |")
                continue
            delta = np.array(
                [row[name] - reference_runs[row["run"]][name] for row in selected if row["run"] in reference_runs]
            )
            se = standard_error(delta)
            margin = delta.mean() if lower_is_better else -delta.mean()
            if np.isnan(se):
                verdict = "one run: no SE"
            else:
                verdict = "yes, > 2 SE" if margin > 2 * se else "yes, > 1 SE" if margin > se else "no"
            difference = mean_se(delta, signed=True)
            lines.append(f"| {label} | {method_label(method)} | {len(values)} | {cell} | {difference} | {verdict} |")
    return "\n".join(lines) + "\n"


def figure3(rows: list[dict[str, Any]], methods: list[str], n_nodes: int, n_agents: int, path: Path) -> None:
    """Avg Unc over mission time at the default setting: mean and a std band per method.

    :param rows: rows of ``runs.csv`` (:func:`read_results`)
    :param methods: the methods to draw
    :param n_nodes: K of the default setting
    :param n_agents: M of the default setting
    :param path: the PNG file to write (atomically)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for method in methods:
        series = [row["unc_over_time"] for row in _select(rows, method=method, n_nodes=n_nodes, n_agents=n_agents)]
        if not series:
            continue
        curves = np.stack(series)
        mean, std = curves.mean(0), curves.std(0)
        steps = np.arange(len(mean))
        # one colour per method of METHODS (ten: matplotlib's cycle, which wraps after C9); a variant dashed in its
        # method's colour
        base = base_method(method)
        color = f"C{METHODS.index(base)}"
        linestyle = "-" if method == base else "--"
        ax.plot(steps, mean, color=color, linestyle=linestyle, label=f"{method_label(method)} ({len(series)} runs)")
        ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2)
    ax.set_xlabel("decision step")
    ax.set_ylabel("Avg Unc (GP std near the targets)")
    ax.set_title(f"Average uncertainty over mission time (K={n_nodes}, M={n_agents})")
    ax.grid(alpha=0.3)
    # beside the axes: with ten methods a legend inside covers the bands
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    _save_figure(fig, path)


def figure1(method: str, model_path: str | None, spec: RunSpec, path: Path) -> None:
    """One episode of ``method``: trajectories over the uncertainty map at the end (the paper's Fig. 1, left).

    :param method: the method to play
    :param model_path: its model file (None for a heuristic)
    :param spec: the episode (setting, seed, env keywords)
    :param path: the PNG file to write (atomically)
    """
    import torch

    from compass_sb3.envs import persistent_monitoring_v0
    from compass_sb3.envs.rendering import draw

    policy = make_team_policy(method, model_path, spec.distinct_destinations)
    torch.manual_seed(spec.seed)  # the same picture every time
    env = persistent_monitoring_v0.parallel_env(**spec.env_kwargs(), render_mode="rgb_array")
    observations, _ = env.reset(seed=spec.seed)
    policy.reset(observations, seed=spec.seed)
    while env.agents:
        observations, *_ = env.step(policy.act(observations))
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 6), dpi=100)
    FigureCanvasAgg(fig)
    scene = env.scene()
    scene.title = f"{method_label(method)}: {scene.title}"
    draw(scene, fig)
    env.close()
    _save_figure(fig, path)


def _save_figure(fig: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp)


def model_digest(path: str | Path) -> str:
    """SHA-256 of a model file: what identifies the model whose runs a folder holds."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_folder_record(
    out: Path, env_kwargs: dict[str, Any], seed: int, models: dict[str, str], distinct_destinations: bool = False
) -> None:
    """Keep ``evaluation.json``: what the folder's runs depend on besides their keys in ``runs.csv``.

    A resumed evaluation skips every run whose method, setting and run index are in ``runs.csv``, so the runs must
    also share ``--env-kwargs``, ``--seed``, ``--distinct-destinations`` and each learned method's model file (by
    content). They are recorded on first use; a later command with others is refused instead of mixing them in one
    table. (A record from before ``--distinct-destinations`` holds runs without it.)

    :param out: the output folder
    :param env_kwargs: the env keywords of ``--env-kwargs``
    :param seed: ``--seed``
    :param models: model file of each learned method
    :param distinct_destinations: ``--distinct-destinations``
    """
    path = out / FOLDER_RECORD
    new: dict[str, Any] = {"env_kwargs": env_kwargs, "seed": seed, "distinct_destinations": distinct_destinations}
    record = json.loads(path.read_text()) if path.is_file() else new
    record.setdefault("models", {})
    record.setdefault("distinct_destinations", False)
    if record["distinct_destinations"] != distinct_destinations:
        flag = "with" if record["distinct_destinations"] else "without"
        raise ValueError(f"{out} holds runs {flag} --distinct-destinations; use another --out")
    if record["env_kwargs"] != env_kwargs:
        raise ValueError(
            f"{out} holds runs with --env-kwargs {record['env_kwargs']}, not {env_kwargs}; use another --out"
        )
    if record["seed"] != seed:
        raise ValueError(f"{out} holds runs from --seed {record['seed']}, not {seed}; use another --out")
    for method, model_path in sorted(models.items()):
        digest = model_digest(model_path)
        if record["models"].setdefault(method, digest) != digest:
            raise ValueError(f"{out} holds {method} runs of another model file than {model_path}; use another --out")
    write_text_atomic(path, json.dumps(record, sort_keys=True, indent=2) + "\n")


def write_reports(args: argparse.Namespace, methods: list[str], models: dict[str, str]) -> None:
    """Tables, comparison and figures from the folder's ``runs.csv`` (the runs of ``methods`` only)."""
    rows = [row for row in read_results(args.out / "runs.csv") if row["method"] in methods]
    default_nodes, default_agents = args.default_setting
    write_text_atomic(
        args.out / "table1.md", table1(rows, methods, args.nodes, args.agents, args.runs, default_nodes, args.std)
    )
    write_text_atomic(args.out / "table2.md", table2(rows, default_nodes, default_agents, args.runs, args.std))
    write_text_atomic(
        args.out / "comparison.md",
        comparison(rows, methods, default_nodes, default_agents, args.reference or "compass"),
    )
    figure3(rows, methods, default_nodes, default_agents, args.out / "fig3_uncertainty.png")
    shown = "compass" if "compass" in methods else methods[0]
    extra = tuple(sorted(shared_env_kwargs(args).items()))
    spec = RunSpec(
        shown, default_nodes, default_agents, args.targets, args.budget, 0, args.seed, extra, args.distinct_destinations
    )
    figure1(shown, models.get(shown), spec, args.out / "fig1_episode.png")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="compass eval", description="The paper's tables and figures.")
    parser.add_argument(
        "--methods",
        nargs="+",
        default=list(METHODS),
        help=f"methods, of {list(METHODS)}, and variants METHOD:TAG of learned ones",
    )
    parser.add_argument(
        "--models",
        nargs="+",
        default=None,
        metavar="METHOD=PATH",
        help="model files of learned methods (METHOD may be a variant METHOD:TAG)",
    )
    parser.add_argument("--nodes", nargs="+", type=int, default=[100, 200, 400], help="graph sizes K")
    parser.add_argument("--agents", nargs="+", type=int, default=[2, 3, 5], help="team sizes M")
    parser.add_argument("--targets", type=int, default=8, help="targets N")
    parser.add_argument("--budget", type=int, default=30, help="budget B")
    parser.add_argument("--runs", type=positive_int, default=10, help="runs per setting and method (tables)")
    parser.add_argument("--fig3-runs", type=int, default=20, help="runs at the default setting (Fig. 3)")
    parser.add_argument("--default-setting", nargs=2, type=int, default=[200, 3], metavar=("K", "M"),
                        help="the setting of Table II and the figures")  # fmt: skip
    parser.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE",
                        help="other env keywords for every setting, as in training (e.g. k_neighbors:6)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=100_000, help="seed of run 0 (run r uses seed + r)")
    parser.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    parser.add_argument("--workers", type=positive_int, default=2, help="worker processes")
    parser.add_argument("--reference", default=None, metavar="METHOD",
                        help="the method comparison.md compares every other against (default: compass)")  # fmt: skip
    parser.add_argument("--distinct-destinations", action="store_true",
                        help="learned teams draw their moves in turn, each agent avoiding the nodes its teammates move "
                             "to (ours, not the paper's; teams that communicate only)")  # fmt: skip
    parser.add_argument("--std", action="store_true", help="tables show mean ± std")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        shared_env_kwargs(args)
        check_no_repeats(args)
        models = parse_models(args.models)
        if tuple(args.default_setting) not in {(k, m) for k in args.nodes for m in args.agents}:
            raise ValueError(f"--default-setting {args.default_setting} is not in --nodes x --agents")
        probe = plan_runs(args, list(HEURISTIC_METHODS[:1]))
        if args.distinct_destinations:
            check_communication(args.methods, probe)
        methods = check_plan(args.methods, models, probe)
        if not methods:
            raise ValueError("no method to evaluate")
        if args.reference is not None and args.reference not in methods:
            if args.reference in args.methods:
                raise ValueError(
                    f"--reference {args.reference!r} has no model file (give --models {args.reference}=PATH)"
                )
            raise ValueError(f"--reference {args.reference!r} is not one of the methods to evaluate {methods}")
    except ValueError as error:
        raise SystemExit(f"compass eval: error: {error}") from None
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        check_folder_record(args.out, shared_env_kwargs(args), args.seed, models, args.distinct_destinations)
    except ValueError as error:
        raise SystemExit(f"compass eval: error: {error}") from None
    failures = run_all(plan_runs(args, methods), models, args.out, args.workers, not args.no_progress)
    write_reports(args, methods, models)
    print(
        f"results in {args.out}/: runs.csv, table1.md, table2.md, comparison.md, fig3_uncertainty.png, "
        "fig1_episode.png, evaluation.json"
    )
    if failures:
        raise SystemExit(f"compass eval: {failures} run(s) failed; see {args.out / 'errors.csv'} (rerun to retry)")


if __name__ == "__main__":
    main()
