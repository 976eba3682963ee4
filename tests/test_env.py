"""The persistent-monitoring environment: API conformance, determinism, observations, rewards, physics, episodes."""

from __future__ import annotations

import copy
import functools
import tracemalloc
import warnings

import gymnasium
import numpy as np
import pytest
from conftest import SMALL_ENV, assert_tree_equal, make_env, masked_actions, run_episode, trees_equal
from pettingzoo import ParallelEnv
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import Matern

from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.envs.graph import LAPLACIAN_ENCODING_DIM

OBS_KEYS = {
    "node_history",
    "history_mask",
    "node_graph",
    "graph_neighbors",
    "agent_id",
    "agent_node",
    "neighbors",
    "action_mask",
    "state",
}
EPISODE_METRIC_KEYS = {"avg_unc", "jsd", "rmse", "min_visits", "avg_visits", "metric_steps"}


# ------------------------------------------------------------------------------------------ API conformance
class MaskFallbackDiscrete(gymnasium.spaces.Discrete):
    """A ``Discrete`` whose unmasked ``sample()`` uses the current action mask of one agent of an environment."""

    def __init__(self, n: int, current_mask) -> None:
        super().__init__(n)
        self._current_mask = current_mask

    def sample(self, mask=None, probability=None):
        if mask is None and probability is None:
            mask = self._current_mask()
        return super().sample(mask=mask, probability=probability)


class MaskedSamplingParallelEnv(ParallelEnv):
    """Forwards everything to a parallel env, but its action spaces sample only valid moves when given no mask.

    ``parallel_seed_test`` samples actions without the mask, and the environment rejects invalid moves by design.
    """

    def __init__(self, env: ParallelEnv) -> None:
        self.env = env
        self.metadata = env.metadata
        self.possible_agents = env.possible_agents
        self._last_observations: dict = {}
        self._action_spaces = {
            agent: MaskFallbackDiscrete(env.action_space(agent).n, functools.partial(self._current_mask, agent))
            for agent in env.possible_agents
        }

    def _current_mask(self, agent: str) -> np.ndarray:
        return self._last_observations[agent]["action_mask"]

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    def reset(self, seed=None, options=None):
        observations, infos = self.env.reset(seed=seed, options=options)
        self._last_observations = observations
        return observations, infos

    def step(self, actions):
        result = self.env.step(actions)
        self._last_observations = result[0]
        return result

    def observation_space(self, agent):
        return self.env.observation_space(agent)

    def action_space(self, agent):
        return self._action_spaces[agent]

    def state(self):
        return self.env.state()

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()

    def __getattr__(self, name):
        if name.startswith("_") or name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)


def test_parallel_api():
    parallel_api_test(make_env(budget=15), num_cycles=40)


def test_aec_api():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # advice that Dict observations "probably should" be Box
        api_test(persistent_monitoring_v0.env(**{**SMALL_ENV, "budget": 15}), num_cycles=40)


def test_parallel_seed_with_mask_fallback_sampling():
    parallel_seed_test(lambda: MaskedSamplingParallelEnv(make_env(n_nodes=30, k_neighbors=3)), num_cycles=20)


def test_mask_fallback_wrapper_samples_valid_seeded_actions():
    wrapped = MaskedSamplingParallelEnv(make_env(n_nodes=30, k_neighbors=3))
    observations, _ = wrapped.reset(seed=1)
    for agent in wrapped.agents:
        space = wrapped.action_space(agent)
        assert space is wrapped.action_space(agent)
        assert isinstance(space, gymnasium.spaces.Discrete) and space.n == wrapped.n_actions
        valid = set(np.flatnonzero(observations[agent]["action_mask"]).tolist())
        assert len(valid) < space.n  # the mask matters for this graph
        space.seed(5)
        first = [int(space.sample()) for _ in range(50)]
        assert set(first) <= valid
        space.seed(5)
        assert [int(space.sample()) for _ in range(50)] == first
    assert wrapped.graph is wrapped.env.graph  # attributes are forwarded


# ---------------------------------------------------------------------------------------------- determinism
def test_same_seed_gives_identical_episodes():
    a, b = make_env(), make_env()
    episode_a, episode_b = run_episode(a, seed=7), run_episode(b, seed=7)
    np.testing.assert_array_equal(a.graph.positions, b.graph.positions)
    assert_tree_equal(episode_a, episode_b)
    # Re-seeding the same instance replays the episode too.
    assert_tree_equal(run_episode(a, seed=7), episode_a)


def test_a_numpy_integer_seed_is_that_seed_and_bad_seeds_are_refused():
    a, b = make_env(), make_env()
    assert_tree_equal(run_episode(a, seed=np.int64(7)), run_episode(b, seed=7))
    for seed in (-1, True, 1.5, "7"):
        with pytest.raises(ValueError, match=r"^seed must be None or an integer >= 0, got"):
            a.reset(seed=seed)


def test_different_seeds_give_different_episodes():
    a, b = make_env(), make_env()
    episode_a, episode_b = run_episode(a, seed=1), run_episode(b, seed=2)
    assert not np.allclose(a.graph.positions, b.graph.positions)
    assert not trees_equal(episode_a[0], episode_b[0])


def test_unseeded_reset_continues_the_generator():
    env = make_env()
    first = run_episode(env, seed=3)
    graph_first = env.graph.positions.copy()
    second = run_episode(env, seed=None, reset_seed=False)
    assert not np.allclose(env.graph.positions, graph_first)
    assert not trees_equal(first[0], second[0])
    # The continuation is itself reproducible.
    other = make_env()
    run_episode(other, seed=3)
    assert_tree_equal(run_episode(other, seed=None, reset_seed=False), second)


