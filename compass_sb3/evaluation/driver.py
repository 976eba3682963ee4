"""The driver: from an :class:`~compass_sb3.evaluation.plan.EvaluationPlan` to a folder of results.

:func:`run_evaluation` checks what needs envs and model files, keeps the folder record, runs what ``runs.csv`` lacks
through an Executor (by default :func:`~compass_sb3.evaluation.runs.worker_pool`) and writes the reports::

    from compass_sb3.evaluation import EvaluationPlan, run_evaluation

    plan = EvaluationPlan(models={"compass": "models/compass_k200_m3.zip"}, methods=["compass", "random"],
                          nodes=[200], agents=[3], runs=10, out="results")
    failures = run_evaluation(plan)
"""

from __future__ import annotations

import concurrent.futures
from pathlib import Path

from compass_sb3.evaluation.figures import figure1, figure3
from compass_sb3.evaluation.methods import base_method, is_learned, method_switches
from compass_sb3.evaluation.plan import EvaluationPlan, plan_runs
from compass_sb3.evaluation.play import RunSpec, load_model
from compass_sb3.evaluation.runs import (
    FOLDER_RECORD,
    RUNS_FILE,
    check_folder_record,
    read_results,
    run_all,
    worker_pool,
)
from compass_sb3.evaluation.tables import comparison, table1, table2
from compass_sb3.files import write_text_atomic

REPORT_FILES = ("table1.md", "table2.md", "comparison.md", "fig3_uncertainty.png", "fig1_episode.png")


