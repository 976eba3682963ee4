"""One agent's decision time on board: the exported ONNX actor under onnxruntime against the torch policy.

The shipped model (``models/compass_k200_m3.zip``) is exported with :func:`compass_sb3.export.export_actor` to a
temporary file, then both runtimes decide on the same real observations: every agent's observation of one whole
``persistent_monitoring_v0`` episode at K = 200, M = 3, N = 8 (env defaults otherwise), driven by the model's own
deterministic moves (the env step runs outside the timed regions). One decision is one agent's observation (batch 1,
numpy, as the env gives it) to its move:

- onnxruntime: ``session.run`` on the actor's inputs with a leading axis, then the arg-max (one intra-op and one
  inter-op thread, the CPU provider, default graph optimisations);
- torch: ``torch.as_tensor`` of the observation's keys with a leading axis, ``policy.logits_and_values(...,
  with_values=False)`` under ``torch.no_grad()``, then the arg-max (one torch thread).

The two are timed alternately on each observation, ``--repeats`` times, after a warm-up; the table gives the median
and the 10th and 90th percentiles, with the 1-minute load average before and after (the machine may be shared).

Run from the repository root::

    nice -n 10 python benchmarks/bench_onboard.py
    nice -n 10 python benchmarks/bench_onboard.py --repeats 10 --n-nodes 400
"""

from __future__ import annotations

import os

# One thread per process; this must happen before numpy (or anything importing it) is loaded.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import datetime  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402
from machine import cpu_model  # noqa: E402  (benchmarks/machine.py, beside this script)

from compass_sb3 import CompassPPO  # noqa: E402
from compass_sb3.envs import persistent_monitoring_v0  # noqa: E402
from compass_sb3.export import ACTOR_OUTPUT, export_actor  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "compass_k200_m3.zip"
WARMUP = 5  # untimed decisions of each runtime before timing
PERCENTILES = (10, 50, 90)


def episode_observations(model: CompassPPO, n_nodes: int, seed: int) -> list[dict[str, np.ndarray]]:
    """Every agent's observation of one episode, driven by the model's deterministic moves."""
    env = persistent_monitoring_v0.parallel_env(n_nodes=n_nodes)
    observations, _ = env.reset(seed=seed)
    collected = []
    while env.agents:
        collected.extend(observations.values())
        observations = env.step(model.act(observations))[0]
    env.close()
    return collected


def onnx_session(path: Path) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def onnx_decision(session: ort.InferenceSession, names: list[str], obs: dict[str, np.ndarray]) -> int:
    (logits,) = session.run([ACTOR_OUTPUT], {name: obs[name][None] for name in names})
    return int(logits[0].argmax())


def torch_decision(model: CompassPPO, obs: dict[str, np.ndarray]) -> int:
    with torch.no_grad():
        batch = {key: torch.as_tensor(value[None]) for key, value in obs.items()}
        logits, _ = model.policy.logits_and_values(batch, with_values=False)
    return int(logits[0].argmax())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=SHIPPED, help="a CompassPPO model .zip")
    parser.add_argument("--n-nodes", type=int, default=200, help="K of the episode")
    parser.add_argument("--repeats", type=int, default=5, help="timed decisions per observation and runtime")
    parser.add_argument("--seed", type=int, default=0, help="the episode's seed")
    args = parser.parse_args()
    torch.set_num_threads(1)
    load_before = os.getloadavg()[0]
    model = CompassPPO.load(args.model, device="cpu")
    model.policy.set_training_mode(False)
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        path = export_actor(model, Path(folder) / "policy.onnx")
        export_s = time.perf_counter() - started
        session = onnx_session(path)
    names = [node.name for node in session.get_inputs()]
    observations = episode_observations(model, args.n_nodes, args.seed)
    for obs in observations[:WARMUP]:
        onnx_decision(session, names, obs)
        torch_decision(model, obs)
    times: dict[str, list[float]] = {"onnxruntime": [], "torch": []}
    agree = 0
    for obs in observations:
        for _ in range(args.repeats):
            started = time.perf_counter()
            onnx_move = onnx_decision(session, names, obs)
            times["onnxruntime"].append(time.perf_counter() - started)
            started = time.perf_counter()
            torch_move = torch_decision(model, obs)
            times["torch"].append(time.perf_counter() - started)
        agree += onnx_move == torch_move
    load_after = os.getloadavg()[0]

    print(f"# bench_onboard {datetime.date.today().isoformat()}: {cpu_model()}, {os.cpu_count()} CPUs")
    print(f"# torch {torch.__version__} ({torch.get_num_threads()} thread), onnxruntime {ort.__version__} (1 thread)")
    print(f"# model {args.model.name}, K={args.n_nodes}, {len(observations)} observations x {args.repeats} repeats")
    print(f"# export {export_s:.1f} s; same move from both on {agree}/{len(observations)} observations")
    print(f"# load average (1 min): {load_before:.2f} before, {load_after:.2f} after")
    print(f"{'runtime':<12} {'p10 ms':>8} {'median ms':>10} {'p90 ms':>8}")
    for runtime, samples in times.items():
        p10, median, p90 = np.percentile(np.array(samples) * 1e3, PERCENTILES)
        print(f"{runtime:<12} {p10:>8.2f} {median:>10.2f} {p90:>8.2f}")
    ratio = np.median(times["torch"]) / np.median(times["onnxruntime"])
    print(f"torch / onnxruntime (medians): {ratio:.2f}")


if __name__ == "__main__":
    main()