# ---------------------------------------------------------------------------------------- observation layout
@pytest.mark.parametrize(("obs_dtype", "dtype"), [("float16", np.float16), ("float32", np.float32)])
def test_observations_in_space_with_documented_dtypes(obs_dtype, dtype):
    env = make_env(obs_dtype=obs_dtype, n_nodes=30, k_neighbors=3)
    default = make_env()
    assert default.observation_space("agent_0")["node_history"].dtype == np.float16
    transcript = run_episode(env, seed=0)
    space = env.observation_space("agent_0")
    assert set(space.spaces) == OBS_KEYS
    n_slots = env.history // env.pool_stride
    for entry in transcript:
        observations = entry[0] if len(entry) == 2 else entry[1]
        assert set(observations) == set(env.possible_agents)
        for m, (agent, obs) in enumerate(observations.items()):
            assert env.observation_space(agent) is space
            assert obs["agent_id"].dtype == np.int64 and obs["agent_id"].tolist() == [m]
            assert space.contains(obs), agent
            assert obs["node_history"].dtype == dtype and obs["node_graph"].dtype == dtype
            assert obs["node_history"].shape == (env.n_nodes, n_slots, 4 * env.n_targets + 1)
            assert obs["node_graph"].shape == (env.n_nodes, 2 + LAPLACIAN_ENCODING_DIM + 1)
            assert obs["action_mask"].dtype == np.int8 and obs["history_mask"].dtype == np.int8
            assert obs["state"].dtype == np.float32 and obs["state"].shape == env.state_space.shape
            assert obs["agent_node"].dtype == np.int64 and obs["neighbors"].dtype == np.int64
            assert obs["graph_neighbors"].dtype == np.int16
            np.testing.assert_array_equal(obs["graph_neighbors"], env.graph.neighbors)
    # The last transcript entry's observations describe the final positions.
    final = transcript[-1][1]
    for m, agent in enumerate(env.possible_agents):
        node = env.agent_nodes[m]
        np.testing.assert_array_equal(final[agent]["agent_node"], [node])
        np.testing.assert_array_equal(final[agent]["action_mask"], env.graph.neighbor_mask[node].astype(np.int8))
        np.testing.assert_array_equal(final[agent]["neighbors"], env.graph.neighbors[node])


def test_per_step_agent_fields_and_state():
    env = make_env(n_nodes=30, k_neighbors=3)
    rng = np.random.default_rng(0)
    observations, _ = env.reset(seed=4)
    saw_padding = False
    while True:
        assert env.state_space.contains(env.state())
        for m, agent in enumerate(env.possible_agents):
            obs = observations[agent]
            node = env.agent_nodes[m]
            mask = env.graph.neighbor_mask[node]
            assert obs["agent_node"].shape == (1,) and obs["agent_node"][0] == node
            np.testing.assert_array_equal(obs["action_mask"], mask.astype(np.int8))
            assert set(np.unique(obs["action_mask"])) <= {0, 1}
            np.testing.assert_array_equal(obs["neighbors"], env.graph.neighbors[node])
            np.testing.assert_array_equal(obs["neighbors"][~mask], node)  # padded with the node itself
            saw_padding |= not mask.all()
            np.testing.assert_array_equal(env.state(), obs["state"])
        positions = env.routes.positions(env.time)
        expected_state = np.concatenate(
            [
                positions.ravel(),
                env.routes.velocities(env.time).ravel(),
                env.graph.positions[env.agent_nodes].ravel(),
                [1.0 - env.steps / env.budget],
            ]
        )
        np.testing.assert_allclose(env.state(), expected_state, rtol=1e-6, atol=1e-7)
        if not env.agents:
            break
        observations, *_ = env.step(masked_actions(rng, observations))
    assert saw_padding
    assert env.state()[-1] == 0.0  # no budget left


def test_node_graph_layout():
    env = make_env(obs_dtype="float32", n_agents=1, k_neighbors=4)
    rng = np.random.default_rng(1)
    observations, _ = env.reset(seed=2)
    clipped = 0
    for _ in range(4):
        clipped += int((env.graph.distances[env.agent_nodes].min(0) > 1.0).sum())
        node_graph = observations["agent_0"]["node_graph"]
        for obs in observations.values():
            np.testing.assert_array_equal(obs["node_graph"], node_graph)  # shared by the team
        np.testing.assert_allclose(node_graph[:, :2], env.graph.positions, rtol=1e-6)
        np.testing.assert_allclose(node_graph[:, 2:-1], env.graph.laplacian_encoding, rtol=1e-6, atol=1e-6)
        expected = np.minimum(env.graph.distances[env.agent_nodes].min(0), 1.0)
        np.testing.assert_allclose(node_graph[:, -1], expected, rtol=1e-6)
        assert np.all(node_graph[env.agent_nodes, -1] == 0)
        observations, *_ = env.step(masked_actions(rng, observations))
    assert clipped > 0  # some nodes are farther than the clip from the agent


def _sklearn_belief(env, t: float, belief=None) -> tuple[np.ndarray, np.ndarray]:
    """(N, K) mean and std at the graph's nodes at time t, from scikit-learn fitted on each target's rows.

    ``belief``: the ``TargetBeliefs`` whose rows to fit (default: the team's).
    """
    belief = env._belief if belief is None else belief
    xy = np.column_stack([env.graph.positions, np.full(env.n_nodes, t)])
    means, stds = [], []
    for j in range(env.n_targets):
        kernel = Matern(length_scale=[env.space_length_scale] * 2 + [env.time_length_scale], nu=1.5)
        gp = GaussianProcessRegressor(kernel=kernel, alpha=1e-6, optimizer=None)
        rows = belief.rows[belief.member[j]]
        if len(rows) == 0:
            means.append(np.zeros(env.n_nodes))
            stds.append(np.ones(env.n_nodes))
            continue
        gp.fit(rows, belief.values[j][belief.member[j]])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mean, std = gp.predict(xy, return_std=True)
        means.append(mean)
        stds.append(std)
    return np.array(means), np.array(stds)


def test_newest_history_frame_is_the_gp_belief_and_presence():
    env = make_env(obs_dtype="float32", pool_stride=1, history=4, sensing_radius=0.25)
    n = env.n_targets
    rng = np.random.default_rng(3)
    observations, _ = env.reset(seed=5)
    for _ in range(6):
        frame = observations["agent_0"]["node_history"][:, -1]
        mean_now, std_now = _sklearn_belief(env, env.time)
        mean_later, std_later = _sklearn_belief(env, env.time + env.horizon)
        np.testing.assert_allclose(frame[:, :n], mean_now.T, atol=1e-5)
        np.testing.assert_allclose(frame[:, n : 2 * n], std_now.T, atol=1e-5)
        np.testing.assert_allclose(frame[:, 2 * n : 3 * n], mean_later.T, atol=1e-5)
        np.testing.assert_allclose(frame[:, 3 * n : 4 * n], std_later.T, atol=1e-5)
        presence = np.zeros(env.n_nodes)
        presence[env.agent_nodes] = 1.0
        np.testing.assert_array_equal(frame[:, -1], presence)
        observations, *_ = env.step(masked_actions(rng, observations))


