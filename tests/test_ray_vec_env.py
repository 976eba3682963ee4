"""The Ray vec env against the in-process one, its faults and its processes, and the Ray executor.

The tests share one local Ray (module fixture); the vec envs join it. The tests of a Ray that the vec env starts
itself run in subprocesses.
"""

import concurrent.futures
import functools
import inspect
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from conftest import assert_tree_equal
from threadpoolctl import threadpool_limits

from compass_sb3 import CompassPPO, make_vec_env
from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.ray_cluster import RayExecutor
from compass_sb3.ray_vec_env import RESTART_INFO_KEY, RayVecEnv, pack_rows, unpack_rows
from compass_sb3.registration import ENV_IDS

# Ray tests share one worker under pytest-xdist: they start and count Ray processes.
pytestmark = pytest.mark.xdist_group("ray")

ray = pytest.importorskip("ray")

SMALL = dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=4)
M = SMALL["n_agents"]
# Seconds for the processes of a Ray that has been shut down (or whose driver has exited) to be gone.
PROCESS_EXIT_WAIT_S = 15.0


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    # The workers import this module's functions by name (the executor's test), as the tests' own sys.path does.
    tests = os.path.dirname(os.path.abspath(__file__))
    runtime_env = {"env_vars": {"PYTHONPATH": os.pathsep.join(filter(None, [tests, os.environ.get("PYTHONPATH")]))}}
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, runtime_env=runtime_env)
    yield
    ray.shutdown()


def first_valid_actions(obs):
    return np.array([np.flatnonzero(mask)[0] for mask in obs["action_mask"]])


def random_valid_actions(rng, obs):
    return np.array([rng.choice(np.flatnonzero(mask)) for mask in obs["action_mask"]])


def assert_same_step(ray_result, local_result):
    for ray_part, local_part in zip(ray_result, local_result, strict=True):
        assert_tree_equal(ray_part, local_part)


# ------------------------------------------------------------------------------------------ equality
@pytest.fixture(autouse=True)
def one_blas_thread():
    """The in-process envs on one BLAS thread, as the Ray workers run theirs (a sum over threads may differ in its
    last bit); without it the equality held only when an earlier test had left the limit in place."""
    with threadpool_limits(1, user_api="blas"):
        yield


@pytest.mark.parametrize("num_workers", [1, 2])
@pytest.mark.parametrize(
    "env_kwargs",
    [{**SMALL, "track_metrics": True}, {**SMALL, "communication": "positions", "mission_end": "termination"}],
    ids=["shared-belief-truncation", "own-beliefs-termination"],
)
def test_equal_seeds_and_actions_give_the_in_process_episodes(num_workers, env_kwargs):
    """Three whole episodes with automatic resets, then a seeded reset: every output equal, dtypes included."""
    n_envs = 3
    ray_env = make_vec_env(n_envs, env_kwargs, seed=11, backend="ray", num_workers=num_workers)
    local_env = make_vec_env(n_envs, env_kwargs, seed=11)
    assert isinstance(ray_env, RayVecEnv) and len(ray_env.actors) == num_workers
    assert (ray_env.num_envs, ray_env.observation_space, ray_env.action_space) == (
        local_env.num_envs,
        local_env.observation_space,
        local_env.action_space,
    )
    rng = np.random.default_rng(0)
    obs = ray_env.reset()
    assert_tree_equal(obs, local_env.reset())
    assert_tree_equal(ray_env.reset_infos, local_env.reset_infos)
    ended = 0
    for _ in range(3 * SMALL["budget"]):
        actions = random_valid_actions(rng, obs)
        result = ray_env.step(actions)
        assert_same_step(result, local_env.step(actions))
        assert_tree_equal(ray_env.reset_infos, local_env.reset_infos)
        obs, _, dones, infos = result
        ended += int(dones.sum())
        assert not any(RESTART_INFO_KEY in info for info in infos)
    assert ended == 3 * ray_env.num_envs
    assert ray_env.seed(5) == local_env.seed(5) == [5, 5, 6, 6, 7, 7]
    assert_tree_equal(ray_env.reset(), local_env.reset())
    ray_env.close()
    local_env.close()


