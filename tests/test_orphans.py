"""A killed main process leaves no orphans: ``compass eval``'s workers, forkserver and resource tracker, and the env
worker processes of ``make_vec_env(num_cpus=...)`` (``compass train --num-cpus``), end with it."""

import functools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc; parent-death is Linux's")


def children_of() -> dict[int, list[int]]:
    """Every live process's children, from /proc."""
    tree: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if fields[0] != "Z":  # a zombie is gone, waiting to be reaped
            tree.setdefault(int(fields[1]), []).append(int(entry.name))
    return tree


def descendants(pid: int) -> set[int]:
    tree, found, stack = children_of(), set(), [pid]
    while stack:
        for child in tree.get(stack.pop(), []):
            found.add(child)
            stack.append(child)
    return found


def alive(pids: set[int]) -> set[int]:
    live = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            live.add(pid)
    return live


def wait_for(condition, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.2)
    return condition()


def assert_sigkill_leaves_no_orphan(main: subprocess.Popen, ready, least_helpers: int) -> None:
    """Once ``ready()`` holds, SIGKILL ``main``; its descendants must end within 10 s (any left are killed after)."""
    helpers: set[int] = set()
    try:
        assert ready(), "the main process never got ready"
        helpers = descendants(main.pid)
        assert len(helpers) >= least_helpers, helpers
        os.kill(main.pid, signal.SIGKILL)
        main.wait()
        assert wait_for(lambda: not alive(helpers), 10), f"still running after 10 s: {alive(helpers)}"
    finally:
        for pid in alive(descendants(main.pid) | helpers):
            os.kill(pid, signal.SIGKILL)


def test_sigkill_of_compass_eval_leaves_no_worker_behind(tmp_path):
    out = tmp_path / "out"
    command = [sys.executable, "-m", "compass_sb3.evaluation", "--methods", "random", "auction", "--nodes", "100",
               "--agents", "3", "--default-setting", "100", "3", "--runs", "200", "--workers", "2", "--no-progress",
               "--out", str(out)]  # fmt: skip
    main = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    runs = out / "runs.csv"
    # ready once runs have finished (the workers are busy); two workers and the forkserver, at least
    ready = functools.partial(wait_for, lambda: runs.is_file() and len(runs.read_text().splitlines()) > 2, 120)
    assert_sigkill_leaves_no_orphan(main, ready, 3)


def test_ctrl_c_of_compass_eval_stops_at_once_keeps_the_finished_runs_and_resumes(tmp_path):
    out, n_runs = tmp_path / "out", 60
    command = [sys.executable, "-m", "compass_sb3.evaluation", "--methods", "random", "--nodes", "100", "--agents",
               "3", "--default-setting", "100", "3", "--runs", str(n_runs), "--workers", "2", "--no-progress",
               "--out", str(out)]  # fmt: skip

    def default_sigint() -> None:  # a background shell starts its jobs with SIGINT ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    # SIGINT to the whole group, as a terminal's Ctrl-C sends it
    main = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=default_sigint)  # fmt: skip
    runs = out / "runs.csv"
    try:
        assert wait_for(lambda: runs.is_file() and len(runs.read_text().splitlines()) > 3, 120)
        helpers = descendants(main.pid)
        os.killpg(main.pid, signal.SIGINT)
        assert main.wait(timeout=30) == 130
        assert main.stderr.read().strip().endswith(f"interrupted; the finished runs are in {runs}, and the same "
                                                   "command resumes")  # fmt: skip
        assert wait_for(lambda: not alive(helpers), 10), f"still running after 10 s: {alive(helpers)}"
    finally:
        for pid in alive(descendants(main.pid)):
            os.kill(pid, signal.SIGKILL)
    rows = runs.read_text().splitlines()[1:]
    assert 3 <= len(rows) < n_runs - 10  # the queued runs did not play first
    resumed = subprocess.run(command, capture_output=True, text=True, check=True)
    assert f"{len(rows)} of {n_runs} runs already in {runs}; running {n_runs - len(rows)}" in resumed.stdout
    assert len(runs.read_text().splitlines()) == 1 + n_runs


def test_sigkill_of_a_script_with_env_worker_processes_leaves_no_worker_behind(tmp_path):
    script = tmp_path / "workers.py"
    script.write_text(
        "import time\n"
        "from compass_sb3 import make_vec_env\n"
        "tiny = dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=10)\n"
        "env = make_vec_env(2, tiny, seed=0, num_cpus=2)\n"
        "env.reset()\n"
        "print('ready', flush=True)\n"
        "time.sleep(600)\n"
    )
    main = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, start_new_session=True)
    assert_sigkill_leaves_no_orphan(main, lambda: main.stdout.readline().strip() == "ready", 2)  # two env workers


# compass train, each finished rollout announced on stderr and its final save slowed, so that the first Ctrl-C comes
# after some training and the second surely while the first one's save is under way.
SLOW_SAVE_TRAIN = """
import sys, time
from compass_sb3 import CompassPPO
from compass_sb3.cli import main

collect, save = CompassPPO.collect_rollouts, CompassPPO.save

def announced_rollout(self, *args, **kwargs):
    result = collect(self, *args, **kwargs)
    print("rolled out", file=sys.stderr, flush=True)
    return result

def slow_save(self, *args, **kwargs):
    time.sleep(2)
    return save(self, *args, **kwargs)

CompassPPO.collect_rollouts, CompassPPO.save = announced_rollout, slow_save
main(sys.argv[1:])
"""


def test_a_second_ctrl_c_of_compass_train_does_not_break_the_final_save(tmp_path):
    from compass_sb3 import CompassPPO

    env_id = "PersistentMonitoringTiny-v0"
    command = [sys.executable, "-c", SLOW_SAVE_TRAIN, "train", "--algo", "compass_ppo", "--env", env_id, "-conf",
               str(Path(__file__).parent.parent / "zoo_configs" / "compass.yml"), "-f", str(tmp_path / "logs"),
               "-n", "1000000", "--seed", "0", "--verbose", "0", "--num-cpus", "2", "--eval-freq", "-1"]  # fmt: skip

    def default_sigint() -> None:  # a background shell starts its jobs with SIGINT ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    main = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=default_sigint)  # fmt: skip
    run = tmp_path / "logs" / "compass_ppo" / f"{env_id}_1"
    lines = []
    try:
        for line in main.stderr:
            lines.append(line)
            if line.strip() == "rolled out" and lines.count(line) == 1:  # the first Ctrl-C, after a rollout
                os.killpg(main.pid, signal.SIGINT)
            elif line.startswith("Interrupted: saving the model"):
                os.killpg(main.pid, signal.SIGINT)  # the second Ctrl-C, during the (slowed) save
                break
        assert main.wait(timeout=60) == 0, "".join(lines) + main.stderr.read()
        assert "Ctrl-C again: ignored while saving the model" in main.stderr.read()
    finally:
        for pid in alive(descendants(main.pid) | {main.pid}):
            os.kill(pid, signal.SIGKILL)
    assert CompassPPO.load(run / f"{env_id}.zip").num_timesteps > 0