def test_history_pools_frames_by_stride():
    frames_env = make_env(obs_dtype="float32", pool_stride=1, history=8)
    pooled_env = make_env(obs_dtype="float32", pool_stride=2, history=8)
    rng = np.random.default_rng(4)
    observations, _ = frames_env.reset(seed=6)
    pooled, _ = pooled_env.reset(seed=6)
    frames = [observations["agent_0"]["node_history"][:, -1]]
    for step in range(1, 7):
        actions = masked_actions(rng, observations)
        observations, *_ = frames_env.step(actions)
        pooled, *_ = pooled_env.step(actions)
        frames.append(observations["agent_0"]["node_history"][:, -1])
        history = pooled["agent_0"]["node_history"]
        # Groups of two frames counted from the start of the episode; the newest group may hold one frame.
        groups = [frames[i : i + 2] for i in range(0, step + 1, 2)]
        for slot, group in zip(range(-1, -len(groups) - 1, -1), reversed(groups), strict=False):
            np.testing.assert_allclose(history[:, slot], np.mean(group, axis=0), rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(history[:, : history.shape[1] - len(groups)], 0)


def test_history_mask_fills_up_from_the_newest_slot():
    env = make_env(history=8, pool_stride=2, budget=12)
    rng = np.random.default_rng(5)
    observations, _ = env.reset(seed=0)
    n_slots = 4
    for steps in range(env.budget + 1):
        frames = steps + 1
        filled = min(-(-frames // env.pool_stride), n_slots)
        expected = np.array([0] * (n_slots - filled) + [1] * filled, dtype=np.int8)
        for obs in observations.values():
            np.testing.assert_array_equal(obs["history_mask"], expected)
            assert np.all(obs["node_history"][:, expected == 0] == 0)
        if steps < env.budget:
            observations, *_ = env.step(masked_actions(rng, observations))


def test_returned_observations_are_not_mutated_by_later_steps():
    env = make_env()
    rng = np.random.default_rng(6)
    first, _ = env.reset(seed=1)
    kept = copy.deepcopy(first)
    observations = first
    for _ in range(3):
        observations, *_ = env.step(masked_actions(rng, observations))
    assert not trees_equal(observations, kept)
    assert_tree_equal(first, kept)


# ------------------------------------------------------------------------------------------- invalid input
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"n_nodes": 2}, "n_nodes"),
        ({"n_nodes": 10.5}, "n_nodes"),
        ({"n_nodes": True}, "n_nodes"),
        ({"n_nodes": 2**15}, "n_nodes"),  # node indices travel as int16
        ({"k_neighbors": 0}, "k_neighbors"),
        ({"n_nodes": 30, "k_neighbors": 30}, "k_neighbors"),
        ({"n_nodes": 30, "k_neighbors": 31}, "k_neighbors"),
        ({"n_agents": 0}, "n_agents"),
        ({"n_nodes": 30, "n_agents": 31}, "n_agents"),
        ({"n_targets": 0}, "n_targets"),
        ({"sensing_radius": -0.1}, "sensing_radius"),
        ({"sensing_radius": 0}, "sensing_radius"),
        ({"sensing_radius": float("nan")}, "sensing_radius"),
        ({"target_speed": -1}, "target_speed"),
        ({"budget": 0}, "budget"),
        ({"budget": 2.0}, "budget"),
        ({"history": 0}, "history"),
        ({"history": 8, "pool_stride": 3}, "pool_stride"),
        ({"pool_stride": 0}, "pool_stride"),
        ({"horizon": -1}, "horizon"),
        ({"reward_weights": (1.0, 2.0)}, "reward_weights"),
        ({"reward_weights": (1.0, 2.0, 3.0, 4.0)}, "reward_weights"),
        ({"reward_weights": (1.0, -0.1, 0.1)}, "reward_weights"),
        ({"detection_position": "x"}, "detection_position"),
        ({"space_length_scale": 0}, "space_length_scale"),
        ({"time_length_scale": -0.4}, "time_length_scale"),
        ({"obs_dtype": "int8"}, "obs_dtype"),
        ({"render_mode": "bogus"}, "render_mode"),
        ({"n_targets": 4, "render_target": 4}, "render_target"),
        ({"n_targets": 4, "render_target": -1}, "render_target"),
        ({"render_target": 1.0}, "render_target"),
    ],
)
def test_invalid_constructor_arguments_raise_naming_the_keyword(kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name} must be"):
        persistent_monitoring_v0.parallel_env(**kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_nodes": 3, "k_neighbors": 2, "n_agents": 3},
        {"target_speed": 0, "horizon": 0, "reward_weights": (0, 0, 0)},
        {"n_nodes": np.int64(30), "k_neighbors": 29, "render_target": 3},
        {"detection_position": "agent", "render_mode": "rgb_array"},
    ],
)
def test_boundary_constructor_arguments_are_accepted(kwargs):
    env = persistent_monitoring_v0.parallel_env(**{**SMALL_ENV, "n_nodes": 30, **kwargs})
    observations, _ = env.reset(seed=0)
    assert all(env.observation_space(agent).contains(obs) for agent, obs in observations.items())


def _snapshot(env) -> dict:
    return {
        "agent_nodes": env.agent_nodes.copy(),
        "time": env.time,
        "steps": env.steps,
        "agents": list(env.agents),
        "trajectories": copy.deepcopy(env.trajectories),
        "visits": env.visits.copy(),
        "rows": env._belief.rows.copy(),
        "shared_precision": env._belief.shared_precision.copy(),
        "state": env.state().copy(),
    }


def _masked_slot(env) -> tuple[str, int]:
    for m, agent in enumerate(env.agents):
        invalid = np.flatnonzero(~env.graph.neighbor_mask[env.agent_nodes[m]])
        if len(invalid):
            return agent, int(invalid[0])
    raise AssertionError("no agent has a masked action slot")


def _invalid_action_dicts(env, valid: dict[str, int]) -> list[dict]:
    agent, masked = _masked_slot(env)
    first = env.agents[0]
    cases = [
        {**valid, agent: masked},
        {**valid, first: env.n_actions},
        {**valid, first: -1},
        {**valid, first: 1.5},
        {**valid, first: 0.0},
        {**valid, first: "0"},
        {**valid, first: np.array([0, 1])},
        {**valid, first: None},
        {key: value for key, value in valid.items() if key != first},
        {**valid, "agent_99": 0},
    ]
    return cases


