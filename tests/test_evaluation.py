"""``compass eval`` end to end: determinism, common random numbers, executors, resuming, failed runs, bad input,
tables and figures of real runs."""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import hashlib
import io
import json
import multiprocessing
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from threadpoolctl import threadpool_limits

from compass_sb3 import CompassPPO, make_vec_env
from compass_sb3 import evaluation as ev
from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.evaluation.cli import plan_from_argv
from compass_sb3.process import BLAS_THREAD_VARIABLES

TRAIN_ENV = dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=5)
TINY_NET = dict(d_model=32, n_heads=2)
# Table I's grid: two K, two M (one agent included), run 2 only at the default setting (for Fig. 3).
GRID = ["--nodes", "30", "40", "--agents", "1", "2", "--targets", "2", "--budget", "10", "--runs", "2",
        "--fig3-runs", "3", "--default-setting", "30", "2", "--seed", "500"]  # fmt: skip
METHODS = ["compass", "no_presence", "auction", "coverage", "random"]
HEURISTIC = ("auction", "coverage", "random")
LABEL = {"compass": "COMPASS", "no_presence": "No PresenceInfo", "auction": "Auction", "coverage": "Coverage",
         "random": "Random"}  # fmt: skip
N_RUNS = len(METHODS) * (3 * 2 + 3)  # three settings with runs 0-1, the default one with runs 0-2
# One small setting for the quick checks.
SMALL = ["--nodes", "30", "--agents", "2", "--targets", "2", "--budget", "10", "--runs", "1", "--fig3-runs", "0",
         "--default-setting", "30", "2"]  # fmt: skip


def evaluate(out: Path, *extra: str, methods=METHODS, models=None, workers: int = 1, grid=GRID) -> str:
    """Run ``compass eval`` in this process; returns what it printed."""
    argv = ["--methods", *methods, *grid, "--out", str(out), "--workers", str(workers), "--no-progress", *extra]
    if models:
        argv += ["--models", *(f"{method}={path}" for method, path in models.items())]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        ev.main(argv)
    return printed.getvalue()


def plan_of(argv: list[str]) -> ev.EvaluationPlan:
    """The plan ``compass eval`` builds from ``argv``."""
    return plan_from_argv(argv)


def raw_rows(path: Path) -> list[dict[str, str]]:
    """The lines of ``runs.csv`` as strings, read without the module under test."""
    with path.open(newline="") as stream:
        return list(csv.DictReader(stream))


def without_timing(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{key: value for key, value in row.items() if key != "inference_ms"} for row in rows]


def key(row: dict) -> tuple:
    return tuple(str(row[name]) for name in ev.KEY_COLUMNS)


def train_tiny(path: Path, **policy_kwargs) -> str:
    model = CompassPPO(
        "CompassPolicy",
        make_vec_env(2, TRAIN_ENV, seed=0),
        n_steps=5,
        batch_size=10,
        n_epochs=1,
        seed=0,
        policy_kwargs={**TINY_NET, **policy_kwargs},
    )
    model.learn(20)
    model.save(path)
    return str(path)


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, str]:
    folder = tmp_path_factory.mktemp("models")
    return {
        "compass": train_tiny(folder / "compass.zip"),
        "no_presence": train_tiny(folder / "no_presence.zip", presence=False),
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory, models) -> tuple[Path, str]:
    """One full evaluation: five methods (two learned) on the grid, one worker."""
    out = tmp_path_factory.mktemp("reference")
    return out, evaluate(out, models=models)


@pytest.fixture(scope="module")
def two_workers(tmp_path_factory) -> tuple[Path, str]:
    """The heuristics on the same grid with two workers; COMPASS asked for without a model file."""
    out = tmp_path_factory.mktemp("two_workers")
    return out, evaluate(out, methods=["compass", *HEURISTIC], workers=2)


# ------------------------------------------------------------------------------------------ the runs
def test_every_planned_run_is_in_runs_csv_once(reference):
    out, printed = reference
    assert f"0 of {N_RUNS} runs already" in printed
    rows = ev.read_results(out / "runs.csv")
    assert len(rows) == N_RUNS == len(raw_rows(out / "runs.csv"))
    assert len({key(row) for row in rows}) == N_RUNS
    for row in rows:
        assert row["run"] < (3 if (row["n_nodes"], row["n_agents"]) == (30, 2) else 2)
        assert row["seed"] == 500 + row["run"]
        assert (row["n_targets"], row["budget"]) == (2, 10)
        assert len(row["unc_over_time"]) == 10 + 1  # the reset and every decision step
        assert np.all((row["unc_over_time"] > 0) & (row["unc_over_time"] <= 1.0 + 1e-6))
        assert row["avg_unc"] == pytest.approx(row["unc_over_time"].mean(), abs=1e-4)
        assert 0 <= row["min_visits"] <= row["avg_visits"] and row["inference_ms"] > 0


