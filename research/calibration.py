"""Training-free calibration of the simulator's regime against the paper's Table I (issue 30).

For each candidate setting (env keywords with a physical meaning and a source), this runs the three heuristics
(Random, Coverage, Auction) at the paper's 9 cells (K in 100 200 400, M in 2 3 5; N = 8, B = 30; 10 runs each on
held-out seeds) through ``compass eval``, reads its ``runs.csv``, and writes one Markdown table per candidate with
Avg Unc, Avg JSD, Min Visits and Avg Visits beside Table I, and the bars of issue 30.

Run from the repository root, one candidate at a time (the CPU is shared)::

    nice -n 10 python research/calibration.py --candidates travel clock
    python research/calibration.py --report-only   # tables from the runs already written

Each candidate's runs go to ``research/calibration/<candidate>/`` (``compass eval``'s folder: runs.csv, its
tables); the tables of all candidates to ``research/calibration/tables.md``.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "calibration"
NODES = (100, 200, 400)
AGENTS = (2, 3, 5)
METHODS = ("random", "coverage", "auction")
RUNS = 10
# Held-out seeds: the evaluation's default, far from training seeds.
SEED = 100_000
METRICS = ("avg_unc", "jsd", "min_visits", "avg_visits")
METRIC_LABELS = {"avg_unc": "Avg Unc", "jsd": "Avg JSD", "min_visits": "Min Visits", "avg_visits": "Avg Visits"}
DEFAULT_CELL = (200, 3)

# The candidates: env keywords and where each comes from (docs/calibration.md).
AUTHORS_GP = {"time_length_scale": 3.0, "window_length_scales": 1.993}
CANDIDATES: dict[str, tuple[dict[str, object], str]] = {
    "short_memory": (
        {"time_length_scale": 0.4, "window_length_scales": 2.0, "sampling": "step_end"},
        "the defaults before this calibration: temporal length scale 0.4, window 2 length scales, one sample per step",
    ),
    "authors_gp": (
        {**AUTHORS_GP, "sampling": "step_end"},
        "the authors' GP: temporal length scale 3.0, window 1.993 length scales (5.979); one sample per step",
    ),
    "travel": (
        {**AUTHORS_GP, "sampling": "travel", "sample_spacing": 0.1},
        "the authors' GP; a sample every 0.1 of each agent's own travel, none while it waits (the authors' code,"
        " single-agent; this grid ran at commit 6f6e3a5 as `sample_spacing:0.1`, the keyword's first form)",
    ),
    "clock": (
        {**AUTHORS_GP, "sampling": "clock", "sample_spacing": 0.1},
        "the authors' GP; every agent senses every 0.1 time units (0.1 of travel while moving, as the authors'"
        " code), also while it waits at its node for the step to end",
    ),
    "clock_slow": (
        {**AUTHORS_GP, "sampling": "clock", "sample_spacing": 0.1, "target_speed": 0.05},
        "as `clock`, with the authors' evaluation target speed (1/20 of the agents')",
    ),
    "clock_at_agent": (
        {**AUTHORS_GP, "sampling": "clock", "sample_spacing": 0.1, "detection_position": "agent"},
        "as `clock`, with detections recorded at the agent (the paper's literal wording)",
    ),
}

# The paper's Table I for the heuristics: TABLE_I[method][metric][(K, M)].
_TABLE_I_ROWS = {
    "auction": {
        "avg_unc": ((0.66, 0.63, 0.59), (0.72, 0.66, 0.60), (0.74, 0.70, 0.64)),
        "jsd": ((0.27, 0.22, 0.19), (0.30, 0.24, 0.20), (0.33, 0.25, 0.22)),
        "min_visits": ((4.6, 6.1, 7.2), (4.8, 6.3, 7.8), (4.5, 6.3, 7.5)),
        "avg_visits": ((6.2, 7.8, 9.1), (6.3, 7.5, 9.3), (5.8, 6.9, 8.4)),
    },
    "coverage": {
        "avg_unc": ((0.76, 0.70, 0.63), (0.79, 0.75, 0.69), (0.83, 0.82, 0.75)),
        "jsd": ((0.37, 0.32, 0.27), (0.39, 0.35, 0.29), (0.42, 0.39, 0.33)),
        "min_visits": ((2.8, 3.5, 5.2), (2.9, 3.7, 5.4), (3.0, 3.7, 5.5)),
        "avg_visits": ((4.1, 5.5, 7.5), (4.0, 4.8, 7.2), (3.4, 3.5, 6.5)),
    },
    "random": {
        "avg_unc": ((0.80, 0.78, 0.71), (0.85, 0.82, 0.75), (0.87, 0.84, 0.76)),
        "jsd": ((0.43, 0.41, 0.35), (0.45, 0.43, 0.37), (0.47, 0.46, 0.39)),
        "min_visits": ((3.2, 4.2, 5.5), (3.1, 3.7, 5.0), (1.7, 2.5, 4.2)),
        "avg_visits": ((4.5, 6.1, 7.8), (4.2, 4.6, 6.9), (3.2, 3.2, 5.8)),
    },
}
TABLE_I = {
    method: {
        metric: {(k, m): rows[i][j] for i, k in enumerate(NODES) for j, m in enumerate(AGENTS)}
        for metric, rows in metrics.items()
    }
    for method, metrics in _TABLE_I_ROWS.items()
}
# The bars of issue 30.
BAR_UNC_DEFAULT, BAR_JSD_DEFAULT, BAR_UNC_MEAN, BAR_VISITS_FRACTION = 0.05, 0.07, 0.06, 0.35


def run_candidate(name: str) -> None:
    """Run the candidate's grid through ``compass eval`` (runs already in its runs.csv are skipped)."""
    env_kwargs, _ = CANDIDATES[name]
    command = [
        sys.executable, "-m", "compass_sb3.cli", "eval", "--methods", *METHODS,
        "--nodes", *map(str, NODES), "--agents", *map(str, AGENTS), "--runs", str(RUNS), "--fig3-runs", str(RUNS),
        "--seed", str(SEED), "--out", str(OUT / name), "--workers", "1", "--no-progress",
    ]  # fmt: skip
    if env_kwargs:
        command += ["--env-kwargs", *(f"{key}:{value}" for key, value in env_kwargs.items())]
    print(" ".join(command[1:]), flush=True)
    subprocess.run(command, check=True)