def test_invalid_actions_raise_and_leave_the_env_untouched():
    env, twin = make_env(n_nodes=30, k_neighbors=3), make_env(n_nodes=30, k_neighbors=3)
    rng = np.random.default_rng(7)
    observations, _ = env.reset(seed=8)
    twin.reset(seed=8)
    for _ in range(3):
        valid = masked_actions(rng, observations)
        before = _snapshot(env)
        cases = _invalid_action_dicts(env, valid)
        for actions in cases:
            with pytest.raises(ValueError):
                env.step(actions)
            assert_tree_equal(_snapshot(env), before)
        # A valid step afterwards gives exactly what an env that never saw the invalid actions gives.
        result = env.step(valid)
        assert_tree_equal(result, twin.step(valid))
        observations = result[0]


@pytest.mark.parametrize(
    "action",
    [
        np.int32(0),
        np.int64(0),
        np.uint8(0),
        np.array(0),
        np.array([0]),
    ],
)
def test_integer_like_actions_are_accepted(action):
    env = make_env()
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        env.step(dict.fromkeys(env.agents, action))  # slot 0 is the nearest neighbour: always valid
    assert env.steps == 1


# ------------------------------------------------------------------------------------------------ episode end
def test_mission_end_termination_terminates_at_the_budget_instead():
    env = make_env(budget=4, mission_end="termination")
    rng = np.random.default_rng(3)
    observations, _ = env.reset(seed=2)
    for step in range(1, env.budget + 1):
        observations, _, terminations, truncations, infos = env.step(masked_actions(rng, observations))
        assert all(terminations.values()) == (step == env.budget) and not any(truncations.values())
        assert any(terminations.values()) == (step == env.budget)
    assert env.agents == [] and "episode_metrics" in infos["agent_0"]
    parallel_api_test(make_env(budget=6, mission_end="termination"), num_cycles=20)


def test_mission_end_rejects_unknown_values():
    with pytest.raises(ValueError, match="mission_end must be one of \\('truncation', 'termination'\\)"):
        make_env(mission_end="terminate")


def test_without_communication_each_agent_observes_the_gp_of_its_own_measurements():
    # one sample per agent and step, so that every row is stamped with a step's time (the log's keys)
    env = make_env(communication="none", obs_dtype="float32", pool_stride=1, history=4, sensing_radius=0.25,
                   sampling="step_end")  # fmt: skip
    n = env.n_targets
    rng = np.random.default_rng(3)
    observations, _ = env.reset(seed=5)
    log = {env.time: (env.graph.positions[env.agent_nodes].copy(), env.routes.positions(env.time))}
    for _ in range(6):
        for m, agent in enumerate(env.agents):
            frame = observations[agent]["node_history"][:, -1]
            belief = env._agent_beliefs[m]
            mean_now, std_now = _sklearn_belief(env, env.time, belief)
            mean_later, std_later = _sklearn_belief(env, env.time + env.horizon, belief)
            np.testing.assert_allclose(frame[:, :n], mean_now.T, atol=1e-5)
            np.testing.assert_allclose(frame[:, n : 2 * n], std_now.T, atol=1e-5)
            np.testing.assert_allclose(frame[:, 2 * n : 3 * n], mean_later.T, atol=1e-5)
            np.testing.assert_allclose(frame[:, 3 * n : 4 * n], std_later.T, atol=1e-5)
            presence = np.zeros(env.n_nodes)
            presence[env.agent_nodes[m]] = 1.0
            np.testing.assert_array_equal(frame[:, -1], presence)
            distance = np.minimum(env.graph.distances[env.agent_nodes[m]], 1.0)
            np.testing.assert_allclose(observations[agent]["node_graph"][:, -1], distance, atol=1e-6)
            # Its rows are its own: misses at its node (one per step), hits at targets within its sensing radius.
            for i, (x, y, t) in enumerate(belief.rows):
                agents, targets = log[t]
                if belief.values[:, i].any():
                    target = targets[np.flatnonzero(belief.values[:, i])[0]]
                    np.testing.assert_array_equal(target, [x, y])
                    assert np.linalg.norm(agents[m] - target) <= env.sensing_radius
                else:
                    np.testing.assert_array_equal(agents[m], [x, y])
            misses = belief.rows[~belief.values.any(0)]
            assert len(np.unique(misses[:, 2])) == len(misses)
        observations, *_ = env.step(masked_actions(rng, observations))
        log[env.time] = (env.graph.positions[env.agent_nodes].copy(), env.routes.positions(env.time))
    # The team belief holds more than any one agent's.
    assert env._belief.n_rows > max(belief.n_rows for belief in env._agent_beliefs)


@pytest.mark.parametrize("communication", ["none", "positions"])
def test_communication_changes_the_observations_but_not_the_mission(communication):
    shared = run_episode(make_env(), seed=4, action_seed=1)
    local = run_episode(make_env(communication=communication), seed=4, action_seed=1)
    assert len(shared) == len(local)
    for (_, *shared_step), (_, *local_step) in zip(shared[1:], local[1:], strict=True):
        # Same moves, so the same rewards, terminations, truncations and infos (the team belief is unchanged).
        assert_tree_equal(shared_step[1:], local_step[1:])
        for agent, obs in local_step[0].items():
            np.testing.assert_array_equal(obs["state"], shared_step[0][agent]["state"])
    last_shared, last_local = shared[-1][1], local[-1][1]
    assert not np.array_equal(last_shared["agent_0"]["node_history"], last_local["agent_0"]["node_history"])
    assert not np.array_equal(last_local["agent_0"]["node_history"], last_local["agent_1"]["node_history"])


@pytest.mark.parametrize("communication", ["none", "positions"])
def test_one_agent_without_communication_observes_the_team_belief(communication):
    shared = run_episode(make_env(n_agents=1), seed=4)
    local = run_episode(make_env(n_agents=1, communication=communication), seed=4)
    assert_tree_equal(shared, local)


def test_positions_only_combines_its_own_belief_with_the_teams_positions():
    # The same moves under the three modes: with "positions" an agent's GP features are those it has without
    # communication, and its presence column and distance to the nearest agent are those of the shared mode.
    runs = {
        mode: run_episode(make_env(communication=mode), seed=4, action_seed=1)
        for mode in persistent_monitoring_v0.COMMUNICATIONS
    }
    n_gp = 4 * make_env().n_targets
    for step in range(len(runs["shared"])):
        # The reset's entry starts with the observations, a step's with the actions.
        shared, none, positions = (runs[mode][step][min(step, 1)] for mode in ("shared", "none", "positions"))
        for agent, obs in positions.items():
            np.testing.assert_array_equal(obs["node_history"][..., :n_gp], none[agent]["node_history"][..., :n_gp])
            np.testing.assert_array_equal(obs["node_history"][..., -1], shared[agent]["node_history"][..., -1])
            np.testing.assert_array_equal(obs["node_graph"], shared[agent]["node_graph"])
            np.testing.assert_array_equal(obs["history_mask"], shared[agent]["history_mask"])
    last = runs["positions"][-1][1]
    assert not np.array_equal(last["agent_0"]["node_history"], last["agent_1"]["node_history"])


