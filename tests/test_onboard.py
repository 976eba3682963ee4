"""On-board agents beside the simulator: fed only their own position, their own sensing and their teammates'
messages, their beliefs and observations equal the env's and their moves equal ``model.act``'s; with lost messages
they go on, and their own beliefs are never more certain than the team's."""

from pathlib import Path

import numpy as np
import pytest
import torch

from compass_sb3 import CompassPPO, make_vec_env
from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.envs.observation import SensorReading
from compass_sb3.messages import MeasurementMessage, decode, message_size
from compass_sb3.model_files import load_model
from compass_sb3.onboard import (
    BELIEF_METRICS,
    ModelPolicy,
    OnboardAgent,
    evaluate_message_loss,
    message_dropped,
    observation_settings,
    play_onboard_episode,
)

SHIPPED = Path(__file__).parents[1] / "models" / "compass_k200_m3.zip"
TINY = dict(n_nodes=30, k_neighbors=6, n_agents=3, n_targets=2, budget=12)
TINY_NET = dict(d_model=16, n_heads=2)
# STAMP*: one network per agent, no centralized critic (as the shipped STAMP* model)
PER_AGENT = dict(share_parameters=False, centralized_critic=False)
REGIMES = {"default": {}, "short_memory": persistent_monitoring_v0.SHORT_MEMORY_REGIME}
SHIPPED_STEPS = 4
BELIEF_TOLERANCE = 1e-9


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    torch.set_num_threads(1)


def fresh_model(env_kwargs, **policy_kwargs) -> CompassPPO:
    env = make_vec_env(1, env_kwargs, seed=0)
    return CompassPPO("CompassPolicy", env, n_steps=4, batch_size=12, seed=0,
                      policy_kwargs={**TINY_NET, **policy_kwargs})  # fmt: skip


@pytest.fixture(scope="module")
def tiny_model():
    return fresh_model(TINY)


@pytest.fixture(scope="module")
def stamp_model():
    return fresh_model({**TINY, "communication": "none"}, **PER_AGENT)


@pytest.fixture(scope="module")
def shipped_model():
    return load_model(SHIPPED, device="cpu")


def side_by_side(model, seed: int, **env_kwargs) -> dict[str, float]:
    """An episode of the env played by on-board agents, fed only the env's hook (``sensor_readings``), each agent's
    ``agent_node``, the clock and each other's encoded messages; at every step their beliefs, observations and
    moves are checked against the env's and ``model.act``'s. Returns the largest belief difference and the steps."""
    env = persistent_monitoring_v0.parallel_env(**env_kwargs)
    observations, _ = env.reset(seed=seed)
    settings = env.observation_settings()
    agents = [OnboardAgent(env.graph, m, model, settings) for m in range(env.n_agents)]
    names = env.possible_agents
    worst, steps = 0.0, 0
    while True:
        readings = env.sensor_readings()
        outbox = [agent.measure(env.steps, env.time, int(observations[name]["agent_node"][0]), readings[name]).encode()
                  for agent, name in zip(agents, names, strict=True)]  # fmt: skip
        inboxes = [[data for j, data in enumerate(outbox) if j != m] for m in range(env.n_agents)]
        if env.agents:
            waypoints = {name: agent.decide(inbox) for agent, name, inbox in zip(agents, names, inboxes, strict=True)}
            expected = model.act(observations, deterministic=True)
            assert {name: w.action for name, w in waypoints.items()} == expected, f"step {env.steps}"
            for name, waypoint in waypoints.items():
                node = env.graph.neighbors[observations[name]["agent_node"][0], waypoint.action]
                assert waypoint.node == node and waypoint.xy == tuple(env.graph.positions[node])
        else:
            for agent, inbox in zip(agents, inboxes, strict=True):
                agent.observe(inbox)
        for m, (agent, name) in enumerate(zip(agents, names, strict=True)):
            reference = env._belief if settings.communication == "shared" else env._agent_beliefs[m]
            times = [env.time, env.time + env.horizon]
            for ours, theirs in zip(agent.belief.predict_at_query_points(times),
                                    reference.predict_at_query_points(times), strict=True):  # fmt: skip
                worst = max(worst, float(np.abs(ours - theirs).max()))
            for key, value in observations[name].items():
                if key != "state":  # a robot has no centralized state
                    assert agent.observation[key].dtype == value.dtype
                    np.testing.assert_array_equal(agent.observation[key], value, err_msg=f"{key}, step {env.steps}")
        if not env.agents:
            break
        observations, *_ = env.step({name: w.action for name, w in waypoints.items()})
        steps += 1
    assert worst <= BELIEF_TOLERANCE
    return {"worst": worst, "steps": steps}


