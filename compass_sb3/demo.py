"""The README's main job: a brief training run, then the shipped COMPASS model against the baselines.

``python -m compass_sb3.demo --out outputs/demo`` (also ``compass demo``), in a few minutes on two CPU cores:

1. trains COMPASS briefly on the tiny zoo block ``PersistentMonitoringTiny-v0`` (K=30, k=6, M=2, N=2, B=10)
   through ``compass train``, with TensorBoard logs in ``<out>/runs`` and the zoo layout in ``<out>/logs``, and
   evaluates it against Auction, Coverage and Random on the tiny setting (``<out>/tiny_eval/<run>``, one folder
   per training run, named as its experiment folder: ``PersistentMonitoringTiny-v0_1``, ``_2``, ...);
2. evaluates the shipped COMPASS model (``models/compass_k200_m3.zip``, trained at the paper's setting; see
   ``models/README.md``) against the same baselines at the paper's default setting (K=200, M=3, N=8, B=30) with
   ``compass eval``, writing ``runs.csv``, ``evaluation.json``, ``table1.md``, ``table2.md``, ``comparison.md``,
   ``fig3_uncertainty.png`` and ``fig1_episode.png`` to ``<out>/eval``;
3. prints both tables.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from compass_sb3 import evaluation, train
from compass_sb3.registration import ENV_IDS, PAPER_SETTING
from compass_sb3.arguments import positive_int

DEMO_ENV = "PersistentMonitoringTiny-v0"
# Agent steps of the brief training run (about a minute here) and evaluation runs per method on its setting.
DEMO_TIMESTEPS = 12_000
DEMO_RUNS = 20
# The shipped model (in the repository, next to this package) and its evaluation runs per method.
SHIPPED_MODEL = Path(__file__).resolve().parents[1] / "models" / "compass_k200_m3.zip"
SHIPPED_RUNS = 20
GRID_KEYS = ("n_nodes", "n_agents", "n_targets", "budget")


def evaluate(model: Path, setting: dict, runs: int, out: Path) -> str:
    """``compass eval`` of COMPASS and the heuristics on one setting; returns Table I."""
    others = [f"{key}:{value}" for key, value in setting.items() if key not in GRID_KEYS]  # e.g. k_neighbors
    evaluation.main(
        ["--models", f"compass={model}", "--methods", "compass", "auction", "coverage", "random",
         "--nodes", str(setting["n_nodes"]), "--agents", str(setting["n_agents"]), "--targets",
         str(setting["n_targets"]), "--budget", str(setting["budget"]), "--runs", str(runs), "--fig3-runs",
         str(runs), "--default-setting", str(setting["n_nodes"]), str(setting["n_agents"]), "--std",
         "--no-progress", "--out", str(out)] + (["--env-kwargs", *others] if others else [])
    )  # fmt: skip
    return (out / "table1.md").read_text()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="compass demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument(
        "-n", "--n-timesteps", type=positive_int, default=DEMO_TIMESTEPS, help="agent steps of training"
    )
    parser.add_argument("--runs", type=positive_int, default=DEMO_RUNS, help="evaluation runs per method, tiny setting")
    parser.add_argument("--model", type=Path, default=SHIPPED_MODEL, help="trained COMPASS model (paper's setting)")
    parser.add_argument(
        "--model-runs", type=positive_int, default=SHIPPED_RUNS, help="evaluation runs per method of --model"
    )
    args = parser.parse_args(argv)
    if not args.model.is_file():
        parser.error(f"--model: no model file at {args.model} (the shipped one is models/compass_k200_m3.zip)")

    folder = train.run(
        train.build_parser().parse_args(
            ["--env", DEMO_ENV, "-tb", str(args.out / "runs"), "-f", str(args.out / "logs"), "-n",
             str(args.n_timesteps), "--seed", str(args.seed), "--eval-freq", str(args.n_timesteps // 2),
             "--eval-episodes", "3", "--verbose", "0"]
        )
    )  # fmt: skip
    # Each demo trains a new model, so its evaluation gets its own folder (compass eval keeps one model per folder).
    tiny_out = args.out / "tiny_eval" / folder.name
    tiny_table = evaluate(folder / f"{DEMO_ENV}.zip", ENV_IDS[DEMO_ENV], args.runs, tiny_out)
    shipped_table = evaluate(args.model, PAPER_SETTING, args.model_runs, args.out / "eval")
    print(f"\nBrief training ({args.n_timesteps} agent steps) on the tiny setting, {args.runs} runs per method:\n")
    print(tiny_table)
    print(f"The trained model {args.model.name} at the paper's setting, {args.model_runs} runs per method:\n")
    print(shipped_table)
    print(f"TensorBoard: tensorboard --logdir {args.out / 'runs'}")


if __name__ == "__main__":
    main()
