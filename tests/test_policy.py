"""CompassPolicy: what the actor and the critic see, masking, team-grouped encoding, ablations, bad input."""

import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.utils import obs_as_tensor

from compass_sb3 import make_vec_env
from compass_sb3.policies import CompassPolicy
from compass_sb3.policies.compass_policy import TEAM_KEYS
from compass_sb3.policies.networks import gather_nodes, neighbour_attention_mask

SMALL = dict(n_nodes=30, k_neighbors=6, n_agents=3, n_targets=2, budget=6)
TINY_NET = dict(d_model=32, n_heads=2)


def constant_lr(_progress: float) -> float:
    return 1e-3


@pytest.fixture(scope="module")
def vec_env():
    env = make_vec_env(2, SMALL, seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def batch():
    """Observations of two env copies after a few steps: 2 teams of 3 agents, as the vec env lays them out.

    From a vec env of its own, so that the same episodes are read whichever tests ran before.
    """
    env = make_vec_env(2, SMALL, seed=0)
    obs = env.reset()
    for _ in range(3):
        obs, *_ = env.step(np.array([np.flatnonzero(mask)[0] for mask in obs["action_mask"]]))
    env.close()
    return obs_as_tensor(obs, "cpu")


def make_policy(vec_env, **kwargs):
    torch.manual_seed(0)
    return CompassPolicy(vec_env.observation_space, vec_env.action_space, constant_lr, **{**TINY_NET, **kwargs})


def with_key(batch, key, value):
    return {**batch, key: value}


def test_actor_ignores_state_and_critic_reads_it(vec_env, batch):
    policy = make_policy(vec_env)
    other_state = batch["state"] + torch.randn_like(batch["state"])
    with torch.no_grad():
        logits, values = policy.logits_and_values(batch)
        other_logits, other_values = policy.logits_and_values(with_key(batch, "state", other_state))
    torch.testing.assert_close(logits, other_logits, rtol=0, atol=0)
    assert (values - other_values).abs().min() > 1e-6


def test_decentralized_critic_ignores_state(vec_env, batch):
    policy = make_policy(vec_env, centralized_critic=False)
    with torch.no_grad():
        _, values = policy.logits_and_values(batch)
        _, other = policy.logits_and_values(with_key(batch, "state", batch["state"] * 0 + 5.0))
    torch.testing.assert_close(values, other, rtol=0, atol=0)


def test_masked_moves_are_never_sampled(vec_env, batch):
    policy = make_policy(vec_env)
    mask = batch["action_mask"]
    with torch.no_grad():
        distribution = policy.get_distribution(batch)
        samples = torch.stack([distribution.get_actions() for _ in range(500)])
    chosen_mask = mask.gather(1, samples.T.long())
    assert torch.all(chosen_mask == 1)
    probabilities = distribution.distribution.probs
    assert torch.all(probabilities[mask == 0] == 0)
    torch.testing.assert_close(probabilities.sum(1), torch.ones(len(mask)))
    assert torch.isfinite(distribution.entropy()).all()


def test_team_grouping_gives_the_same_outputs_as_encoding_each_agent(vec_env, batch):
    policy = make_policy(vec_env)
    assert policy.team_groups(batch) == SMALL["n_agents"]
    with torch.no_grad():
        grouped_logits, grouped_values = policy.logits_and_values(batch)
        rows = range(len(batch["state"]))
        single = [policy.logits_and_values({k: v[i : i + 1] for k, v in batch.items()}) for i in rows]
    torch.testing.assert_close(grouped_logits, torch.cat([logits for logits, _ in single]), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(grouped_values, torch.cat([values for _, values in single]), rtol=1e-5, atol=1e-5)


def test_groups_that_differ_are_not_merged(vec_env, batch):
    policy = make_policy(vec_env)
    shuffled = {key: value[[0, 3, 1, 4, 2, 5]] for key, value in batch.items()}
    assert policy.team_groups(shuffled) == 1


@pytest.mark.parametrize(
    "variant",
    [
        dict(presence=False),
        dict(presence=False, nearest_agent_distance=False),
        dict(spatial_attention=False),
        dict(temporal_attention=False),
        dict(share_parameters=False, centralized_critic=False),
        dict(agent_embedding=True),
    ],
    ids=[
        "no-presence", "no-presence-distance", "no-spatial-attention", "no-temporal-attention", "stamp-star",
        "agent-embedding",
    ],
)  # fmt: skip
def test_ablations_build_and_give_valid_distributions(vec_env, batch, variant):
    policy = make_policy(vec_env, **variant)
    with torch.no_grad():
        actions, values, log_prob = policy(batch)
    assert torch.all(batch["action_mask"].gather(1, actions[:, None].long()) == 1)
    assert values.shape == (len(actions), 1) and torch.isfinite(log_prob).all()
    reference = make_policy(vec_env)
    assert sum(p.numel() for p in policy.parameters()) != sum(p.numel() for p in reference.parameters())


def test_neighbour_scope_attends_to_graph_neighbours_only(vec_env, batch):
    """A node's embedding changes with a neighbour's history; with the neighbour scope, not with a far node's."""
    team = {key: batch[key][:1].float() for key in TEAM_KEYS}
    neighbours = team["graph_neighbors"][0].long()
    node = 0
    near = next(j for j in neighbours[node].tolist() if j != node)
    far = next(j for j in range(len(neighbours)) if j != node and j not in neighbours[node].tolist())

    def embedding_of_node(encoder, changed_node=None):
        obs = {**team, "node_history": team["node_history"].clone()}
        if changed_node is not None:
            obs["node_history"][0, changed_node] += 1.0
        with torch.no_grad():
            return encoder(obs)[0, node]

    for scope, far_node_matters in (("graph", True), ("neighbours", False)):
        policy = make_policy(vec_env, spatial_attention_scope=scope)
        assert policy._get_constructor_parameters()["spatial_attention_scope"] == scope
        encoder = policy.networks[0].encoder
        unchanged = embedding_of_node(encoder)
        assert not torch.allclose(unchanged, embedding_of_node(encoder, near))
        assert torch.allclose(unchanged, embedding_of_node(encoder, far), atol=1e-6) != far_node_matters, scope


def test_spatial_attention_scope_is_validated(vec_env):
    with pytest.raises(ValueError, match="spatial_attention_scope must be 'graph' or 'neighbours', got 'local'"):
        make_policy(vec_env, spatial_attention_scope="local")
    with pytest.raises(ValueError, match="needs spatial_attention=True"):
        make_policy(vec_env, spatial_attention=False, spatial_attention_scope="neighbours")


def test_unshared_parameters_give_each_agent_its_own_network(vec_env, batch):
    policy = make_policy(vec_env, share_parameters=False)
    assert len(policy.networks) == SMALL["n_agents"]
    with torch.no_grad():
        logits, _ = policy.logits_and_values(batch)
        for parameter in policy.networks[1].parameters():
            parameter.add_(1.0)
        changed, _ = policy.logits_and_values(batch)
    agent_id = batch["agent_id"].reshape(-1)
    rows_of_1 = agent_id == 1
    torch.testing.assert_close(logits[~rows_of_1], changed[~rows_of_1], rtol=0, atol=0)
    assert not torch.allclose(logits[rows_of_1], changed[rows_of_1])


@pytest.mark.parametrize("agent_embedding", [False, True])
def test_only_an_agent_embedding_lets_the_agent_index_change_the_moves(vec_env, batch, agent_embedding):
    policy = make_policy(vec_env, agent_embedding=agent_embedding)
    agent_id, team = batch["agent_id"], SMALL["n_agents"]
    with torch.no_grad():
        logits, values = policy.logits_and_values(batch)
        swapped, swapped_values = policy.logits_and_values(with_key(batch, "agent_id", (agent_id + 1) % team))
        wrapped, _ = policy.logits_and_values(with_key(batch, "agent_id", agent_id + team))
    torch.testing.assert_close(values, swapped_values, rtol=0, atol=0)  # the critic does not read the index
    torch.testing.assert_close(logits, wrapped, rtol=0, atol=0)  # indices beyond the trained team wrap around
    moved = (logits - swapped)[batch["action_mask"] > 0].abs().max()
    assert (moved > 1e-4) == agent_embedding


def test_layout_errors_name_what_is_wrong(vec_env):
    action_space = vec_env.action_space
    with pytest.raises(ValueError, match="Dict observation"):
        CompassPolicy(spaces.Box(0, 1, (3,)), action_space, constant_lr)
    partial = spaces.Dict({k: v for k, v in vec_env.observation_space.spaces.items() if k != "state"})
    with pytest.raises(ValueError, match="lacks \\['state'\\]"):
        CompassPolicy(partial, action_space, constant_lr)
    wrong_graph = spaces.Dict({**vec_env.observation_space.spaces, "node_graph": spaces.Box(0, 1, (30, 7))})
    with pytest.raises(ValueError, match="node_graph"):
        CompassPolicy(wrong_graph, action_space, constant_lr)
    with pytest.raises(ValueError, match="action_space"):
        CompassPolicy(vec_env.observation_space, spaces.Discrete(3), constant_lr)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(d_model=30, n_heads=4), "divisible"),
        (dict(d_model=0), "d_model"),
        (dict(n_layers=True), "n_layers"),
        (dict(presence="False"), "presence must be True or False"),
        (dict(agent_embedding=1), "agent_embedding must be True or False"),
        (dict(n_layers=0), "n_layers"),
        (dict(ff_dim=-1), "ff_dim"),
        (dict(use_sde=True), "use_sde"),
    ],
)
def test_bad_sizes_fail_at_construction(vec_env, kwargs, match):
    with pytest.raises(ValueError, match=match):
        CompassPolicy(vec_env.observation_space, vec_env.action_space, constant_lr, **kwargs)