def read_means(name: str) -> dict[tuple[str, int, int], dict[str, float]]:
    """Mean of each metric per (method, K, M) over the runs of the candidate's runs.csv."""
    groups: dict[tuple[str, int, int], list[dict[str, str]]] = {}
    with open(OUT / name / "runs.csv", newline="") as handle:
        for row in csv.DictReader(handle):
            groups.setdefault((row["method"], int(row["n_nodes"]), int(row["n_agents"])), []).append(row)
    return {key: {metric: float(np.mean([float(r[metric]) for r in rows])) for metric in METRICS}
            for key, rows in groups.items()}  # fmt: skip


def bars(means: dict[tuple[str, int, int], dict[str, float]]) -> list[tuple[str, bool, str]]:
    """Each bar of issue 30: (what, met, the numbers)."""
    k, m = DEFAULT_CELL
    out = []
    for method in METHODS:
        ours, paper = means[(method, k, m)], TABLE_I[method]
        d_unc = ours["avg_unc"] - paper["avg_unc"][(k, m)]
        d_jsd = ours["jsd"] - paper["jsd"][(k, m)]
        out.append((f"{method} Avg Unc within {BAR_UNC_DEFAULT} at K={k}, M={m}", abs(d_unc) <= BAR_UNC_DEFAULT,
                    f"{ours['avg_unc']:.3f} vs {paper['avg_unc'][(k, m)]:.2f} ({d_unc:+.3f})"))  # fmt: skip
        out.append((f"{method} Avg JSD within {BAR_JSD_DEFAULT} at K={k}, M={m}", abs(d_jsd) <= BAR_JSD_DEFAULT,
                    f"{ours['jsd']:.3f} vs {paper['jsd'][(k, m)]:.2f} ({d_jsd:+.3f})"))  # fmt: skip
    deviations = [abs(means[(method, kk, mm)]["avg_unc"] - TABLE_I[method]["avg_unc"][(kk, mm)])
                  for method in METHODS for kk in NODES for mm in AGENTS]  # fmt: skip
    mean_dev = float(np.mean(deviations))
    out.append((f"mean |Avg Unc - Table I| over the 27 cells <= {BAR_UNC_MEAN}", mean_dev <= BAR_UNC_MEAN,
                f"{mean_dev:.3f} (largest {max(deviations):.3f})"))  # fmt: skip
    for method in METHODS:
        ours, paper = means[(method, k, m)]["avg_visits"], TABLE_I[method]["avg_visits"][(k, m)]
        ratio = ours / paper
        out.append((f"{method} Avg Visits within {BAR_VISITS_FRACTION:.0%} at K={k}, M={m}",
                    abs(ratio - 1) <= BAR_VISITS_FRACTION, f"{ours:.2f} vs {paper:.1f} ({ratio:.0%})"))  # fmt: skip
    broken = [f"K={kk}, M={mm}" for kk in NODES for mm in AGENTS
              if not means[("random", kk, mm)]["avg_unc"] > means[("coverage", kk, mm)]["avg_unc"]
              > means[("auction", kk, mm)]["avg_unc"]]  # fmt: skip
    out.append(("Random > Coverage > Auction on Avg Unc at every cell", not broken,
                "all 9 cells" if not broken else "broken at " + "; ".join(broken)))  # fmt: skip
    return out


