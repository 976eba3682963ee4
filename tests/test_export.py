"""compass export: the ONNX actor, run by onnxruntime, equals the torch policy on real observations of every size."""

import json
import re
import shutil
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from compass_sb3 import CompassPPO, make_vec_env
from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.export import (
    ACTOR_OUTPUT,
    METADATA_NETWORK,
    METADATA_POLICY,
    actor_input_names,
    export_actor,
    main,
)
from compass_sb3.policies.layout import REQUIRED_KEYS

SHIPPED = Path(__file__).parents[1] / "models" / "compass_k200_m3.zip"
# The fresh models' setting: N and the history fix the network's input widths; K and k vary in the checks.
SMALL = dict(n_nodes=40, k_neighbors=6, n_agents=2, n_targets=2, budget=4)
TINY_NET = dict(d_model=16, n_heads=2)
GRAPH_SIZES = (100, 200, 400)
COMMUNICATIONS = ("shared", "none")
DECISIONS = 3  # the reset's and two steps' observations of each episode
# Every switch of the actor beside the defaults, in two models (each export takes tens of seconds here).
SWITCHES = dict(presence=False, nearest_agent_distance=False, temporal_attention=False,
                spatial_attention_scope="neighbours", agent_embedding=True, n_layers=2)  # fmt: skip
PER_AGENT = dict(spatial_attention=False, share_parameters=False, centralized_critic=False)
EXPORTED_AGENT = 1
TOLERANCE = 1e-4
# numpy dtype names as onnxruntime prints the input types
ONNX_TYPES = {"float16": "float16", "float32": "float", "int8": "int8", "int16": "int16", "int64": "int64"}


def fresh_model(**policy_kwargs) -> CompassPPO:
    """An untrained ``CompassPPO`` of the small setting."""
    env = make_vec_env(1, SMALL, seed=0)
    return CompassPPO(
        "CompassPolicy", env, n_steps=4, batch_size=8, seed=0, policy_kwargs={**TINY_NET, **policy_kwargs}
    )


def session(path: Path) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def decisions(seed: int = 0, **env_kwargs) -> list[dict[str, dict[str, np.ndarray]]]:
    """The per-agent observations of the first ``DECISIONS`` team decisions of an episode (random valid moves)."""
    env = persistent_monitoring_v0.parallel_env(**env_kwargs)
    rng = np.random.default_rng(seed)
    observations, _ = env.reset(seed=seed)
    result = [observations]
    while len(result) < DECISIONS:
        moves = {agent: int(rng.choice(np.flatnonzero(obs["action_mask"]))) for agent, obs in observations.items()}
        observations = env.step(moves)[0]
        result.append(observations)
    env.close()
    return result