def test_unknown_keyword_is_named(vec_env):
    with pytest.raises(TypeError, match="d_modle"):
        CompassPolicy(vec_env.observation_space, vec_env.action_space, constant_lr, d_modle=64)


def test_the_policy_reads_the_envs_laplacian_encoding_width():
    from compass_sb3.envs.graph import LAPLACIAN_ENCODING_DIM as ENV_DIM
    from compass_sb3.policies.layout import LAPLACIAN_ENCODING_DIM as POLICY_DIM

    assert ENV_DIM == POLICY_DIM  # the policy reads the env's layout without importing the simulator


def test_the_observed_nearest_agent_distance_is_zero_exactly_at_the_agents_nodes(vec_env):
    obs = vec_env.reset()
    for _ in range(4):
        tensors = obs_as_tensor(obs, "cpu")
        present = (tensors["node_graph"][..., -1] == 0).float()
        nodes = vec_env.get_attr("agent_nodes")[0]
        expected = torch.zeros(SMALL["n_nodes"])
        expected[list(nodes)] = 1.0
        torch.testing.assert_close(present[0].float(), expected)
        obs, *_ = vec_env.step(np.array([np.flatnonzero(mask)[0] for mask in obs["action_mask"]]))


@pytest.mark.parametrize("nearest_agent_distance", [True, False])
def test_only_the_distance_tells_a_no_presence_actor_where_the_team_stands(vec_env, batch, nearest_agent_distance):
    policy = make_policy(vec_env, presence=False, nearest_agent_distance=nearest_agent_distance)
    moved = {key: value.clone() for key, value in batch.items()}
    moved["node_history"][..., -1] = 1.0 - moved["node_history"][..., -1]  # presence flags of other nodes
    moved["node_graph"][..., -1] = moved["node_graph"][..., -1].flip(-1)  # distances of a team elsewhere
    with torch.no_grad():
        logits, _ = policy.logits_and_values(batch)
        moved_logits, _ = policy.logits_and_values(moved)
    if nearest_agent_distance:
        assert not torch.allclose(logits, moved_logits)
    else:
        torch.testing.assert_close(logits, moved_logits, rtol=0, atol=0)