def test_every_method_meets_the_same_episodes(reference):
    out, _ = reference
    episodes = {}
    for row in raw_rows(out / "runs.csv"):
        setting_run = (row["n_nodes"], row["n_agents"], row["run"])
        # Same seed, and the same episode: Avg Unc after the reset, before any decision, is the same for all.
        episodes.setdefault(setting_run, set()).add((row["seed"], row["unc_over_time"].split()[0]))
    assert len(episodes) == N_RUNS // len(METHODS)
    assert all(len(methods_saw) == 1 for methods_saw in episodes.values()), episodes
    for n_nodes, n_agents in [("30", "1"), ("30", "2"), ("40", "1"), ("40", "2")]:
        first, second = episodes[(n_nodes, n_agents, "0")], episodes[(n_nodes, n_agents, "1")]
        assert first != second  # another run is another episode


def test_two_fresh_evaluations_give_the_same_runs(reference, models, tmp_path):
    out, _ = reference
    evaluate(tmp_path, models=models)
    # Identical line by line, learned methods included (one worker: the same runs in the same order), except the
    # wall-clock inference time.
    assert without_timing(raw_rows(tmp_path / "runs.csv")) == without_timing(raw_rows(out / "runs.csv"))


def test_two_workers_give_the_same_rows_as_one(reference, two_workers):
    (one, _), (two, _) = reference, two_workers
    heuristic_rows = [row for row in raw_rows(one / "runs.csv") if row["method"] in HEURISTIC]
    rows = raw_rows(two / "runs.csv")
    assert len(rows) == len(heuristic_rows) == 3 * N_RUNS // len(METHODS)
    assert sorted(map(str, without_timing(rows))) == sorted(map(str, without_timing(heuristic_rows)))


def spawned_pool() -> concurrent.futures.Executor:
    return concurrent.futures.ProcessPoolExecutor(2, multiprocessing.get_context("spawn"))


@pytest.mark.parametrize(
    "make_executor",
    [lambda: concurrent.futures.ThreadPoolExecutor(1), pytest.param(spawned_pool, marks=pytest.mark.slow)],
    ids=["one-thread", "two-spawned-processes"],
)
def test_an_executor_given_plays_the_same_runs_as_the_default_pool(make_executor, reference, models, tmp_path):
    """run_evaluation through another Executor (a Ray backend's, say): the same rows, records and reports."""
    out, _ = reference
    argv = ["--methods", *METHODS, *GRID, "--out", str(tmp_path), "--no-progress"]
    plan = plan_of([*argv, "--models", *(f"{method}={path}" for method, path in models.items())])
    # One BLAS thread, as the default pool's workers run (a thread of this process would otherwise use as many as
    # this process does, and the sums of a product differ in the last bit)
    with contextlib.redirect_stdout(io.StringIO()), threadpool_limits(1), make_executor() as executor:
        assert ev.run_evaluation(plan, executor) == 0
        assert executor.submit(sum, [1, 2]).result() == 3  # left open: it is its owner's to shut down
    assert sorted(map(str, without_timing(raw_rows(tmp_path / "runs.csv")))) == sorted(
        map(str, without_timing(raw_rows(out / "runs.csv")))
    )
    for name in (ev.FOLDER_RECORD, "table2.md", "comparison.md"):  # (table1.md shows the wall-clock times)
        assert (tmp_path / name).read_text() == (out / name).read_text(), name


def test_evaluation_workers_run_one_blas_thread():
    import concurrent.futures
    import importlib
    import multiprocessing

    from threadpoolctl import threadpool_info

    def blas_threads(pool: concurrent.futures.Executor) -> set[int]:
        with pool:
            return {info["num_threads"] for info in pool.submit(threadpool_info).result() if info["user_api"] == "blas"}

    if any(name in os.environ for name in BLAS_THREAD_VARIABLES):
        pytest.skip("a BLAS thread variable is set")
    context = multiprocessing.get_context("forkserver")
    load_numpy = {"initializer": importlib.import_module, "initargs": ("numpy",)}
    bare_pool = concurrent.futures.ProcessPoolExecutor(1, context, **load_numpy)
    if max(blas_threads(bare_pool), default=1) < 2:
        pytest.skip("a fresh process runs one BLAS thread here anyway")
    assert blas_threads(ev.worker_pool(1)) == {1}


def test_a_learned_method_without_a_model_file_is_skipped_not_replaced(two_workers):
    out, printed = two_workers
    assert "skipping compass: no model file" in printed
    assert {row["method"] for row in raw_rows(out / "runs.csv")} == set(HEURISTIC)
    header = (out / "table1.md").read_text().splitlines()[0]
    assert "COMPASS" not in header and "Auction M=1" in header


