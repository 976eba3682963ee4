"""``CompassPolicy``: an SB3 ``ActorCriticPolicy`` around the COMPASS spatio-temporal attention network.

The actor reads only what an agent observes on board (the node history of its belief, the graph, its own node
and moves); the critic also reads the env's centralized ``state``, which the actor never sees. Observations of the M
agents of one team decision share their node tensors, so the encoder runs once for them: whenever a batch holds
such groups (consecutive rows, as the vector env and ``CompassPPO``'s minibatches lay them out) and they really
are equal, the group is encoded once and its agents read the same node embeddings. The heads read only each agent's
node and its neighbours, so the encoder's last spatial layer and its output layer run on those nodes alone.
"""

from __future__ import annotations

from typing import Any, Literal, cast, overload

import torch
from gymnasium import spaces
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from compass_sb3.policies.layout import ObservationLayout, agents_from_state, targets_from_node_features
from compass_sb3.policies.networks import (
    SPATIAL_ATTENTION_SCOPES,
    NeighbourAttentionActor,
    SpatioTemporalEncoder,
    ValueHead,
)
from compass_sb3.validation import is_choice, is_integer, require

# Observation keys the encoder reads; equal across the agents of one team decision.
TEAM_KEYS = ("node_history", "history_mask", "node_graph", "graph_neighbors")


def row_bits(tensor: torch.Tensor) -> torch.Tensor:
    """The bytes of each row of ``tensor`` (B, ...), as (B, n) integers of 8 bytes where they divide evenly.

    Rows with equal bits give the encoder equal inputs; comparing them as wide integers is several times faster than
    comparing float16 values (measured).
    """
    raw = tensor.reshape(tensor.shape[0], -1).contiguous().view(torch.uint8)
    if raw.shape[-1] % 8 == 0 and raw.storage_offset() % 8 == 0:
        return raw.view(torch.int64)
    return raw


class CompassNetwork(nn.Module):
    """One encoder with its actor and critic heads (one per agent when parameters are not shared)."""

    def __init__(
        self, layout: ObservationLayout, encoder_kwargs: dict[str, Any], state_size: int, n_agent_embeddings: int
    ) -> None:
        super().__init__()
        self.encoder = SpatioTemporalEncoder(layout, **encoder_kwargs)
        self.actor = NeighbourAttentionActor(encoder_kwargs["d_model"], n_agent_embeddings)
        self.critic = ValueHead(encoder_kwargs["d_model"], state_size)


