"""CompassPPO: curriculum, learning-rate decay, team minibatches and statistics, save/load, acting, learning."""

import numpy as np
import pytest
import torch
from stable_baselines3.common.buffers import DictRolloutBuffer
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from compass_sb3 import CompassPPO, make_vec_env
from compass_sb3.buffers import TeamDictRolloutBuffer
from compass_sb3.curriculum import LinearCurriculum, TeamRewardWrapper
from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.ppo import ExponentialSchedule

SMALL = dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=5)
TINY_NET = dict(d_model=32, n_heads=2)


def tiny_model(vec_env, **kwargs):
    defaults = dict(n_steps=5, batch_size=10, n_epochs=1, seed=0, policy_kwargs=TINY_NET)
    return CompassPPO("CompassPolicy", vec_env, **{**defaults, **kwargs})


def test_paper_curriculum_weights():
    curriculum = LinearCurriculum()
    assert curriculum.weights(0.0) == pytest.approx((3.0, 0.1, 0.05))
    assert curriculum.weights(0.5) == pytest.approx((2.25, 0.25, 0.075))
    assert curriculum.weights(1.0) == pytest.approx((1.5, 0.4, 0.1))
    assert curriculum.weights(7.0) == curriculum.weights(1.0)


def test_team_reward_wrapper_recombines_the_terms_and_reports_team_episodes():
    weights = (2.0, 0.5, 0.25)
    vec_env = TeamRewardWrapper(make_vec_env(2, SMALL, seed=0), agents_per_env=2, weights=weights)
    obs = vec_env.reset()
    total = np.zeros(2)
    for _ in range(SMALL["budget"]):
        obs, rewards, dones, infos = vec_env.step(np.array([np.flatnonzero(m)[0] for m in obs["action_mask"]]))
        expected = [2.0 * i["info_gain"] - 0.5 * i["coverage_penalty"] - 0.25 * i["path_penalty"] for i in infos]
        np.testing.assert_allclose(rewards, expected, rtol=1e-6)
        total += rewards[::2]
    assert dones.all()
    episodes = [infos[0]["team_episode"], infos[2]["team_episode"]]
    assert "team_episode" not in infos[1] and "team_episode" not in infos[3]
    np.testing.assert_allclose([e["return"] for e in episodes], total, rtol=1e-5)
    assert all(e["length"] == SMALL["budget"] for e in episodes)


def test_learning_rate_decays_exponentially():
    schedule = ExponentialSchedule(1e-4, 0.1)
    assert schedule(1.0) == pytest.approx(1e-4)
    assert schedule(0.5) == pytest.approx(1e-4 * 0.1**0.5)
    assert schedule(0.0) == pytest.approx(1e-5)
    model = tiny_model(make_vec_env(1, SMALL, seed=0), learning_rate=1e-3, lr_decay=0.5)
    assert model.lr_schedule(0.0) == pytest.approx(5e-4)


def test_minibatches_hold_whole_teams():
    vec_env = make_vec_env(3, SMALL, seed=0)
    model = tiny_model(vec_env)
    assert isinstance(model.rollout_buffer, TeamDictRolloutBuffer)
    model.learn(30)
    old_values = []
    for samples in model.rollout_buffer.get(10):
        assert model.policy.team_groups(samples.observations) == SMALL["n_agents"]
        old_values.append(samples.old_values)
    # Every sample comes exactly once per epoch.
    np.testing.assert_array_equal(np.sort(torch.cat(old_values).numpy()), np.sort(model.rollout_buffer.values.ravel()))


class SB3RolloutLoop(CompassPPO):
    """CompassPPO with SB3's own rollout loop, which bootstraps truncated episodes one agent at a time."""

    def collect_rollouts(self, env, callback, rollout_buffer, n_rollout_steps):
        env.set_weights(self.current_reward_weights())
        env.reward_scale = self.reward_scale
        return OnPolicyAlgorithm.collect_rollouts(self, env, callback, rollout_buffer, n_rollout_steps)


