"""The README's main job: a brief training run, then the shipped COMPASS model against the baselines.

``python -m compass_sb3.demo --out outputs/demo`` (also ``compass demo``), in a few minutes on two CPU cores:

1. trains COMPASS briefly on the tiny zoo block ``PersistentMonitoringTiny-v0`` (K=30, k=6, M=2, N=2, B=10), with
   TensorBoard logs in ``<out>/runs`` and the zoo layout in ``<out>/logs``, and evaluates it against Auction,
   Coverage and Random on the tiny setting (``<out>/tiny_eval/<run>``, one folder per training run, named as its run
   folder: ``PersistentMonitoringTiny-v0_1``, ``_2``, ...);
2. evaluates the shipped COMPASS model (models/manifest.json; see models/README.md) against the same baselines at
   the paper's default setting (K=200, M=3, N=8, B=30), writing ``runs.csv``, ``evaluation.json``, ``table1.md``,
   ``table2.md``, ``comparison.md``, ``fig3_uncertainty.png`` and ``fig1_episode.png`` to ``<out>/eval``;
3. prints both tables (cells: mean ± standard deviation over the runs; docs/results.md gives standard errors).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from compass_sb3.arguments import positive_int

DEMO_ENV = "PersistentMonitoringTiny-v0"
# Agent steps of the brief training run (about a minute here) and evaluation runs per method on its setting.
DEMO_TIMESTEPS = 12_000
DEMO_RUNS = 20
# Evaluation runs per method of the shipped model.
SHIPPED_RUNS = 20
GRID_KEYS = ("n_nodes", "n_agents", "n_targets", "budget")
# What the printed tables' cells are (the evaluation's ``std=True``; docs/results.md gives standard errors).
TABLE_CELLS = "mean ± standard deviation over the runs"


def evaluate(model: Path, setting: dict[str, Any], runs: int, out: Path) -> str:
    """COMPASS and the heuristics on one setting (``compass eval``'s plan and run); returns Table I."""
    from compass_sb3.evaluation import EvaluationPlan, run_evaluation
    from compass_sb3.evaluation.methods import heuristic_methods

    plan = EvaluationPlan(
        models={"compass": str(model)},
        methods=("compass", *heuristic_methods()),
        nodes=(setting["n_nodes"],),
        agents=(setting["n_agents"],),
        n_targets=setting["n_targets"],
        budget=setting["budget"],
        runs=runs,
        fig3_runs=runs,
        default_setting=(setting["n_nodes"], setting["n_agents"]),
        env_kwargs={key: value for key, value in setting.items() if key not in GRID_KEYS},  # e.g. k_neighbors
        std=True,
        progress=False,
        out=out,
    )
    try:
        failures = run_evaluation(plan)
    except ValueError as error:  # a check before any run (a model file that is refused, say)
        raise SystemExit(f"compass demo: error: {error}") from None
    if failures:
        raise SystemExit(f"compass demo: {failures} evaluation run(s) failed; see {out / 'errors.csv'}")
    return (out / "table1.md").read_text()


def main(argv: list[str] | None = None) -> None:
    from compass_sb3.manifest import shipped_model

    parser = argparse.ArgumentParser(prog="compass demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument(
        "-n", "--n-timesteps", type=positive_int, default=DEMO_TIMESTEPS, help="agent steps of training"
    )
    parser.add_argument("--runs", type=positive_int, default=DEMO_RUNS, help="evaluation runs per method, tiny setting")
    parser.add_argument("--model", type=Path, default=None, help="trained COMPASS model (default: the shipped one)")
    parser.add_argument(
        "--model-runs", type=positive_int, default=SHIPPED_RUNS, help="evaluation runs per method of --model"
    )
    args = parser.parse_args(argv)
    model = args.model or shipped_model("compass")
    if not model.is_file():
        parser.error(f"--model: no model file at {model} (the shipped ones are listed in models/manifest.json)")

    from compass_sb3.experiment import DEFAULT_CONFIG, Experiment
    from compass_sb3.registration import ENV_IDS, PAPER_SETTING
    from compass_sb3.training import train

    try:
        experiment = Experiment.from_config(
            DEFAULT_CONFIG, DEMO_ENV, seed=args.seed, n_timesteps=args.n_timesteps, log_folder=args.out / "logs"
        )
    except ValueError as error:
        parser.error(str(error))
    folder = train(
        experiment, tensorboard_log=str(args.out / "runs"), eval_freq=args.n_timesteps // 2, eval_episodes=3, verbose=0
    )
    # Each demo trains a new model, so its evaluation gets its own folder (compass eval keeps one model per folder).
    tiny_table = evaluate(
        folder / f"{DEMO_ENV}.zip", ENV_IDS[DEMO_ENV], args.runs, args.out / "tiny_eval" / folder.name
    )
    shipped_table = evaluate(model, PAPER_SETTING, args.model_runs, args.out / "eval")
    print(f"\nBrief training ({args.n_timesteps} agent steps) on the tiny setting, {args.runs} runs per method")
    print(f"({TABLE_CELLS}):\n")
    print(tiny_table)
    print(f"The trained model {model.name} at the paper's setting, {args.model_runs} runs per method")
    print(f"({TABLE_CELLS}):\n")
    print(shipped_table)
    print(f"TensorBoard: tensorboard --logdir {args.out / 'runs'}")


if __name__ == "__main__":
    main()
