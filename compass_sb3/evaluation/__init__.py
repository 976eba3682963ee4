"""``compass eval``: the paper's evaluation (Section V): methods x settings, Table I, Table II, Fig. 3, Fig. 1.

::

    compass eval --models compass=models/compass_k200_m3.zip \\
        stamp_star_no_communication=models/stamp_star_no_communication_k200_m3.zip \\
        --nodes 100 200 400 --agents 2 3 5 --runs 10 --out results

or, from Python, ``run_evaluation(EvaluationPlan(models={"compass": PATH}, nodes=[200], agents=[3]))``.

Every method meets the same episodes (common random numbers: run ``r`` of a setting uses seed ``seed + r`` for the
env and for the policy's draws). Each finished run is appended at once to ``runs.csv``, so an interrupted evaluation
resumes where it stopped; a run that crashes is written to ``errors.csv`` and the others go on. Learned methods are
the zoo configs (:mod:`~compass_sb3.evaluation.methods`) and run the model files given to them; a method without
one is skipped, never replaced.

Modules, one job each: ``methods`` (the registry and labels), ``play`` (one run and its episode), ``plan`` (the
:class:`EvaluationPlan` and its runs), ``runs`` (runs.csv, errors.csv, the folder record, the worker pool),
``tables`` (statistics, Table I, Table II, comparison.md), ``figures`` (Fig. 3, Fig. 1), ``driver``
(:func:`run_evaluation`) and ``cli`` (:func:`main`). The names below are imported on first use: importing the
package loads neither torch nor the env.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Public names and the module that defines each.
_EXPORTS = {
    "main": "cli",
    "build_parser": "cli",
    "EvaluationPlan": "plan",
    "plan_runs": "plan",
    "run_evaluation": "driver",
    "prepare_evaluation": "driver",
    "execute_evaluation": "driver",
    "write_reports": "driver",
    "RunSpec": "play",
    "RESULT_COLUMNS": "play",
    "KEY_COLUMNS": "play",
    "evaluate_run": "play",
    "make_team_policy": "play",
    "FOLDER_RECORD": "runs",
    "read_results": "runs",
    "append_row": "runs",
    "run_all": "runs",
    "worker_pool": "runs",
    "check_folder_record": "runs",
    "all_methods": "methods",
    "learned_methods": "methods",
    "heuristic_methods": "methods",
    "method_label": "methods",
    "method_switches": "methods",
    "method_env_kwargs": "methods",
    "mean_se": "tables",
    "standard_error": "tables",
    "table1": "tables",
    "table2": "tables",
    "comparison": "tables",
    "figure1": "figures",
    "figure3": "figures",
}
__all__ = [
    "main",
    "build_parser",
    "EvaluationPlan",
    "plan_runs",
    "run_evaluation",
    "prepare_evaluation",
    "execute_evaluation",
    "write_reports",
    "RunSpec",
    "RESULT_COLUMNS",
    "KEY_COLUMNS",
    "evaluate_run",
    "make_team_policy",
    "FOLDER_RECORD",
    "read_results",
    "append_row",
    "run_all",
    "worker_pool",
    "check_folder_record",
    "all_methods",
    "learned_methods",
    "heuristic_methods",
    "method_label",
    "method_switches",
    "method_env_kwargs",
    "mean_se",
    "standard_error",
    "table1",
    "table2",
    "comparison",
    "figure1",
    "figure3",
]

if TYPE_CHECKING:
    from compass_sb3.evaluation.cli import build_parser, main
    from compass_sb3.evaluation.driver import execute_evaluation, prepare_evaluation, run_evaluation, write_reports
    from compass_sb3.evaluation.figures import figure1, figure3
    from compass_sb3.evaluation.methods import (
        all_methods,
        heuristic_methods,
        learned_methods,
        method_env_kwargs,
        method_label,
        method_switches,
    )
    from compass_sb3.evaluation.plan import EvaluationPlan, plan_runs
    from compass_sb3.evaluation.play import KEY_COLUMNS, RESULT_COLUMNS, RunSpec, evaluate_run, make_team_policy
    from compass_sb3.evaluation.runs import (
        FOLDER_RECORD,
        append_row,
        check_folder_record,
        read_results,
        run_all,
        worker_pool,
    )
    from compass_sb3.evaluation.tables import comparison, mean_se, standard_error, table1, table2


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'compass_sb3.evaluation' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
