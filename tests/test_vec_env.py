"""The per-agent SB3 vector env: each fix of SuperSuit's defects, the index layout, and SB3 itself on top."""

import subprocess
import sys

import numpy as np
import pytest
from conftest import assert_tree_equal
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor

from compass_sb3 import CompassVecEnv, make_vec_env
from compass_sb3.envs import persistent_monitoring_v0

SMALL = dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=4)


def first_valid_actions(obs):
    return np.array([np.flatnonzero(mask)[0] for mask in obs["action_mask"]])


def run_episode(vec_env, obs):
    """Step with the first valid move until the episode ends; return the last step's results."""
    for _ in range(SMALL["budget"]):
        obs, rewards, dones, infos = vec_env.step(first_valid_actions(obs))
    return obs, rewards, dones, infos


@pytest.fixture(params=[0, 2], ids=["in-process", "two-processes"])
def num_cpus(request):
    return request.param


def test_copies_are_distinct_and_seeded_like_standalone_envs(num_cpus):
    vec_env = make_vec_env(3, SMALL, seed=11, num_cpus=num_cpus)
    obs = vec_env.reset()
    m = SMALL["n_agents"]
    graphs = obs["node_graph"][::m]
    assert not np.array_equal(graphs[0], graphs[1]) and not np.array_equal(graphs[1], graphs[2])
    for e in range(3):
        reference, _ = persistent_monitoring_v0.parallel_env(**SMALL).reset(seed=11 + e)
        for j in range(m):
            for key, value in reference[f"agent_{j}"].items():
                np.testing.assert_array_equal(obs[key][e * m + j], value)
    vec_env.close()


def test_process_layout_does_not_change_the_episodes():
    runs = []
    for num_cpus in (0, 2):
        vec_env = make_vec_env(4, SMALL, seed=3, num_cpus=num_cpus)
        obs = vec_env.reset()
        steps = [obs]
        for _ in range(SMALL["budget"]):  # every step's observations, rewards, dones and infos
            obs, rewards, dones, infos = vec_env.step(first_valid_actions(obs))
            steps.append((obs, rewards, dones, infos))
        runs.append(steps)
        vec_env.close()
    assert_tree_equal(runs[0], runs[1])


def test_seed_reproduces_and_unseeded_reset_moves_on():
    vec_env = make_vec_env(2, SMALL, seed=5)
    first = vec_env.reset()["node_graph"].copy()
    second = vec_env.reset()["node_graph"].copy()
    assert vec_env.seed(5) == [5, 5, 6, 6]
    again = vec_env.reset()["node_graph"]
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, second)


def test_truncation_is_flagged_for_bootstrapping(num_cpus):
    vec_env = make_vec_env(2, SMALL, seed=0, num_cpus=num_cpus)
    obs = vec_env.reset()
    for step in range(SMALL["budget"]):
        obs, _, dones, infos = vec_env.step(first_valid_actions(obs))
        last = step == SMALL["budget"] - 1
        assert dones.all() == last and dones.any() == last
        assert all(("TimeLimit.truncated" in info) == last for info in infos)
    assert all(info["TimeLimit.truncated"] is True for info in infos)
    assert all(set(info["terminal_observation"]) == set(obs) for info in infos)
    vec_env.close()


def test_termination_is_not_flagged_for_bootstrapping():
    vec_env = make_vec_env(1, {**SMALL, "mission_end": "termination"}, seed=0)
    obs = vec_env.reset()
    for _ in range(SMALL["budget"]):
        obs, _, dones, infos = vec_env.step(first_valid_actions(obs))
    assert dones.all() and all(info["TimeLimit.truncated"] is False for info in infos)
    vec_env.close()


def test_terminal_observation_is_the_last_observation_of_the_episode():
    vec_env = make_vec_env(1, SMALL, seed=2)
    env = persistent_monitoring_v0.parallel_env(**SMALL)
    obs = vec_env.reset()
    env_obs, _ = env.reset(seed=2)
    for _ in range(SMALL["budget"]):
        actions = first_valid_actions(obs)
        obs, _, _, infos = vec_env.step(actions)
        env_obs, *_ = env.step({f"agent_{j}": int(a) for j, a in enumerate(actions)})
    for j in range(SMALL["n_agents"]):
        for key, value in env_obs[f"agent_{j}"].items():
            np.testing.assert_array_equal(infos[j]["terminal_observation"][key], value)