def test_rollouts_bootstrap_truncated_episodes_as_sb3_does():
    buffers = []
    for algo in (CompassPPO, SB3RolloutLoop):
        model = algo("CompassPolicy", make_vec_env(2, SMALL, seed=0), n_steps=12, batch_size=12, n_epochs=1, seed=0,
                     policy_kwargs=TINY_NET)  # fmt: skip
        model.learn(12 * model.n_envs)  # one rollout: the budget of 5 truncates every episode twice
        buffers.append(model.rollout_buffer)
    ours, sb3 = buffers
    np.testing.assert_array_equal(ours.actions, sb3.actions)
    assert not np.array_equal(ours.rewards, sb3.rewards * 0)
    np.testing.assert_allclose(ours.rewards, sb3.rewards, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ours.returns, sb3.returns, rtol=1e-5, atol=1e-6)


def test_the_buffer_stores_what_sb3s_buffer_stores():
    vec_env = make_vec_env(2, SMALL, seed=0)
    n_steps = 4
    spaces = (vec_env.observation_space, vec_env.action_space)
    buffers = [
        TeamDictRolloutBuffer(n_steps, *spaces, n_envs=vec_env.num_envs, team_size=SMALL["n_agents"]),
        DictRolloutBuffer(n_steps, *spaces, n_envs=vec_env.num_envs),
    ]
    rng = np.random.default_rng(0)
    obs = vec_env.reset()
    for step in range(n_steps):
        actions = np.array([rng.choice(np.flatnonzero(mask)) for mask in obs["action_mask"]])
        next_obs, rewards, dones, _ = vec_env.step(actions)
        values, log_probs = torch.randn(vec_env.num_envs, 1), torch.randn(vec_env.num_envs)
        for buffer in buffers:
            buffer.add(obs, actions.reshape(-1, 1), rewards, np.full(vec_env.num_envs, step == 0), values, log_probs)
        obs = next_obs
    vec_env.close()
    ours, sb3 = buffers
    assert ours.full and sb3.full
    for key, stored in sb3.observations.items():
        assert ours.observations[key].dtype == stored.dtype
        np.testing.assert_array_equal(ours.observations[key], stored)
    for name in ("actions", "rewards", "episode_starts", "values", "log_probs"):
        np.testing.assert_array_equal(getattr(ours, name), getattr(sb3, name))


def test_minibatch_samples_are_the_buffers_rows():
    vec_env = make_vec_env(3, SMALL, seed=0)
    model = tiny_model(vec_env)
    model.learn(30)
    buffer = model.rollout_buffer
    for samples in buffer.get(10):
        states, agent_ids = samples.observations["state"].numpy(), samples.observations["agent_id"].numpy()
        for row, (state, agent_id) in enumerate(zip(states, agent_ids, strict=True)):
            same = (buffer.observations["state"] == state).all(-1)
            same &= (buffer.observations["agent_id"] == agent_id).all(-1)
            ((step, env),) = np.argwhere(same)  # exactly one row of the buffer
            assert samples.old_values[row] == buffer.values[step, env]
            assert samples.returns[row] == buffer.returns[step, env]
            assert samples.actions[row, 0] == buffer.actions[step, env, 0]