@pytest.mark.parametrize("communication", ["none", "positions"])
def test_communication_passes_the_parallel_api_test(communication):
    parallel_api_test(make_env(budget=6, communication=communication), num_cycles=20)


def test_communication_rejects_unknown_values():
    with pytest.raises(ValueError, match="communication must be one of \\('shared', 'positions', 'none'\\)"):
        make_env(communication="local")


def test_episode_truncates_after_budget():
    env = make_env(budget=6)
    rng = np.random.default_rng(8)
    observations, infos = env.reset(seed=1)
    assert infos == {agent: {} for agent in env.possible_agents}
    for step in range(1, env.budget + 1):
        assert env.agents == env.possible_agents
        observations, rewards, terminations, truncations, infos = env.step(masked_actions(rng, observations))
        for mapping in (observations, rewards, terminations, truncations, infos):
            assert set(mapping) == set(env.possible_agents)
        assert not any(terminations.values())
        assert all(truncations.values()) == (step == env.budget)
        assert not any(truncations.values()) or step == env.budget
        assert all(("episode_metrics" in info) == (step == env.budget) for info in infos.values())
        assert all("metrics" not in info for info in infos.values())
    assert env.agents == []
    metrics = infos["agent_0"]["episode_metrics"]
    assert set(metrics) == EPISODE_METRIC_KEYS
    assert metrics["metric_steps"] == 1
    assert metrics["min_visits"] == env.visits.min() and metrics["avg_visits"] == env.visits.mean()
    current = env.current_metrics()
    for key in ("avg_unc", "jsd", "rmse"):
        assert metrics[key] == pytest.approx(current[key], abs=1e-12)
    assert 0 <= metrics["avg_unc"] <= 1 and 0 <= metrics["jsd"] <= np.log(2) + 1e-12 and metrics["rmse"] >= 0
    with pytest.raises(RuntimeError):
        env.step({})
    with pytest.raises(RuntimeError):
        env.step(masked_actions(rng, observations))
    env.reset(seed=2)
    assert env.agents == env.possible_agents and env.steps == 0 and env.time == 0.0


def test_tracked_metrics_every_step_and_episode_average():
    env = make_env(budget=5, track_metrics=True)
    transcript = run_episode(env, seed=3)
    per_step = [transcript[0][1]["agent_0"]["metrics"]]
    for _, _, _, _, _, infos in transcript[1:]:
        for info in infos.values():
            assert set(info["metrics"]) == {"avg_unc", "jsd", "rmse", "min_visits", "avg_visits"}
        per_step.append(infos["agent_0"]["metrics"])
    episode = transcript[-1][5]["agent_0"]["episode_metrics"]
    assert set(episode) == EPISODE_METRIC_KEYS
    assert episode["metric_steps"] == env.budget + 1 == len(per_step)
    for key in ("avg_unc", "jsd", "rmse"):
        assert episode[key] == pytest.approx(np.mean([m[key] for m in per_step]), rel=1e-12)
    assert episode["min_visits"] == per_step[-1]["min_visits"] == env.visits.min()
    # Visit counts never decrease.
    assert np.all(np.diff([m["avg_visits"] for m in per_step]) >= 0)


# ----------------------------------------------------------------------------------------------------- rewards
def test_reward_combines_the_three_terms_with_custom_weights():
    weights = (0.7, 1.3, 2.1)
    env = make_env(reward_weights=weights, sensing_radius=0.2, budget=10)
    rng = np.random.default_rng(9)
    observations, _ = env.reset(seed=4)
    gains = []
    while env.agents:
        actions = masked_actions(rng, observations)
        moves = np.array([actions[agent] for agent in env.agents])
        old_nodes = env.agent_nodes.copy()
        expected_path = env.graph.edge_lengths[old_nodes, moves].sum()
        observations, rewards, _, _, infos = env.step(actions)
        euclidean = np.linalg.norm(env.graph.positions[env.agent_nodes] - env.graph.positions[old_nodes], axis=1)
        info = infos["agent_0"]
        assert {"info_gain", "coverage_penalty", "path_penalty"} <= set(info)
        assert all(other == info for other in infos.values())
        assert len(set(rewards.values())) == 1  # one team reward
        ig, cp, pp = info["info_gain"], info["coverage_penalty"], info["path_penalty"]
        assert rewards["agent_0"] == pytest.approx(weights[0] * ig - weights[1] * cp - weights[2] * pp, abs=1e-12)
        assert pp == pytest.approx(expected_path, abs=1e-12)
        assert pp == pytest.approx(euclidean.sum(), abs=1e-12)
        assert ig >= -1e-9
        assert 0.0 <= cp <= 1.0
        gains.append(ig)
    assert max(gains) > 0  # the observations do reduce the uncertainty


def test_default_reward_weights_are_the_papers():
    env = make_env(budget=3)
    assert env.reward_weights == (1.5, 0.4, 0.1)
    rng = np.random.default_rng(10)
    observations, _ = env.reset(seed=0)
    _, rewards, _, _, infos = env.step(masked_actions(rng, observations))
    info = infos["agent_1"]
    expected = 1.5 * info["info_gain"] - 0.4 * info["coverage_penalty"] - 0.1 * info["path_penalty"]
    assert rewards["agent_1"] == pytest.approx(expected, abs=1e-12)


def test_info_gain_and_coverage_penalty_follow_their_definitions():
    """IG: variance reduction by this step's observations (after forgetting), summed over targets, mean over nodes.
    CP: one minus the mean variance over targets at each agent's new node before the observations, mean over agents.
    """
    env = make_env(sensing_radius=0.2)
    rng = np.random.default_rng(11)
    observations, _ = env.reset(seed=5)
    for _ in range(6):
        before = copy.deepcopy(env._belief)
        observations, _, _, _, infos = env.step(masked_actions(rng, observations))
        before.forget_before(env.time - before.window)
        _, var_before = before.predict(env.graph.positions, env.time)
        _, var_after = env._belief.predict(env.graph.positions, env.time)
        info = infos["agent_0"]
        assert info["info_gain"] == pytest.approx((var_before - var_after).sum(0).mean(), abs=1e-9)
        per_agent = 1.0 - var_before[:, env.agent_nodes].mean(0)
        assert info["coverage_penalty"] == pytest.approx(per_agent.mean(), abs=1e-9)


