"""``compass export``: the actor of a trained ``CompassPPO`` model as an ONNX file, to run on board (docs/onboard.md).

::

    compass export models/compass_k200_m3.zip --out policy.onnx
    compass export models/stamp_star_no_communication_k200_m3.zip --agent-id 1 --out stamp_star_agent1.onnx

The file holds the encoder and the neighbour-attention actor of ``CompassPolicy`` (no critic, no ``state``). Its
inputs are the observation keys the actor reads (:func:`actor_input_names`), each one agent's observation with a
leading batch axis, in the dtypes of the model's observation space; its output ``logits`` (batch, A) are the masked
move logits of ``CompassPolicy.logits_and_values``. The batch, the graph size K and the neighbour count A are dynamic
axes, so one file serves every graph the torch policy serves. A model with one network per agent
(``share_parameters=False``, STAMP*) is exported one file per agent: ``agent_id`` picks the network.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import warnings
from pathlib import Path
from typing import Any

import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from torch import nn

from compass_sb3.envs.persistent_monitoring_v0 import MAX_NODES
from compass_sb3.files import atomic_path
from compass_sb3.policies import CompassPolicy
from compass_sb3.policies.compass_policy import CompassNetwork
from compass_sb3.policies.layout import REQUIRED_KEYS
from compass_sb3.validation import is_integer, require

ACTOR_OUTPUT = "logits"
# Observation keys every actor reads; graph_neighbors and agent_id only with some switches (actor_input_names).
ACTOR_KEYS = ("node_history", "history_mask", "node_graph", "agent_node", "neighbors", "action_mask")
# The dynamic axes of each input (axis: name); the pooled history length H' and the features stay as trained.
DYNAMIC_AXES = {
    "node_history": {0: "batch", 1: "n_nodes"},
    "history_mask": {0: "batch"},
    "node_graph": {0: "batch", 1: "n_nodes"},
    "graph_neighbors": {0: "batch", 1: "n_nodes", 2: "n_actions"},
    "agent_id": {0: "batch"},
    "agent_node": {0: "batch"},
    "neighbors": {0: "batch", 1: "n_actions"},
    "action_mask": {0: "batch", 1: "n_actions"},
}
# torch.export specialises axes of size 0 or 1, so the example observations have 2 rows.
EXAMPLE_BATCH = 2
# Keys of the file's metadata_props: the policy's switches (JSON) and the network exported ("shared" or an index).
METADATA_POLICY = "compass_sb3.policy_kwargs"
METADATA_NETWORK = "compass_sb3.network"


def actor_input_names(policy: CompassPolicy) -> tuple[str, ...]:
    """The observation keys the actor of ``policy`` reads, in the observation layout's order.

    ``graph_neighbors`` feeds the mean pooling (``spatial_attention=False``) and the neighbour-scoped attention mask;
    ``agent_id`` feeds the agent embedding. The network of a per-agent model is chosen at export, not by an input.
    """
    keys = set(ACTOR_KEYS)
    if not policy.spatial_attention or policy.spatial_attention_scope == "neighbours":
        keys.add("graph_neighbors")
    if policy.agent_embedding:
        keys.add("agent_id")
    return tuple(key for key in REQUIRED_KEYS if key in keys)


class CompassActor(nn.Module):
    """One network's encoder and actor, as a module of the actor's observation tensors (the exported graph).

    :param network: the ``CompassNetwork`` whose encoder and actor run (its critic is not used)
    :param input_names: the observation keys it reads (:func:`actor_input_names`)
    """

    def __init__(self, network: CompassNetwork, input_names: tuple[str, ...]) -> None:
        super().__init__()
        self.encoder = network.encoder
        self.actor = network.actor
        self.input_names = input_names

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, A) masked move logits of a batch of observations (the keys of ``input_names``, env dtypes)."""
        # As SB3's preprocess_obs does for Box spaces: every input to float32 (node indices stay exact below 2**24).
        floats = {key: obs[key].float() for key in self.input_names}
        return self.actor(self.encoder(floats), floats)


def load_compass_model(model_path: str | os.PathLike) -> BaseAlgorithm:
    """A ``CompassPPO`` model file loaded on the CPU, checked first (:func:`compass_sb3.model_files.load_model`: none
    of its pickled code runs); ``ValueError`` for a missing, unreadable or refused file.

    :param model_path: the ``.zip`` of a ``CompassPPO`` model
    """
    from compass_sb3.model_files import load_model

    path = Path(model_path)
    if not path.is_file():
        raise ValueError(f"model_path: no such model file {path}")
    try:
        return load_model(path, device="cpu")
    except ValueError as error:  # refused by the check (its message names the file and the entry), or by SB3's load
        raise ValueError(f"model_path: {error}") from None
    except (KeyError, TypeError, RuntimeError, OSError) as error:  # an SB3 zip, but not this plugin's
        reason = f"{type(error).__name__}: {error}"
        raise ValueError(f"model_path: {path} is not a CompassPPO model file ({reason})") from None


def compass_policy(model: BaseAlgorithm | str | os.PathLike) -> CompassPolicy:
    """The ``CompassPolicy`` of a model or model file; ``ValueError`` if its policy is another one."""
    algorithm = model if isinstance(model, BaseAlgorithm) else load_compass_model(model)
    policy = algorithm.policy
    if not isinstance(policy, CompassPolicy):
        raise ValueError(f"model: the policy must be a CompassPolicy, got {type(policy).__name__}")
    return policy