def test_defaults_follow_the_paper_and_run_on_one_cpu_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # whatever earlier tests left, the model must set one thread itself
    try:
        model = CompassPPO("CompassPolicy", make_vec_env(1, SMALL, seed=0), batch_size=10)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    assert (model.gamma, model.gae_lambda, model.n_steps) == (0.99, 0.95, 100)
    assert model.clip_range(1.0) == 0.2 and model.lr_schedule(1.0) == pytest.approx(1e-4)
    assert model.device.type == "cpu" and model.torch_threads == 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(batch_size=9), "batch_size"),
        (dict(lr_decay=0.0), "lr_decay"),
        (dict(curriculum_steps=0), "curriculum_steps"),
        (dict(reward_weights=(1.0, -1.0, 0.0)), "reward_weights"),
        (dict(torch_threads=0), "torch_threads"),
        (dict(torch_threads=True), "torch_threads"),
        (dict(lr_decay=float("nan")), "lr_decay"),
        (dict(reward_scale=0.0), "reward_scale"),
        # SB3's own keywords, which SB3 accepts silently or refuses with a bare assertion
        (dict(n_epochs=0), "n_epochs must be an integer >= 1, got 0"),
        (dict(batch_size=1), "batch_size must be an integer >= 2, got 1"),
        (dict(n_steps=2.5), "n_steps must be an integer >= 1, got 2.5"),
        (dict(gamma=1.5), "gamma must be a number in \\[0, 1\\], got 1.5"),
        (dict(gae_lambda=-0.1), "gae_lambda must be a number in \\[0, 1\\]"),
        (dict(learning_rate=0.0), "learning_rate must be a number > 0 or a schedule"),
        (dict(clip_range="0.2"), "clip_range must be a number > 0 or a schedule"),
        (dict(ent_coef=-0.01), "ent_coef must be a number >= 0"),
        (dict(max_grad_norm=0), "max_grad_norm must be a number > 0"),
        (dict(max_grad_norm=float("nan")), "max_grad_norm must be a number > 0"),
        (dict(target_kl=-1.0), "target_kl must be None or a number > 0, got -1.0"),
        (dict(normalize_advantage="yes"), "normalize_advantage must be True or False, got 'yes'"),
        (dict(seed=-1), "seed must be None or an integer in \\[0, 2147483646\\], got -1"),
        (dict(reward_weights=(1e300, 1.0, 1.0)), "reward_weights must be three numbers in \\[0, 1e\\+06\\]"),
        (dict(reward_scale=1e308), "reward_scale must be a number in \\(0, 1e\\+06\\]"),
        (dict(clip_range_vf=-0.2), "clip_range_vf must be None, a number > 0 or a schedule, got -0.2"),
        (dict(verbose=7), "verbose must be 0, 1 or 2, got 7"),
        (dict(tensorboard_log=123), "tensorboard_log must be None or a folder, got 123"),
        (dict(stats_window_size=0), "stats_window_size must be an integer >= 1, got 0"),
    ],
)
def test_bad_hyperparameters_fail_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tiny_model(make_vec_env(1, SMALL, seed=0), **kwargs)


def test_a_model_needs_an_env_and_learn_a_whole_number_of_steps():
    with pytest.raises(ValueError, match=r"^env must be a VecEnv from compass_sb3.make_vec_env .*got None$"):
        CompassPPO("CompassPolicy", None)
    model = tiny_model(make_vec_env(1, SMALL, seed=0))
    for bad in (-5, 2.5, "100"):
        with pytest.raises(ValueError, match=r"^total_timesteps must be a whole number >= 0"):
            model.learn(bad)
    with pytest.raises(ValueError, match=r"^log_interval must be None or an integer >= 1, got 0"):
        model.learn(10, log_interval=0)
    assert model.num_timesteps == 0
    model.learn(float(model.n_steps * model.n_envs))  # 1e6-style counts are whole numbers too
    assert model.num_timesteps == model.n_steps * model.n_envs


def test_an_env_that_set_env_refuses_leaves_the_model_as_it_was():
    model = tiny_model(make_vec_env(3, SMALL, seed=0))  # 3 teams of 2 agents
    other = make_vec_env(2, {**SMALL, "n_agents": 3}, seed=0)  # as many agents, in 2 teams of 3
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        model.set_env(other)
    assert model.team_size == SMALL["n_agents"]
    model.learn(model.n_steps * model.n_envs)  # and it still trains on its own env


