"""Train the six models that ``models/`` ships (issue 30), two at a time, each resumable from its checkpoints.

Each run is ``compass train`` on the CPU block of its zoo config at the paper's default setting, with its own log
folder ``runs/models/<name>/`` (run folders, TensorBoard events, ``train.log``). Started again after a stop (a killed
session, a crash), a run goes on from the newest model file it wrote (a checkpoint every 48 000 agent steps, or the
model saved on an interrupt) for the agent steps it still lacks; a run that reached its steps is skipped::

    nohup nice -n 5 python research/train_models.py > runs/models/queue.log 2>&1 &
    python research/train_models.py --status      # agent steps of each run, its newest file, its explained variance
    python research/train_models.py --ship        # all six finished: their final models into models/, the manifest

Each ``compass train`` runs one BLAS and one torch thread, so two runs share the two cores without oversubscribing
them. Killing this script (even with SIGKILL) ends the runs it started; their checkpoints stay.
"""

from __future__ import annotations

import argparse
import ctypes
import inspect
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
LOGS = ROOT / "runs" / "models"
ENV_ID = "PersistentMonitoringCPU-v0"
# The CPU block's n_timesteps (zoo_configs/*.yml); a run ends at the first whole rollout past it (1 003 200).
AGENT_STEPS = 1_000_000
SAVE_FREQ = 48_000
EVAL_FREQ = 96_000
EVAL_EPISODES = 5
PARALLEL_RUNS = 2
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
PR_SET_PDEATHSIG = 1  # linux/prctl.h


@dataclass(frozen=True)
class Run:
    """One training run: its name (its log folder and model file), its zoo config, its seed, its manifest entry."""

    name: str
    config: str
    seed: int
    method: str
    tag: str | None = None

    @property
    def folder(self) -> Path:
        return LOGS / self.name

    @property
    def model_file(self) -> str:
        """The shipped model's name in models/."""
        return f"{self.name}_k200_m3.zip"


# The paper's COMPASS (two training seeds), STAMP* as the paper defines it, and its three ablations. The slowest
# (STAMP*: one network per agent, a belief per agent) goes first, so that it does not run alone at the end.
RUNS = (
    Run("stamp_star_no_communication", "zoo_configs/stamp_star_no_communication.yml", 1, "stamp_star_no_communication"),
    Run("compass", "zoo_configs/compass.yml", 1, "compass"),
    Run("compass_seed11", "zoo_configs/compass.yml", 11, "compass", tag="seed11"),
    Run("no_presence", "zoo_configs/compass_no_presence.yml", 1, "no_presence"),
    Run("no_spatial_attention", "zoo_configs/compass_no_spatial_attention.yml", 1, "no_spatial_attention"),
    Run("no_temporal_attention", "zoo_configs/compass_no_temporal_attention.yml", 1, "no_temporal_attention"),
)
# The setting's keywords, always listed in a manifest entry (the env's other keywords only where not the default).
SETTING_KEYS = ("n_nodes", "n_agents", "n_targets", "budget")


def agent_steps_of(model_file: Path) -> int:
    """The agent steps a saved model was trained for (SB3's ``num_timesteps`` in the zip's ``data``; no unpickling)."""
    with zipfile.ZipFile(model_file) as archive:
        return int(json.loads(archive.read("data"))["num_timesteps"])


def newest_model(run: Run) -> tuple[int, Path | None]:
    """The model file of ``run`` trained furthest (a final model or a checkpoint) and its agent steps."""
    best: tuple[int, Path | None] = (0, None)
    for model_file in sorted(run.folder.glob(f"compass_ppo/{ENV_ID}_*/*.zip")):
        if model_file.name == "best_model.zip":
            continue
        try:
            steps = agent_steps_of(model_file)
        except (zipfile.BadZipFile, KeyError, ValueError):
            continue  # a file being written when the run was stopped
        if steps > best[0]:
            best = (steps, model_file)
    return best


def _end_with_parent() -> None:
    """In the child: receive SIGTERM when this script ends, even by SIGKILL (Linux)."""
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def start(run: Run) -> subprocess.Popen[bytes]:
    """Start ``run``'s ``compass train``, from scratch or from its newest model file."""
    steps, model_file = newest_model(run)
    command = [sys.executable, "-m", "compass_sb3.cli", "train", "--algo", "compass_ppo", "--env", ENV_ID,
               "-conf", run.config, "--seed", str(run.seed), "-f", str(run.folder), "-tb", str(run.folder / "tb"),
               "--save-freq", str(SAVE_FREQ), "--eval-freq", str(EVAL_FREQ),
               "--eval-episodes", str(EVAL_EPISODES)]  # fmt: skip
    if model_file is not None:
        command += ["-i", str(model_file), "-n", str(AGENT_STEPS - steps)]
    run.folder.mkdir(parents=True, exist_ok=True)
    log = open(run.folder / "train.log", "ab")  # noqa: SIM115 (the child keeps it open)
    log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} from {model_file} ({steps} agent steps)\n".encode())
    log.flush()
    return subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **ONE_THREAD},
                            preexec_fn=_end_with_parent)  # fmt: skip