def test_info_gain_at_targets_is_the_variance_reduction_at_the_true_positions():
    """With info_gain_at="targets", IG sums each target's variance reduction at its own true position (never
    negative); the other reward terms are those of the node-averaged variant."""
    env = make_env(sensing_radius=0.2, info_gain_at="targets")
    nodes_env = make_env(sensing_radius=0.2)
    rng = np.random.default_rng(11)
    observations, _ = env.reset(seed=5)
    nodes_env.reset(seed=5)
    gains = []
    for _ in range(8):
        before = copy.deepcopy(env._belief)
        actions = masked_actions(rng, observations)
        observations, _, _, _, infos = env.step(actions)
        _, _, _, _, nodes_infos = nodes_env.step(actions)
        before.forget_before(env.time - before.window)
        targets = env.routes.positions(env.time)
        expected = sum(
            before.predict(targets[j : j + 1], env.time)[1][j, 0]
            - env._belief.predict(targets[j : j + 1], env.time)[1][j, 0]
            for j in range(env.n_targets)
        )
        info = infos["agent_0"]
        assert info["info_gain"] == pytest.approx(expected, abs=1e-9)
        assert info["info_gain"] >= -1e-12  # observations never add variance
        assert info["coverage_penalty"] == nodes_infos["agent_0"]["coverage_penalty"]
        assert info["path_penalty"] == nodes_infos["agent_0"]["path_penalty"]
        gains.append(info["info_gain"])
    assert max(gains) > 0.1  # the wide sensing radius makes some step observe near a target


def test_info_gain_at_rejects_unknown_sites():
    with pytest.raises(ValueError, match="info_gain_at"):
        make_env(info_gain_at="grid")


# ----------------------------------------------------------------------------------------------------- physics
def test_moves_follow_edges_and_time_advances_by_the_longest_move():
    env = make_env(n_nodes=30, k_neighbors=4, budget=15)
    rng = np.random.default_rng(12)
    observations, _ = env.reset(seed=6)
    assert env.time == 0.0 and len(set(env.agent_nodes.tolist())) == env.n_agents  # distinct start nodes
    while env.agents:
        actions = masked_actions(rng, observations)
        old_nodes, old_time, old_steps = env.agent_nodes.copy(), env.time, env.steps
        observations, *_ = env.step(actions)
        lengths = []
        for m, agent in enumerate(env.possible_agents):
            old, new = old_nodes[m], env.agent_nodes[m]
            real = env.graph.neighbors[old][env.graph.neighbor_mask[old]]
            assert new in real and new != old
            assert old in env.graph.neighbors[new][env.graph.neighbor_mask[new]]  # edges are symmetric
            assert new == env.graph.neighbors[old, actions[agent]]
            assert env.trajectories[m][-2:] == [old, new]
            lengths.append(np.linalg.norm(env.graph.positions[new] - env.graph.positions[old]))
        assert env.time - old_time == pytest.approx(max(lengths), abs=1e-12)
        assert env.steps == old_steps + 1
    assert all(len(path) == env.budget + 1 for path in env.trajectories)


@pytest.mark.parametrize("speed", [0.6, 0.25])
def test_targets_stay_in_the_square_and_move_at_target_speed(speed):
    env = make_env(target_speed=speed, n_targets=8, budget=30)
    env.reset(seed=7)
    horizon = env.budget * env.graph.max_edge_length
    dt = 0.01
    times = np.linspace(0.0, horizon - dt, 300)
    positions = np.array([env.routes.positions(t) for t in times])
    later = np.array([env.routes.positions(t + dt) for t in times])
    assert np.all((positions >= 0.0) & (positions <= 1.0))
    ratio = np.linalg.norm(later - positions, axis=-1) / dt / speed
    assert np.all(ratio <= 1.0 + 1e-6)  # never faster than the speed (chords are no longer than arcs)
    assert np.median(ratio) == pytest.approx(1.0, abs=0.01)
    assert np.mean(np.abs(ratio - 1.0) < 0.03) > 0.95  # slower only across the sharpest turns
    velocity = np.linalg.norm([env.routes.velocities(t) for t in times], axis=-1) / speed
    assert np.median(velocity) == pytest.approx(1.0, abs=0.01)
    # Targets differ from each other and move.
    assert not np.allclose(positions[0], positions[-1])
    assert len(np.unique(positions[0].round(6), axis=0)) == env.n_targets


def test_targets_do_not_move_at_zero_speed():
    env = make_env(target_speed=0)
    transcript = run_episode(env, seed=8)
    n = env.n_targets
    start = transcript[0][0]["agent_0"]["state"][: 2 * n]
    end = transcript[-1][1]["agent_0"]["state"][: 2 * n]
    np.testing.assert_array_equal(start, end)
    np.testing.assert_array_equal(env.routes.velocities(env.time), 0.0)


def test_visits_count_detections_within_sensing_radius():
    env = make_env(sensing_radius=0.2, budget=25, sampling="step_end")  # one sample per agent, at its node
    rng = np.random.default_rng(13)
    observations, _ = env.reset(seed=9)

    def detected() -> np.ndarray:
        agents = env.graph.positions[env.agent_nodes]
        targets = env.routes.positions(env.time)
        return (np.linalg.norm(agents[:, None] - targets[None], axis=-1) <= env.sensing_radius).any(0)

    np.testing.assert_array_equal(env.visits, detected().astype(int))
    n_hits = n_misses = 0
    while env.agents:
        before = env.visits.copy()
        observations, *_ = env.step(masked_actions(rng, observations))
        expected = detected()
        np.testing.assert_array_equal(env.visits - before, expected.astype(int))
        n_hits += expected.sum()
        n_misses += (~expected).sum()
    assert n_hits > 0 and n_misses > 0


def _step_log(env, steps: int, rng) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """Play ``steps`` steps; map each observation time to (agent node positions, target positions)."""
    observations, _ = env.reset(seed=10)
    log = {env.time: (env.graph.positions[env.agent_nodes].copy(), env.routes.positions(env.time))}
    for _ in range(steps):
        observations, *_ = env.step(masked_actions(rng, observations))
        log[env.time] = (env.graph.positions[env.agent_nodes].copy(), env.routes.positions(env.time))
    return log


