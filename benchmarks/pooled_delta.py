"""Paired differences of one method against a reference, averaged over several ``compass eval`` folders.

For two or more training seeds of a pair of methods, each evaluated in its own folder on the same episodes (the
same ``--seed``), this prints per metric the mean ± SE over runs of Δ = method - reference, for each folder and
for all of them, where an episode's pooled Δ is the mean of the folders' Δ on that episode, matched by its seed (so
the SE counts each episode once; ``docs/results.md``, "both pairs"). The method and the reference may be named
differently in each folder (``--methods`` / ``--references``, one per folder, or one for all).

    python benchmarks/pooled_delta.py results/positions_final results/positions_final_s21 \\
        --methods no_presence_distance --references compass
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from compass_sb3.evaluation import COMPARISON_METRICS, mean_se, read_results


def run_deltas(folder: Path, method: str, reference: str, n_nodes: int, n_agents: int) -> dict[str, dict[int, float]]:
    """Per metric, episode seed -> Δ (method - reference) of the runs both have in ``folder`` at the setting."""
    rows = [r for r in read_results(folder / "runs.csv") if (r["n_nodes"], r["n_agents"]) == (n_nodes, n_agents)]
    by_method = {name: {r["run"]: r for r in rows if r["method"] == name} for name in (method, reference)}
    for name, runs in by_method.items():
        if not runs:
            raise SystemExit(f"{folder}/runs.csv: no runs of {name!r} at K={n_nodes}, M={n_agents}")
    shared = sorted(set(by_method[method]) & set(by_method[reference]))
    for run in shared:
        if by_method[method][run]["seed"] != by_method[reference][run]["seed"]:
            raise SystemExit(f"{folder}/runs.csv: run {run} of {method!r} and {reference!r} had different seeds")
    return {
        metric: {
            by_method[method][run]["seed"]: by_method[method][run][metric] - by_method[reference][run][metric]
            for run in shared
        }
        for metric, _, _ in COMPARISON_METRICS
    }


def one_per_folder(values: list[str], folders: list[Path], flag: str) -> list[str]:
    if len(values) == 1:
        return values * len(folders)
    if len(values) != len(folders):
        raise SystemExit(f"{flag}: give one name, or one per folder ({len(folders)}), not {len(values)}")
    return values


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", type=Path, nargs="+", help="compass eval output folders (each with runs.csv)")
    parser.add_argument("--methods", nargs="+", required=True, help="the method's name in each folder")
    parser.add_argument("--references", nargs="+", default=["compass"], help="the reference's name in each folder")
    parser.add_argument("--nodes", type=int, default=200, help="K of the setting")
    parser.add_argument("--agents", type=int, default=3, help="M of the setting")
    parser.add_argument("--digits", type=int, default=3, help="decimals shown")
    args = parser.parse_args(argv)

    methods = one_per_folder(args.methods, args.folders, "--methods")
    references = one_per_folder(args.references, args.folders, "--references")
    deltas = [
        run_deltas(folder, method, reference, args.nodes, args.agents)
        for folder, method, reference in zip(args.folders, methods, references, strict=True)
    ]
    common = sorted(set.intersection(*(set(d["avg_unc"]) for d in deltas)))
    if not common:
        raise SystemExit("the folders share no episode seed: evaluate them with the same --seed")
    print(f"K={args.nodes}, M={args.agents}: Δ = method - reference, mean ± SE over runs")
    columns = [f"{f.name} ({m} - {r})" for f, m, r in zip(args.folders, methods, references, strict=True)]
    print("| Metric | " + " | ".join(columns) + f" | pooled ({len(common)} episodes in every folder) |")
    print("|---|" + "---:|" * (len(deltas) + 1))
    for metric, label, _ in COMPARISON_METRICS:
        cells = [mean_se(np.array(list(d[metric].values())), signed=True, digits=args.digits) for d in deltas]
        pooled = np.array([np.mean([d[metric][run] for d in deltas]) for run in common])
        print(f"| {label} | " + " | ".join(cells) + f" | {mean_se(pooled, signed=True, digits=args.digits)} |")


if __name__ == "__main__":
    main()
