"""The README's main job on a small embedded default: train briefly, evaluate against the baselines, plot.

``python -m compass_sb3.demo --out outputs/demo`` (also ``compass demo``), in a few minutes on two CPU cores:

1. trains COMPASS on the tiny zoo block ``PersistentMonitoringTiny-v0`` (K=30, k=6, M=2, N=2, B=10) through
   ``compass train``, with TensorBoard logs in ``<out>/runs`` and the zoo layout in ``<out>/logs``;
2. evaluates it with ``compass eval`` against Auction, Coverage and Random (and a shipped model given with
   ``--model``) on the tiny setting, writing ``runs.csv``, ``table1.md``, ``table2.md``, ``fig3_uncertainty.png`` and
   ``fig1_episode.png`` to ``<out>/eval``;
3. prints the table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from compass_sb3 import evaluation, train
from compass_sb3.registration import ENV_IDS

DEMO_ENV = "PersistentMonitoringTiny-v0"
# Agent steps of the brief training run (about a minute here) and evaluation runs per method.
DEMO_TIMESTEPS = 12_000
DEMO_RUNS = 20


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="compass demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("-n", "--n-timesteps", type=int, default=DEMO_TIMESTEPS, help="agent steps of training")
    parser.add_argument("--runs", type=int, default=DEMO_RUNS, help="evaluation runs per method")
    parser.add_argument("--model", type=Path, default=None, help="also evaluate this trained model (as 'compass')")
    args = parser.parse_args(argv)

    folder = train.run(
        train.build_parser().parse_args(
            ["--env", DEMO_ENV, "-tb", str(args.out / "runs"), "-f", str(args.out / "logs"), "-n",
             str(args.n_timesteps), "--seed", str(args.seed), "--eval-freq", str(args.n_timesteps // 2),
             "--eval-episodes", "3", "--verbose", "0"]
        )
    )  # fmt: skip
    model = args.model or folder / f"{DEMO_ENV}.zip"
    setting = ENV_IDS[DEMO_ENV]
    grid = ("n_nodes", "n_agents", "n_targets", "budget")
    others = [f"{key}:{value}" for key, value in setting.items() if key not in grid]  # k_neighbors, as trained
    evaluation.main(
        ["--models", f"compass={model}", "--methods", "compass", "auction", "coverage", "random",
         "--nodes", str(setting["n_nodes"]), "--agents", str(setting["n_agents"]), "--targets",
         str(setting["n_targets"]), "--budget", str(setting["budget"]), "--runs", str(args.runs), "--fig3-runs",
         str(args.runs), "--default-setting", str(setting["n_nodes"]), str(setting["n_agents"]), "--std",
         "--no-progress", "--out", str(args.out / "eval"), "--env-kwargs", *others]
    )  # fmt: skip
    print()
    print((args.out / "eval" / "table1.md").read_text())
    print(f"TensorBoard: tensorboard --logdir {args.out / 'runs'}")


if __name__ == "__main__":
    main()