def train_all(runs: tuple[Run, ...], parallel: int) -> int:
    """Run every unfinished run of ``runs``, ``parallel`` at a time; the number of runs that failed."""
    waiting = [run for run in runs if newest_model(run)[0] < AGENT_STEPS]
    running: dict[Run, subprocess.Popen[bytes]] = {}
    failed = 0
    while waiting or running:
        while waiting and len(running) < parallel:
            run = waiting.pop(0)
            running[run] = start(run)
            print(f"{time.strftime('%H:%M:%S')} started {run.name} (pid {running[run].pid})", flush=True)
        time.sleep(10)
        for run, process in list(running.items()):
            if process.poll() is not None:
                del running[run]
                print(f"{time.strftime('%H:%M:%S')} {run.name} ended, rc {process.returncode}", flush=True)
                failed += process.returncode != 0
    return failed


def explained_variance(run: Run) -> float | None:
    """The last ``train/explained_variance`` SB3 logged to TensorBoard in ``run``'s events (None: none yet)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    last: tuple[int, float] | None = None
    for events in sorted(run.folder.glob("tb/**/events.out.tfevents.*")):
        accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
        accumulator.Reload()
        if "train/explained_variance" in accumulator.Tags()["scalars"]:
            point = accumulator.Scalars("train/explained_variance")[-1]
            if last is None or point.step > last[0]:
                last = (point.step, point.value)
    return None if last is None else last[1]


def training_seconds(run: Run) -> int:
    """Wall time of ``run`` so far: the last ``time_elapsed`` SB3 printed in each start of ``train.log``."""
    log = run.folder / "train.log"
    if not log.is_file():
        return 0
    total = 0
    for part in log.read_text(errors="replace").split("\n=== ")[1:]:
        elapsed = re.findall(r"\|\s+time_elapsed\s+\|\s+(\d+)", part)
        total += int(elapsed[-1]) if elapsed else 0
    return total


def print_status(runs: tuple[Run, ...]) -> None:
    """One line per run: agent steps, wall time and rate, the critic's last explained variance, the newest model."""
    for run in runs:
        steps, model_file = newest_model(run)
        variance = explained_variance(run)
        shown = "-" if variance is None else f"{variance:.3f}"
        seconds = training_seconds(run)
        rate = steps / seconds if seconds else 0.0
        print(f"{run.name:28s} {steps:>9d} / {AGENT_STEPS}  {seconds / 3600:5.2f} h  {rate:4.0f} agent-steps/s  "
              f"explained variance {shown:>6s}  {model_file}")  # fmt: skip


def manifest_entry(run: Run, model_file: Path) -> dict[str, Any]:
    """``run``'s entry of models/manifest.json, from its run record (config.yml) and its model file."""
    import yaml

    from compass_sb3.envs.persistent_monitoring_v0 import PersistentMonitoringEnv
    from compass_sb3.manifest import file_sha256
    from compass_sb3.zoo import parse_policy_kwargs

    config = yaml.safe_load((model_file.parent / ENV_ID / "config.yml").read_text())
    defaults = {name: p.default for name, p in inspect.signature(PersistentMonitoringEnv.__init__).parameters.items()}
    env_kwargs = {key: value for key, value in config["env_kwargs"].items()
                  if key in SETTING_KEYS or value != _plain(defaults[key])}  # fmt: skip
    return {"file": run.model_file, "method": run.method, "tag": run.tag, "env_id": ENV_ID, "env_kwargs": env_kwargs,
            "agent_steps": agent_steps_of(model_file), "sha256": file_sha256(model_file),
            "size_bytes": model_file.stat().st_size,
            "policy_kwargs": parse_policy_kwargs(config["policy_kwargs"], run.config)}  # fmt: skip


def _plain(value: Any) -> Any:
    """A default as the run record's YAML holds it (tuples as lists)."""
    return list(value) if isinstance(value, tuple) else value


def ship(runs: tuple[Run, ...], models: Path) -> None:
    """Copy each run's final model into ``models`` and write its manifest; remove the models it no longer lists."""
    from compass_sb3.files import atomic_path, write_text_atomic
    from compass_sb3.manifest import MANIFEST_NAME

    finals = {run: newest_model(run) for run in runs}
    unfinished = [run.name for run, (steps, _) in finals.items() if steps < AGENT_STEPS]
    if unfinished:
        raise SystemExit(f"--ship: runs not finished: {', '.join(unfinished)} (python {__file__} --status)")
    entries = []
    for run, (_, model_file) in finals.items():
        assert model_file is not None  # every run is finished
        with atomic_path(models / run.model_file) as target:
            shutil.copyfile(model_file, target)
        entries.append(manifest_entry(run, model_file))
    write_text_atomic(models / MANIFEST_NAME, json.dumps(entries, indent=2) + "\n")
    for stale in sorted(set(models.glob("*.zip")) - {models / run.model_file for run in runs}):
        stale.unlink()
        print(f"removed {stale}")
    print(f"wrote {len(entries)} models and {models / MANIFEST_NAME}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--status", action="store_true", help="print each run's progress and stop")
    parser.add_argument("--ship", action="store_true", help="copy the six final models into models/ with a manifest")
    parser.add_argument("--only", nargs="+", choices=[run.name for run in RUNS], help="these runs only")
    parser.add_argument("--parallel", type=int, default=PARALLEL_RUNS, choices=(1, 2), help="runs at a time")
    args = parser.parse_args(argv)
    runs = tuple(run for run in RUNS if args.only is None or run.name in args.only)
    if args.status:
        print_status(runs)
        return 0
    if args.ship:
        ship(RUNS, ROOT / "models")
        return 0
    return 1 if train_all(runs, args.parallel) else 0


if __name__ == "__main__":
    sys.exit(main())