def test_pack_rows_restores_every_array_bitwise():
    m = 3
    shared = np.repeat(np.array([[np.nan, -0.0], [1.0, 2.0]], dtype=np.float16), m, axis=0)
    signed_zeros = shared.copy()
    signed_zeros[1, 1] = 0.0  # equal to -0.0 as a number, not bitwise: must not be merged
    own = np.arange(12, dtype=np.int64).reshape(6, 2)
    chunks = [pack_rows({"shared": shared, "zeros": signed_zeros, "own": own}, m) for _ in range(2)]
    assert chunks[0][1] == {"shared"} and chunks[0][0]["shared"].shape == (2, 2)
    joined = unpack_rows(chunks, m)
    for key, array in (("shared", shared), ("zeros", signed_zeros), ("own", own)):
        expected = np.concatenate([array, array])
        assert joined[key].dtype == expected.dtype and joined[key].flags.writeable
        np.testing.assert_array_equal(joined[key].view(np.uint8), expected.view(np.uint8))
    assert pack_rows({"odd": np.zeros((4, 1))}, m)[1] == frozenset()  # rows not a multiple of M: sent as they are


# ------------------------------------------------------------------------------------------ layout, attributes, render
def test_layout_attributes_and_render_match_the_in_process_env():
    kwargs = {**SMALL, "render_mode": "rgb_array"}
    ray_env = make_vec_env(3, kwargs, seed=4, backend="ray", num_workers=2)
    local_env = make_vec_env(3, kwargs, seed=4)
    obs = ray_env.reset()
    local_env.reset()
    nodes = ray_env.get_attr("agent_nodes")
    for i in range(ray_env.num_envs):  # agent j of copy e at e * M + j, across the actors' chunks
        assert obs["agent_node"][i, 0] == nodes[i][i % M]
    assert_tree_equal(nodes, local_env.get_attr("agent_nodes"))
    assert ray_env.get_attr("budget", indices=[1, 4]) == [SMALL["budget"]] * 2
    for vec_env in (ray_env, local_env):
        vec_env.set_attr("reward_weights", (1.0, 0.0, 0.0), indices=[2, 3])
    assert ray_env.get_attr("reward_weights") == local_env.get_attr("reward_weights")
    assert ray_env.get_attr("reward_weights", indices=[1, 2]) != [(1.0, 0.0, 0.0)] * 2
    assert ray_env.env_method("observation_space", "agent_0", indices=[0]) == [local_env.observation_space]
    assert ray_env.render_mode == "rgb_array"
    frame = ray_env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3
    np.testing.assert_array_equal(frame, local_env.render())
    ray_env.close()
    local_env.close()


# ------------------------------------------------------------------------------------------ faults
def kill_with_ray(vec_env, worker):
    pid = vec_env.process_ids()[worker]
    process = {pid: ("actor", process_start(pid))}
    ray.kill(vec_env.actors[worker])
    # ray.kill is asynchronous: a step sent before it lands would still be answered (seen on a loaded machine)
    assert wait_until_gone(process) == {}


def kill_the_process(vec_env, worker):
    os.kill(vec_env.process_ids()[worker], signal.SIGKILL)


@pytest.mark.parametrize(
    "kill", [kill_with_ray, pytest.param(kill_the_process, marks=pytest.mark.slow)], ids=["ray.kill", "SIGKILL"]
)
def test_a_dead_actor_is_restarted_and_its_copies_end_their_episode_by_truncation(kill):
    ray_env = make_vec_env(4, SMALL, seed=2, backend="ray", num_workers=2)  # chunks: copies 0-1 and 2-3
    local_env = make_vec_env(4, SMALL, seed=2)
    rng = np.random.default_rng(1)
    obs = ray_env.reset()
    local_env.reset()
    for _ in range(2):
        actions = random_valid_actions(rng, obs)
        obs, *_ = ray_env.step(actions)
        local_env.step(actions)
    old_pid = ray_env.process_ids()[1]
    kill(ray_env, 1)
    actions = random_valid_actions(rng, obs)
    with pytest.warns(RuntimeWarning, match=r"env copies \[2, 3\]") as record:
        new_obs, rewards, dones, infos = ray_env.step(actions)
    assert len(record) == 1
    local_obs, local_rewards, local_dones, local_infos = local_env.step(actions)
    kept, cut = slice(0, 2 * M), slice(2 * M, 4 * M)
    # The surviving chunk goes on as in process.
    assert_tree_equal({k: v[kept] for k, v in new_obs.items()}, {k: v[kept] for k, v in local_obs.items()})
    assert_tree_equal(infos[kept], local_infos[kept])
    np.testing.assert_array_equal(rewards[kept], local_rewards[kept])
    # The restarted chunk: the lost step ends its episodes by truncation at the last observation.
    assert dones[cut].all() and not dones[kept].any() and (rewards[cut] == 0).all()
    for i in range(2 * M, 4 * M):
        assert infos[i]["TimeLimit.truncated"] is True and infos[i][RESTART_INFO_KEY] is True
        assert infos[i]["info_gain"] == infos[i]["coverage_penalty"] == infos[i]["path_penalty"] == 0.0
        assert_tree_equal(infos[i]["terminal_observation"], {k: v[i] for k, v in obs.items()})
        assert ray_env.observation_space["action_mask"].contains(new_obs["action_mask"][i])
    assert ray_env.get_attr("steps")[::M] == [3, 3, 0, 0]  # the restarted copies are at their new episode's start
    assert ray_env.process_ids()[1] != old_pid
    # Rollouts go on, and a seeded reset puts the restarted actor back in step with the in-process env.
    obs = new_obs
    for _ in range(SMALL["budget"] + 1):
        obs, *_ = ray_env.step(random_valid_actions(rng, obs))
    ray_env.seed(9)
    local_env.seed(9)
    assert_tree_equal(ray_env.reset(), local_env.reset())
    ray_env.close()
    local_env.close()