def check_models(plan: EvaluationPlan) -> list[str]:
    """Fail before any run on an impossible setting or an unusable model file; return the methods that run.

    Builds one env per setting (its constructor names an impossible keyword) and loads each model file.

    :param plan: the evaluation
    :return: the plan's methods that run (a learned method without a model file is skipped, with a message)
    """
    from compass_sb3.envs import persistent_monitoring_v0

    methods = plan.runnable_methods()
    settings = [spec for spec in plan_runs(plan, methods) if spec.run == 0]
    envs = {repr(s.env_kwargs()): persistent_monitoring_v0.parallel_env(**s.env_kwargs()) for s in settings}
    n_slots = {env.history // env.pool_stride for env in envs.values()}
    for env in envs.values():
        env.close()
    for method in plan.skipped_methods():
        print(f"skipping {method}: no model file (give --models {method}=PATH)")
    for method in methods:
        if is_learned(method):
            check_model(method, plan.model_files()[method], n_slots, {s.n_targets for s in settings})
    return methods


def check_model(method: str, model_path: str, n_slots: set[int], n_targets: set[int]) -> None:
    """Refuse a model file that is missing, not a ``CompassPolicy``, has other switches than its method's config
    (:func:`~compass_sb3.evaluation.methods.method_switches`) or reads other observations than the settings give.

    :param method: the learned method (or variant) it is given for
    :param model_path: the model file
    :param n_slots: the history slots of the settings' envs
    :param n_targets: the targets of the settings
    """
    from compass_sb3.policies import CompassPolicy

    path = Path(model_path)
    if not path.is_file():
        raise ValueError(f"--models {method}: no such file {path}")
    model = load_model(str(path))
    if not isinstance(model.policy, CompassPolicy):
        raise ValueError(f"--models {method}: {path} holds a {type(model.policy).__name__}, not a CompassPolicy")
    expected = method_switches(base_method(method))
    switches = {name: getattr(model.policy, name) for name in expected}
    if switches != expected:
        raise ValueError(f"--models {method}: {path} is a policy with {switches}, not {expected}")
    if {model.policy.layout.n_slots} != n_slots:
        raise ValueError(
            f"--models {method}: {path} reads {model.policy.layout.n_slots} history slots, the envs give "
            f"{sorted(n_slots)} (set history/pool_stride with --env-kwargs as in training)"
        )
    trained_targets = model.policy.layout.n_targets
    wrong = sorted(n for n in n_targets if n != trained_targets)
    if wrong:
        raise ValueError(
            f"--models {method}: {path} was trained with {trained_targets} targets (node features 4N + 1), "
            f"the settings ask for {wrong}"
        )


def prepare_evaluation(plan: EvaluationPlan) -> list[str]:
    """Everything before the runs: :func:`check_models`, the output folder and its record
    (:func:`~compass_sb3.evaluation.runs.check_folder_record`). Raises ``ValueError`` before any run.

    :param plan: the evaluation
    :return: the methods that run
    """
    methods = check_models(plan)  # loads each model file: model_files.load_model refuses unsafe or tampered ones
    plan.out.mkdir(parents=True, exist_ok=True)
    models = plan.model_files()
    digests = check_folder_record(plan.out, plan.env_kwargs, plan.seed, models, plan.distinct_destinations)
    for method, digest in digests.items():
        print(f"{method}: {models[method]} sha256 {digest}")
    return methods


def execute_evaluation(
    plan: EvaluationPlan, methods: list[str], executor: concurrent.futures.Executor | None = None
) -> int:
    """Run what ``runs.csv`` lacks and write the reports (after :func:`prepare_evaluation`).

    :param plan: the evaluation
    :param methods: the methods that run (:func:`prepare_evaluation`)
    :param executor: plays the runs; None: :func:`~compass_sb3.evaluation.runs.worker_pool` of ``plan.workers``,
        shut down at the end (an Executor given is left open). Learned runs seed torch's global RNG, so an
        Executor runs one at a time per process (processes, or a single thread)
    :return: how many runs failed (written to ``errors.csv``; a rerun retries them)
    """
    specs = plan_runs(plan, methods)
    if executor is None:
        with worker_pool(plan.workers) as pool:
            failures = run_all(specs, plan.model_files(), plan.out, pool, plan.progress)
    else:
        failures = run_all(specs, plan.model_files(), plan.out, executor, plan.progress)
    write_reports(plan, methods)
    print(f"results in {plan.out}/: {', '.join((RUNS_FILE, *REPORT_FILES, FOLDER_RECORD))}")
    return failures


def run_evaluation(plan: EvaluationPlan, executor: concurrent.futures.Executor | None = None) -> int:
    """The whole evaluation: checks, folder record, runs, reports.

    :param plan: the evaluation
    :param executor: plays the runs (see :func:`execute_evaluation`); None: the plan's worker processes
    :return: how many runs failed
    """
    return execute_evaluation(plan, prepare_evaluation(plan), executor)


def write_reports(plan: EvaluationPlan, methods: list[str]) -> None:
    """Tables, comparison and figures from the folder's ``runs.csv`` (the runs of ``methods`` only).

    :param plan: the evaluation
    :param methods: the methods to report
    """
    rows = [row for row in read_results(plan.out / RUNS_FILE) if row["method"] in methods]
    assert plan.default_setting is not None  # resolved when the plan was built
    n_nodes, n_agents = plan.default_setting
    nodes, agents = list(plan.nodes), list(plan.agents)
    write_text_atomic(plan.out / "table1.md", table1(rows, methods, nodes, agents, plan.runs, n_nodes, plan.std))
    write_text_atomic(plan.out / "table2.md", table2(rows, n_nodes, n_agents, plan.runs, plan.std))
    reference = plan.reference_method()
    write_text_atomic(plan.out / "comparison.md", comparison(rows, methods, n_nodes, n_agents, reference))
    figure3(rows, methods, n_nodes, n_agents, plan.out / "fig3_uncertainty.png")
    shown = "compass" if "compass" in methods else methods[0]
    extra = tuple(sorted(plan.env_kwargs.items()))
    spec = RunSpec(
        shown, n_nodes, n_agents, plan.n_targets, plan.budget, 0, plan.seed, extra, plan.distinct_destinations
    )
    figure1(spec, plan.model_files().get(shown), plan.out / "fig1_episode.png")