def test_automatic_reset_infos_go_to_reset_infos_not_into_the_last_step(num_cpus):
    """As SB3's vec envs do: the last step's infos are the env's own, the new episode's go to ``reset_infos``."""
    kwargs = {**SMALL, "track_metrics": True}
    vec_env = make_vec_env(2, kwargs, seed=7, num_cpus=num_cpus)
    envs = [persistent_monitoring_v0.parallel_env(**kwargs) for _ in range(2)]
    obs = vec_env.reset()
    for e, env in enumerate(envs):
        env.reset(seed=7 + e)
    for _ in range(SMALL["budget"]):
        actions = first_valid_actions(obs)
        obs, _, _, infos = vec_env.step(actions)
        m = SMALL["n_agents"]
        env_infos = [
            env.step({f"agent_{j}": int(actions[e * m + j]) for j in range(m)})[4] for e, env in enumerate(envs)
        ]
    new_episode_infos = [env.reset()[1] for env in envs]  # unseeded: each copy's RNG goes on, as the vec env's
    for e in range(2):
        for j in range(m):
            last, reset = env_infos[e][f"agent_{j}"]["metrics"], new_episode_infos[e][f"agent_{j}"]["metrics"]
            assert last != reset  # so that a merge of the two would show
            assert infos[e * m + j]["metrics"] == last
            assert vec_env.reset_infos[e * m + j]["metrics"] == reset
            assert not any(key.startswith("_compass") for key in infos[e * m + j])
    vec_env.close()


