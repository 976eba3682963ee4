"""``compass eval``'s command line: argv becomes an :class:`~compass_sb3.evaluation.plan.EvaluationPlan`, which
:func:`~compass_sb3.evaluation.driver.run_evaluation`'s two steps carry out."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from compass_sb3.arguments import positive_int
from compass_sb3.evaluation.methods import all_methods
from compass_sb3.evaluation.plan import (
    DEFAULT_FIG3_RUNS,
    DEFAULT_RUNS,
    DEFAULT_SEED,
    PAPER_AGENTS,
    PAPER_NODES,
    EvaluationPlan,
)
from compass_sb3.evaluation.runs import ERRORS_FILE, RUNS_FILE
from compass_sb3.ray_cluster import LOCAL_RAY
from compass_sb3.registration import PAPER_SETTING

PROG = "compass eval"
# The exit status of a command that a Ctrl-C ended (128 + SIGINT, as a shell reports it).
INTERRUPTED_EXIT_CODE = 130


def build_parser() -> argparse.ArgumentParser:
    """The flags of ``compass eval`` (their defaults: the paper's evaluation, those of :class:`EvaluationPlan`)."""
    parser = argparse.ArgumentParser(prog=PROG, description="The paper's tables and figures.")
    parser.add_argument("--methods", nargs="+", default=None,
                        help="methods (default: all), and variants METHOD:TAG of learned ones")  # fmt: skip
    parser.add_argument("--models", nargs="+", default=None, metavar="METHOD=PATH",
                        help="model files of learned methods (METHOD may be a variant METHOD:TAG)")  # fmt: skip
    parser.add_argument("--nodes", nargs="+", type=int, default=list(PAPER_NODES), help="graph sizes K")
    parser.add_argument("--agents", nargs="+", type=int, default=list(PAPER_AGENTS), help="team sizes M")
    parser.add_argument("--targets", type=int, default=PAPER_SETTING["n_targets"], help="targets N")
    parser.add_argument("--budget", type=int, default=PAPER_SETTING["budget"], help="budget B")
    parser.add_argument("--runs", type=positive_int, default=DEFAULT_RUNS, help="runs per setting and method (tables)")
    parser.add_argument("--fig3-runs", type=int, default=DEFAULT_FIG3_RUNS, help="runs at the default setting (Fig. 3)")
    parser.add_argument("--default-setting", nargs=2, type=int, metavar=("K", "M"), default=None,
                        help="the setting of Table II and the figures (default: the paper's, K=200 M=3, or the grid's "
                             "only setting)")  # fmt: skip
    parser.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE",
                        help="other env keywords for every setting, as in training (e.g. k_neighbors:6)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of run 0 (run r uses seed + r)")
    parser.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    parser.add_argument("--workers", type=positive_int, default=2, help="worker processes (not with --ray)")
    parser.add_argument("--ray", nargs="?", const=LOCAL_RAY, default=None, metavar="ADDRESS",
                        help="run the runs as Ray tasks: on the cluster at ADDRESS, or without one on a Ray started "
                             "here (docs/scaling.md); this process alone writes runs.csv")  # fmt: skip
    parser.add_argument("--reference", default=None, metavar="METHOD",
                        help="the method comparison.md compares every other against (default: compass)")  # fmt: skip
    parser.add_argument("--distinct-destinations", action="store_true",
                        help="learned teams draw their moves in turn, each agent avoiding the nodes its teammates move "
                             "to (ours, not the paper's; teams that communicate only)")  # fmt: skip
    parser.add_argument("--std", action="store_true", help="tables show mean ± std")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def parse_models(pairs: list[str] | None) -> dict[str, str]:
    """``--models METHOD=PATH ...`` as a dict (which methods may have one, :class:`EvaluationPlan` checks).

    :param pairs: the flag's values
    """
    models: dict[str, str] = {}
    for pair in pairs or []:
        method, sep, path = pair.partition("=")
        if not sep:
            raise ValueError(f"--models takes METHOD=PATH, got {pair!r}")
        if method in models:
            raise ValueError(f"--models names {method!r} twice (give another model a variant name {method}:TAG)")
        models[method] = path
    return models


def plan_from_argv(argv: list[str] | None = None) -> EvaluationPlan:
    """The evaluation the flags ask for; raises ``ValueError`` naming the flag of a problem (argparse exits on
    a flag it cannot parse).

    :param argv: the arguments (None: ``sys.argv[1:]``)
    """
    args = build_parser().parse_args(argv)
    env_kwargs = {}
    if args.env_kwargs:
        from compass_sb3.config_files import parse_override

        env_kwargs = parse_override(args.env_kwargs, "--env-kwargs")
    return EvaluationPlan(
        methods=all_methods() if args.methods is None else args.methods,
        models=parse_models(args.models),
        nodes=args.nodes,
        agents=args.agents,
        n_targets=args.targets,
        budget=args.budget,
        runs=args.runs,
        fig3_runs=args.fig3_runs,
        default_setting=None if args.default_setting is None else tuple(args.default_setting),
        env_kwargs=env_kwargs,
        seed=args.seed,
        out=args.out,
        workers=args.workers,
        reference=args.reference,
        distinct_destinations=args.distinct_destinations,
        std=args.std,
        progress=not args.no_progress,
    )


def ray_from_argv(argv: list[str] | None = None) -> tuple[bool, str | None]:
    """Whether ``--ray`` is given, and its cluster address (None: a Ray started on this machine)."""
    address = build_parser().parse_args(argv).ray
    return address is not None, None if address in (None, LOCAL_RAY) else address


def main(argv: list[str] | None = None) -> None:
    """``compass eval``: exits with an error line on bad input, and with a failure count if runs failed.

    :param argv: the arguments (None: ``sys.argv[1:]``)
    """
    from compass_sb3.evaluation.driver import execute_evaluation, prepare_evaluation

    try:
        plan = plan_from_argv(argv)
        methods = prepare_evaluation(plan)
    except ValueError as error:
        raise SystemExit(f"{PROG}: error: {error}") from None
    use_ray, address = ray_from_argv(argv)
    try:
        if not use_ray:
            failures = execute_evaluation(plan, methods)
        else:
            from compass_sb3.ray_cluster import RayExecutor

            executor = RayExecutor(address)
            try:
                failures = execute_evaluation(plan, methods, executor)
            finally:
                executor.shutdown(cancel_futures=True)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; the finished runs are in {plan.out / RUNS_FILE}, and the same command resumes",
              file=sys.stderr)  # fmt: skip
        raise SystemExit(INTERRUPTED_EXIT_CODE) from None
    if failures:
        raise SystemExit(f"{PROG}: {failures} run(s) failed; see {plan.out / ERRORS_FILE} (rerun to retry)")