def env_that_hangs_at_step(hang_at, **kwargs):
    """The monitoring env, whose step ``hang_at`` never returns (built in the actors, which import it by name)."""
    env = persistent_monitoring_v0.parallel_env(**kwargs)
    step = env.step

    def hanging_step(actions):
        if env.steps + 1 == hang_at:
            time.sleep(3600)
        return step(actions)

    env.step = hanging_step
    return env


@pytest.mark.slow
def test_an_actor_that_stops_answering_is_replaced_after_the_timeout():
    env_fns = [functools.partial(persistent_monitoring_v0.parallel_env, **SMALL)] * 2
    env_fns += [functools.partial(env_that_hangs_at_step, 2, **SMALL)]
    vec_env = RayVecEnv(env_fns, num_workers=2, timeout=5)  # chunks: copies 0-1 and 2
    obs = vec_env.reset()
    obs, _, dones, _ = vec_env.step(first_valid_actions(obs))
    assert not dones.any()
    with pytest.warns(RuntimeWarning, match=r"env copies \[2\]"):
        obs, _, dones, infos = vec_env.step(first_valid_actions(obs))
    assert dones.tolist() == [False] * 4 + [True] * 2 and infos[4]["TimeLimit.truncated"] is True
    obs, _, dones, _ = vec_env.step(first_valid_actions(obs))  # the new actor is at its step 1
    assert not dones.any()
    vec_env.close()


@pytest.mark.slow
def test_an_actor_dead_at_reset_is_restarted_with_its_seed():
    ray_env = make_vec_env(2, SMALL, seed=3, backend="ray", num_workers=2)
    local_env = make_vec_env(2, SMALL, seed=3)
    kill_with_ray(ray_env, 0)
    with pytest.warns(RuntimeWarning, match=r"env copies \[0\]"):
        obs = ray_env.reset()
    assert_tree_equal(obs, local_env.reset())
    assert_tree_equal(ray_env.reset_infos, local_env.reset_infos)
    ray_env.close()


def test_compass_ppo_trains_on_the_ray_vec_env_as_on_a_local_one():
    tiny = ENV_IDS["PersistentMonitoringTiny-v0"]
    trained = {}
    for backend in ("ray", "local"):
        vec_env = make_vec_env(2, tiny, seed=0, backend=backend, num_workers=2 if backend == "ray" else 1)
        model = CompassPPO("CompassPolicy", vec_env, n_steps=30, batch_size=40, n_epochs=1, seed=0,
                           policy_kwargs=dict(d_model=32, n_heads=2))  # fmt: skip
        initial = {name: value.numpy().copy() for name, value in model.policy.state_dict().items()}
        model.learn(240)
        assert model.num_timesteps == 240
        vec_env.close()
        trained[backend] = {name: value.numpy() for name, value in model.policy.state_dict().items()}
    assert any(not np.array_equal(initial[name], value) for name, value in trained["local"].items())  # it learned
    assert_tree_equal(trained["ray"], trained["local"])  # the same episodes, so the same updates