def test_a_resumed_learned_run_matches_the_uninterrupted_one(reference, models, tmp_path):
    out, _ = reference
    rows = raw_rows(out / "runs.csv")
    missing = next(row for row in rows if row["method"] == "compass" and row["run"] == "1")
    with (tmp_path / "runs.csv").open("w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=ev.RESULT_COLUMNS)
        writer.writeheader()
        writer.writerows(row for row in rows if row is not missing)
    specs = ev.plan_runs(plan_of(["--methods", *METHODS, *GRID, "--out", str(tmp_path)]), METHODS)
    with ev.worker_pool(1) as pool:
        assert ev.run_all(specs, models, tmp_path, pool) == 0
    (resumed,) = [row for row in raw_rows(tmp_path / "runs.csv") if key(row) == key(missing)]
    assert without_timing([resumed]) == without_timing([missing])


# ------------------------------------------------------------------------------------------- resuming
def test_an_interrupted_evaluation_resumes_where_it_stopped(tmp_path):
    out = tmp_path / "out"
    argv = ["--methods", "random", "--nodes", "30", "--agents", "2", "--targets", "2", "--budget", "10", "--fig3-runs",
            "0", "--default-setting", "30", "2", "--out", str(out), "--workers", "1", "--no-progress"]  # fmt: skip
    runs = out / "runs.csv"
    process = subprocess.Popen(
        [sys.executable, "-m", "compass_sb3.evaluation", *argv, "--runs", "1000"],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60
        while not (runs.is_file() and runs.read_text().count("\n") >= 4):  # the header and three runs
            assert process.poll() is None, "the evaluation ended before it was interrupted"
            assert time.monotonic() < deadline, "no runs written within 60 s"
            time.sleep(0.02)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)  # the evaluation and its worker processes, mid-run
        process.wait()
    done = ev.read_results(runs)
    n_done = len(done)
    assert n_done >= 3 and [row["run"] for row in done] == list(range(n_done))
    # A line torn by a crash mid-write (and ended by a later write): it stays in the file and counts as no run.
    last = runs.read_text().splitlines()[-1]
    with runs.open("a", newline="") as stream:
        stream.write(last[: len(last) // 2] + "\r\n")
    before = runs.read_bytes()

    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        ev.main([*argv, "--runs", str(n_done + 2)])
    assert f"{n_done} of {n_done + 2} runs already in {runs}; running 2" in printed.getvalue()
    assert runs.read_bytes().startswith(before)  # finished runs are neither rerun nor rewritten
    rows = ev.read_results(runs)
    assert sorted(row["run"] for row in rows) == list(range(n_done + 2))  # each key once, none lost
    assert len(raw_rows(runs)) == n_done + 2 + 1  # the torn line is still there, skipped


def test_a_line_cut_short_is_ignored(reference, tmp_path):
    out, _ = reference
    text = (out / "runs.csv").read_text()
    lines = text.splitlines()
    runs = tmp_path / "runs.csv"
    runs.write_text(text + lines[3][:60] + "\r\n")  # a crash in the middle of a line, at the metrics
    rows = ev.read_results(runs)
    assert len(rows) == N_RUNS and len({key(row) for row in rows}) == N_RUNS
    runs.write_text(text + lines[3] + "\r\n")  # a run written twice (two evaluations in one folder) counts once
    rows = ev.read_results(runs)
    assert len(rows) == N_RUNS and len({key(row) for row in rows}) == N_RUNS
    runs.write_text(lines[0] + "\r\n")
    assert ev.read_results(runs) == []
    assert ev.read_results(tmp_path / "nothing.csv") == []


def _small_plan(out: Path) -> list[ev.RunSpec]:
    return ev.plan_runs(plan_of(["--methods", "random", *SMALL, "--runs", "3", "--out", str(out)]), ["random"])


def test_resuming_after_a_crash_mid_write_keeps_every_run(tmp_path):
    specs = _small_plan(tmp_path)
    rows = [ev.evaluate_run(spec, None) for spec in specs[:2]]
    for row in rows[:1]:
        ev.append_row(tmp_path / "runs.csv", row, ev.RESULT_COLUMNS)
    full = io.StringIO()
    csv.DictWriter(full, fieldnames=ev.RESULT_COLUMNS).writerow({c: rows[1][c] for c in ev.RESULT_COLUMNS})
    with (tmp_path / "runs.csv").open("a", newline="") as stream:
        stream.write(full.getvalue()[:50])  # killed while writing run 1
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        assert ev.run_all(specs, {}, tmp_path, pool) == 0
    results = ev.read_results(tmp_path / "runs.csv")
    assert sorted(row["run"] for row in results) == [0, 1, 2]


def test_a_line_cut_in_its_last_field_is_ignored(reference, tmp_path):
    out, _ = reference
    header, first, second = (out / "runs.csv").read_text().splitlines()[:3]
    runs = tmp_path / "runs.csv"
    runs.write_text(f"{header}\r\n{first}\r\n{second[:-20]}")  # killed near the end of the last line
    assert [key(row) for row in ev.read_results(runs)] == [key(raw_rows(out / "runs.csv")[0])]


# ---------------------------------------------------------------------------------------- failed runs
def test_a_failed_run_does_not_lose_the_others(tmp_path):
    good = [ev.RunSpec("random", 30, 2, 2, 10, 0, 7), ev.RunSpec("coverage", 30, 2, 2, 10, 0, 7)]
    bad = [
        ev.RunSpec("auction", 30, 40, 2, 10, 0, 7),  # more agents than nodes: the env refuses it (check_plan skipped)
        ev.RunSpec("compass", 30, 2, 2, 10, 0, 7),  # its model file does not exist
    ]
    specs = [good[0], bad[0], bad[1], good[1]]
    models = {"compass": str(tmp_path / "missing.zip")}
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), ev.worker_pool(1) as pool:
        assert ev.run_all(specs, models, tmp_path, pool) == 2
    assert sorted(key(row) for row in raw_rows(tmp_path / "runs.csv")) == sorted(map(key, map(vars, good)))
    errors = raw_rows(tmp_path / "errors.csv")
    assert sorted(key(row) for row in errors) == sorted(map(key, map(vars, bad)))
    by_method = {row["method"]: row["error"] for row in errors}
    assert "n_agents" in by_method["auction"]
    assert "no such model file" in by_method["compass"]
    # A rerun retries only the failed runs.
    with contextlib.redirect_stdout(printed), ev.worker_pool(1) as pool:
        assert ev.run_all(specs, models, tmp_path, pool) == 2
    assert "2 of 4 runs already" in printed.getvalue() and "running 2" in printed.getvalue()
    assert len(raw_rows(tmp_path / "runs.csv")) == 2 and len(raw_rows(tmp_path / "errors.csv")) == 4


# ------------------------------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def bad_models(tmp_path_factory) -> dict[str, str]:
    folder = tmp_path_factory.mktemp("bad_models")
    mlp = CompassPPO("MultiInputPolicy", make_vec_env(1, TRAIN_ENV, seed=0), n_steps=5, batch_size=10, seed=0)
    mlp.save(folder / "mlp.zip")
    (folder / "corrupt.zip").write_text("not a model")
    return {"mlp": str(folder / "mlp.zip"), "corrupt": str(folder / "corrupt.zip"), "missing": str(folder / "no.zip")}


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--methods", "random", "nosuch"], "unknown method.*nosuch"),
        (["--models", "random=x.zip"], "'random' is not a learned method"),
        (["--models", "compass"], "METHOD=PATH.*'compass'"),
        (["--methods", "compass", "random", "--models", "compass={missing}"], "--models compass: no such file"),
        (["--methods", "compass", "--models", "compass={compass}", "--targets", "3"],
         "trained with 2 targets.*\\[3\\]"),
        (["--methods", "compass", "--models", "compass={mlp}"], "MultiInputActorCriticPolicy, not a CompassPolicy"),
        (["--methods", "compass", "--models", "compass={corrupt}"], "zip"),
        (["--methods", "random", "--agents", "2", "40"], "n_agents must be .* got 40"),
        (["--methods", "random", "--budget", "0"], "budget must be"),
        (["--methods", "random", "--default-setting", "50", "2"], "--default-setting \\[50, 2\\] is not in"),
        (["--methods", "compass"], "no method to evaluate"),
        (["--methods", "random:x"], "unknown method.*'random:x'.*METHOD:TAG"),
        (["--models", "random:x=x.zip"], "'random:x' is not a learned method"),
        (["--models", "compass:a/b=x.zip"], "'compass:a/b' is not a learned method.*TAG of letters"),
        (["--methods", "compass:np", "--models", "compass:np={no_presence}"], "--models compass:np: .* is a policy"),
        (["--methods", "random", "auction", "--reference", "coverage"], "--reference 'coverage' is not one of"),
        (["--methods", "compass", "random", "--reference", "compass"], "--reference 'compass' has no model file"),
        (["--methods", "random", "auction", "random"], "--methods gives \\['random'\\] more than once"),
        (["--methods", "random", "--agents", "2", "2"], "--agents gives \\[2\\] more than once"),
        (["--models", "compass=a.zip", "compass=b.zip"], "--models names 'compass' twice"),
    ],
    ids=["unknown-method", "models-not-learned", "models-no-equals", "models-missing-file", "models-other-targets",
         "models-not-compass", "models-corrupt", "agents-over-nodes", "budget-zero", "default-setting-off-grid",
         "nothing-to-run", "variant-of-heuristic", "models-variant-of-heuristic", "models-variant-bad-tag",
         "models-variant-other-architecture", "reference-not-evaluated", "reference-without-model", "repeated-method",
         "repeated-grid-value", "repeated-model"],
)  # fmt: skip
def test_bad_input_fails_before_any_run(extra, message, models, bad_models, tmp_path):
    paths = {**models, **bad_models}
    argv = [*SMALL, "--out", str(tmp_path / "out"), "--workers", "1", "--no-progress"]
    argv += [part.format(**paths) for part in extra]
    with pytest.raises(SystemExit) as failure:
        with contextlib.redirect_stdout(io.StringIO()):
            ev.main(argv)
    text = str(failure.value.code)
    assert text.startswith("compass eval: error: ")
    assert re.search(message, text), text
    assert not (tmp_path / "out" / "runs.csv").exists()