@pytest.mark.parametrize("regime", REGIMES)
def test_fresh_model_agents_equal_the_env_for_whole_episodes(tiny_model, regime):
    for seed in (0, 1):
        result = side_by_side(tiny_model, seed, **TINY, **REGIMES[regime])
        assert result["steps"] == TINY["budget"]


@pytest.mark.parametrize(
    "extra",
    [
        dict(communication="positions"),
        dict(sampling="travel", sample_spacing=0.03, detection_position="agent", sensing_radius=0.3),
        dict(n_agents=4, sensing_radius=0.3, obs_dtype="float32", sampling="clock", sample_spacing=0.02),
    ],
    ids=["positions", "travel-agent", "clock-float32"],
)
def test_other_settings_equal_the_env(extra):
    kwargs = {**TINY, **extra}
    side_by_side(fresh_model(kwargs), 2, **kwargs)


def test_stamp_star_agents_use_only_their_own_measurements(stamp_model):
    side_by_side(stamp_model, 0, **TINY, communication="none")
    # and no message changes what such an agent believes or does
    env = persistent_monitoring_v0.parallel_env(**TINY, communication="none")
    observations, _ = env.reset(seed=4)
    readings = env.sensor_readings()
    settings = env.observation_settings()
    alone, told = (OnboardAgent(env.graph, 0, stamp_model, settings) for _ in range(2))
    for agent in (alone, told):
        agent.measure(0, env.time, int(observations["agent_0"]["agent_node"][0]), readings["agent_0"])
    others = [MeasurementMessage(m, 0, int(env.agent_nodes[m]), readings[f"agent_{m}"]) for m in (1, 2)]
    assert alone.decide() == told.decide(others)
    np.testing.assert_array_equal(alone.observation["node_history"], told.observation["node_history"])


@pytest.mark.parametrize("regime", REGIMES)
def test_shipped_model_agents_equal_the_env(shipped_model, regime):
    result = side_by_side(shipped_model, 0, n_nodes=200, budget=SHIPPED_STEPS, **REGIMES[regime])
    assert result["steps"] == SHIPPED_STEPS


def test_without_losses_each_agents_metrics_are_the_teams(tiny_model):
    episode = play_onboard_episode(tiny_model, 3, 0.0, **TINY)
    assert episode.dropped == 0 and episode.messages == 3 * 2 * (TINY["budget"] + 1)
    assert len(episode.actions) == TINY["budget"]
    # one broadcast per robot per step, each at least the fixed part of a message (no samples, no detections)
    assert len(episode.broadcast_bytes) == 3 * (TINY["budget"] + 1)
    assert min(episode.broadcast_bytes) >= message_size(0, TINY["n_targets"], 0)
    for metrics in episode.agent_metrics:
        for key in BELIEF_METRICS:
            assert metrics[key] == pytest.approx(episode.episode_metrics[key], abs=1e-12)


@pytest.mark.parametrize("drop", (0.1, 0.3))
def test_with_lost_messages_agents_go_on_and_know_less_than_the_team(tiny_model, drop):
    diverged = dropped = 0
    for seed in (0, 1, 2):
        episode = play_onboard_episode(tiny_model, seed, drop, **TINY)
        assert len(episode.actions) == TINY["budget"]  # the agents went on to the end
        assert episode.dropped < episode.messages
        dropped += episode.dropped
        # an agent's rows are a subset of the team's, so its GP is nowhere more certain: Avg Unc at least the team's
        for metrics in episode.agent_metrics:
            assert metrics["avg_unc"] >= episode.episode_metrics["avg_unc"] - 1e-12
            diverged += metrics["avg_unc"] > episode.episode_metrics["avg_unc"] + 1e-9
    assert dropped > 0 and diverged > 0


