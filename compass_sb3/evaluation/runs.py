"""A folder of runs: ``runs.csv`` (read, appended), ``errors.csv``, resumption, the folder record, the worker pool.

Each finished run is appended at once to ``runs.csv`` (one line, flushed) by the driver alone, whichever Executor
played it, so an interrupted evaluation resumes where it stopped; a run that fails goes to ``errors.csv`` and the
others go on. ``evaluation.json`` keeps a folder to one set of runs (see :func:`check_folder_record`).
"""

from __future__ import annotations

import concurrent.futures
import csv
import json
import multiprocessing
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, cast

import numpy as np

from compass_sb3.envs.persistent_monitoring_v0 import EPISODE_METRICS
from compass_sb3.evaluation.methods import is_method_name
from compass_sb3.evaluation.play import KEY_COLUMNS, RESULT_COLUMNS, RunSpec, evaluate_run, spec_fields
from compass_sb3.files import write_text_atomic
from compass_sb3.manifest import file_sha256
from compass_sb3.process import init_worker

RUNS_FILE = "runs.csv"
ERRORS_FILE = "errors.csv"
# What a folder's runs were made with besides their keys (see check_folder_record).
FOLDER_RECORD = "evaluation.json"
# The columns of runs.csv read as numbers.
INTEGER_COLUMNS = ("n_nodes", "n_agents", "n_targets", "budget", "run", "seed")
REAL_COLUMNS = (*EPISODE_METRICS, "team_return", "inference_ms")


def read_results(path: Path) -> list[dict[str, Any]]:
    """Rows of ``runs.csv``, one per run key.

    A line cut short by an interruption (or glued to one) is dropped, and so is a repeat of a run already read (two
    evaluations writing to one folder at once), which would otherwise count twice in the means and shrink the
    standard errors.

    :param path: the ``runs.csv`` file (none: no rows)
    :return: the rows with their numbers parsed (``unc_over_time`` as an array)
    """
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
        for name in INTEGER_COLUMNS:
            parsed[name] = int(fields[name])
        for name in REAL_COLUMNS:
            parsed[name] = float(fields[name])
        parsed["unc_over_time"] = np.array([float(u) for u in fields["unc_over_time"].split()])
    except ValueError:
        return None
    if not is_method_name(parsed["method"]) or len(parsed["unc_over_time"]) != parsed["budget"] + 1:
        return None
    return parsed


def append_row(path: Path, row: Mapping[str, Any], columns: tuple[str, ...]) -> None:
    """Append one line and flush it to disk, writing the header first for a new file.

    A last line cut by an interruption is first closed with a line end, so that the new row starts a line of its
    own (the cut line is then dropped by :func:`read_results`).

    :param path: the CSV file
    :param row: the values, by column
    :param columns: the file's columns, in order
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


def worker_pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """The default Executor: processes that run the episodes; they share the cores, so each runs one BLAS thread
    (:func:`compass_sb3.process.limit_blas_threads`; measured in docs/benchmarks.md), and each ends with its parent
    (a killed ``compass eval`` leaves no worker behind).

    :param workers: worker processes
    """
    context = multiprocessing.get_context("forkserver")
    return concurrent.futures.ProcessPoolExecutor(workers, context, initializer=init_worker, initargs=(os.getpid(),))


def run_all(
    specs: Iterable[RunSpec],
    models: Mapping[str, str],
    out: Path,
    executor: concurrent.futures.Executor,
    progress: bool = False,
) -> int:
    """Run what ``runs.csv`` lacks through ``executor``; the results are written here as they finish.

    :param specs: every run of the evaluation (:func:`compass_sb3.evaluation.plan.plan_runs`)
    :param models: model file of each learned method
    :param out: the output folder
    :param executor: plays the runs (its ``submit(fn, *args)`` returns a ``concurrent.futures.Future``); left open
    :param progress: show a progress bar
    :return: how many runs failed (written to ``errors.csv``)
    """
    specs = list(specs)
    runs = out / RUNS_FILE
    done = {tuple(row[c] for c in KEY_COLUMNS) for row in read_results(runs)}
    todo = [spec for spec in specs if spec.key() not in done]
    print(f"{len(specs) - len(todo)} of {len(specs)} runs already in {runs}; running {len(todo)}")
    futures = {executor.submit(evaluate_run, spec, models.get(spec.method)): spec for spec in todo}
    finished: Iterable[concurrent.futures.Future] = concurrent.futures.as_completed(futures)
    if progress:
        from tqdm import tqdm

        finished = tqdm(finished, total=len(futures), desc="compass eval", unit="run")
    failures = 0
    recorded: set[concurrent.futures.Future] = set()
    try:
        for future in finished:
            failures += _record(future, futures[future], out)
            recorded.add(future)
    except KeyboardInterrupt:
        # Ctrl-C: no queued run starts; those already playing finish and are kept (a rerun resumes after them)
        for future in futures:
            future.cancel()
        for future in concurrent.futures.as_completed([f for f in futures if f not in recorded and not f.cancelled()]):
            if not isinstance(future.exception(), KeyboardInterrupt):  # a worker that got the Ctrl-C too: rerun
                _record(future, futures[future], out)
        raise
    return failures


def _record(future: concurrent.futures.Future, spec: RunSpec, out: Path) -> int:
    """Append a finished run's result to ``runs.csv``, or its error to ``errors.csv``; returns 1 for an error."""
    try:
        append_row(out / RUNS_FILE, future.result(), RESULT_COLUMNS)
        return 0
    except Exception as error:  # one broken run must not lose the others
        fields = spec_fields(spec)
        append_row(out / ERRORS_FILE, {**fields, "error": f"{type(error).__name__}: {error}"}, (*fields, "error"))
        return 1


def check_folder_record(
    out: Path,
    env_kwargs: Mapping[str, Any],
    seed: int,
    models: Mapping[str, str],
    distinct_destinations: bool = False,
) -> dict[str, str]:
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
    :return: the SHA-256 of each model file, by method
    """
    env_kwargs = dict(env_kwargs)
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
    digests = {method: file_sha256(Path(model_path)) for method, model_path in sorted(models.items())}
    for method, digest in digests.items():
        if record["models"].setdefault(method, digest) != digest:
            raise ValueError(
                f"{out} holds {method} runs of another model file than {models[method]}; use another --out"
            )
    write_text_atomic(path, json.dumps(record, sort_keys=True, indent=2) + "\n")
    return digests