def test_values_given_on_load_are_checked_too(tmp_path):
    env = make_vec_env(1, SMALL, seed=0)
    tiny_model(env).save(tmp_path / "model.zip")
    with pytest.raises(ValueError, match=f"batch_size \\(5\\) must be a multiple of M = {SMALL['n_agents']}"):
        CompassPPO.load(tmp_path / "model.zip", env=env, batch_size=5)
    with pytest.raises(ValueError, match="gamma must be a number in \\[0, 1\\], got 1.5"):  # the other checks too
        CompassPPO.load(tmp_path / "model.zip", env=env, gamma=1.5)
    assert CompassPPO.load(tmp_path / "model.zip", max_grad_norm=float("inf")).max_grad_norm == float("inf")


@pytest.mark.parametrize(
    "policy_kwargs",
    [
        dict(presence=False),
        dict(spatial_attention=False),
        dict(temporal_attention=False),
        dict(share_parameters=False, centralized_critic=False),
    ],
    ids=["no-presence", "no-spatial-attention", "no-temporal-attention", "stamp-star"],
)
def test_ablation_variants_train_one_iteration(policy_kwargs):
    model = tiny_model(make_vec_env(2, SMALL, seed=0), policy_kwargs={**TINY_NET, **policy_kwargs})
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(20)
    assert model.num_timesteps == 20
    assert any(not torch.equal(b, p) for b, p in zip(before, model.policy.parameters(), strict=True))


def test_save_load_round_trip(tmp_path):
    vec_env = make_vec_env(2, SMALL, seed=0)
    policy_kwargs = {**TINY_NET, "presence": False, "agent_embedding": True}
    model = tiny_model(vec_env, curriculum_steps=1234, lr_decay=0.3, policy_kwargs=policy_kwargs)
    model.learn(20)
    model.save(tmp_path / "model.zip")
    loaded = CompassPPO.load(tmp_path / "model.zip")
    assert (loaded.curriculum_steps, loaded.lr_decay, loaded.team_size) == (1234, 0.3, 2)
    assert loaded.policy.presence is False and loaded.policy.agent_embedding is True and loaded.policy.d_model == 32
    obs = vec_env.reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


def test_act_moves_every_agent_of_a_pettingzoo_env():
    model = tiny_model(make_vec_env(1, SMALL, seed=0))
    env = persistent_monitoring_v0.parallel_env(**SMALL)
    observations, _ = env.reset(seed=3)
    while env.agents:
        actions = model.act(observations)
        assert set(actions) == set(env.agents)
        assert all(observations[agent]["action_mask"][action] == 1 for agent, action in actions.items())
        observations, *_ = env.step(actions)


def test_act_refuses_what_is_not_an_envs_observations_in_one_line():
    model = tiny_model(make_vec_env(1, SMALL, seed=0))
    observations, _ = persistent_monitoring_v0.parallel_env(**SMALL).reset(seed=3)
    own = observations["agent_0"]
    bad = {
        "^act: observations must be the env's dict of one observation dict per agent, got list": [own],
        "^act: observations must map each agent to its observation dict .* 'node_history' maps to a ndarray": own,
        "^act: action_mask of agent_0 must be an array of 1 dimensions .* got NoneType": {
            "agent_0": {key: value for key, value in own.items() if key != "action_mask"}},
        "^act: node_history of agent_0 must be an array of 3 dimensions .* got shape \\(1, ": {
            "agent_0": {**own, "node_history": own["node_history"][None]}},
        "^act: the action_mask of agent_1 allows no move": {
            **observations, "agent_1": {**observations["agent_1"], "action_mask": np.zeros_like(own["action_mask"])}},
        "^act: node_graph of agent_1 is .* of agent_0": {
            **observations, "agent_1": {**observations["agent_1"], "node_graph": own["node_graph"][:-1]}},
    }  # fmt: skip
    for match, given in bad.items():
        with pytest.raises(ValueError, match=match):
            model.act(given)
    with pytest.raises(ValueError, match="^deterministic must be True or False, got 'no'"):
        model.act(observations, deterministic="no")
    with pytest.raises(ValueError, match="^distinct_destinations must be True or False, got 1"):
        model.act(observations, distinct_destinations=1)


