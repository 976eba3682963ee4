"""compass fleet: robot processes and a simulator over ZeroMQ play the in-process episode; a killed robot is reported
and the episode ends; no process outlives the command."""

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from test_orphans import alive, descendants, wait_for

from compass_sb3 import CompassPPO, make_vec_env
from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.envs.persistent_monitoring_v0 import EPISODE_METRICS
from compass_sb3.episode import ModelTeamPolicy, play_episode
from compass_sb3.export import export_actor
from compass_sb3.fleet import main, run_fleet
from compass_sb3.onboard import OnnxPolicy, play_onboard_episode

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="abstract ipc endpoints and /proc")

ROOT = Path(__file__).parents[1]
TINY = dict(n_nodes=30, k_neighbors=6, n_agents=3, n_targets=2, budget=10)
# long enough that a robot killed after a few steps dies mid-episode
LONG = {**TINY, "budget": 150}
KILLED = 1
KILL_AFTER_STEP = 5
COMMAND_TIMEOUT_S = 300


@pytest.fixture(scope="module")
def policy_files(tmp_path_factory):
    """A fresh tiny model, as a .zip and exported as .onnx."""
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("fleet")
    env = make_vec_env(1, TINY, seed=0)
    model = CompassPPO("CompassPolicy", env, n_steps=4, batch_size=12, seed=0,
                       policy_kwargs=dict(d_model=16, n_heads=2))  # fmt: skip
    model.save(folder / "tiny.zip")
    export_actor(model, folder / "tiny.onnx")
    return model, folder / "tiny.zip", folder / "tiny.onnx"


def env_flags(kwargs: dict) -> list[str]:
    return ["--env-kwargs", *[f"{key}:{value}" for key, value in kwargs.items()]]


def printed_metrics(stdout: str) -> dict[str, float]:
    metrics = {}
    for line in stdout.splitlines():
        key, _, value = line.partition(" ")
        if key in ("avg_unc", "jsd", "rmse", "min_visits", "avg_visits"):
            metrics[key] = float(value)
    return metrics


class Command:
    """``compass fleet`` in its own session, its stderr read line by line."""

    def __init__(self, *args: str) -> None:
        command = [sys.executable, "-m", "compass_sb3.fleet", *args, "--verbose"]
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                        cwd=ROOT, start_new_session=True)  # fmt: skip
        self.lines: queue.Queue[str] = queue.Queue()
        self.stderr: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stderr:
            self.lines.put(line.rstrip("\n"))

    def wait_for_line(self, prefix: str, timeout: float = COMMAND_TIMEOUT_S) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=1)
            except queue.Empty:
                assert self.process.poll() is None, f"ended before {prefix!r}: {self.stderr}"
                continue
            self.stderr.append(line)
            if line.startswith(prefix):
                return line
        raise AssertionError(f"no line {prefix!r} within {timeout} s: {self.stderr}")

    def robot_pids(self) -> dict[int, int]:
        return {int(line.split()[1].rstrip(":")): int(line.split()[-1]) for line in self.stderr
                if line.startswith("robot ") and " pid " in line}  # fmt: skip


def test_fleet_metrics_equal_the_in_process_episode(policy_files):
    model, zip_path, _ = policy_files
    result = run_fleet(zip_path, seed=3, env_kwargs=TINY)
    env = persistent_monitoring_v0.parallel_env(**TINY, track_metrics=True)
    expected = play_episode(env, ModelTeamPolicy(model, deterministic=True), 3).episode_metrics
    assert result.lost == {} and result.late == 0 and result.steps == TINY["budget"]
    assert result.episode_metrics == {key: expected[key] for key in EPISODE_METRICS}


@pytest.mark.slow
def test_command_with_lost_messages_prints_the_in_process_metrics(policy_files):
    _, _, onnx_path = policy_files
    command = [sys.executable, "-m", "compass_sb3.fleet", "--model", str(onnx_path), "--seed", "1", "--drop", "0.3",
               *env_flags(TINY)]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=COMMAND_TIMEOUT_S)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[0] == f"compass fleet: 3 robots, seed 1, drop 0.3, {TINY['budget']} steps"
    expected = play_onboard_episode(OnnxPolicy(onnx_path), 1, 0.3, **TINY)
    assert expected.dropped > 0
    assert printed_metrics(done.stdout) == expected.episode_metrics


def test_a_killed_robot_is_reported_and_the_others_finish_the_episode(policy_files):
    _, _, onnx_path = policy_files
    command = Command("--model", str(onnx_path), "--seed", "0", *env_flags(LONG))
    try:
        command.wait_for_line(f"step {KILL_AFTER_STEP}")
        robots = command.robot_pids()
        assert sorted(robots) == [0, 1, 2]
        os.kill(robots[KILLED], signal.SIGKILL)
        stdout, _ = command.process.communicate(timeout=COMMAND_TIMEOUT_S)
    finally:
        if command.process.poll() is None:
            command.process.kill()
    assert command.process.returncode == 0
    lines = stdout.splitlines()
    assert lines[0].endswith(f"{LONG['budget']} steps")  # the episode went on to its end
    lost = [line for line in lines if line.startswith("robot ")]
    assert len(lost) == 1 and lost[0].startswith(f"robot {KILLED} lost at step "), lines
    step = int(lost[0].split()[5].rstrip(":"))
    assert KILL_AFTER_STEP <= step < LONG["budget"] and "exit code -9" in lost[0]
    assert set(printed_metrics(stdout)) == {"avg_unc", "jsd", "rmse", "min_visits", "avg_visits"}
    assert wait_for(lambda: not alive(set(robots.values())), 10)


def test_killing_the_command_leaves_no_process_behind(policy_files):
    _, _, onnx_path = policy_files
    command = Command("--model", str(onnx_path), "--seed", "0", *env_flags(LONG))
    try:
        command.wait_for_line("step 2")
        helpers = descendants(command.process.pid)
        assert set(command.robot_pids().values()) <= helpers and len(helpers) >= 3
        os.kill(command.process.pid, signal.SIGKILL)
        command.process.wait()
        assert wait_for(lambda: not alive(helpers), 10), f"still running after 10 s: {alive(helpers)}"
    finally:
        for pid in alive(descendants(command.process.pid) | locals().get("helpers", set())):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize(
    "args,message",
    [
        (["--drop", "1.5"], "drop must be a fraction"),
        (["--seed", "-1"], "--seed must be"),
        (["--env-kwargs", "n_agents:0"], "n_agents must be"),
    ],
)
def test_bad_arguments_stop_with_one_line(policy_files, args, message):
    _, zip_path, _ = policy_files
    argv = ["--model", str(zip_path), "--seed", "0", *args]
    with pytest.raises(SystemExit, match=message) as stop:
        main(argv)
    assert str(stop.value).startswith("compass fleet: error: ") and "\n" not in str(stop.value)
    with pytest.raises(SystemExit, match="model must be an existing"):
        main(["--model", str(zip_path.with_suffix(".txt")), "--seed", "0"])