class CompassPolicy(ActorCriticPolicy):
    """Actor-critic policy with the COMPASS network and a centralized value input.

    :param observation_space: the env's per-agent Dict observation space
    :param action_space: the env's ``Discrete(A)`` action space
    :param lr_schedule: learning-rate schedule (given by the algorithm)
    :param d_model: embedding size of every layer
    :param n_heads: attention heads of the temporal and spatial encoders; must divide ``d_model``
    :param n_layers: spatial Transformer layers
    :param ff_dim: feed-forward width of the spatial Transformer (None: 2 * d_model)
    :param presence: use the agent-presence flag and embedding ("No PresenceInfo" ablation: False)
    :param nearest_agent_distance: append the distance to the nearest agent to the final node embedding (False
        with ``presence=False``: the actor cannot see where its teammates are, docs/policy.md)
    :param spatial_attention: Transformer over the nodes ("No SpatialAttn" ablation: False, neighbour mean pooling)
    :param temporal_attention: attention over the history ("No TemporalAttn" ablation: False, uniform average)
    :param spatial_attention_scope: the nodes each node's spatial attention reads: "graph" (all nodes, the paper) or
        "neighbours" (itself and its graph neighbours, ours; needs ``spatial_attention=True``)
    :param share_parameters: one network for all agents (STAMP*: False, one network per agent)
    :param centralized_critic: feed the env's ``state`` to the critic (STAMP*: False)
    :param agent_embedding: add a learned embedding of the agent's index to the actor's query (ours, not in the
        paper: agents of one shared network can then prefer different moves; in teams larger than the trained one,
        agents reuse the embeddings, index modulo M)
    :param use_sde: must be False (passed by SB3's on-policy algorithms)
    :param optimizer_class: optimizer
    :param optimizer_kwargs: optimizer keywords, excluding the learning rate
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        d_model: int = 64,
        n_heads: int = 4,
        n_layers: int = 1,
        ff_dim: int | None = None,
        presence: bool = True,
        nearest_agent_distance: bool = True,
        spatial_attention: bool = True,
        temporal_attention: bool = True,
        spatial_attention_scope: str = "graph",
        share_parameters: bool = True,
        centralized_critic: bool = True,
        agent_embedding: bool = False,
        use_sde: bool = False,
        optimizer_class: type[torch.optim.Optimizer] = torch.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        self.layout = ObservationLayout.from_space(observation_space)
        if not isinstance(action_space, spaces.Discrete) or action_space.n != self.layout.n_actions:
            raise ValueError(
                f"action_space must be Discrete({self.layout.n_actions}) to match the observation, got {action_space}"
            )
        for name, value in (("d_model", d_model), ("n_heads", n_heads), ("n_layers", n_layers)):
            require(name, value, is_integer(value) and value >= 1, "an integer >= 1")
        if d_model % n_heads:
            raise ValueError(f"d_model ({d_model}) must be divisible by n_heads ({n_heads})")
        require("ff_dim", ff_dim, ff_dim is None or (is_integer(ff_dim) and ff_dim >= 1), "None or an integer >= 1")
        if use_sde:
            raise ValueError("use_sde must be False: CompassPolicy acts in a discrete action space")
        switches = {"presence": presence, "nearest_agent_distance": nearest_agent_distance,
                    "spatial_attention": spatial_attention, "temporal_attention": temporal_attention,
                    "share_parameters": share_parameters, "centralized_critic": centralized_critic,
                    "agent_embedding": agent_embedding}  # fmt: skip
        for name, value in switches.items():
            require(name, value, isinstance(value, bool), "True or False")
        require(
            "spatial_attention_scope",
            spatial_attention_scope,
            is_choice(spatial_attention_scope, SPATIAL_ATTENTION_SCOPES),
            " or ".join(repr(scope) for scope in SPATIAL_ATTENTION_SCOPES),
        )
        if spatial_attention_scope != "graph" and not spatial_attention:
            raise ValueError(
                f"spatial_attention_scope={spatial_attention_scope!r} needs spatial_attention=True (without spatial "
                "attention each layer averages a node with its graph neighbours)"
            )
        self.d_model = d_model
        self.n_heads = n_heads
        self.n_layers = n_layers
        self.ff_dim = ff_dim if ff_dim is not None else 2 * d_model
        self.presence = presence
        self.nearest_agent_distance = nearest_agent_distance
        self.spatial_attention = spatial_attention
        self.temporal_attention = temporal_attention
        self.spatial_attention_scope = spatial_attention_scope
        self.share_parameters = share_parameters
        self.centralized_critic = centralized_critic
        self.agent_embedding = agent_embedding
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            ortho_init=False,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )

    def _encoder_kwargs(self) -> dict[str, Any]:
        return dict(
            d_model=self.d_model,
            n_heads=self.n_heads,
            n_layers=self.n_layers,
            ff_dim=self.ff_dim,
            presence=self.presence,
            nearest_agent_distance=self.nearest_agent_distance,
            spatial_attention=self.spatial_attention,
            temporal_attention=self.temporal_attention,
            spatial_attention_scope=self.spatial_attention_scope,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        encoder_kwargs = self._encoder_kwargs()
        state_size = self.layout.state_size if self.centralized_critic else 0
        n_networks = 1 if self.share_parameters else self.layout.n_agents
        n_agent_embeddings = self.layout.n_agents if self.agent_embedding else 0
        self.networks = nn.ModuleList(
            CompassNetwork(self.layout, encoder_kwargs, state_size, n_agent_embeddings) for _ in range(n_networks)
        )
        # Optimizer's own __init__ takes no lr, every optimizer class does (SB3's ActorCriticPolicy ignores it too)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        for unused in ("net_arch", "activation_fn", "ortho_init", "log_std_init", "squash_output", "full_std",
                       "use_expln", "features_extractor_class", "features_extractor_kwargs",
                       "share_features_extractor", "normalize_images"):  # fmt: skip
            data.pop(unused, None)
        data.update(
            **self._encoder_kwargs(),
            share_parameters=self.share_parameters,
            centralized_critic=self.centralized_critic,
            agent_embedding=self.agent_embedding,
        )
        return data

    # --------------------------------------------------------------------------------------- the network
    def team_groups(self, obs: dict[str, torch.Tensor]) -> int:
        """Size of the groups of consecutive rows that share their node tensors (bit for bit): M if every group does,
        else 1.

        M is read off the batch's ``state`` (4N + 2M + 1 wide), so a policy trained with one team size also groups
        the teams of another.
        """
        m = agents_from_state(obs["state"].shape[-1], targets_from_node_features(obs["node_history"].shape[-1]))
        batch = obs["node_history"].shape[0]
        if m == 1 or batch % m:
            return 1
        for key in TEAM_KEYS:
            grouped = row_bits(obs[key]).reshape(batch // m, m, -1)
            if not torch.equal(grouped, grouped[:, :1].expand_as(grouped)):
                return 1
        return m

    def _network(self, index: int) -> CompassNetwork:
        return cast(CompassNetwork, self.networks[index])  # _build fills the list with CompassNetworks

    def _network_outputs(
        self, network: CompassNetwork, obs: dict[str, torch.Tensor], with_values: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        group = self.team_groups(obs)
        # The nodes each agent's heads read, its own and its neighbours, as one row of node indices per team.
        read = torch.cat([obs["agent_node"], obs["neighbors"]], dim=1).long()  # (B, 1 + A)
        batch, width = read.shape
        # The first agent of each group, in the observation's dtypes: the encoder converts what it reads.
        team_obs = {key: obs[key][::group] for key in TEAM_KEYS}
        nodes = network.encoder(team_obs, at=read.reshape(batch // group, group * width)).reshape(batch, width, -1)
        here, neighbours = nodes[:, :1], nodes[:, 1:]
        values = network.critic.value(here, obs) if with_values else None
        return network.actor.logits(here, neighbours, obs), values

    # The overloads tell callers that the values are there unless they ask for none.
    @overload
    def logits_and_values(
        self, obs: PyTorchObs, with_values: Literal[True] = True
    ) -> tuple[torch.Tensor, torch.Tensor]: ...
    @overload
    def logits_and_values(self, obs: PyTorchObs, with_values: Literal[False]) -> tuple[torch.Tensor, None]: ...
    def logits_and_values(self, obs: PyTorchObs, with_values: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Move logits (B, A), masked, and values (B, 1) (None without ``with_values``) of per-agent observations.

        Acting needs no values, and the actor reads no size that depends on K or M, so a policy acts in graphs and
        teams of other sizes than it was trained on (agents beyond its networks reuse them, ``agent_id`` modulo).
        """
        # A dict of tensors: __init__ accepts only the env's Dict observation space. SB3's preprocessing (float32
        # for these Box spaces) is left to the encoder for the node tensors, which it reads once per team.
        obs = cast(dict[str, torch.Tensor], obs)
        per_agent = {key: value for key, value in obs.items() if key not in TEAM_KEYS}
        per_agent = cast(dict[str, torch.Tensor], preprocess_obs(per_agent, self.observation_space,
                                                                 normalize_images=False))  # fmt: skip
        obs = {**obs, **per_agent}
        if self.share_parameters:
            return self._network_outputs(self._network(0), obs, with_values)
        agent_id = obs["agent_id"].long().reshape(-1) % len(self.networks)
        batch = agent_id.shape[0]
        logits = obs["action_mask"].new_empty((batch, obs["action_mask"].shape[-1]))
        values = obs["action_mask"].new_empty((batch, 1)) if with_values else None
        for m in range(len(self.networks)):
            rows = torch.nonzero(agent_id == m).reshape(-1)
            if len(rows):
                subset = {key: value[rows] for key, value in obs.items()}
                logits[rows], subset_values = self._network_outputs(self._network(m), subset, with_values)
                if values is not None and subset_values is not None:  # both there with with_values, else neither
                    values[rows] = subset_values
        return logits, values

    # -------------------------------------------------------------------------------------- SB3 interface
    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        logits, values = self.logits_and_values(obs)
        distribution = self._distribution(logits)
        actions = distribution.get_actions(deterministic=deterministic)
        return actions, values, distribution.log_prob(actions)

    def evaluate_actions(
        self, obs: PyTorchObs, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        logits, values = self.logits_and_values(obs)
        distribution = self._distribution(logits)
        return values, distribution.log_prob(actions), distribution.entropy()

    def _distribution(self, logits: torch.Tensor) -> CategoricalDistribution:
        # categorical: __init__ accepts only a Discrete action space
        return cast(CategoricalDistribution, self.action_dist).proba_distribution(action_logits=logits)

    def get_distribution(self, obs: PyTorchObs) -> CategoricalDistribution:
        logits, _ = self.logits_and_values(obs, with_values=False)
        return self._distribution(logits)

    def predict_values(self, obs: PyTorchObs) -> torch.Tensor:
        return self.logits_and_values(obs)[1]

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> torch.Tensor:
        return self.get_distribution(observation).get_actions(deterministic=deterministic)