def test_loss_evaluation_rows(tiny_model):
    rows = evaluate_message_loss(tiny_model, seeds=(0, 1), drops=(0.0, 0.3), **TINY)
    assert [(row["drop"], row["seed"]) for row in rows] == [(0.0, 0), (0.0, 1), (0.3, 0), (0.3, 1)]
    for row in rows[:2]:
        assert row["dropped"] == 0 and row["agent_avg_unc"] == pytest.approx(row["avg_unc"], abs=1e-12)
    assert all(0 < row["dropped"] < 1 and row["agent_avg_unc"] >= row["avg_unc"] - 1e-12 for row in rows[2:])
    for row in rows:  # no message is shorter than the fixed part (no samples, no detections)
        assert message_size(0, TINY["n_targets"], 0) <= row["message_bytes"] <= row["max_message_bytes"]


def test_message_losses_are_seeded_independent_draws():
    draws = np.array([[message_dropped(7, r, s, step, 0.3) for step in range(400)] for r in range(3) for s in range(3)])
    assert abs(draws.mean() - 0.3) < 0.03
    again = np.array([[message_dropped(7, r, s, step, 0.3) for step in range(400)] for r in range(3) for s in range(3)])
    np.testing.assert_array_equal(draws, again)
    assert not (draws[0] == draws[1]).all()  # another sender, other draws
    assert not any(message_dropped(7, 0, 1, step, 0.0) for step in range(100))
    assert all(message_dropped(7, 0, 1, step, 1.0) for step in range(100))


def test_bad_inputs_are_refused(tiny_model):
    env = persistent_monitoring_v0.parallel_env(**TINY)
    observations, _ = env.reset(seed=0)
    settings = env.observation_settings()
    with pytest.raises(ValueError, match="agent_index"):
        OnboardAgent(env.graph, 3, tiny_model, settings)
    agent = OnboardAgent(env.graph, 0, tiny_model, settings)
    with pytest.raises(RuntimeError, match="after measure"):
        agent.decide()
    reading = env.sensor_readings()["agent_0"]
    with pytest.raises(ValueError, match="step must be 0"):
        agent.measure(1, 0.0, 0, reading)
    with pytest.raises(ValueError, match="node"):
        agent.measure(0, 0.0, TINY["n_nodes"], reading)
    for node in (1.5, True, np.float64(2.0)):
        with pytest.raises(ValueError, match=r"^node must be a node of the graph, an integer in \[0, 29\]"):
            agent.measure(0, 0.0, node, reading)
    for time in (np.nan, np.inf, -1.0):
        with pytest.raises(ValueError, match=r"^time must be a number >= the last step's time \(0.0\)"):
            agent.measure(0, time, 0, reading)
    with pytest.raises(ValueError, match="targets"):
        agent.measure(0, 0.0, 0, SensorReading.empty(TINY["n_targets"] + 1))
    nan_reading = SensorReading(np.full((1, 2), np.nan), np.zeros(1), np.zeros((1, 2), dtype=bool), np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match="^reading: a position or time is not finite"):
        agent.measure(0, 0.0, 0, nan_reading)
    agent.measure(0, 0.0, int(env.agent_nodes[0]), reading)
    with pytest.raises(ValueError, match="targets"):
        agent.decide([MeasurementMessage(1, 0, 0, SensorReading.empty(5))])
    with pytest.raises(ValueError, match="malformed measurement message"):
        agent.decide([b"\x01\x02"])
    with pytest.raises(ValueError, match="^message from robot 1: reading: a position or time is not finite"):
        agent.decide([MeasurementMessage(1, 0, 0, nan_reading)])
    # a teammate's node outside the graph: refused before anything of the step is recorded, so the robot goes on
    off_graph = MeasurementMessage(1, 0, 999, SensorReading.empty(TINY["n_targets"])).encode()
    with pytest.raises(ValueError, match=r"^message from robot 1: node 999 is not a node of the graph \(0 to 29\)"):
        agent.decide([off_graph])
    with pytest.raises(ValueError, match=r"^message from robot 1: node must be an integer in \[0, 65535\], got 2.5"):
        agent.decide([MeasurementMessage(1, 0, 2.5, SensorReading.empty(TINY["n_targets"]))])
    assert agent.teammate_nodes == {} and agent.belief.n_rows == 0
    # what compass fleet's robots drop as lost before deciding
    assert agent.message_problem(decode(off_graph)) == "node 999 is not a node of the graph (0 to 29)"
    assert agent.message_problem(MeasurementMessage(1, 0, 3, SensorReading.empty(TINY["n_targets"]))) is None
    # another step's message and this robot's own are ignored, whatever they hold
    agent.decide([MeasurementMessage(1, 5, 0, nan_reading), MeasurementMessage(0, 0, 0, nan_reading)])
    with pytest.raises(ValueError, match="drop"):
        play_onboard_episode(tiny_model, 0, 1.5, **TINY)
    with pytest.raises(ValueError, match="n_targets"):
        observation_settings(30, 3, n_targets=0)