@pytest.mark.parametrize("flag", ["--runs", "--workers"])
def test_counts_below_one_are_refused_by_the_parser(flag, tmp_path, capsys):
    with pytest.raises(SystemExit) as failure:
        ev.main([*SMALL, flag, "0", "--out", str(tmp_path / "out")])
    assert failure.value.code == 2 and f"argument {flag}: must be an integer >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------------------- tables
def cells_of(line: str) -> list[str]:
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def number(cell: str) -> str:
    return cell.strip("*").split(" ± ")[0]


def means(rows: list[dict[str, str]], column: str, **where) -> dict[str, float]:
    """Mean of ``column`` per method over the rows matching ``where`` (the tables' runs: run < 2)."""
    chosen = [r for r in rows if int(r["run"]) < 2 and all(r[k] == str(v) for k, v in where.items())]
    return {m: float(np.mean([float(r[column]) for r in chosen if r["method"] == m])) for m in METHODS}


TABLE1_ROWS = [("Avg Unc ↓", "avg_unc", min), ("Avg JSD ↓", "jsd", min), ("Min Visits ↑", "min_visits", max),
               ("Avg Visits ↑", "avg_visits", max)]  # fmt: skip


def test_table1_has_the_papers_layout_and_bolds_the_best_method(reference):
    out, _ = reference
    lines = (out / "table1.md").read_text().splitlines()
    header = cells_of(lines[0])
    columns = [(m, a) for m in METHODS for a in (1, 2)]
    assert header == ["Metric", "K"] + [f"{LABEL[m]} M={a}" for m, a in columns]
    assert lines[1] == "|---|---|" + "---:|" * len(columns)
    expected = [(label, column, best, k) for label, column, best in TABLE1_ROWS for k in (30, 40)]
    expected.append(("Inference Time (ms) ↓", "inference_ms", min, 30))  # at the default K only
    assert len(lines) == 2 + len(expected)
    rows = raw_rows(out / "runs.csv")
    for line, (label, column, best, k) in zip(lines[2:], expected, strict=True):
        cells = cells_of(line)
        assert cells[:2] == [label, str(k)]
        values = dict(zip(columns, cells[2:], strict=True))
        digits = 1 if "visits" in column else 2
        for a in (1, 2):
            group = means(rows, column, n_nodes=k, n_agents=a)
            bold = [m for m in METHODS if values[(m, a)].startswith("**")]
            assert len(bold) == 1, (label, k, a, values)
            assert group[bold[0]] == best(group.values()), (label, k, a, group, bold)
            for m in METHODS:
                assert number(values[(m, a)]) == f"{group[m]:.{digits}f}", (label, k, m, a)