def network_index(policy: CompassPolicy, agent_id: int | None) -> int:
    """The network of ``policy`` that agent ``agent_id`` acts with: 0 if shared, else ``agent_id`` modulo their count.

    :param policy: the policy
    :param agent_id: None for a model whose agents share one network; the agent for ``share_parameters=False`` (as
        the torch policy picks it: agents beyond the trained team reuse the networks, index modulo their count)
    """
    if policy.share_parameters:
        require("agent_id", agent_id, agent_id is None, "None: the model's agents share one network")
        return 0
    n_networks = len(policy.networks)
    if agent_id is None or not is_integer(agent_id) or agent_id < 0:
        allowed = f"an integer >= 0: the model has one network per agent ({n_networks})"
        raise ValueError(f"agent_id must be {allowed}, got {agent_id!r}")
    return int(agent_id) % n_networks


def actor_module(policy: CompassPolicy, network: int) -> CompassActor:
    """A copy, in eval mode, of the encoder and actor of ``policy``'s network ``network`` (see ``network_index``)."""
    return CompassActor(copy.deepcopy(policy._network(network)), actor_input_names(policy)).eval()


def example_observation(policy: CompassPolicy, input_names: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """Zero observations of ``EXAMPLE_BATCH`` rows in the shapes and dtypes of the model's observation space."""
    example = {}
    for key in input_names:
        space = policy.observation_space[key]  # type: ignore[index]  # a Dict space (ObservationLayout checks it)
        example[key] = torch.zeros((EXAMPLE_BATCH, *space.shape), dtype=torch.from_numpy(space.sample()).dtype)
    return example


def export_actor(
    model: BaseAlgorithm | str | os.PathLike,
    out_path: str | os.PathLike,
    agent_id: int | None = None,
) -> Path:
    """Write the actor of a ``CompassPPO`` model as ONNX (torch's dynamo exporter), atomically; returns the path.

    :param model: a ``CompassPPO`` model or its ``.zip`` (loaded with :func:`load_compass_model`)
    :param out_path: the ``.onnx`` file to write
    :param agent_id: the agent whose network a per-agent model (``share_parameters=False``) exports; None otherwise
    """
    if not isinstance(model, (BaseAlgorithm, str, os.PathLike)):
        raise ValueError(f"model must be a CompassPPO model or the path of its .zip, got {type(model).__name__}")
    if not isinstance(out_path, (str, os.PathLike)) or Path(out_path).is_dir():
        shown = os.fspath(out_path) if isinstance(out_path, os.PathLike) else out_path
        raise ValueError(f"out_path (--out) must be the path of the .onnx file to write (not a folder), got {shown!r}")
    policy = compass_policy(model)
    network = network_index(policy, agent_id)
    actor = actor_module(policy, network)
    example = example_observation(policy, actor.input_names)
    # One Dim per axis name, shared by the inputs that carry it (K of node_history is K of node_graph).
    dims = {
        "batch": torch.export.Dim("batch", min=1),
        "n_nodes": torch.export.Dim("n_nodes", min=2, max=MAX_NODES),
        "n_actions": torch.export.Dim("n_actions", min=1, max=MAX_NODES - 1),
    }
    dynamic_shapes = {
        "obs": {key: {axis: dims[name] for axis, name in DYNAMIC_AXES[key].items()} for key in actor.input_names}
    }
    with torch.no_grad(), warnings.catch_warnings():
        # Raised once per input that shares an axis with another; the axes keep their names (the tests check them).
        warnings.filterwarnings("ignore", message="# The axis name", category=UserWarning)
        program = torch.onnx.export(
            actor,
            (),  # a trailing dict in args would be taken for keywords
            kwargs={"obs": example},
            dynamo=True,
            dynamic_shapes=dynamic_shapes,
            input_names=list(actor.input_names),
            output_names=[ACTOR_OUTPUT],
            verbose=False,
        )
    assert program is not None  # dynamo=True returns the ONNXProgram
    program.model.metadata_props[METADATA_POLICY] = json.dumps(policy_switches(policy), sort_keys=True)
    program.model.metadata_props[METADATA_NETWORK] = "shared" if policy.share_parameters else str(network)
    with atomic_path(Path(out_path)) as tmp:
        program.save(tmp)
    return Path(out_path)


def policy_switches(policy: CompassPolicy) -> dict[str, Any]:
    """The constructor keywords that shape the actor (stored in the file's metadata)."""
    keys = ("d_model", "n_heads", "n_layers", "ff_dim", "presence", "nearest_agent_distance", "spatial_attention",
            "temporal_attention", "spatial_attention_scope", "share_parameters", "agent_embedding")  # fmt: skip
    return {key: getattr(policy, key) for key in keys}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="compass export", description=__doc__.splitlines()[0].split(": ", 1)[1])
    parser.add_argument("model", type=Path, help="a CompassPPO model .zip")
    parser.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    parser.add_argument(
        "--agent-id", type=int, default=None, help="the agent of a per-agent model (share_parameters=False)"
    )
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        model = load_compass_model(args.model)
        path = export_actor(model, args.out, args.agent_id)
    except ValueError as error:  # a missing or foreign model file, another policy, a bad --agent-id
        raise SystemExit(f"compass export: error: {error}") from None
    print(f"wrote {path}: inputs {', '.join(actor_input_names(compass_policy(model)))}; output {ACTOR_OUTPUT}")


if __name__ == "__main__":
    main()