def test_a_model_policy_acts_for_one_agent(tiny_model):
    env = persistent_monitoring_v0.parallel_env(**TINY)
    observations, _ = env.reset(seed=0)
    policy = ModelPolicy(tiny_model)
    assert {name: policy(obs) for name, obs in observations.items()} == tiny_model.act(observations)


def test_a_policy_for_other_targets_or_history_is_refused_at_construction(tiny_model, tmp_path):
    from compass_sb3.export import export_actor
    from compass_sb3.onboard import OnnxPolicy

    onnx_path = export_actor(tiny_model, tmp_path / "tiny.onnx")  # trained with 2 targets, 4 history slots
    other = persistent_monitoring_v0.parallel_env(**{**TINY, "n_targets": 3})
    other.reset(seed=0)
    for policy in (OnnxPolicy(onnx_path), tiny_model):
        with pytest.raises(
            ValueError,
            match=r"^policy: the model was trained with 2 targets and 4 history slots, the "
            r"mission gives 3 and 4",
        ):
            OnboardAgent(other.graph, 0, policy, other.observation_settings())
    with pytest.raises(ValueError, match=r"^threads must be an integer >= 1, got -3"):
        OnnxPolicy(onnx_path, threads=-3)
    with pytest.raises(ValueError, match=r"^agent_index must be an integer"):
        OnboardAgent(other.graph, True, tiny_model, other.observation_settings())
    with pytest.raises(ValueError, match=r"^graph must be the mission's Graph"):
        OnboardAgent(None, 0, tiny_model, other.observation_settings())
    with pytest.raises(ValueError, match=r"^settings must be the env's ObservationSettings"):
        OnboardAgent(other.graph, 0, tiny_model, None)


def test_a_policy_must_return_a_move_index_and_decide_a_list_of_messages(tiny_model):
    env = persistent_monitoring_v0.parallel_env(**TINY)
    env.reset(seed=0)
    reading = env.sensor_readings()["agent_0"]
    for returned in ("2", 1.7):
        agent = OnboardAgent(env.graph, 0, lambda observation, r=returned: r, env.observation_settings())
        message = agent.measure(0, 0.0, int(env.agent_nodes[0]), reading)
        with pytest.raises(RuntimeError, match=rf"^the policy returned {returned!r}, not the index of a move"):
            agent.decide([])
    agent = OnboardAgent(env.graph, 0, tiny_model, env.observation_settings())
    agent.measure(0, 0.0, int(env.agent_nodes[0]), reading)
    with pytest.raises(ValueError, match="^messages must be a list of the teammates' messages, got one bytes"):
        agent.decide(message.encode())
    with pytest.raises(ValueError, match=r"^message sender must be an integer in \[0, 65535\], got 1.5"):
        MeasurementMessage(1.5, 0, 0, reading).encode()


def test_episode_keywords_are_checked_before_any_episode(tiny_model):
    with pytest.raises(ValueError, match="^env_kwargs: track_metrics is set by play_onboard_episode"):
        play_onboard_episode(tiny_model, 0, 0.0, **TINY, track_metrics=False)
    for kwargs, match in ((dict(seeds=3), "^seeds must be a list, got 3"), (dict(seeds=[0], drops=0.1),
                                                                            "^drops must be a list, got 0.1"),
                          (dict(seeds=[0], drops=[0.1, 2.0]), "^drop must be a fraction in \\[0, 1\\]")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            evaluate_message_loss(tiny_model, **kwargs, **TINY)