def test_std_adds_the_spread_to_every_cell_without_rerunning(reference, models, tmp_path):
    out, _ = reference
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    printed = evaluate(copy, "--std", models=models)
    assert f"{N_RUNS} of {N_RUNS} runs already" in printed and "running 0" in printed
    for name in ("table1.md", "table2.md"):
        plain = (out / name).read_text().splitlines()[2:]
        spread = (copy / name).read_text().splitlines()[2:]
        for line, line_std in zip(plain, spread, strict=True):
            assert all(" ± " in cell for cell in cells_of(line_std)[2 if name == "table1.md" else 1 :])
            assert [number(c) for c in cells_of(line_std)] == [number(c) for c in cells_of(line)]
    row = raw_rows(out / "runs.csv")
    unc = [float(r["avg_unc"]) for r in row if (r["method"], r["n_nodes"], r["n_agents"]) == ("random", "30", "1")]
    assert (
        cells_of((copy / "table1.md").read_text().splitlines()[2])[2 + 8].strip("*").endswith(f" ± {np.std(unc):.2f}")
    )


def test_table2_lists_the_full_model_and_the_ablations_present(reference):
    out, _ = reference
    lines = (out / "table2.md").read_text().splitlines()
    assert cells_of(lines[0]) == ["Variant", "Uncertainty", "RMSE", "Visits"]
    assert lines[1] == "|---|---:|---:|---:|"
    assert [cells_of(line)[0] for line in lines[2:]] == ["Full COMPASS", "No PresenceInfo"]
    rows = raw_rows(out / "runs.csv")
    table = {cells_of(line)[0]: cells_of(line)[1:] for line in lines[2:]}
    for i, (column, best, digits) in enumerate([("avg_unc", min, 2), ("rmse", min, 2), ("avg_visits", max, 1)]):
        group = {
            m: v for m, v in means(rows, column, n_nodes=30, n_agents=2).items() if m in ("compass", "no_presence")
        }
        shown = {"compass": table["Full COMPASS"][i], "no_presence": table["No PresenceInfo"][i]}
        bold = [m for m, cell in shown.items() if cell.startswith("**")]
        assert len(bold) == 1 and group[bold[0]] == best(group.values())
        assert all(number(shown[m]) == f"{group[m]:.{digits}f}" for m in shown)


