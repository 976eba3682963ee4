"""The environment's limits and API edges: each bad input gets one clear line (issue 31).

- Every bound of a keyword: just inside, the env resets and steps with finite observations; just outside (and at
  the values that used to give NaN, crash or exhaust memory), construction raises one ``ValueError`` line naming the
  keyword and the accepted range.
- Every method that reads an episode, called before ``reset``, says so in one line.
- Bad actions (not a dict, unknown or missing agents, non-integers, out of range, masked), in the parallel env and
  at the agent's own step of the AEC env.
- Observation arrays are read-only: a write raises instead of changing another agent's observation, ``state()`` or
  the env's next observation.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
from conftest import SMALL_ENV, assert_tree_equal, make_env, masked_actions

from compass_sb3.envs import persistent_monitoring_v0 as pm
from compass_sb3.envs.targets import ARC_STEP

SCALES = "a number in [1e-06, 1e+06]"
ABOVE = np.inf  # direction of np.nextafter for "just above"


def _resets_and_steps(**kwargs) -> None:
    """Build the env, reset it and take one valid step; every float in the observations and the reward is finite."""
    env = make_env(**kwargs)
    observations, _ = env.reset(seed=0)
    observations, rewards, *_ = env.step(masked_actions(np.random.default_rng(0), observations))
    for obs in observations.values():
        assert all(np.isfinite(array).all() for array in obs.values() if array.dtype.kind == "f")
    assert all(np.isfinite(reward) for reward in rewards.values())
    assert all(np.isfinite(value) for value in env.current_metrics().values())


def _refused(message: str, **kwargs) -> None:
    with pytest.raises(ValueError) as error:
        make_env(**kwargs)
    text = str(error.value)
    assert "\n" not in text
    assert text.startswith(message), text


# ------------------------------------------------------------------------------------ bounds of single keywords
# (keywords, the message's start); the values are just outside a bound, or the examples.
OUTSIDE = [
    ({"n_nodes": pm.MAX_NODES + 1}, f"n_nodes must be an integer in [3, {pm.MAX_NODES}], got {pm.MAX_NODES + 1}"),
    ({"n_nodes": 32767}, "n_nodes must be an integer in [3, 4096], got 32767"),
    ({"n_targets": pm.MAX_TARGETS + 1}, "n_targets must be an integer in [1, 256], got 257"),
    ({"n_targets": 10**7}, "n_targets must be an integer in [1, 256], got 10000000"),
    ({"budget": pm.MAX_BUDGET + 1}, "budget must be an integer in [1, 1000000], got 1000001"),
    ({"budget": 10**7}, "budget must be an integer in [1, 1000000], got 10000000"),
    ({"sensing_radius": np.nextafter(np.sqrt(2), ABOVE)}, "sensing_radius must be a number in (0, 1.41421]"),
    ({"target_speed": np.nextafter(100.0, ABOVE)}, "target_speed must be a number in [0, 100], got"),
    ({"target_speed": 1e300}, "target_speed must be a number in [0, 100], got 1e+300"),
    ({"horizon": np.nextafter(1e6, ABOVE)}, "horizon must be a number in [0, 1e+06], got"),
    ({"horizon": 1e160}, "horizon must be a number in [0, 1e+06], got 1e+160"),
    ({"reward_weights": (1.0, np.nextafter(1e6, ABOVE), 0.0)}, "reward_weights must be three numbers in [0, 1e+06]"),
    ({"space_length_scale": np.nextafter(1e-6, 0)}, f"space_length_scale must be {SCALES}, got"),
    ({"space_length_scale": np.nextafter(1e6, ABOVE)}, f"space_length_scale must be {SCALES}, got"),
    ({"space_length_scale": 1e-160}, f"space_length_scale must be {SCALES}, got 1e-160"),
    ({"space_length_scale": 1e160}, f"space_length_scale must be {SCALES}, got 1e+160"),
    ({"time_length_scale": np.nextafter(1e-6, 0)}, f"time_length_scale must be {SCALES}, got"),
    ({"time_length_scale": np.nextafter(1e6, ABOVE)}, f"time_length_scale must be {SCALES}, got"),
    ({"time_length_scale": 1e-300}, f"time_length_scale must be {SCALES}, got 1e-300"),
    ({"time_length_scale": 1e160}, f"time_length_scale must be {SCALES}, got 1e+160"),
    ({"window_length_scales": np.nextafter(1e-6, 0)}, f"window_length_scales must be {SCALES}, got"),
    ({"window_length_scales": np.nextafter(1e6, ABOVE)}, f"window_length_scales must be {SCALES}, got"),
    ({"sample_spacing": np.nextafter(1e-6, 0)}, f"sample_spacing must be {SCALES}, got"),
    ({"sample_spacing": np.nextafter(1e6, ABOVE)}, f"sample_spacing must be {SCALES}, got"),
    ({"history": 10**7}, "history must be at most 197379 pooled slots (history / pool_stride) with n_nodes=40"),
]


@pytest.mark.parametrize(("kwargs", "message"), OUTSIDE)
def test_values_outside_a_bound_are_refused_in_one_line(kwargs, message):
    _refused(message, **kwargs)


# Just inside each bound (others at the small env's values); n_nodes = MAX_NODES is the slow test below.
INSIDE = [
    {"n_targets": pm.MAX_TARGETS},
    {"budget": pm.MAX_BUDGET, "sampling": "clock", "sample_spacing": 1e6, "target_speed": 0.0},
    {"sensing_radius": float(np.sqrt(2))},
    {"sensing_radius": 1e-300},
    {"target_speed": 100.0},
    {"horizon": 1e6},
    {"reward_weights": (1e6, 1e6, 1e6)},
    {"space_length_scale": 1e-6},
    {"space_length_scale": 1e6},
    {"time_length_scale": 1e-6},
    {"time_length_scale": 1e6},
    {"time_length_scale": 1e-6, "horizon": 1e6},  # the largest (horizon / time_length_scale)^2
    {"window_length_scales": 1e-6},
    {"window_length_scales": 1e6},
    {"sample_spacing": 1e-6, "sampling": "step_end"},  # unused with sampling="step_end"
    {"sample_spacing": 1e6, "sampling": "clock"},
    {"sample_spacing": 1e6, "sampling": "travel"},
]


@pytest.mark.parametrize("kwargs", INSIDE)
def test_values_at_a_bound_reset_and_step_with_finite_numbers(kwargs):
    _resets_and_steps(**kwargs)


@pytest.mark.slow
def test_the_largest_graph_resets_and_steps():
    # Measured: about 25 s to construct and 22 s to reset, 1 GiB (docs/environment.md, Limits).
    _resets_and_steps(n_nodes=pm.MAX_NODES, k_neighbors=10, n_agents=3, n_targets=8)


# --------------------------------------------------------------------------------- bounds of keyword combinations
def test_gp_rows_of_a_long_step_end_mission_are_bounded_by_the_budget():
    largest = pm.MAX_WINDOW_ROWS // SMALL_ENV["n_agents"] - 1  # n_agents x (budget + 1) rows at most
    _resets_and_steps(budget=largest, sampling="step_end")
    _refused(f"budget must be at most {largest} with n_agents=3 and sampling='step_end'", budget=largest + 1,
             sampling="step_end")  # fmt: skip


@pytest.mark.parametrize("sampling", ["clock", "travel"])
def test_gp_rows_of_dense_sampling_are_bounded_by_the_spacing(sampling):
    m, window = SMALL_ENV["n_agents"], pm.AUTHORS_WINDOW_LENGTH_SCALES * pm.AUTHORS_TIME_LENGTH_SCALE
    span = min(window + np.sqrt(2), SMALL_ENV["budget"] * np.sqrt(2))
    smallest = span / (pm.MAX_WINDOW_ROWS / m - 1)  # n_agents x (span / spacing + 1) rows at most
    _resets_and_steps(sampling=sampling, sample_spacing=smallest * (1 + 1e-9))
    _refused(f"sample_spacing must be at least {smallest:.3g} with n_agents=3, budget=12 and a window of 5.98",
             sampling=sampling, sample_spacing=smallest * (1 - 1e-9))  # fmt: skip


def test_target_routes_are_bounded_by_speed_budget_and_targets():
    n, budget = pm.MAX_TARGETS, 5000
    fastest = (pm.MAX_ROUTE_POINTS / n - 3) * ARC_STEP / (budget * np.sqrt(2))
    kwargs = {"n_agents": 1, "n_targets": n, "budget": budget}
    _resets_and_steps(**kwargs, target_speed=fastest * (1 - 1e-9))
    _refused(f"target_speed must be at most {fastest:.3g} with n_targets={n} and budget={budget}",
             **kwargs, target_speed=fastest * (1 + 1e-9))  # fmt: skip


def test_node_history_is_bounded_by_its_entries():
    # Without shared measurements each agent has its own node history: 40 x 40 x (4 * 256 + 1) entries per slot.
    kwargs = {"n_agents": 40, "n_targets": 256, "communication": "none", "pool_stride": 1}
    slots = pm.MAX_NODE_HISTORY_ENTRIES // (40 * 40 * (4 * 256 + 1))
    _resets_and_steps(**kwargs, history=slots)
    _refused(f"history must be at most {slots} pooled slots (history / pool_stride) with n_nodes=40, n_targets=256 "
             "and 40 node histories", **kwargs, history=slots + 1)  # fmt: skip


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_nodes": 200, "k_neighbors": 10, "n_agents": 3, "n_targets": 8, "budget": 30},  # the paper
        {"n_nodes": 400, "k_neighbors": 10, "n_agents": 5, "n_targets": 8, "budget": 30},  # the paper's largest
        {"n_nodes": 30, "k_neighbors": 6, "n_agents": 2, "n_targets": 2, "budget": 10},  # the Tiny zoo block
        {"info_gain_at": "targets"},  # the full-setting zoo blocks
        {**pm.SHORT_MEMORY_REGIME, "communication": "none"},
        {"budget": 500, "sampling": "travel"},  # long missions
    ],
)
def test_the_papers_and_the_zoos_settings_stay_accepted(kwargs):
    env = pm.parallel_env(**kwargs)
    observations, _ = env.reset(seed=0)
    env.step(masked_actions(np.random.default_rng(0), observations))


# -------------------------------------------------------------------------------------------- before reset
@pytest.mark.parametrize(
    ("method", "args"),
    [("state", ()), ("render", ()), ("current_metrics", ()), ("episode_metrics", ()), ("scene", ()),
     ("step", ({"agent_0": 0, "agent_1": 0, "agent_2": 0},))],
)  # fmt: skip
def test_methods_that_read_an_episode_say_so_before_reset(method, args):
    env = make_env(render_mode="rgb_array")
    with pytest.raises(RuntimeError, match=rf"^{method}\(\) called before reset\(\); call reset\(\) first$"):
        getattr(env, method)(*args)
    env.close()  # nothing to read: fine before reset


def test_step_after_the_last_step_says_the_episode_is_finished():
    env = make_env(budget=1)
    observations, _ = env.reset(seed=0)
    env.step(masked_actions(np.random.default_rng(0), observations))
    with pytest.raises(RuntimeError, match=r"^step\(\) called on a finished episode; call reset\(\) first$"):
        env.step({})
    assert env.state()[-1] == 0.0  # the last state stays readable


# ------------------------------------------------------------------------------------------------- actions
def _bad_actions(env) -> list[tuple[object, str]]:
    """(actions, the start of the message) for a freshly reset env."""
    valid = dict.fromkeys(env.agents, 0)  # slot 0, the nearest neighbour, is always a valid move
    node = env.agent_nodes[0]
    masked = np.flatnonzero(~env.graph.neighbor_mask[node])
    assert len(masked), "agent_0 has no masked slot on this graph"
    top = env.n_actions - 1
    return [
        (None, "actions must be a dict of one action per live agent, got NoneType"),
        ([0, 0, 0], "actions must be a dict of one action per live agent, got list"),
        (0, "actions must be a dict of one action per live agent, got int"),
        (np.zeros(3, dtype=np.int64), "actions must be a dict of one action per live agent, got ndarray"),
        ({**valid, "agent_9": 0}, "actions must name every live agent once: missing [], unknown ['agent_9']"),
        ({"agent_0": 0, "agent_1": 0}, "actions must name every live agent once: missing ['agent_2'], unknown []"),
        ({}, "actions must name every live agent once: missing ['agent_0', 'agent_1', 'agent_2'], unknown []"),
        ({**valid, "agent_0": None}, "action of agent_0 must be one integer, got None"),
        ({**valid, "agent_0": 1.5}, "action of agent_0 must be one integer, got 1.5"),
        ({**valid, "agent_0": 0.0}, "action of agent_0 must be one integer, got 0.0"),
        ({**valid, "agent_0": True}, "action of agent_0 must be one integer, got True"),
        ({**valid, "agent_0": "0"}, "action of agent_0 must be one integer, got '0'"),
        ({**valid, "agent_0": [0, 1]}, "action of agent_0 must be one integer, got [0, 1]"),
        ({**valid, "agent_0": [[0], [1, 2]]}, "action of agent_0 must be one integer, got [[0], [1, 2]]"),
        ({**valid, "agent_0": -1}, f"action of agent_0 must be an integer in [0, {top}], got -1"),
        ({**valid, "agent_0": top + 1}, f"action of agent_0 must be an integer in [0, {top}], got {top + 1}"),
        ({**valid, "agent_0": int(masked[0])}, f"action {masked[0]} of agent_0 is not a valid move from node {node}"),
    ]


def test_bad_actions_get_one_clear_line_and_change_nothing():
    env = make_env(n_nodes=30, k_neighbors=3)
    env.reset(seed=8)
    state, rows = env.state().copy(), env._belief.rows.copy()
    cases = _bad_actions(env)
    for actions, message in cases:
        with pytest.raises(ValueError, match="^" + re.escape(message)):
            env.step(actions)
    assert len(cases) == 17
    assert env.steps == 0 and env.time == 0.0
    np.testing.assert_array_equal(env.state(), state)
    np.testing.assert_array_equal(env._belief.rows, rows)


def test_aec_env_refuses_an_invalid_move_at_the_agents_own_step():
    aec = pm.env(**{**SMALL_ENV, "n_nodes": 30, "k_neighbors": 3})
    aec.reset(seed=8)
    parallel = aec.unwrapped
    node = parallel.agent_nodes[0]
    masked = int(np.flatnonzero(~parallel.graph.neighbor_mask[node])[0])
    for action, message in [
        (masked, f"action {masked} of agent_0 is not a valid move from node {node}"),
        (parallel.n_actions, f"action of agent_0 must be an integer in [0, {parallel.n_actions - 1}]"),
        (None, "action of agent_0 must be one integer, got None"),
        (0.5, "action of agent_0 must be one integer, got 0.5"),
    ]:
        with pytest.raises(ValueError, match="^" + re.escape(message)):
            aec.step(action)
        assert aec.agent_selection == "agent_0"  # the move was refused where it was made
    aec.step(0)
    assert aec.agent_selection == "agent_1"
    with pytest.raises(ValueError, match="^action of agent_1 must be an integer in"):
        aec.step(-1)
    aec.step(0)
    aec.step(0)
    assert parallel.steps == 1


# ------------------------------------------------------------------------------------ observations are read-only
def test_observation_arrays_are_read_only_so_no_write_reaches_another_agent_or_the_env():
    env, twin = make_env(), make_env()
    observations, _ = env.reset(seed=3)
    twin.reset(seed=3)
    before = {agent: {key: array.copy() for key, array in obs.items()} for agent, obs in observations.items()}
    for obs in observations.values():
        for key, array in obs.items():
            assert not array.flags.writeable, key
            with pytest.raises(ValueError, match="read-only"):
                array[...] = 1
    with pytest.raises(ValueError, match="read-only"):
        env.state()[0] = 1.0
    assert_tree_equal(observations, before)
    own = np.array(observations["agent_0"]["node_history"])  # a copy is the caller's to write
    own[...] = 7
    actions = masked_actions(np.random.default_rng(0), observations)
    assert_tree_equal(env.step(actions), twin.step(actions))


def test_aec_observations_are_read_only():
    aec = pm.env(**SMALL_ENV)
    aec.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        observation = aec.observe("agent_1")
    assert not any(array.flags.writeable for array in observation.values())
    assert not aec.state().flags.writeable