def test_detection_position_agent_records_rows_at_agent_nodes():
    env = make_env(detection_position="agent", sensing_radius=0.3, sampling="step_end")
    log = _step_log(env, 8, np.random.default_rng(14))
    belief = env._belief
    assert belief.n_rows > 0 and belief.member.all()
    for i, (x, y, t) in enumerate(belief.rows):
        agents, targets = log[t]
        assert np.any(np.all(agents == [x, y], axis=1)), "row not at an agent's node"
        hit = np.linalg.norm(targets - [x, y], axis=1) <= env.sensing_radius
        np.testing.assert_array_equal(belief.values[:, i], hit.astype(float))
    assert belief.values.any() and not belief.values.all()


def test_detection_position_target_records_hits_at_targets():
    env = make_env(detection_position="target", sensing_radius=0.3, sampling="step_end")
    log = _step_log(env, 8, np.random.default_rng(14))
    belief = env._belief
    n_hit_rows = 0
    for i, (x, y, t) in enumerate(belief.rows):
        agents, targets = log[t]
        at_agent = np.all(agents == [x, y], axis=1).any()
        at_target = np.flatnonzero(np.all(targets == [x, y], axis=1))
        assert at_agent != (len(at_target) == 1), "a row is either a miss at a node or a hit at a target"
        if at_agent:
            # A miss row: it belongs to the targets that this node did not detect, with value 0.
            missed = np.linalg.norm(targets - [x, y], axis=1) > env.sensing_radius
            np.testing.assert_array_equal(belief.member[:, i], missed)
            np.testing.assert_array_equal(belief.values[:, i], 0.0)
        else:
            j = at_target[0]
            n_hit_rows += 1
            assert belief.member[:, i].sum() == 1 and belief.member[j, i]
            assert belief.values[j, i] == 1.0
            assert (np.linalg.norm(agents - targets[j], axis=1) <= env.sensing_radius).any()
    assert n_hit_rows > 0


def test_agents_sharing_a_node_make_one_observation():
    for seed in range(50):
        env = make_env(n_nodes=30, k_neighbors=4, n_agents=2, detection_position="agent", pool_stride=1,
                       sampling="step_end")  # fmt: skip
        observations, _ = env.reset(seed=seed)
        slots = [
            {int(v): i for i, v in enumerate(env.graph.neighbors[node]) if env.graph.neighbor_mask[node, i]}
            for node in env.agent_nodes
        ]
        common = sorted(set(slots[0]) & set(slots[1]))
        if common:
            break
    else:
        raise AssertionError("no seed puts a common neighbour next to both agents")
    meeting = common[0]
    observations, rewards, _, _, infos = env.step({"agent_0": slots[0][meeting], "agent_1": slots[1][meeting]})
    np.testing.assert_array_equal(env.agent_nodes, [meeting, meeting])
    belief = env._belief
    assert (belief.rows[:, 2] == env.time).sum() == 1  # duplicate GP inputs would make the kernel singular
    assert np.isfinite(belief.shared_precision).all() and np.isfinite(rewards["agent_0"])
    for obs in observations.values():
        presence = obs["node_history"][:, -1, -1]
        assert presence[meeting] == 1.0 and presence.sum() == 1.0
    assert 0.0 <= infos["agent_0"]["coverage_penalty"] <= 1.0


def test_graph_parameters_without_any_valid_graph_fail_at_construction():
    # A 1-NN graph of 20 nodes is (almost) never connected with degree <= 2, and 2-NN graphs of 200 nodes neither.
    for n_nodes, k_neighbors in ((20, 1), (200, 2)):
        with pytest.raises(ValueError, match="k_neighbors"):
            persistent_monitoring_v0.parallel_env(n_nodes=n_nodes, k_neighbors=k_neighbors)


# Regression: before 223a122 such a step forgot every row and the zero-row prediction raised ValueError.
def test_step_longer_than_the_window_does_not_crash():
    # window 2e-3, far shorter than any edge; one sample per agent at the step's end
    env = make_env(n_nodes=30, time_length_scale=1e-3, sampling="step_end")
    rng = np.random.default_rng(15)
    observations, _ = env.reset(seed=0)
    observations, rewards, *_ = env.step(masked_actions(rng, observations))
    assert np.isfinite(rewards["agent_0"])
    assert np.all(env._belief.rows[:, 2] == env.time)  # only this step's rows remain


# --------------------------------------------------------------------------------------------- long mission
def _check_mission_step(env, observations, rewards, infos, stamps: list[float]) -> int:
    """Finite outputs and a belief bounded by its window after one step; returns the number of GP rows."""
    for obs in observations.values():
        assert np.isfinite(obs["node_history"]).all() and np.isfinite(obs["node_graph"]).all()
        assert np.isfinite(obs["state"]).all()
    assert all(np.isfinite(r) for r in rewards.values())
    assert all(np.isfinite(v) for v in infos["agent_0"].values() if isinstance(v, float))
    belief = env._belief
    n = belief.n_rows
    assert np.all(belief.rows[:, 2] >= env.time - belief.window)
    # Each observation time adds miss rows at the (distinct) agent nodes plus at most one hit row per target.
    in_window = sum(1 for s in stamps if s >= env.time - belief.window)
    assert n <= (env.n_agents + env.n_targets) * in_window
    assert belief.shared_precision.shape == (belief.shared.sum(),) * 2
    assert belief.values.shape == belief.member.shape == (env.n_targets, n)
    assert belief._row_query_scaled_sq_dist.shape == (n, env.n_nodes)
    return n


def test_500_step_mission_is_finite_and_bounded():
    # one sample per agent and step (the row bound below counts steps); the defaults' rows: test_env_limits.py
    env = persistent_monitoring_v0.parallel_env(n_nodes=100, budget=500, **persistent_monitoring_v0.SHORT_MEMORY_REGIME)
    rng = np.random.default_rng(16)
    observations, _ = env.reset(seed=11)
    stamps = [env.time]
    max_rows = 0
    try:
        while env.agents:
            if env.steps == 100:  # measure after the window has filled up
                tracemalloc.start()
                traced = tracemalloc.get_traced_memory()[0]
            observations, rewards, _, _, infos = env.step(masked_actions(rng, observations))
            stamps.append(env.time)
            max_rows = max(max_rows, _check_mission_step(env, observations, rewards, infos, stamps))
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert env.steps == 500
    assert max_rows < 500  # the window keeps far fewer rows than the episode produced
    assert current - traced < 2 * 2**20  # no growth beyond the trajectories (a few ints per step)
    assert peak - traced < 32 * 2**20
    metrics = infos["agent_0"]["episode_metrics"]
    assert all(np.isfinite(v) for v in metrics.values())