def candidate_report(name: str) -> str:
    """The candidate's tables (ours / Table I per cell) and its bars, in Markdown."""
    env_kwargs, source = CANDIDATES[name]
    means = read_means(name)
    keywords = ", ".join(f"`{key}={value!r}`" for key, value in env_kwargs.items()) or "none (the defaults)"
    lines = [f"### `{name}`", "", f"Env keywords: {keywords}. {source}.", ""]
    lines += ["Each cell: ours / Table I (mean of 10 runs, seeds 100000-100009).", ""]
    for metric in METRICS:
        digits = 2 if metric in ("avg_unc", "jsd") else 1
        lines.append(f"**{METRIC_LABELS[metric]}**")
        lines.append("")
        lines.append("| K | " + " | ".join(f"{method} M={m}" for method in METHODS for m in AGENTS) + " |")
        lines.append("|---:|" + "---:|" * (len(METHODS) * len(AGENTS)))
        for k in NODES:
            cells = [f"{means[(method, k, m)][metric]:.{digits}f} / {TABLE_I[method][metric][(k, m)]:.{digits}f}"
                     for method in METHODS for m in AGENTS]  # fmt: skip
            lines.append(f"| {k} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["| bar | met | numbers |", "|---|:-:|---|"]
    lines += [f"| {what} | {'yes' if met else 'no'} | {numbers} |" for what, met, numbers in bars(means)]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """Run the requested candidates' grids, then write the tables of every candidate that has runs."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", nargs="+", choices=sorted(CANDIDATES), default=[], help="grids to run")
    parser.add_argument("--report-only", action="store_true", help="only write the tables of the runs there are")
    args = parser.parse_args(argv)
    if not args.report_only:
        for name in args.candidates:
            run_candidate(name)
    reports = [candidate_report(name) for name in CANDIDATES if (OUT / name / "runs.csv").exists()]
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "tables.md").write_text("\n".join(reports))
    print(f"wrote {OUT / 'tables.md'} ({len(reports)} candidates)")


if __name__ == "__main__":
    main()
