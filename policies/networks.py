"""The COMPASS spatio-temporal attention network (paper, Section IV-C), as torch modules.

``SpatioTemporalEncoder`` maps one observation to an embedding of every node; it depends only on what all agents
of a team decision share (the node history and the graph), so a team's agents can share one encoding.
``NeighbourAttentionActor`` and ``ValueHead`` read that embedding per agent.
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from compass_sb3.policies.layout import LAPLACIAN_ENCODING_DIM, ObservationLayout

# Attention logits are squashed to [-C, C] before masking (the clipping of attention-based routing policies,
# Kool et al. 2019, also used by the authors' STAMP), so that no move's probability collapses early in training.
LOGIT_CLIP = 10.0
# Masked moves get this logit: exp underflows to exactly 0, while softmax and entropy stay finite.
MASKED_LOGIT = -1e9
# What a node's spatial attention may read: every node of the graph (the paper's spatial encoder) or only itself and
# its graph neighbours (ours: the locality that the "No SpatialAttn" mean pooling builds in, docs/policy.md).
SPATIAL_ATTENTION_SCOPES = ("graph", "neighbours")


def masked_mean(values: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Mean of ``values`` over ``dim`` where ``mask`` (broadcastable, 1 = keep) is set."""
    mask = mask.to(values.dtype)
    return (values * mask).sum(dim) / mask.sum(dim).clamp(min=1.0)