def test_mean_se_is_the_mean_and_scipys_standard_error():
    from scipy import stats

    values = np.random.default_rng(0).normal(0.3, 0.1, size=17)
    assert ev.standard_error(values) == pytest.approx(stats.sem(values))
    assert ev.mean_se(values) == f"{values.mean():.3f} ± {stats.sem(values):.3f}"
    assert ev.mean_se(np.array([0.25, 0.75]), signed=True) == "+0.500 ± 0.250"
    assert ev.mean_se(np.array([-0.25, -0.75]), signed=True) == "-0.500 ± 0.250"
    assert np.isnan(ev.standard_error(np.array([0.4])))  # one run has no spread to measure
    assert ev.mean_se(np.array([0.4])) == "0.400"


def test_comparison_pairs_the_runs_and_grades_the_differences():
    """Paired differences against COMPASS: mean and standard error of the per-run differences, with the verdict."""
    rng = np.random.default_rng(0)
    base = rng.uniform(0.5, 1.0, size=20)  # per-episode difficulty, shared by all methods (common random numbers)
    shifts = {"compass": 0.0, "auction": 0.05, "random": 0.0, "coverage": -0.05}
    rows = []
    for method, shift in shifts.items():
        noise = rng.normal(0.0, 0.01, size=20) if method != "compass" else np.zeros(20)
        noise -= noise.mean()  # the mean difference is exactly the shift
        for run in range(20):
            value = base[run] + shift + noise[run]
            rows.append(dict(method=method, n_nodes=200, n_agents=3, run=run, avg_unc=value, jsd=value, rmse=value,
                             min_visits=-value, avg_visits=-value))  # fmt: skip
    rows.append(dict(rows[-1], n_nodes=100))  # another setting is left out
    text = ev.comparison(rows, ["compass", "auction", "random", "coverage"], 200, 3)
    table = {(cells_of(line)[0], cells_of(line)[1]): cells_of(line)[2:] for line in text.splitlines() if "|" in line}
    for method, verdict in (("Auction", "yes, > 2 SE"), ("Random", "no"), ("Coverage", "no")):
        for metric in ("Avg Unc", "Avg JSD", "RMSE", "Min Visits", "Avg Visits"):
            runs, _, delta, shown_verdict = table[(metric, method)]
            assert runs == "20" and shown_verdict == verdict, (metric, method)
        selected = [r for r in rows if r["method"] == method.lower() and r["n_nodes"] == 200]
        differences = np.array([r["avg_unc"] for r in selected]) - base
        expected = f"{differences.mean():+.3f} ± {differences.std(ddof=1) / np.sqrt(20):.3f}"
        assert table[("Avg Unc", method)][2] == expected
    # The unpaired spread of the episodes (std of base, about 0.15) would hide a 0.05 shift; the pairing shows it.
    assert float(table[("Avg Unc", "Auction")][2].split(" ± ")[1]) < 0.01
    # Without the reference's runs, or with nothing beside them, the file says so in one line instead of a table.
    text = ev.comparison([r for r in rows if r["method"] != "compass"], list(shifts), 200, 3)
    assert "|" not in text and "No runs of compass at K=200, M=3" in text and "--reference" in text
    text = ev.comparison([r for r in rows if r["method"] == "compass"], list(shifts), 200, 3)
    assert "|" not in text and "Only compass has runs" in text
    # Another reference: every difference is taken against it, and the verdict says whether it is the better one.
    text = ev.comparison(rows, ["compass", "auction", "random", "coverage"], 200, 3, reference="coverage")
    assert "| Coverage better |" in text and "Δ = method - Coverage" in text
    table = {(cells_of(line)[0], cells_of(line)[1]): cells_of(line)[2:] for line in text.splitlines() if "|" in line}
    assert table[("Avg Unc", "Coverage")][2:] == ["", ""]
    coverage = np.array([r["avg_unc"] for r in rows if r["method"] == "coverage" and r["n_nodes"] == 200])
    differences = base - coverage
    expected = f"{differences.mean():+.3f} ± {differences.std(ddof=1) / np.sqrt(20):.3f}"
    assert table[("Avg Unc", "COMPASS")][2:] == [expected, "yes, > 2 SE"]  # Coverage's shift is -0.05: it is better
    assert table[("Avg Unc", "Auction")][3] == table[("Min Visits", "Auction")][3] == "yes, > 2 SE"
    # One run has no standard error: the cells show the means alone and the verdict says why there is none.
    first = [r for r in rows if r["run"] == 0 and r["n_nodes"] == 200]
    text = ev.comparison(first, ["compass", "auction"], 200, 3)
    table = {(cells_of(line)[0], cells_of(line)[1]): cells_of(line)[2:] for line in text.splitlines() if "|" in line}
    auction = next(r["avg_unc"] for r in first if r["method"] == "auction")
    assert table[("Avg Unc", "Auction")] == ["1", f"{auction:.3f}", f"{auction - base[0]:+.3f}", "one run: no SE"]