@pytest.mark.parametrize("deterministic", [True, False])
def test_act_with_distinct_destinations_sends_no_two_agents_to_one_node(deterministic):
    model = tiny_model(make_vec_env(1, SMALL, seed=0))
    env = persistent_monitoring_v0.parallel_env(**{**SMALL, "n_agents": 3})
    observations, _ = env.reset(seed=3)
    torch.manual_seed(0)
    while env.agents:
        actions = model.act(observations, deterministic=deterministic, distinct_destinations=True)
        assert all(observations[agent]["action_mask"][action] == 1 for agent, action in actions.items())
        destinations = [int(observations[agent]["neighbors"][action]) for agent, action in actions.items()]
        assert len(set(destinations)) == len(destinations)
        observations, *_ = env.step(actions)


def test_tensorboard_gets_team_statistics(tmp_path):
    model = tiny_model(make_vec_env(2, SMALL, seed=0), tensorboard_log=str(tmp_path), curriculum_steps=50)
    model.learn(40)
    (run,) = tmp_path.iterdir()
    assert run.name == "CompassPPO_1"
    events = EventAccumulator(str(run))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    expected = {"compass/team_return", "compass/info_gain", "compass/coverage_penalty", "compass/path_penalty"}
    expected |= {"compass/alpha_info", "compass/alpha_cov", "compass/alpha_path", "compass/avg_unc", "compass/jsd"}
    expected |= {"compass/rmse", "compass/min_visits", "compass/avg_visits", "rollout/ep_rew_mean", "train/value_loss"}
    assert expected <= tags
    logged = events.Scalars("compass/alpha_info")
    assert len(logged) >= 1
    for event in logged:  # the paper's alpha_info = 3.0 - 1.5 rho, rho the progress at the logged step
        assert event.value == pytest.approx(3.0 - 1.5 * min(event.step / 50, 1.0), rel=1e-6), event.step


def team_return(act, seeds, env_kwargs):
    """Mean team return (env weights: the paper's final ones) and its standard error over ``seeds``."""
    returns = []
    for seed in seeds:
        env = persistent_monitoring_v0.parallel_env(**env_kwargs)
        observations, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        total = 0.0
        while env.agents:
            observations, rewards, *_ = env.step(act(observations, rng))
            total += rewards["agent_0"]
        returns.append(total)
    return np.mean(returns), np.std(returns) / np.sqrt(len(returns))


def test_a_short_training_run_beats_a_random_policy():
    env_kwargs = dict(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=20)
    seeds = range(1000, 1040)  # evaluation seeds, never trained on (training uses seed 0 + copy index)
    model = CompassPPO(
        "CompassPolicy",
        make_vec_env(8, env_kwargs, seed=0),
        n_steps=20,
        batch_size=80,
        learning_rate=3e-4,
        lr_decay=1.0,
        curriculum=False,
        reward_scale=1.0,  # returns here are a few units; the default 0.1 is sized for the paper's setting
        seed=0,
        policy_kwargs=TINY_NET,
    )

    def random_policy(observations, rng):
        return {agent: int(rng.choice(np.flatnonzero(obs["action_mask"]))) for agent, obs in observations.items()}

    def learned_policy(observations, rng):
        return model.act(observations, deterministic=False)

    untrained, untrained_se = team_return(learned_policy, seeds, env_kwargs)
    model.learn(12_800)
    trained, trained_se = team_return(learned_policy, seeds, env_kwargs)
    random, random_se = team_return(random_policy, seeds, env_kwargs)
    # Measured: random 3.47 +- 0.13, trained 4.08 +- 0.10 after 10k steps. A broken gradient stays near untrained.
    assert trained > random + 0.3 and trained > untrained + 0.3, (trained, random, untrained)
    assert trained - random > 2 * np.hypot(trained_se, random_se)