# --------------------------------------------------------------------------------------------------- rendering
def test_rgb_array_rendering(tmp_path):
    import matplotlib.pyplot as plt

    env = make_env(render_mode="rgb_array", render_target=1)
    rng = np.random.default_rng(17)
    observations, _ = env.reset(seed=12)
    for _ in range(3):
        observations, *_ = env.step(masked_actions(rng, observations))
    image = env.render()
    assert isinstance(image, np.ndarray) and image.dtype == np.uint8
    assert image.ndim == 3 and image.shape[2] == 3 and image.shape[0] > 100 and image.shape[1] > 100
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 50  # not a uniform picture
    path = tmp_path / "frame.png"
    plt.imsave(path, image)
    assert path.exists() and path.stat().st_size > 1000
    back = plt.imread(path)
    np.testing.assert_allclose(back[..., :3] * 255, image, atol=1)
    mean_env = make_env(render_mode="rgb_array")
    mean_env.reset(seed=12)
    assert mean_env.render().shape == image.shape
    env.close()


def test_render_without_mode_returns_none():
    env = make_env()
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert env.render() is None


def test_agents_ending_on_one_node_pay_the_full_coverage_penalty():
    env = make_env(n_nodes=30, k_neighbors=6, n_agents=2)
    observations, _ = env.reset(seed=3)
    # Find a step where both agents can move to one common neighbour.
    for _ in range(50):
        first, second = (set(env.graph.neighbors[v][env.graph.neighbor_mask[v]]) for v in env.agent_nodes)
        common = first & second
        if common:
            break
        observations, *_ = env.step(masked_actions(np.random.default_rng(0), observations))
    assert common, "no step with a common neighbour"
    target = min(common)
    actions = {agent: int(np.flatnonzero(env.graph.neighbors[v] == target)[0])
               for agent, v in zip(env.agents, env.agent_nodes, strict=True)}  # fmt: skip
    # The variance at the common node before the step's observations, computed as the env does.
    belief = copy.deepcopy(env._belief)  # (a deepcopy of the env itself rebuilds it: EzPickle)
    t_new = env.time + max(env.graph.edge_lengths[v, a] for v, a in zip(env.agent_nodes, actions.values(), strict=True))
    belief.forget_before(t_new - belief.window)
    _, var_before = belief.predict_at_query_points([t_new])
    first_redundancy = 1.0 - var_before[:, target].mean()
    _, _, _, _, infos = env.step(actions)
    # The first agent pays its redundancy, the second (same node, nothing new) pays 1.
    assert infos["agent_0"]["coverage_penalty"] == pytest.approx((first_redundancy + 1.0) / 2)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"sampling": "often"}, "sampling must be one of"),
        ({"sample_spacing": 0.0}, "sample_spacing must be a number in \\[1e-06, 1e\\+06\\], got 0.0"),
        ({"window_length_scales": -1.0}, "window_length_scales must be a number in \\[1e-06, 1e\\+06\\], got -1.0"),
    ],
)
def test_sensing_and_window_keywords_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_env(**kwargs)


@pytest.mark.parametrize("sampling", ["travel", "clock"])
def test_samples_lie_on_the_travelled_edges_at_their_times(sampling):
    env = make_env(sampling=sampling, sample_spacing=0.03, detection_position="agent", time_length_scale=3.0)
    rng = np.random.default_rng(4)
    observations, _ = env.reset(seed=2)
    assert np.all(env._belief.rows[:, 2] == 0.0)  # at reset: every agent at its start node, t = 0
    travelled = np.zeros(env.n_agents)
    n_rows = env._belief.n_rows
    for _ in range(8):
        origins, start_time = env.agent_nodes.copy(), env.time
        observations, *_ = env.step(masked_actions(rng, observations))
        p0, p1 = env.graph.positions[origins], env.graph.positions[env.agent_nodes]
        lengths = np.linalg.norm(p1 - p0, axis=1)
        new_rows = env._belief.rows[n_rows:]
        n_rows = env._belief.n_rows
        assert np.all(np.diff(new_rows[:, 2]) >= 0) and np.all(new_rows[:, 2] > start_time)
        assert np.all(new_rows[:, 2] <= env.time + 1e-12)
        for x, y, t in new_rows:
            along = np.minimum(t - start_time, lengths)
            on_edge = p0 + (along / lengths)[:, None] * (p1 - p0)
            assert np.linalg.norm(on_edge - [x, y], axis=1).min() < 1e-9  # some agent is there at time t
        if sampling == "clock":
            np.testing.assert_allclose(new_rows[:, 2] / 0.03, np.round(new_rows[:, 2] / 0.03), atol=1e-9)
        travelled += lengths
    if sampling == "travel":  # one sample per spacing of travel, plus the start (agents on distinct places)
        assert env._belief.n_rows <= int(np.floor(travelled / 0.03).sum()) + env.n_agents


def test_clock_sampling_counts_a_visit_per_instant_and_matches_sklearn():
    env = make_env(sampling="clock", sample_spacing=0.05, time_length_scale=3.0, window_length_scales=1.993,
                   sensing_radius=0.3, obs_dtype="float32", pool_stride=1)  # fmt: skip
    rng = np.random.default_rng(5)
    observations, _ = env.reset(seed=3)
    for _ in range(6):
        observations, *_ = env.step(masked_actions(rng, observations))
    belief = env._belief
    detection_times = [np.unique(belief.rows[belief.values[j] == 1.0][:, 2]) for j in range(env.n_targets)]
    np.testing.assert_array_equal(env.visits, [len(times) for times in detection_times])
    assert env.visits.sum() > env.n_targets  # several instants per step see targets
    n = env.n_targets
    mean_now, std_now = _sklearn_belief(env, env.time)
    frame = observations["agent_0"]["node_history"][:, -1]
    np.testing.assert_allclose(frame[:, :n], mean_now.T, atol=1e-5)
    np.testing.assert_allclose(frame[:, n : 2 * n], std_now.T, atol=1e-5)


def test_defaults_are_the_calibrated_regime_and_the_short_memory_regime_stays_valid():
    default = persistent_monitoring_v0.parallel_env()
    assert (default.sampling, default.sample_spacing) == ("clock", 0.1)
    assert (default.time_length_scale, default.window_length_scales) == (3.0, 1.993)
    env = persistent_monitoring_v0.parallel_env(**persistent_monitoring_v0.SHORT_MEMORY_REGIME)
    assert (env.sampling, env.time_length_scale, env.window_length_scales) == ("step_end", 0.4, 2.0)
    observations, _ = env.reset(seed=0)
    assert all(env.observation_space(agent).contains(obs) for agent, obs in observations.items())