def stacked(observations: dict[str, dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    """One team's observations as a batch of tensors, one row per agent (as ``CompassPPO.act`` stacks them)."""
    agents = list(observations)
    return {key: torch.as_tensor(np.stack([observations[a][key] for a in agents])) for key in observations[agents[0]]}


def torch_logits(model: CompassPPO, observations: dict[str, dict[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The torch policy's masked logits and its distribution's logits (log-probabilities), one row per agent."""
    model.policy.set_training_mode(False)
    with torch.no_grad():
        batch = stacked(observations)
        logits, _ = model.policy.logits_and_values(batch, with_values=False)
        log_probs = model.policy.get_distribution(batch).distribution.logits
    return logits.numpy(), log_probs.numpy()


def metadata(path: Path) -> dict[str, str]:
    return {prop.key: prop.value for prop in onnx.load(path).metadata_props}


def log_softmax(logits: np.ndarray) -> np.ndarray:
    shifted = logits - logits.max(-1, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(-1, keepdims=True))


def assert_matches_torch(runner: ort.InferenceSession, model: CompassPPO, observations, agents=None) -> None:
    """Each agent's logits from the file (batch 1) equal the torch policy's on its valid moves, masked ones below."""
    names = [node.name for node in runner.get_inputs()]
    reference, reference_log_probs = torch_logits(model, observations)
    for row, (agent, obs) in enumerate(observations.items()):
        if agents is not None and agent not in agents:
            continue
        (logits,) = runner.run([ACTOR_OUTPUT], {name: obs[name][None] for name in names})
        valid = obs["action_mask"].astype(bool)
        assert logits.shape == (1, len(valid)) and valid.any()
        np.testing.assert_allclose(logits[0, valid], reference[row, valid], rtol=0, atol=TOLERANCE, err_msg=agent)
        np.testing.assert_allclose(
            log_softmax(logits[0])[valid], reference_log_probs[row, valid], rtol=0, atol=TOLERANCE, err_msg=agent
        )
        if not valid.all():
            assert logits[0, ~valid].max() < logits[0, valid].min()


class Exports:
    """Fresh models of each switch set and the ONNX file of each (the per-agent one: agent 1's network), each built
    on first use (an export takes tens of seconds: the default run exports only what its tests read)."""

    SWITCH_SETS = {"default": {}, "switches": SWITCHES, "per_agent": PER_AGENT}

    def __init__(self, folder):
        self.folder = folder
        self.built: dict[str, tuple] = {}

    def __getitem__(self, name):
        if name not in self.built:
            model = fresh_model(**self.SWITCH_SETS[name])
            agent_id = EXPORTED_AGENT if name == "per_agent" else None
            self.built[name] = model, export_actor(model, self.folder / f"{name}.onnx", agent_id=agent_id)
        return self.built[name]


class Part:
    """The models (0) or the files (1) of :class:`Exports`, indexed by switch set."""

    def __init__(self, exports, index):
        self.exports, self.index = exports, index

    def __getitem__(self, name):
        return self.exports[name][self.index]

    def items(self):
        return [(name, self[name]) for name in Exports.SWITCH_SETS]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    exports = Exports(tmp_path_factory.mktemp("export"))
    return Part(exports, 0), Part(exports, 1)


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    """The shipped model and its file, written by the command."""
    folder = tmp_path_factory.mktemp("shipped")
    main([str(SHIPPED), "--out", str(folder / "policy.onnx")])
    return CompassPPO.load(SHIPPED, device="cpu"), folder / "policy.onnx"


@pytest.mark.parametrize("communication", COMMUNICATIONS)
def test_fresh_model_equals_torch_at_every_graph_size(exported, communication):
    models, files = exported
    runner = session(files["default"])
    for n_nodes in GRAPH_SIZES:
        for observations in decisions(**{**SMALL, "n_nodes": n_nodes, "communication": communication}):
            assert_matches_torch(runner, models["default"], observations)
    # another neighbour count A = 2 k: the move axis is dynamic too
    for observations in decisions(**{**SMALL, "n_nodes": 100, "k_neighbors": 3, "communication": communication}):
        assert next(iter(observations.values()))["action_mask"].shape == (6,)
        assert_matches_torch(runner, models["default"], observations)


@pytest.mark.parametrize("communication", COMMUNICATIONS)
def test_shipped_model_equals_torch_at_every_graph_size(shipped, communication):
    model, path = shipped
    runner = session(path)
    for n_nodes in GRAPH_SIZES:
        for observations in decisions(seed=1, n_nodes=n_nodes, communication=communication, budget=DECISIONS):
            assert_matches_torch(runner, model, observations)


@pytest.mark.slow
@pytest.mark.parametrize("communication", COMMUNICATIONS)
def test_switches_equal_torch(exported, communication):
    models, files = exported
    runner = session(files["switches"])
    for observations in decisions(**{**SMALL, "n_nodes": 100, "communication": communication}):
        assert_matches_torch(runner, models["switches"], observations)


@pytest.mark.slow
def test_per_agent_file_holds_its_agents_network(exported):
    models, files = exported
    runner = session(files["per_agent"])
    exported_agent = f"agent_{EXPORTED_AGENT}"
    for communication in COMMUNICATIONS:
        for observations in decisions(**{**SMALL, "n_nodes": 100, "communication": communication}):
            assert_matches_torch(runner, models["per_agent"], observations, agents={exported_agent})
    # the other agent's torch network differs: the file is agent 1's, not the first network
    other = observations["agent_0"]
    names = [node.name for node in runner.get_inputs()]
    (logits,) = runner.run([ACTOR_OUTPUT], {name: other[name][None] for name in names})
    reference, _ = torch_logits(models["per_agent"], observations)
    valid = other["action_mask"].astype(bool)
    assert np.abs(logits[0, valid] - reference[0, valid]).max() > 1e-3
    assert metadata(files["per_agent"])[METADATA_NETWORK] == str(EXPORTED_AGENT)
    assert metadata(files["default"])[METADATA_NETWORK] == "shared"


def test_batch_axis_runs_a_team_at_once(exported):
    models, files = exported
    runner = session(files["default"])
    observations = decisions(**{**SMALL, "n_nodes": 100})[-1]
    names = [node.name for node in runner.get_inputs()]
    batch = {name: np.stack([obs[name] for obs in observations.values()]) for name in names}
    (logits,) = runner.run([ACTOR_OUTPUT], batch)
    for row, obs in enumerate(observations.values()):
        (single,) = runner.run([ACTOR_OUTPUT], {name: obs[name][None] for name in names})
        np.testing.assert_allclose(logits[row], single[0], rtol=0, atol=1e-5)


@pytest.mark.slow
def test_inputs_are_the_observation_keys_the_actor_reads(exported, shipped):
    models, files = exported
    models, files = {**dict(models.items()), "shipped": shipped[0]}, {**dict(files.items()), "shipped": shipped[1]}
    base = ("node_history", "history_mask", "node_graph", "agent_node", "neighbors", "action_mask")
    with_neighbours = (*base[:3], "graph_neighbors", *base[3:])
    expected = {
        "default": base,
        "shipped": base,
        "per_agent": with_neighbours,
        "switches": (*with_neighbours[:4], "agent_id", *with_neighbours[4:]),
    }
    for name, path in files.items():
        graph = onnx.load(path).graph
        names = [node.name for node in graph.input]
        assert names == list(expected[name]) == list(actor_input_names(models[name].policy))
        assert [node.name for node in graph.output] == [ACTOR_OUTPUT]
        space = models[name].observation_space
        for node in session(path).get_inputs():
            assert node.shape[0] == "batch" and len(node.shape) == 1 + len(space[node.name].shape)
            assert (node.shape[1] == "n_nodes") == (node.name in ("node_history", "node_graph", "graph_neighbors"))
            assert node.type == f"tensor({ONNX_TYPES[space[node.name].dtype.name]})"
        assert session(path).get_outputs()[0].shape == ["batch", "n_actions"]
        assert json.loads(metadata(path)[METADATA_POLICY])["share_parameters"] == (name != "per_agent")


def altered(key: str, batch: dict[str, torch.Tensor], n_agents: int) -> torch.Tensor:
    """``batch[key]`` changed so that a reader of it must see the difference."""
    value = batch[key]
    if key == "agent_id":
        return (value + 1) % n_agents
    if key == "agent_node":
        return (value + 1) % batch["node_history"].shape[1]
    if key in ("graph_neighbors", "neighbors"):
        return value.roll(1, dims=1)
    if key == "action_mask":
        return torch.cat([torch.zeros_like(value[:, :1]), value[:, 1:]], dim=1)  # the nearest neighbour: always valid
    if key == "history_mask":
        return torch.ones_like(value)  # the reset's observation holds one slot
    return value + torch.randn_like(value.float()).to(value.dtype)


@pytest.mark.parametrize("name", ["default", "switches", "per_agent"])
def test_actor_reads_exactly_its_inputs(name):
    """Changing a key the file takes changes the torch logits, changing any other leaves them as they are."""
    torch.manual_seed(0)
    model = {"default": fresh_model, "switches": lambda: fresh_model(**SWITCHES),
             "per_agent": lambda: fresh_model(**PER_AGENT)}[name]()  # fmt: skip
    batch = stacked(decisions(**{**SMALL, "n_nodes": 60})[0])
    inputs = actor_input_names(model.policy)
    with torch.no_grad():
        reference, _ = model.policy.logits_and_values(batch, with_values=False)
        for key in REQUIRED_KEYS:
            logits, _ = model.policy.logits_and_values(
                {**batch, key: altered(key, batch, SMALL["n_agents"])}, with_values=False
            )
            changed = not torch.equal(logits, reference)
            # a per-agent model's torch policy picks its network by agent_id; the file has one network, no such input
            reads = key in inputs or (name == "per_agent" and key == "agent_id")
            assert changed == reads, key


def exit_line(argv: list[str]) -> str:
    """The message ``compass export`` exits with, checked to be one line."""
    with pytest.raises(SystemExit) as exited:
        main(argv)
    assert "\n" not in str(exited.value), exited.value
    return str(exited.value)


def test_errors_are_one_line(tmp_path):
    out = tmp_path / "policy.onnx"
    message = exit_line([str(tmp_path / "none.zip"), "--out", str(out)])
    assert re.match(r"^compass export: error: model_path: no such model file .*none\.zip$", message)
    import gymnasium
    from stable_baselines3 import PPO

    PPO("MlpPolicy", gymnasium.make("CartPole-v1"), n_steps=8, batch_size=8).save(tmp_path / "cartpole.zip")
    # refused by the model-file check before anything is unpickled: its policy is not this plugin's
    message = exit_line([str(tmp_path / "cartpole.zip"), "--out", str(out)])
    assert re.match(r"^compass export: error: model_path: .*cartpole\.zip: data entry 'policy_c", message)
    fresh_model(**PER_AGENT).save(tmp_path / "per_agent.zip")
    message = exit_line([str(tmp_path / "per_agent.zip"), "--out", str(out)])
    assert message.startswith("compass export: error: agent_id must be an integer >= 0: the model has")
    message = exit_line([str(SHIPPED), "--out", str(out), "--agent-id", "0"])
    assert message.startswith("compass export: error: agent_id must be None: the model's agents share")
    assert sorted(path.name for path in tmp_path.iterdir()) == ["cartpole.zip", "per_agent.zip"]


def test_export_actor_refuses_a_folder_or_no_model_before_exporting(shipped, tmp_path):
    model, _ = shipped
    with pytest.raises(ValueError, match=r"^out_path \(--out\) must be the path of the .onnx file to write"):
        export_actor(model, tmp_path)
    for wrong in (None, 123, model.policy):
        with pytest.raises(ValueError, match=r"^model must be a CompassPPO model or the path of its .zip, got"):
            export_actor(wrong, tmp_path / "policy.onnx")
    assert list(tmp_path.iterdir()) == []


def test_written_atomically(shipped, tmp_path, monkeypatch):
    model, path = shipped
    assert [child.name for child in path.parent.iterdir()] == ["policy.onnx"]
    onnx.checker.check_model(onnx.load(path))
    out = tmp_path / "policy.onnx"
    shutil.copy(path, out)

    def save_half_then_fail(program, destination):  # a save cut short: the disk filled, say
        Path(destination).write_bytes(b"half an onnx file")
        raise OSError("No space left on device")

    monkeypatch.setattr(torch.onnx.ONNXProgram, "save", save_half_then_fail)
    with pytest.raises(OSError, match="No space left"):
        export_actor(model, out)
    assert out.read_bytes() == path.read_bytes()  # the earlier export stands
    assert [child.name for child in tmp_path.iterdir()] == ["policy.onnx"]  # no temporary left behind
