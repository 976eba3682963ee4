"""Statistics and the markdown reports: Table I, Table II (the paper's layouts) and ``comparison.md``.

Every function reads rows of ``runs.csv`` (:func:`compass_sb3.evaluation.runs.read_results`) and returns markdown;
none runs an episode.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from compass_sb3.evaluation.methods import ablations, base_method, method_label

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


def select(rows: list[dict[str, Any]], **where: Any) -> list[dict[str, Any]]:
    """The rows whose columns have the values of ``where`` (``select(rows, method="random", n_agents=3)``)."""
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
            stats = {(m, a): select(rows, method=m, n_nodes=n_nodes, n_agents=a) for m in methods for a in agents}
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
    order = ablations()
    present = sorted((m for m in in_rows if base_method(m) in order), key=lambda m: (order.index(base_method(m)), m))
    lines = [
        "| Variant | " + " | ".join(label for _, label, _ in TABLE2_METRICS) + " |",
        "|---|" + "---:|" * len(TABLE2_METRICS),
    ]
    best = {}
    for name, _, lower in TABLE2_METRICS:
        means = {m: _mean_std(select(rows, method=m), name)[0] for m in present}
        if means:
            best[name] = (min if lower else max)(means, key=means.__getitem__)
    for m in present:
        selected = select(rows, method=m)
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
    rows = select(rows, n_nodes=n_nodes, n_agents=n_agents)
    reference_runs = {row["run"]: row for row in select(rows, method=reference)}
    others = [m for m in methods if m != reference and select(rows, method=m)]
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
            selected = select(rows, method=method)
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