# --------------------------------------------------------------------------------------------- figures
@pytest.mark.parametrize("name", ["fig3_uncertainty.png", "fig1_episode.png"])
def test_figures_are_real_pictures(reference, name):
    out, _ = reference
    with Image.open(out / name) as image:
        assert image.format == "PNG"
        width, height = image.size
        pixels = np.asarray(image.convert("RGB"))
    assert width > 100 and height > 100
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 10  # not a blank canvas
    assert not list(out.glob(".*tmp*"))  # written atomically: no temporary files left


def test_env_kwargs_reach_every_run_and_are_kept_per_folder(tmp_path, capsys):
    out = tmp_path / "out"
    argv = [*SMALL, "--methods", "random", "--out", str(out), "--workers", "1", "--no-progress"]
    ev.main([*argv, "--env-kwargs", "k_neighbors:6", "target_speed:0.3"])
    record = json.loads((out / ev.FOLDER_RECORD).read_text())
    assert record == {
        "env_kwargs": {"k_neighbors": 6, "target_speed": 0.3}, "seed": 100_000, "models": {},
        "distinct_destinations": False,
    }  # fmt: skip
    (row,) = ev.read_results(out / "runs.csv")
    spec = ev.RunSpec("random", 30, 2, 2, 10, 0, row["seed"], (("k_neighbors", 6), ("target_speed", 0.3)))
    assert ev.evaluate_run(spec, None)["team_return"] == pytest.approx(row["team_return"])
    with pytest.raises(SystemExit, match="holds runs with --env-kwargs"):
        ev.main([*argv, "--env-kwargs", "k_neighbors:8"])
    with pytest.raises(SystemExit, match="set by the evaluation"):
        ev.main([*argv, "--env-kwargs", "n_nodes:50"])


def test_stamp_star_no_communication_runs_without_communication(tmp_path):
    path = train_tiny(tmp_path / "stamp_star.zip", share_parameters=False, centralized_critic=False)
    out = tmp_path / "out"
    pair = ["stamp_star", "stamp_star_no_communication"]
    evaluate(out, methods=pair, models=dict.fromkeys(pair, path),
             grid=[*SMALL[:-7], "--runs", "2", "--fig3-runs", "0", "--default-setting", "30", "2"])  # fmt: skip
    rows = ev.read_results(out / "runs.csv")
    by_method = {m: [r for r in rows if r["method"] == m] for m in ("stamp_star", "stamp_star_no_communication")}
    assert [len(v) for v in by_method.values()] == [2, 2]
    # The same policy on the same episodes sees other observations without communication, so it plays otherwise.
    pairs = zip(by_method["stamp_star"], by_method["stamp_star_no_communication"], strict=True)
    assert not all(np.array_equal(a["unc_over_time"], b["unc_over_time"]) for a, b in pairs)
    spec = ev.RunSpec("stamp_star_no_communication", 30, 2, 2, 10, 0, 100_000, (("communication", "shared"),))
    assert spec.env_kwargs()["communication"] == "none"
    assert "communication" not in ev.RunSpec("stamp_star", 30, 2, 2, 10, 0, 100_000).env_kwargs()


def test_distinct_destinations_reach_the_learned_teams_and_are_kept_per_folder(models, tmp_path):
    policy = ev.make_team_policy("compass", models["compass"], distinct_destinations=True)
    env = persistent_monitoring_v0.parallel_env(**{**TRAIN_ENV, "n_agents": 5})
    observations, _ = env.reset(seed=0)
    while env.agents:
        actions = policy.act(observations)
        destinations = [int(observations[agent]["neighbors"][move]) for agent, move in actions.items()]
        assert len(set(destinations)) == len(destinations)
        observations, *_ = env.step(actions)
    out = tmp_path / "out"
    argv = [*SMALL, "--out", str(out), "--workers", "1", "--no-progress", "--models", f"compass={models['compass']}"]
    ev.main([*argv, "--methods", "compass", "random", "--distinct-destinations"])
    assert json.loads((out / ev.FOLDER_RECORD).read_text())["distinct_destinations"] is True
    (row,) = [r for r in ev.read_results(out / "runs.csv") if r["method"] == "compass"]
    spec = ev.RunSpec("compass", 30, 2, 2, 10, 0, row["seed"], distinct_destinations=True)
    again = ev.evaluate_run(spec, models["compass"])
    assert [float(u) for u in again["unc_over_time"].split()] == pytest.approx(row["unc_over_time"], abs=1e-5)
    with pytest.raises(SystemExit, match="holds runs with --distinct-destinations"):
        ev.main([*argv, "--methods", "compass"])
    ev.main([*argv[:-2], "--out", str(tmp_path / "plain"), "--methods", "random"])
    with pytest.raises(SystemExit, match="holds runs without --distinct-destinations"):
        ev.main([*argv[:-2], "--out", str(tmp_path / "plain"), "--methods", "random", "--distinct-destinations"])


@pytest.mark.parametrize(
    "extra",
    [
        ["--methods", "stamp_star_no_communication", "--models", "stamp_star_no_communication=unused.zip"],
        ["--methods", "compass", "--models", "compass=unused.zip", "--env-kwargs", "communication:none"],
    ],
)
def test_distinct_destinations_are_refused_for_teams_that_do_not_communicate(extra, tmp_path):
    with pytest.raises(SystemExit, match="do not communicate"):
        ev.main([*SMALL, "--out", str(tmp_path / "out"), "--no-progress", "--distinct-destinations", *extra])
    assert not (tmp_path / "out").exists()