def test_a_script_that_crashes_with_worker_processes_open_still_exits():
    """SuperSuit's workers are not daemons: without the exit hook, multiprocessing waited for them forever."""
    script = (
        "from compass_sb3 import make_vec_env\n"
        f"vec_env = make_vec_env(2, {SMALL!r}, seed=0, num_cpus=2)\n"
        "vec_env.reset()\n"
        "raise RuntimeError('user code fails before close()')\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    assert "user code fails before close()" in result.stderr


def test_every_index_gets_its_own_info_dict(num_cpus):
    vec_env = make_vec_env(3, SMALL, seed=0, num_cpus=num_cpus)
    obs = vec_env.reset()
    assert len(vec_env.reset_infos) == vec_env.num_envs
    assert all(isinstance(info, dict) for info in vec_env.reset_infos)
    assert len({id(info) for info in vec_env.reset_infos}) == vec_env.num_envs
    _, _, _, infos = vec_env.step(first_valid_actions(obs))
    assert len({id(info) for info in infos}) == vec_env.num_envs
    infos[0]["marker"] = 1
    assert all("marker" not in info for info in infos[1:])
    vec_env.close()


def test_index_layout_is_env_major():
    vec_env = make_vec_env(3, SMALL, seed=4)
    obs = vec_env.reset()
    nodes = vec_env.get_attr("agent_nodes")
    m = SMALL["n_agents"]
    for i in range(vec_env.num_envs):
        assert obs["agent_node"][i, 0] == nodes[i][i % m]
    assert vec_env.num_envs == 3 * m


def test_render_mode_and_attributes():
    vec_env = make_vec_env(2, {**SMALL, "render_mode": "rgb_array"}, seed=0)
    vec_env.reset()
    assert vec_env.render_mode == "rgb_array"
    assert vec_env.get_attr("render_mode") == ["rgb_array"] * vec_env.num_envs
    frame = vec_env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert vec_env.get_attr("budget", indices=[0]) == [SMALL["budget"]]
    vec_env.set_attr("reward_weights", (1.0, 0.0, 0.0))
    assert vec_env.get_attr("reward_weights") == [(1.0, 0.0, 0.0)] * vec_env.num_envs
    assert vec_env.env_is_wrapped(VecMonitor) == [False] * vec_env.num_envs


def test_attributes_across_processes_say_why_they_fail():
    vec_env = make_vec_env(2, SMALL, seed=0, num_cpus=2)
    assert vec_env.get_attr("render_mode") == [None] * vec_env.num_envs
    with pytest.raises(AttributeError, match="num_cpus"):
        vec_env.get_attr("budget")
    vec_env.close()


def test_vec_monitor_counts_one_episode_per_agent():
    vec_env = VecMonitor(make_vec_env(2, SMALL, seed=0))
    obs = vec_env.reset()
    _, rewards, _, infos = run_episode(vec_env, obs)
    episodes = [info["episode"] for info in infos]
    assert [episode["l"] for episode in episodes] == [SMALL["budget"]] * vec_env.num_envs
    # The team reward: every agent of a copy has the same return.
    assert episodes[0]["r"] == episodes[1]["r"] and episodes[2]["r"] == episodes[3]["r"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_envs=0), "n_envs"),
        (dict(num_cpus=-1), "num_cpus"),
        (dict(seed=-1), "seed must be None or an integer >= 0, got -1"),
        (dict(seed=2.7), "seed must be None or an integer >= 0, got 2.7"),  # not cut to 2
    ],
)
def test_bad_arguments_name_themselves(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_vec_env(**{"env_kwargs": SMALL, **kwargs})
    with pytest.raises(ValueError, match="env_fns"):
        CompassVecEnv([])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(backend="dask"), r"backend must be one of \('local', 'ray'\), got 'dask'"),
        (dict(backend="ray", num_workers=0), r"num_workers must be an integer from 1 to n_envs \(3\), got 0"),
        (dict(backend="ray", num_workers=4), r"num_workers must be an integer from 1 to n_envs \(3\), got 4"),
        (dict(backend="ray", num_workers=1.5), "num_workers must be an integer"),
        (dict(backend="ray", num_cpus=2), "num_cpus must be 0 with backend 'ray'"),
        (dict(ray_address="auto"), "ray_address must be None with backend 'local'"),
        (dict(num_workers=2), "num_workers must be 1 with backend 'local'"),
    ],
)
def test_bad_backend_arguments_name_themselves_before_ray_starts(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_vec_env(3, SMALL, **kwargs)


def test_the_ray_backend_without_ray_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` meets where the package is not installed
    with pytest.raises(ImportError, match=r'pip install -e "\.\[ray\]"'):
        make_vec_env(2, SMALL, backend="ray")


def test_importing_the_vec_env_modules_does_not_import_ray():
    script = (
        "import sys\n"
        "import compass_sb3.vec_env, compass_sb3.ray_vec_env, compass_sb3.ray_cluster\n"
        "assert 'ray' not in sys.modules, 'ray was imported'\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_sb3_ppo_trains_with_a_seed_on_it(num_cpus):
    # On a 3-node graph every move is valid, so SB3's unmasked PPO can act in it.
    tiny = dict(n_nodes=3, k_neighbors=2, n_agents=2, n_targets=1, budget=3)
    trained = []
    for _ in range(2):  # the same seed twice: the same parameters
        vec_env = make_vec_env(2, tiny, num_cpus=num_cpus)
        model = PPO("MultiInputPolicy", vec_env, n_steps=6, batch_size=12, n_epochs=1, seed=0, device="cpu")
        initial = {name: value.numpy().copy() for name, value in model.policy.state_dict().items()}
        model.learn(24)
        assert model.num_timesteps == 24
        vec_env.close()
        trained.append({name: value.numpy() for name, value in model.policy.state_dict().items()})
    assert any(not np.array_equal(initial[name], value) for name, value in trained[0].items())  # it learned
    assert_tree_equal(trained[0], trained[1])


def test_bad_actions_are_refused_in_one_line_before_the_copies_see_them(num_cpus):
    vec_env = make_vec_env(2, SMALL, seed=0, num_cpus=num_cpus)  # 2 copies x 2 agents
    obs = vec_env.reset()
    good = first_valid_actions(obs)
    masked_out = np.flatnonzero(obs["action_mask"][1] == 0)
    assert len(masked_out)  # a move agent 1 may not make
    bad = {
        r"^actions must be 4 integers .* got an array of shape \(8,\)": np.zeros(8, dtype=np.int64),
        r"^actions must be 4 integers .* got an array of shape \(3,\)": good[:3],
        r"^actions must be 4 integers .* shape \(4,\) and dtype float64": good.astype(float),
        r"^actions\[1\] = .* is not a move that agent.s action_mask": np.array([good[0], masked_out[0], *good[2:]]),
        r"^actions\[2\] = 99 is not a move": np.array([*good[:2], 99, good[3]]),
    }  # fmt: skip
    for match, actions in bad.items():
        with pytest.raises(ValueError, match=match) as error:
            vec_env.step(actions)
        assert "\n" not in str(error.value)
    vec_env.step(good)  # nothing changed: the copies (and their worker processes) step on
    vec_env.close()


def test_make_vec_env_refuses_what_builds_no_parallel_env():
    with pytest.raises(ValueError, match="^env_kwargs must be None or a dict of the env's keywords, got 'n_nodes=30'"):
        make_vec_env(1, "n_nodes=30")
    with pytest.raises(ValueError, match="^env_fn must be a constructor of a PettingZoo ParallelEnv, got 'x'"):
        make_vec_env(1, SMALL, env_fn="x")
    with pytest.raises(ValueError, match="^env_fns must build PettingZoo ParallelEnvs .* got a OrderEnforcingWrapper"):
        make_vec_env(1, SMALL, env_fn=persistent_monitoring_v0.env)  # the AEC env
    with pytest.raises(ValueError, match="^env_fn must build PettingZoo ParallelEnvs .* got a OrderEnforcingWrapper"):
        make_vec_env(1, SMALL, env_fn=persistent_monitoring_v0.env, backend="ray")  # before any Ray starts