def test_neighbour_mean_pooling_ignores_padding():
    from compass_sb3.policies.networks import NeighbourMeanPooling

    torch.manual_seed(0)
    pooling = NeighbourMeanPooling(d_model=2, n_layers=1)
    nodes = torch.tensor([[[1.0, 0.0], [2.0, 1.0], [6.0, -1.0]]])
    # Node 0's neighbours are 1 and 2, then padding (its own index); nodes 1 and 2 have node 0 only.
    neighbors = torch.tensor([[[1, 2, 0, 0], [0, 1, 1, 1], [0, 2, 2, 2]]])
    means = torch.stack([nodes[0].mean(0), nodes[0, [0, 1]].mean(0), nodes[0, [0, 2]].mean(0)])[None]
    with torch.no_grad():
        expected = pooling.norms[0](nodes + torch.relu(pooling.layers[0](means)))
        torch.testing.assert_close(pooling(nodes, neighbors), expected)


@pytest.mark.parametrize("presence", [True, False])
def test_projected_temporal_attention_equals_attention_over_the_embedded_history(vec_env, presence):
    """The factored computation (keys and values never formed per slot) against the direct one, with padded slots."""
    policy = make_policy(vec_env, presence=presence)
    encoder = policy.networks[0].encoder
    obs = vec_env.reset()
    obs, *_ = vec_env.step(np.array([np.flatnonzero(mask)[0] for mask in obs["action_mask"]]))
    batch = obs_as_tensor(obs, "cpu")
    assert 0 < batch["history_mask"].sum() < batch["history_mask"].numel()  # some slots are padding
    history, coordinates = batch["node_history"], batch["node_graph"][..., :2]
    results = []
    for factored in (True, False):
        policy.zero_grad()
        if factored:
            out = encoder.temporal.forward_projected(encoder.input_projection, history, coordinates,
                                                     batch["history_mask"])  # fmt: skip
        else:
            out = encoder.temporal(encoder.input_projection(history, coordinates), batch["history_mask"])
        (out * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
        results.append((out.detach(), [p.grad.clone() for p in encoder.parameters() if p.grad is not None]))
    (factored_out, factored_grads), (direct_out, direct_grads) = results
    torch.testing.assert_close(factored_out, direct_out, rtol=1e-5, atol=1e-5)
    assert len(factored_grads) == len(direct_grads) > 0
    for factored_grad, direct_grad in zip(factored_grads, direct_grads, strict=True):
        torch.testing.assert_close(factored_grad, direct_grad, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("scope", ["graph", "neighbours"])
def test_node_attention_layer_trains_as_torchs_transformer_layer(vec_env, batch, scope):
    policy = make_policy(vec_env, spatial_attention_scope=scope)
    layer = policy.networks[0].encoder.spatial.layers[0]
    reference = torch.nn.TransformerEncoderLayer(32, 2, 64, dropout=0.0, batch_first=True)
    reference.load_state_dict(layer.state_dict())
    nodes = torch.randn(2, SMALL["n_nodes"], 32)
    mask = neighbour_attention_mask(batch["graph_neighbors"][::3].long(), 2) if scope == "neighbours" else None
    grads = []
    for module in (layer, reference):
        module.train()
        module.zero_grad()
        out = module(nodes, src_mask=mask)
        out.square().sum().backward()
        grads.append((out.detach(), [p.grad.clone() for p in module.parameters()]))
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=1e-6, atol=1e-6)
    for ours, theirs in zip(grads[0][1], grads[1][1], strict=True):
        torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"spatial_attention_scope": "neighbours"}, {"n_layers": 2}, {"spatial_attention": False},
     {"presence": False, "nearest_agent_distance": False}],
)  # fmt: skip
def test_embeddings_of_chosen_nodes_equal_the_full_encoders_at_those_nodes(vec_env, batch, kwargs):
    """``encoder(obs, at)`` (the last spatial layer and the output layer on the chosen rows only) gives what the full
    encoder gives at those nodes, with the same gradients, repeated nodes included."""
    policy = make_policy(vec_env, **kwargs)
    encoder = policy.networks[0].encoder
    team = {key: batch[key][:: SMALL["n_agents"]] for key in TEAM_KEYS}
    # each team's agents' own nodes and neighbours, as the policy reads them (the padding repeats nodes)
    at = torch.cat([batch["agent_node"], batch["neighbors"]], dim=1).long().reshape(len(team["node_graph"]), -1)
    weights = torch.linspace(-1, 1, at.numel() * TINY_NET["d_model"]).reshape(*at.shape, -1)
    results = []
    for chosen in (True, False):
        policy.zero_grad()
        nodes = encoder(team, at=at) if chosen else gather_nodes(encoder(team), at)
        (nodes * weights).sum().backward()
        results.append((nodes.detach(), [p.grad.clone() for p in encoder.parameters() if p.grad is not None]))
    (chosen_nodes, chosen_grads), (full_nodes, full_grads) = results
    torch.testing.assert_close(chosen_nodes, full_nodes, rtol=1e-5, atol=1e-6)
    assert len(chosen_grads) == len(full_grads) > 0
    for chosen_grad, full_grad in zip(chosen_grads, full_grads, strict=True):
        torch.testing.assert_close(chosen_grad, full_grad, rtol=1e-4, atol=1e-5)
    with torch.no_grad():  # inference: the full encoder takes torch's fused Transformer layer there
        policy.eval()
        torch.testing.assert_close(encoder(team, at=at), gather_nodes(encoder(team), at), rtol=1e-5, atol=1e-6)