class InputProjection(nn.Module):
    """Per-component embeddings of a history frame (GP features, presence, coordinates), summed into one.

    The paper embeds each component by its own projection and projects the concatenation; written as a sum of
    per-component projections (the same linear map), the coordinates, which do not change over the history, are
    embedded once per node.

    :param layout: the observation layout
    :param d_model: embedding size
    :param presence: embed the presence flag (False: the "No PresenceInfo" ablation drops it)
    """

    def __init__(self, layout: ObservationLayout, d_model: int, presence: bool) -> None:
        super().__init__()
        self.gp_features = layout.gp_features
        self.gp = nn.Sequential(nn.Linear(layout.gp_features, d_model), nn.ReLU(), nn.Linear(d_model, d_model))
        self.coordinates = nn.Sequential(nn.Linear(2, d_model), nn.ReLU(), nn.Linear(d_model, d_model, bias=False))
        # A scalar in [0, 1] (pooled 0/1 flags): a linear embedding suffices and costs K * H' * d, not K * H' * d^2.
        self.presence_flag = nn.Linear(1, d_model, bias=False) if presence else None

    def forward(self, node_history: torch.Tensor, coordinates: torch.Tensor) -> torch.Tensor:
        """(B, K, H', F) history and (B, K, 2) coordinates (any float dtype) to (B, K, H', d) float32 embeddings."""
        # Converting the slice (float16 in the buffer) gives the first layer a contiguous input in one pass.
        gp_features = node_history[..., : self.gp_features].float()
        embedded = self.gp(gp_features) + self.coordinates(coordinates.float()).unsqueeze(2)
        if self.presence_flag is not None:
            # The layer's product written out: a matrix product with an inner size of 1 is several times slower.
            flag = node_history[..., self.gp_features :].float()
            embedded = embedded + flag * self.presence_flag.weight[:, 0]
        return embedded

    def parts(
        self, node_history: torch.Tensor, coordinates: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The terms of ``forward``'s embedding before they are summed: the GP features' hidden layer (B, K, H', d),
        the node's term (coordinate embedding plus the second GP layer's bias, (B, K, d)) and the presence flags
        (B, K, H', 1) or None; ``forward`` is ``gp[2].weight @ hidden + node + presence_flag.weight * flags``."""
        hidden = torch.relu(self.gp[0](node_history[..., : self.gp_features].float()))
        node_term = self.coordinates(coordinates.float()) + cast(nn.Linear, self.gp[2]).bias
        flags = node_history[..., self.gp_features :].float() if self.presence_flag is not None else None
        return hidden, node_term, flags


class _SlotScores(torch.autograd.Function):
    """``bmm(slots, reads.transpose(1, 2))`` with a backward that forms the gradient of ``reads`` as (rows, heads, d):
    autograd's own forms that of the transposed view, (rows, d, heads), a product several times slower (measured)."""

    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, slots: torch.Tensor, reads: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(slots, reads)
        return torch.bmm(slots, reads.transpose(1, 2))

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        slots, reads = ctx.saved_tensors  # type: ignore[attr-defined]  # (saved by forward)
        return torch.bmm(grad, reads), torch.bmm(grad.transpose(1, 2), slots)


def slot_scores(slots: torch.Tensor, reads: torch.Tensor) -> torch.Tensor:
    """(rows, H', d) slots and (rows, heads, d) reads to their products (rows, H', heads).

    Without gradients (acting, export) it is the plain product."""
    if torch.is_grad_enabled() and (slots.requires_grad or reads.requires_grad):
        return cast(torch.Tensor, _SlotScores.apply(slots, reads))
    return torch.bmm(slots, reads.transpose(1, 2))


class TemporalEncoder(nn.Module):
    """Attention of each node's newest pooled step (query) over its pooled history (keys and values).

    Multi-head attention with one query per node, written out with broadcasting: for sequences of H' = 4 slots this
    is several times faster on CPU than ``nn.MultiheadAttention``'s fused kernel or batched matmuls (measured).

    :param d_model: embedding size
    :param n_heads: attention heads
    :param attention: False gives the "No TemporalAttn" ablation: a uniform average over the valid history
    """

    def __init__(self, d_model: int, n_heads: int, attention: bool) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.attention = attention
        if attention:
            self.query = nn.Linear(d_model, d_model)
            self.key_value = nn.Linear(d_model, 2 * d_model)
            self.out = nn.Linear(d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, history: torch.Tensor, history_mask: torch.Tensor) -> torch.Tensor:
        """(B, K, H', d) embeddings and (B, H') validity to (B, K, d)."""
        if not self.attention:
            return self.norm(masked_mean(history, history_mask[:, None, :, None], dim=2))
        batch, n_nodes, n_slots, d_model = history.shape
        head_dim = d_model // self.n_heads
        newest = history[:, :, -1]
        query = self.query(newest).reshape(batch, n_nodes, self.n_heads, head_dim)
        key, value = self.key_value(history).reshape(batch, n_nodes, n_slots, 2, self.n_heads, head_dim).unbind(3)
        # Products and sums over the short axes (broadcasting): batched matmuls of 1 x 16 matrices are far slower.
        scores = (query.unsqueeze(2) * key).sum(-1) * head_dim**-0.5  # (B, K, H', heads)
        scores = scores.masked_fill(history_mask[:, None, :, None] < 0.5, float("-inf"))
        fused = (scores.softmax(2).unsqueeze(-1) * value).sum(2).reshape(batch, n_nodes, d_model)
        return self.norm(newest + self.out(fused))

    def forward_projected(
        self, projection: InputProjection, node_history: torch.Tensor, coordinates: torch.Tensor,
        history_mask: torch.Tensor,
    ) -> torch.Tensor:  # fmt: skip
        """``forward(projection(node_history, coordinates), history_mask)``, computed without the history's embeddings.

        The same function and gradients up to float32 rounding, in about half the arithmetic. A slot's embedding is
        ``e_s = W2 h_s + c + p f_s`` (``h_s`` the GP features' hidden layer, ``c`` the node's coordinate embedding and
        the layer's bias, ``f_s`` the presence flag), and keys and values are linear in it, so:

        - a head's score ``q . (Wk e_s + bk)`` is ``(Wk W2)^T q . h_s + f_s q . Wk p`` plus a term that does not
          depend on the slot, which the softmax over the slots cancels;
        - a head's output ``sum_s a_s (Wv e_s + bv)`` is ``Wv W2 (sum_s a_s h_s) + (sum_s a_s f_s) Wv p + Wv c + bv``,
          as the weights ``a_s`` sum to 1.

        So the second GP layer runs on the newest slot only, and keys and values are never formed per slot: the
        per-slot work is two batched products of (H' x d) by (d x heads) per node.
        """
        if not self.attention:
            return self(projection(node_history, coordinates), history_mask)
        hidden, node_term, flags = projection.parts(node_history, coordinates)  # (B, K, H', d), (B, K, d), flags
        batch, n_nodes, n_slots, d_model = hidden.shape
        head_dim = d_model // self.n_heads
        rows, heads = batch * n_nodes, self.n_heads
        second = cast(nn.Linear, projection.gp[2])
        presence = None if projection.presence_flag is None else projection.presence_flag.weight[:, 0]
        newest = F.linear(hidden[:, :, -1], second.weight) + node_term  # (the bias is in node_term)
        if flags is not None and presence is not None:
            newest = newest + flags[:, :, -1] * presence
        query = self.query(newest).reshape(rows, heads, head_dim)
        w_key, w_value = self.key_value.weight.reshape(2, heads, head_dim, d_model).unbind()
        b_value = self.key_value.bias[d_model:]
        key_map = torch.matmul(w_key, second.weight)  # (heads, head_dim, d): Wk W2 per head
        value_map = torch.matmul(w_value, second.weight)
        slots = hidden.reshape(rows, n_slots, d_model)
        reads = torch.matmul(query.transpose(0, 1), key_map).transpose(0, 1)  # (rows, heads, d)
        scores = slot_scores(slots, reads)  # (rows, H', heads)
        if flags is not None and presence is not None:
            presence_key = torch.matmul(w_key, presence)  # (heads, head_dim)
            scores = scores + flags.reshape(rows, n_slots, 1) * (query * presence_key).sum(-1).unsqueeze(1)
        scores = scores * head_dim**-0.5
        scores = scores.masked_fill(history_mask.reshape(batch, 1, n_slots, 1).expand(batch, n_nodes, n_slots, 1)
                                    .reshape(rows, n_slots, 1) < 0.5, float("-inf"))  # fmt: skip
        weights = scores.softmax(1)
        pooled = torch.bmm(weights.transpose(1, 2), slots)  # (rows, heads, d): sum_s a_s h_s per head
        fused = torch.matmul(pooled.transpose(0, 1), value_map.transpose(1, 2)).transpose(0, 1)  # (rows, heads, hd)
        if flags is not None and presence is not None:
            presence_value = torch.matmul(w_value, presence)  # (heads, head_dim)
            pooled_flags = (weights * flags.reshape(rows, n_slots, 1)).sum(1)  # (rows, heads)
            fused = fused + pooled_flags.unsqueeze(-1) * presence_value
        constant = F.linear(node_term, w_value.reshape(d_model, d_model), b_value)
        fused = fused.reshape(batch, n_nodes, d_model) + constant
        return self.norm(newest + self.out(fused))


class NeighbourMeanPooling(nn.Module):
    """The "No SpatialAttn" ablation: each layer averages a node with its graph neighbours instead of attending.

    :param d_model: embedding size
    :param n_layers: rounds of pooling
    """

    def __init__(self, d_model: int, n_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(d_model, d_model) for _ in range(n_layers))
        self.norms = nn.ModuleList(nn.LayerNorm(d_model) for _ in range(n_layers))

    def forward(self, nodes: torch.Tensor, graph_neighbors: torch.Tensor) -> torch.Tensor:
        """(B, K, d) embeddings and (B, K, A) neighbour indices (padded with the node itself) to (B, K, d).

        Each node averages itself and its real neighbours (padding, which repeats the node's own index, is masked).
        """
        batch, n_nodes, n_actions = graph_neighbors.shape
        flat_index = graph_neighbors.reshape(batch, n_nodes * n_actions, 1)
        own = torch.arange(n_nodes, device=graph_neighbors.device)[None, :, None]
        real = (graph_neighbors != own).unsqueeze(-1).to(nodes.dtype)  # (B, K, A, 1)
        count = real.sum(2) + 1.0
        for linear, norm in zip(self.layers, self.norms, strict=True):
            gathered = nodes.gather(1, flat_index.expand(-1, -1, nodes.shape[-1]))
            gathered = gathered.reshape(batch, n_nodes, n_actions, -1)
            mean = (nodes + (gathered * real).sum(2)) / count
            nodes = norm(nodes + torch.relu(linear(mean)))
        return nodes


def neighbour_attention_mask(graph_neighbors: torch.Tensor, n_heads: int) -> torch.Tensor:
    """(B, K, A) neighbour indices to the (B * n_heads, K, K) mask of ``nn.MultiheadAttention``: True blocks.

    Each node may attend to itself and its graph neighbours (padding repeats the node's own index).
    """
    batch, n_nodes, _ = graph_neighbors.shape
    allowed = torch.eye(n_nodes, dtype=torch.bool, device=graph_neighbors.device).repeat(batch, 1, 1)
    allowed.scatter_(2, graph_neighbors, True)
    return (~allowed).repeat_interleave(n_heads, dim=0)


class NodeAttentionLayer(nn.TransformerEncoderLayer):
    """``nn.TransformerEncoderLayer`` (post-norm, no dropout) whose self-attention is written out where it trains.

    Inference takes torch's fused fast path as before. With gradients, ``nn.MultiheadAttention`` splits its packed
    projection by indexing, whose backward fills three zero tensors the size of all three projections; splitting with
    ``unbind`` gives the same forward (bit for bit, measured) and a backward without them. The parameters, and so the
    saved state, are those of the stock layer.
    """

    def _sa_block(
        self,
        x: torch.Tensor,
        attn_mask: torch.Tensor | None,
        key_padding_mask: torch.Tensor | None,
        is_causal: bool = False,
    ) -> torch.Tensor:
        if key_padding_mask is not None or is_causal or (attn_mask is not None and attn_mask.dtype == torch.bool):
            return super()._sa_block(x, attn_mask, key_padding_mask, is_causal)
        attention = self.self_attn
        batch, n_nodes, d_model = x.shape
        n_heads = attention.num_heads
        packed = F.linear(x, attention.in_proj_weight, attention.in_proj_bias)
        query, key, value = packed.view(batch, n_nodes, 3, n_heads, d_model // n_heads).permute(2, 0, 3, 1, 4).unbind()
        # the layer has turned a mask (B * heads, K, K) into an additive one (-inf where blocked)
        additive = None if attn_mask is None else attn_mask.view(batch, n_heads, n_nodes, n_nodes)
        fused = F.scaled_dot_product_attention(query, key, value, attn_mask=additive)
        return attention.out_proj(fused.transpose(1, 2).reshape(batch, n_nodes, d_model))

    def forward_at(self, x: torch.Tensor, index: torch.Tensor, blocked: torch.Tensor | None = None) -> torch.Tensor:
        """The layer's output ``forward(x)`` at the rows ``index`` (B, J) of ``x`` (B, K, d) only, as (B, J, d).

        Every row of ``x`` is still read as a key and a value, but the queries, the attention's output, the
        feed-forward block and the norms run on J rows instead of K: the actor and critic read a few nodes. The same
        function as ``forward`` (post-norm, no dropout, as ``SpatioTemporalEncoder`` builds the layer) up to float32
        rounding.

        :param x: (B, K, d) node embeddings
        :param index: (B, J) node indices (repeats allowed)
        :param blocked: None, or ``neighbour_attention_mask``'s (B * heads, K, K) mask (True blocks)
        """
        attention = self.self_attn
        batch, n_nodes, d_model = x.shape
        width = index.shape[1]
        n_heads = attention.num_heads
        head_dim = d_model // n_heads
        rows = x.gather(1, index.unsqueeze(-1).expand(-1, -1, d_model))
        w_query, w_key_value = attention.in_proj_weight.split([d_model, 2 * d_model])
        b_query, b_key_value = attention.in_proj_bias.split([d_model, 2 * d_model])
        query = F.linear(rows, w_query, b_query).view(batch, width, n_heads, head_dim).transpose(1, 2)
        key_value = F.linear(x, w_key_value, b_key_value).view(batch, n_nodes, 2, n_heads, head_dim)
        key, value = key_value.permute(2, 0, 3, 1, 4).unbind()
        allowed = None
        if blocked is not None:  # the rows of the queries kept, as SDPA's boolean mask (True takes part)
            by_head = blocked.view(batch, n_heads, n_nodes, n_nodes)
            allowed = ~by_head.gather(2, index[:, None, :, None].expand(-1, n_heads, -1, n_nodes))
        fused = F.scaled_dot_product_attention(query, key, value, attn_mask=allowed)
        rows = self.norm1(rows + attention.out_proj(fused.transpose(1, 2).reshape(batch, width, d_model)))
        return self.norm2(rows + self._ff_block(rows))


class SpatioTemporalEncoder(nn.Module):
    """Node embeddings ``e_final`` of one observation (paper Fig. 2: input projection, temporal, spatial encoders).

    :param layout: the observation layout
    :param d_model: embedding size
    :param n_heads: heads of the temporal and spatial attention
    :param n_layers: spatial Transformer layers (or pooling rounds without spatial attention)
    :param ff_dim: feed-forward width of the spatial Transformer
    :param presence: use the presence flag and the presence embedding
    :param nearest_agent_distance: append the distance to the nearest agent to the final embedding
    :param spatial_attention: Transformer over the nodes (False: mean pooling over graph neighbours)
    :param temporal_attention: attention over the history (False: uniform average)
    :param spatial_attention_scope: the nodes each node's spatial attention reads: "graph" (all nodes, the paper)
        or "neighbours" (itself and its graph neighbours, ours)
    """

    def __init__(
        self,
        layout: ObservationLayout,
        d_model: int,
        n_heads: int,
        n_layers: int,
        ff_dim: int,
        presence: bool,
        nearest_agent_distance: bool,
        spatial_attention: bool,
        temporal_attention: bool,
        spatial_attention_scope: str = "graph",
    ) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.spatial_attention_scope = spatial_attention_scope
        self.presence = presence
        self.nearest_agent_distance = nearest_agent_distance
        self.input_projection = InputProjection(layout, d_model, presence)
        self.temporal = TemporalEncoder(d_model, n_heads, temporal_attention)
        self.laplacian = nn.Linear(LAPLACIAN_ENCODING_DIM, d_model)
        self.presence_embedding = nn.Embedding(2, d_model) if presence else None
        if spatial_attention:
            layer = NodeAttentionLayer(d_model, n_heads, ff_dim, dropout=0.0, batch_first=True)
            self.spatial: nn.Module = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        else:
            self.spatial = NeighbourMeanPooling(d_model, n_layers)
        self.output = nn.Linear(d_model + int(nearest_agent_distance), d_model)

    def forward(self, obs: dict[str, torch.Tensor], at: torch.Tensor | None = None) -> torch.Tensor:
        """Observation tensors (batch first, in the observation's dtypes or as SB3 preprocesses them) to (B, K, d)
        node embeddings; each feature is converted to float32 where it is read.

        With ``at`` (B, J) node indices, only the embeddings of those nodes, (B, J, d): the same values up to float32
        rounding, in less arithmetic, as the last spatial layer and the output layer then run on J rows (the actor
        and critic read the agent's node and its neighbours, a third of the nodes at the paper's setting).
        """
        node_graph = obs["node_graph"]
        coordinates = node_graph[..., :2]
        laplacian = node_graph[..., 2 : 2 + LAPLACIAN_ENCODING_DIM].float()
        nearest_agent = node_graph[..., -1:].float()
        nodes = self.temporal.forward_projected(self.input_projection, obs["node_history"], coordinates,
                                                obs["history_mask"])  # fmt: skip
        nodes = nodes + self.laplacian(laplacian)
        if self.presence_embedding is not None:
            # An agent stands on a node now exactly where the distance to the nearest agent is 0 (the pooled presence
            # flag of the history averages the last frames and cannot say).
            present_now = (nearest_agent[..., 0] == 0).long()
            nodes = nodes + self.presence_embedding(present_now)
        if isinstance(self.spatial, NeighbourMeanPooling):
            nodes = self.spatial(nodes, obs["graph_neighbors"].long())
            if at is not None:
                nodes = gather_nodes(nodes, at)
        else:
            blocked = None
            if self.spatial_attention_scope == "neighbours":
                blocked = neighbour_attention_mask(obs["graph_neighbors"].long(), self.n_heads)
            if at is None:
                nodes = self.spatial(nodes, mask=blocked)
            else:
                *first_layers, last_layer = cast(list[NodeAttentionLayer], self.spatial.layers)
                for layer in first_layers:
                    nodes = layer(nodes, src_mask=blocked)
                nodes = last_layer.forward_at(nodes, at, blocked)
        if self.nearest_agent_distance:
            if at is not None:
                nearest_agent = gather_nodes(nearest_agent, at)
            nodes = torch.cat([nodes, nearest_agent], dim=-1)
        return self.output(nodes)


def gather_nodes(nodes: torch.Tensor, index: torch.Tensor, group: int = 1) -> torch.Tensor:
    """Embeddings at ``index`` (B, J) as (B, J, d), from ``nodes`` (B / group, K, d) shared by groups of rows.

    Row ``b`` of the batch reads the embeddings of its team ``b // group``; no per-row copy of ``nodes`` is made.
    """
    batch, width = index.shape
    team_index = index.long().reshape(batch // group, group * width, 1)
    picked = nodes.gather(1, team_index.expand(-1, -1, nodes.shape[-1]))
    return picked.reshape(batch, width, nodes.shape[-1])


class NeighbourAttentionActor(nn.Module):
    """Single-head attention of the agent's node over its neighbours; the scores are the move logits.

    :param d_model: embedding size
    :param n_agent_embeddings: with a positive count, a learned embedding of the agent's index (modulo the count) is
        added to the query, so that agents on one node can prefer different moves (0: none, as in the paper)
    """

    def __init__(self, d_model: int, n_agent_embeddings: int = 0) -> None:
        super().__init__()
        self.query = nn.Linear(d_model, d_model, bias=False)
        self.key = nn.Linear(d_model, d_model, bias=False)
        self.agent_embedding = nn.Embedding(n_agent_embeddings, d_model) if n_agent_embeddings else None
        self.scale = d_model**-0.5

    def forward(self, nodes: torch.Tensor, obs: dict[str, torch.Tensor], group: int = 1) -> torch.Tensor:
        """(B, A) logits, ``MASKED_LOGIT`` on the moves the action mask forbids (``group``: see ``gather_nodes``)."""
        here = gather_nodes(nodes, obs["agent_node"], group)
        return self.logits(here, gather_nodes(nodes, obs["neighbors"], group), obs)

    def logits(self, here: torch.Tensor, neighbours: torch.Tensor, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``forward`` from the embeddings of the agent's node (B, 1, d) and of its neighbours (B, A, d)."""
        if self.agent_embedding is not None:
            agent_index = obs["agent_id"].long().reshape(-1) % self.agent_embedding.num_embeddings
            here = here + self.agent_embedding(agent_index).unsqueeze(1)
        scores = (self.query(here) * self.key(neighbours)).sum(-1) * self.scale
        logits = LOGIT_CLIP * torch.tanh(scores)
        return logits.masked_fill(obs["action_mask"] < 0.5, MASKED_LOGIT)


class ValueHead(nn.Module):
    """State value from the agent's node embedding and, for a centralized critic, the env's ``state``.

    :param d_model: embedding size
    :param state_size: size of the centralized state, or 0 for a decentralized critic
    """

    def __init__(self, d_model: int, state_size: int) -> None:
        super().__init__()
        self.state_projection = nn.Linear(state_size, d_model) if state_size else None
        width = 2 * d_model if state_size else d_model
        self.mlp = nn.Sequential(nn.Linear(width, d_model), nn.ReLU(), nn.Linear(d_model, 1))

    def forward(self, nodes: torch.Tensor, obs: dict[str, torch.Tensor], group: int = 1) -> torch.Tensor:
        """(B, 1) values (``group``: see ``gather_nodes``)."""
        return self.value(gather_nodes(nodes, obs["agent_node"], group), obs)

    def value(self, here: torch.Tensor, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``forward`` from the embedding of the agent's node (B, 1, d)."""
        features = here.squeeze(1)
        if self.state_projection is not None:
            features = torch.cat([features, torch.relu(self.state_projection(obs["state"]))], dim=-1)
        return self.mlp(features)
