"""Where a trained model's spatial Transformer looks: how spread its attention is, and how much of it is local.

Runs the model (sampled moves) on episodes of the paper's setting (``--seed``, away from the evaluation seeds),
captures the input of each spatial Transformer layer, recomputes that layer's attention weights and prints, per layer
and head, for the rows of the nodes the agents stand on and for all rows:

- the entropy of the attention over the K nodes, as a fraction of a uniform spread's (log K);
- the mass on the node itself and its graph neighbours (uniform attention puts (1 + degree) / K there);
- the mass on the nodes an agent stands on (uniform: about M / K);
- the mass on the 10 nodes it attends to most.

A spread near 1 and a local mass near the uniform share mean that the layer pools over the whole graph rather than
over a node's surroundings, which is what the "No SpatialAttn" ablation's mean over graph neighbours does.

    python benchmarks/spatial_attention.py models/compass_k200_m3.zip --episodes 5
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.ppo import CompassPPO
from compass_sb3.registration import PAPER_SETTING
from compass_sb3.arguments import positive_int

# How many of the most-attended nodes the top-mass column sums (the degree of the paper's k-NN graph, k=10).
TOP_NODES = 10


def attention_rows(layer: torch.nn.TransformerEncoderLayer, nodes: torch.Tensor) -> torch.Tensor:
    """(H, K, K) attention weights of ``layer`` on the (1, K, d) embeddings it receives."""
    attention = layer.self_attn
    _, weights = attention(nodes, nodes, nodes, need_weights=True, average_attn_weights=False)
    return weights[0]


def row_statistics(weights: torch.Tensor, local: torch.Tensor, occupied: torch.Tensor) -> np.ndarray:
    """(H, K, 4): normalized entropy, local, occupied-node and top-node mass of (H, K, K) attention rows.

    ``local`` (K, K) marks each row's node and its graph neighbours, ``occupied`` (K,) the nodes agents stand on.
    """
    n_nodes = weights.shape[-1]
    entropy = -(weights * weights.clamp_min(1e-12).log()).sum(-1) / np.log(n_nodes)
    local_mass = (weights * local).sum(-1)
    occupied_mass = (weights * occupied).sum(-1)
    top_mass = weights.topk(TOP_NODES, dim=-1).values.sum(-1)
    return torch.stack([entropy, local_mass, occupied_mass, top_mass], dim=-1).numpy()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path, help="a CompassPPO .zip with spatial attention")
    parser.add_argument("--episodes", type=positive_int, default=5, help="episodes to run")
    parser.add_argument("--seed", type=int, default=300_000, help="seed of the first episode")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    model = CompassPPO.load(args.model, device="cpu")
    if not model.policy.spatial_attention:
        parser.error(f"model {args.model} has no spatial attention (spatial_attention=False)")
    if model.policy.spatial_attention_scope != "graph":
        parser.error(f"model {args.model} attends to graph neighbours only: its attention is local by construction")
    layers = model.policy.networks[0].encoder.spatial.layers
    captured: list[list[torch.Tensor]] = [[] for _ in layers]
    for index, layer in enumerate(layers):
        layer.register_forward_pre_hook(lambda _module, inputs, i=index: captured[i].append(inputs[0].detach()))

    env = persistent_monitoring_v0.parallel_env(**PAPER_SETTING)
    agent_rows: list[list[np.ndarray]] = [[] for _ in layers]
    all_rows: list[list[np.ndarray]] = [[] for _ in layers]
    uniform_local: list[float] = []
    uniform_occupied: list[float] = []
    for episode in range(args.episodes):
        torch.manual_seed(args.seed + episode)  # moves are sampled, as compass eval does
        observations, _ = env.reset(seed=args.seed + episode)
        # The graph is drawn at reset and fixed for the episode.
        neighbours = torch.as_tensor(observations[env.agents[0]]["graph_neighbors"]).long()  # (K, A), self-padded
        n_nodes = neighbours.shape[0]
        local = torch.zeros(n_nodes, n_nodes)
        local.scatter_(1, neighbours, 1.0)
        local.fill_diagonal_(1.0)
        uniform_local.append(float(local.sum(1).mean()) / n_nodes)
        while env.agents:
            agent_nodes = [int(observations[agent]["agent_node"][0]) for agent in env.agents]
            occupied = torch.zeros(n_nodes)
            occupied[agent_nodes] = 1.0
            uniform_occupied.append(float(occupied.sum()) / n_nodes)
            for store in captured:
                store.clear()
            actions = model.act(observations, deterministic=False)
            with torch.no_grad():
                for i, layer in enumerate(layers):
                    weights = attention_rows(layer, captured[i][0][:1])
                    stats = row_statistics(weights, local, occupied)
                    agent_rows[i].append(stats[:, agent_nodes])
                    all_rows[i].append(stats)
            observations, _, _, _, _ = env.step(actions)
    env.close()

    print(f"{args.model}: {args.episodes} episodes from seed {args.seed}, K={PAPER_SETTING['n_nodes']}")
    print(f"uniform attention: spread 1.000, local mass {np.mean(uniform_local):.3f}, "
          f"occupied mass {np.mean(uniform_occupied):.3f}, top-{TOP_NODES} mass "
          f"{TOP_NODES / PAPER_SETTING['n_nodes']:.3f}")  # fmt: skip
    print(f"layer head | rows         | spread | local mass | occupied mass | top-{TOP_NODES} mass")
    for i in range(len(layers)):
        for rows_name, rows in (("agents' node", agent_rows[i]), ("all nodes", all_rows[i])):
            stats = np.concatenate(rows, axis=1)  # (H, rows, 4)
            for head in range(stats.shape[0]):
                spread, local_mass, occupied_mass, top_mass = stats[head].mean(0)
                print(f"{i:5d} {head:4d} | {rows_name:12s} | {spread:6.3f} | {local_mass:10.3f} | "
                      f"{occupied_mass:13.3f} | {top_mass:11.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