def test_variants_run_their_own_model_files_as_methods_of_their_own(models, tmp_path):
    """``METHOD:TAG`` is a second model of a learned method: its own rows, labels and paired difference."""
    out = tmp_path / "out"
    variants = {"compass:same": models["compass"], "no_presence:again": models["no_presence"]}
    grid = [*SMALL[:-7], "--runs", "2", "--fig3-runs", "0", "--default-setting", "30", "2"]
    evaluate(out, methods=["compass", "no_presence", *variants, "random"], models={**models, **variants}, grid=grid)
    rows = without_timing(raw_rows(out / "runs.csv"))
    by_method = {m: [{k: v for k, v in r.items() if k != "method"} for r in rows if r["method"] == m]
                 for m in ("compass", "compass:same", "no_presence", "no_presence:again", "random")}  # fmt: skip
    assert all(len(v) == 2 for v in by_method.values())
    # The same model file on the same episodes plays the same moves (each run seeds torch), so a variant differs
    # from its method only by the model file it was given.
    assert sorted(by_method["compass:same"], key=str) == sorted(by_method["compass"], key=str)
    assert sorted(by_method["no_presence:again"], key=str) == sorted(by_method["no_presence"], key=str)
    assert by_method["compass"] != by_method["no_presence"]
    table2 = (out / "table2.md").read_text().splitlines()[2:]
    assert [cells_of(line)[0] for line in table2] == [
        "Full COMPASS", "Full COMPASS [same]", "No PresenceInfo", "No PresenceInfo [again]"
    ]  # fmt: skip
    comparison = {(cells_of(line)[0], cells_of(line)[1]): cells_of(line)[2:]
                  for line in (out / "comparison.md").read_text().splitlines() if "|" in line}  # fmt: skip
    assert comparison[("Avg Unc", "COMPASS [same]")][2] == "+0.000 ± 0.000"
    assert comparison[("Avg Unc", "No PresenceInfo [again]")][2] == comparison[("Avg Unc", "No PresenceInfo")][2]
    assert "COMPASS [same] M=2" in (out / "table1.md").read_text()
    assert set(json.loads((out / ev.FOLDER_RECORD).read_text())["models"]) == {"compass", "no_presence", *variants}
    # Again with the variant as the reference: no new runs, and every difference is taken against the variant.
    printed = evaluate(out, "--reference", "compass:same", methods=["compass", "no_presence", *variants, "random"],
                       models={**models, **variants}, grid=grid)  # fmt: skip
    assert "running 0" in printed
    text = (out / "comparison.md").read_text()
    assert "| COMPASS [same] better |" in text
    against_variant = {(cells_of(line)[0], cells_of(line)[1]): cells_of(line)[2:] for line in text.splitlines()
                       if "|" in line}  # fmt: skip
    assert against_variant[("Avg Unc", "COMPASS")][2] == "+0.000 ± 0.000"
    assert against_variant[("Avg Unc", "No PresenceInfo")][2] == comparison[("Avg Unc", "No PresenceInfo")][2]


def test_a_folder_keeps_its_seed_and_model_files(models, tmp_path):
    """Resuming matches runs by method, setting and run index: another --seed or model file must not reuse them."""
    out = tmp_path / "out"
    argv = [*SMALL, "--out", str(out), "--workers", "1", "--no-progress"]
    ev.main([*argv, "--methods", "compass", "random", "--models", f"compass={models['compass']}"])
    record = json.loads((out / ev.FOLDER_RECORD).read_text())
    assert record["models"] == {"compass": hashlib.sha256(Path(models["compass"]).read_bytes()).hexdigest()}
    rows = raw_rows(out / "runs.csv")
    with pytest.raises(SystemExit, match="from --seed 100000, not 7"):
        ev.main([*argv, "--methods", "random", "--seed", "7"])
    other = tmp_path / "other.zip"  # the same architecture with other weights
    model = CompassPPO.load(models["compass"])
    with torch.no_grad():
        next(model.policy.parameters()).add_(0.1)
    model.save(other)
    with pytest.raises(SystemExit, match="holds compass runs of another model file"):
        ev.main([*argv, "--methods", "compass", "--models", f"compass={other}"])
    assert raw_rows(out / "runs.csv") == rows  # nothing ran
    # The same file under another name is the same model; a new method joins the record.
    same = shutil.copy(models["compass"], tmp_path / "renamed.zip")
    ev.main([*argv, "--methods", "compass", "no_presence", "random", "--models", f"compass={same}",
             f"no_presence={models['no_presence']}"])  # fmt: skip
    assert set(json.loads((out / ev.FOLDER_RECORD).read_text())["models"]) == {"compass", "no_presence"}
    assert len(raw_rows(out / "runs.csv")) == len(rows) * 3 // 2