# ------------------------------------------------------------------------------------------ processes
def process_start(pid):
    """The start time of process ``pid`` (psutil where installed, else /proc); None when it is gone or a zombie."""
    try:
        import psutil
    except ImportError:
        psutil = None
    if psutil is not None:
        try:
            process = psutil.Process(pid)
            return None if process.status() == psutil.STATUS_ZOMBIE else process.create_time()
        except psutil.NoSuchProcess:
            return None
    try:
        with open(f"/proc/{pid}/stat") as stat:
            state, *fields = stat.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if state == "Z" else float(fields[18])


def descendants(root):
    """The live processes descending from ``root``, as {pid: [name, start time]} (psutil or /proc, as above)."""
    try:
        import psutil
    except ImportError:
        psutil = None
    if psutil is not None:
        found = {p.pid: [p.name(), process_start(p.pid)] for p in psutil.Process(root).children(recursive=True)}
    else:
        parents = {}
        for entry in filter(str.isdigit, os.listdir("/proc")):
            try:
                with open(f"/proc/{entry}/stat") as stat:
                    parents[int(entry)] = int(stat.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
        found, frontier = {}, [root]
        while frontier:
            parent = frontier.pop()
            for pid in [pid for pid, ppid in parents.items() if ppid == parent and pid not in found]:
                try:
                    with open(f"/proc/{pid}/comm") as comm:
                        found[pid] = [comm.read().strip(), process_start(pid)]
                except OSError:
                    continue
                frontier.append(pid)
    return {pid: value for pid, value in found.items() if value[1] is not None}


def still_running(processes):
    """The names of those of ``processes`` (from :func:`descendants`) still alive: same pid, same start time."""
    return {pid: name for pid, (name, start) in processes.items() if process_start(pid) == start}


def run_script(body):
    script = (
        "import os\n"
        + inspect.getsource(process_start)
        + inspect.getsource(descendants)
        + textwrap.dedent(
            f"""
        import json, time
        from compass_sb3 import make_vec_env
        vec_env = make_vec_env(2, {SMALL!r}, seed=0, backend="ray", num_workers=2)
        obs = vec_env.reset()
        vec_env.step([int(mask.argmax()) for mask in obs["action_mask"]])
        print(json.dumps(descendants(os.getpid())), flush=True)
        """
        )
        + textwrap.dedent(body)
    )
    # A fresh Ray for the script: it must not join this module's.
    env = {key: value for key, value in os.environ.items() if not key.startswith("RAY_ADDRESS")}
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    started = {int(pid): value for pid, value in json.loads(lines[0]).items()}
    names = {name for name, _ in started.values()}
    assert {"raylet", "gcs_server"} <= names and any(name.startswith("ray::") for name in names), names
    return started, lines[1:]


def wait_until_gone(processes):
    deadline = time.monotonic() + PROCESS_EXIT_WAIT_S
    while (alive := still_running(processes)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return alive


def test_a_script_that_exits_without_close_leaves_no_ray_process():
    started, _ = run_script("")
    assert wait_until_gone(started) == {}


def test_close_ends_the_ray_that_the_vec_env_started():
    started, lines = run_script(
        """
        import ray
        vec_env.close()
        print(ray.is_initialized(), flush=True)
        deadline = time.monotonic() + 15
        while descendants(os.getpid()) and time.monotonic() < deadline:
            time.sleep(0.2)
        print(json.dumps(descendants(os.getpid())), flush=True)
        """
    )
    assert lines[0] == "False"
    assert lines[1] == "{}"
    assert wait_until_gone(started) == {}


# ------------------------------------------------------------------------------------------ executor
def scaled_sum(values, scale=1):
    """A module-level function for the executor (the workers import it by name)."""
    if scale < 0:
        raise ValueError("scale must be >= 0")
    return scale * sum(values)


def process_id():
    return os.getpid()


def test_ray_executor_runs_calls_as_ray_tasks():
    executor = RayExecutor()
    assert isinstance(executor, concurrent.futures.Executor)
    assert executor.submit(process_id).result(timeout=120) != os.getpid()  # in a Ray worker, not here
    future = executor.submit(scaled_sum, [1, 2, 3], scale=2)
    assert isinstance(future, concurrent.futures.Future)
    assert future.result(timeout=120) == 12
    assert list(executor.map(scaled_sum, [[1], [2, 2], []])) == [1, 4, 0]
    with pytest.raises(ValueError, match="scale must be >= 0"):
        executor.submit(scaled_sum, [1], scale=-1).result(timeout=120)
    executor.shutdown()
    with pytest.raises(RuntimeError, match="after shutdown"):
        executor.submit(scaled_sum, [1])
    assert ray.is_initialized()  # the module's Ray, which the executor joined, is left running
