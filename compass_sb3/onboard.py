"""One robot's belief and policy: its own position, sensing and its teammates' messages in, its next waypoint out.

An :class:`OnboardAgent` is what runs on one robot of the team (docs/onboard.md, The per-robot loop). It holds

- the mission's graph (:class:`~compass_sb3.envs.graph.Graph`: nodes, edges, shortest paths, Laplacian encoding),
  given to it at the start, as the simulator drew it (a robot does not resample or recompute it);
- its own GP belief, a :class:`~compass_sb3.envs.belief.TargetBeliefs` recording measurements through
  ``compass_sb3.envs.observation``, the code the env records its own with;
- its policy: an exported actor (``compass export``, run with onnxruntime) or a ``CompassPPO`` model.

Every step it is told its own node and its own :class:`~compass_sb3.envs.observation.SensorReading`, and the clock
(the time at the step's end); :meth:`OnboardAgent.measure` turns them into its
:class:`~compass_sb3.messages.MeasurementMessage`, which it broadcasts. :meth:`OnboardAgent.decide` takes the messages
of its teammates for that step (each names its sender's node, which is how a robot learns where the others stand),
records the measurements its communication mode uses, builds its observation and returns its next
:class:`Waypoint`.

- ``communication="shared"``: it records its own and every received message's samples, merged as the env merges
  the team's, and places every teammate at the node its message names: its belief and observation equal the env's.
- ``"positions"``: it records only its own samples, and places its teammates from their messages.
- ``"none"`` (STAMP*): it records only its own samples and ignores messages.

A teammate whose message did not arrive is placed where its last message put it (nowhere before its first). Message
loss is what :func:`play_onboard_episode` measures (``drop``).
"""

from __future__ import annotations

import operator
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from compass_sb3.envs.graph import Graph
from compass_sb3.envs.observation import (
    NodeFeatures,
    ObservationSettings,
    SensorReading,
    agent_observation,
    graph_neighbors,
    merge_readings,
    read_only,
    record_reading,
)
from compass_sb3.envs.persistent_monitoring_v0 import EPISODE_METRICS, parallel_env
from compass_sb3.messages import MeasurementMessage, decode, reading_problem
from compass_sb3.policies.layout import fit_problem, targets_from_node_features
from compass_sb3.validation import is_integer, is_list, is_real, require

Observation = dict[str, np.ndarray]
# The metrics of the env that a belief has (the visits are the team's, counted by the simulator).
BELIEF_METRICS = ("avg_unc", "jsd", "rmse")


class MovePolicy(Protocol):
    """What an on-board agent needs of a policy: one observation in, the index of its move (into ``neighbors``)."""

    def __call__(self, observation: Observation) -> int:
        """The move of the agent whose observation this is."""
        ...


class OnnxPolicy:
    """An exported actor (``compass export``) run with onnxruntime; the move is the arg-max of its logits.

    :param path: the ``.onnx`` file
    :param threads: onnxruntime's intra-op threads (one: a robot's computer runs other work too)
    """

    # onnxruntime's names of the input element types the exported actor takes
    INPUT_DTYPES = {"tensor(float16)": np.float16, "tensor(float)": np.float32, "tensor(int8)": np.int8,
                    "tensor(int16)": np.int16, "tensor(int64)": np.int64}  # fmt: skip

    def __init__(self, path: str | os.PathLike, threads: int = 1) -> None:
        import onnxruntime

        self.path = Path(path)
        self.threads = threads
        if not self.path.is_file():
            raise ValueError(f"policy: no such ONNX file {self.path}")
        require("threads", threads, is_integer(threads) and threads >= 1, "an integer >= 1")
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        self.inputs = {node.name: self.INPUT_DTYPES[node.type] for node in self.session.get_inputs()}

    def __call__(self, observation: Observation) -> int:
        feed = {name: np.asarray(observation[name], dtype=dtype)[None] for name, dtype in self.inputs.items()}
        (logits,) = self.session.run(["logits"], feed)
        return int(np.argmax(logits[0]))


class ModelPolicy:
    """A ``CompassPPO`` model (torch) acting for one agent: ``model.act`` on its observation alone.

    :param model: the model (or anything with ``CompassPPO.act``'s signature)
    :param deterministic: take the most likely move (else draw it from torch's RNG)
    """

    def __init__(self, model: Any, deterministic: bool = True) -> None:
        self.model = model
        self.deterministic = deterministic

    def __call__(self, observation: Observation) -> int:
        return self.model.act({"agent": observation}, deterministic=self.deterministic)["agent"]


def load_policy(source: Any) -> MovePolicy:
    """A move policy from an ``.onnx`` file, a ``CompassPPO`` ``.zip`` (loaded on the CPU, one torch thread), a model
    with ``act`` or a :class:`MovePolicy` itself."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.suffix == ".onnx":
            return OnnxPolicy(path)
        if path.suffix == ".zip":
            import torch

            from compass_sb3.model_files import load_model

            torch.set_num_threads(1)
            return ModelPolicy(load_model(path, device="cpu"))
        raise ValueError(f"policy: a .onnx or a CompassPPO .zip file, got {path}")
    if hasattr(source, "act"):
        return ModelPolicy(source)
    if callable(source):
        return source
    raise ValueError(f"policy: a file, a model with act() or a callable, got {type(source).__name__}")


def check_policy_fits(policy: MovePolicy, settings: ObservationSettings) -> None:
    """Refuse, at construction, an exported actor or a model that reads another number of targets or history slots
    than ``settings`` give (the first decision would fail with onnxruntime's or torch's error).

    :param policy: the agent's policy (:func:`load_policy`); a callable of the user's is not checked
    :param settings: the mission's observation settings
    """
    if isinstance(policy, OnnxPolicy):
        shape = next((node.shape for node in policy.session.get_inputs() if node.name == "node_history"), None)
        if shape is None:
            raise ValueError(f"policy: {policy.path} has no node_history input: not an actor that compass export wrote")
        if not all(isinstance(d, int) for d in shape[2:]):
            return  # an actor with a dynamic history axis reads any
        trained = (targets_from_node_features(shape[3]), shape[2])
    elif isinstance(policy, ModelPolicy) and hasattr(getattr(policy.model, "policy", None), "layout"):
        trained = (policy.model.policy.layout.n_targets, policy.model.policy.layout.n_slots)
    else:
        return  # a callable of the user's: it reads what it reads
    problem = fit_problem(trained, (settings.n_targets, settings.n_slots), "mission")
    if problem is not None:
        raise ValueError(f"policy: {problem}")


def observation_settings(n_nodes: int, n_agents: int, **env_kwargs: Any) -> ObservationSettings:
    """The observation settings of ``persistent_monitoring_v0(n_nodes, n_agents, **env_kwargs)``: the env checks the
    keywords and fills in its defaults (it is built once for that, and not reset)."""
    return parallel_env(n_nodes=n_nodes, n_agents=n_agents, **env_kwargs).observation_settings()


@dataclass(frozen=True)
class Waypoint:
    """Where a robot goes next.

    :param action: the move, an index into its node's neighbours (the env's action)
    :param node: the neighbour it moves to
    :param xy: that node's coordinates in the unit square
    """

    action: int
    node: int
    xy: tuple[float, float]


class OnboardAgent:
    """One robot: its graph, its own belief, its observation and its policy (see the module docstring).

    :param graph: the mission's graph, as the simulator drew it
    :param agent_index: this robot's index m in the team
    :param policy: its policy (see :func:`load_policy`)
    :param settings: the env's observation settings (``env.observation_settings()`` or :func:`observation_settings`)
    """

    def __init__(self, graph: Graph, agent_index: int, policy: Any, settings: ObservationSettings) -> None:
        if not isinstance(graph, Graph):
            raise ValueError(f"graph must be the mission's Graph (env.graph), got {type(graph).__name__}")
        if not isinstance(settings, ObservationSettings):
            raise ValueError("settings must be the env's ObservationSettings (env.observation_settings() or "
                             f"observation_settings(...)), got {type(settings).__name__}")  # fmt: skip
        n_agents = settings.n_agents
        if not (is_integer(agent_index) and 0 <= agent_index < n_agents):
            raise ValueError(f"agent_index must be an integer in [0, n_agents - 1] = [0, {n_agents - 1}]")
        self.graph = graph
        self.agent_index = int(agent_index)
        self.policy = load_policy(policy)
        check_policy_fits(self.policy, settings)
        self.settings = settings
        self.belief = settings.new_belief()
        self.belief.set_query_points(graph.positions)
        self.features: NodeFeatures = settings.new_node_features(graph.n_nodes)
        self.features.reset(graph)
        self._neighbors_table = graph_neighbors(graph)
        # A robot has no centralized state; the actor does not read it (zeros of the width a torch policy expects).
        self._state = read_only(np.zeros(settings.state_size, dtype=np.float32))
        self.step = -1
        self.time = 0.0
        self.node = -1
        self.reading = SensorReading.empty(settings.n_targets)
        self.teammate_nodes: dict[int, int] = {}
        self.observation: Observation | None = None
        self._observed_step = -1

    def measure(self, step: int, time: float, node: int, reading: SensorReading) -> MeasurementMessage:
        """Take this step's own position and sensing; return the message to broadcast.

        :param step: the decision step (0 at the start, then one more after every move)
        :param time: the clock at the step's end (the team's common clock)
        :param node: the node where this robot stands
        :param reading: its sensing since the last step (the simulator's ``sensor_readings()``, or its own sensor's)
        """
        if step != self.step + 1:
            raise ValueError(f"step must be {self.step + 1} (the step after the last one measured), got {step}")
        require("time", time, is_real(time) and time >= self.time, f"a number >= the last step's time ({self.time})")
        require("node", node, is_integer(node) and 0 <= node < self.graph.n_nodes,
                f"a node of the graph, an integer in [0, {self.graph.n_nodes - 1}]")  # fmt: skip
        if not isinstance(reading, SensorReading):
            raise ValueError(f"reading must be a SensorReading, got {type(reading).__name__}")
        problem = reading_problem(reading)
        if problem is not None:
            raise ValueError(f"reading: {problem}")
        if reading.n_targets != self.settings.n_targets:
            raise ValueError(f"reading must cover {self.settings.n_targets} targets, got {reading.n_targets}")
        self.step, self.time, self.node, self.reading = step, float(time), int(node), reading
        return MeasurementMessage(self.agent_index, step, self.node, reading)

    def observe(self, messages: Iterable[MeasurementMessage | bytes] = ()) -> Observation:
        """Record this step's measurements and return this robot's observation (as the env's, ``state`` zero).

        :param messages: the teammates' messages received for this step (encoded or decoded); messages of another
            step, this robot's own and a sender's second are ignored
        """
        if self._observed_step == self.step:
            raise RuntimeError("observe() or decide() once per step, after measure()")
        received = self._this_steps_messages(messages)
        communication = self.settings.communication
        if communication != "none":
            self.teammate_nodes.update({message.sender: message.node for message in received})
        parts = [(self.agent_index, self.node, self.reading)]
        if communication == "shared":
            parts += [(message.sender, message.node, message.reading) for message in received]
        belief = self.belief
        belief.forget_before(self.time - belief.window)
        record_reading(belief, merge_readings(parts), self.settings.detection_position)
        observers = np.array([self.node, *self.teammate_nodes.values()], dtype=np.int64)
        view = self.features.update(self.settings.node_prediction(belief, self.time), observers)
        self.observation = agent_observation(
            self.graph, self._neighbors_table, self.agent_index, self.node, view, self._state
        )
        self._observed_step = self.step
        return self.observation

    def decide(self, messages: Iterable[MeasurementMessage | bytes] = ()) -> Waypoint:
        """Record this step's measurements, observe (:meth:`observe`) and choose the next waypoint."""
        observation = self.observe(messages)
        chosen = self.policy(observation)
        try:
            action = operator.index(chosen)  # an int, a numpy integer, a 0-d integer tensor; not "2" or 1.7
        except TypeError:
            raise RuntimeError(f"the policy returned {chosen!r}, not the index of a move") from None
        if not (0 <= action < self.graph.neighbors.shape[1] and self.graph.neighbor_mask[self.node, action]):
            raise RuntimeError(f"the policy chose move {action}, not a valid move from node {self.node}")
        destination = int(self.graph.neighbors[self.node, action])
        x, y = self.graph.positions[destination]
        return Waypoint(action, destination, (float(x), float(y)))

    def message_problem(self, message: MeasurementMessage) -> str | None:
        """Why this robot cannot record a teammate's message, or None: a field unfit to send
        (:meth:`MeasurementMessage.problem`), a sender outside the team, another target count, a node outside the
        graph.

        :param message: the decoded message
        """
        problem = message.problem()
        if problem is not None:
            return problem
        if not 0 <= message.sender < self.settings.n_agents:
            return f"the team has {self.settings.n_agents} robots"
        if message.reading.n_targets != self.settings.n_targets:
            return f"{message.reading.n_targets} targets, this mission has {self.settings.n_targets}"
        if not 0 <= message.node < self.graph.n_nodes:
            return f"node {message.node} is not a node of the graph (0 to {self.graph.n_nodes - 1})"
        return None

    def _this_steps_messages(self, messages: Iterable[MeasurementMessage | bytes]) -> list[MeasurementMessage]:
        """This step's teammates' messages, one per sender; one that cannot be recorded is refused before anything
        of the step is recorded."""
        if isinstance(messages, (bytes, bytearray, memoryview, MeasurementMessage)):
            raise ValueError(f"messages must be a list of the teammates' messages, got one {type(messages).__name__}")
        received: dict[int, MeasurementMessage] = {}
        for message in messages:
            if not isinstance(message, MeasurementMessage):
                message = decode(message)
            if message.step != self.step or message.sender == self.agent_index or message.sender in received:
                continue
            problem = self.message_problem(message)
            if problem is not None:
                raise ValueError(f"message from robot {message.sender}: {problem}")
            received[message.sender] = message
        return list(received.values())


def message_dropped(seed: int, receiver: int, sender: int, step: int, fraction: float) -> bool:
    """Whether the message of ``sender`` at ``step`` is lost on its way to ``receiver``: an independent draw with
    probability ``fraction`` per (receiver, sender, step), the same in every process and in every order."""
    if fraction <= 0.0:
        return False
    return bool(np.random.default_rng([seed, receiver, sender, step]).random() < fraction)


def check_drop(drop: Any) -> float:
    """``drop`` as a float; ``ValueError`` unless it is a fraction in [0, 1]."""
    if not (is_real(drop) and 0.0 <= drop <= 1.0):
        raise ValueError(f"drop must be a fraction in [0, 1] (of the messages lost), got {drop!r}")
    return float(drop)


@dataclass
class OnboardEpisode:
    """What one episode of on-board agents gave.

    :param episode_metrics: the env's ``episode_metrics`` (the team's belief of every measurement, as ``compass eval``)
    :param agent_metrics: per agent, its own belief's Avg Unc, JSD and RMSE averaged over the reset and every step
        (the env's metric code, against the true targets)
    :param actions: every step's actions
    :param messages: messages sent to a teammate (M - 1 per robot per step)
    :param dropped: of those, the ones lost
    :param broadcast_bytes: the size of every message broadcast (one per robot per step, after the reset too)
    """

    episode_metrics: dict[str, float] = field(default_factory=dict)
    agent_metrics: list[dict[str, float]] = field(default_factory=list)
    actions: list[dict[str, int]] = field(default_factory=list)
    messages: int = 0
    dropped: int = 0
    broadcast_bytes: list[int] = field(default_factory=list)

    def agent_mean(self, metric: str) -> float:
        """``metric`` of the agents' own beliefs, averaged over the agents."""
        return float(np.mean([metrics[metric] for metrics in self.agent_metrics]))


def play_onboard_episode(
    policies: Any | Sequence[Any], seed: int, drop: float = 0.0, **env_kwargs: Any
) -> OnboardEpisode:
    """One episode of ``persistent_monitoring_v0`` played by M :class:`OnboardAgent`\\ s, in one process.

    Each agent is fed only its own node (its observation's ``agent_node``), its own sensing (``sensor_readings()``),
    the clock and its teammates' messages, of which each (receiver, sender, step) is lost with probability ``drop``
    (:func:`message_dropped`, seeded by ``seed``); the env moves the agents to their waypoints.

    :param policies: one policy for every agent, or one per agent (see :func:`load_policy`)
    :param seed: the env's reset seed, and the seed of the message losses
    :param drop: the fraction of messages lost
    :param env_kwargs: keywords of the env (built with ``track_metrics=True``, as ``compass eval`` does)
    """
    drop = check_drop(drop)
    if "track_metrics" in env_kwargs:
        raise ValueError("env_kwargs: track_metrics is set by play_onboard_episode (True, as compass eval)")
    env = parallel_env(**env_kwargs, track_metrics=True)
    observations, _ = env.reset(seed=seed)
    n_agents = env.n_agents
    if isinstance(policies, Sequence) and not isinstance(policies, (str, bytes)):
        if len(policies) != n_agents:
            raise ValueError(f"policies: one for the team or one per agent ({n_agents}), got {len(policies)}")
        sources = list(policies)
    else:
        shared = load_policy(policies)
        sources = [shared] * n_agents
    settings = env.observation_settings()
    agents = [OnboardAgent(env.graph, m, sources[m], settings) for m in range(n_agents)]
    episode = OnboardEpisode()
    sums = [dict.fromkeys(BELIEF_METRICS, 0.0) for _ in agents]
    n_metric_steps = 0
    while True:
        readings = env.sensor_readings()
        outbox = [
            agent.measure(env.steps, env.time, int(observations[name]["agent_node"][0]), readings[name]).encode()
            for agent, name in zip(agents, env.possible_agents, strict=True)
        ]
        episode.broadcast_bytes.extend(len(message) for message in outbox)
        waypoints = {}
        for receiver, (agent, name) in enumerate(zip(agents, env.possible_agents, strict=True)):
            inbox = []
            for sender, message in enumerate(outbox):
                if sender == receiver:
                    continue
                episode.messages += 1
                if message_dropped(seed, receiver, sender, env.steps, drop):
                    episode.dropped += 1
                else:
                    inbox.append(message)
            if env.agents:
                waypoints[name] = agent.decide(inbox)
            else:  # the mission is over: the last measurements still count for the belief
                agent.observe(inbox)
        for total, agent in zip(sums, agents, strict=True):
            for key, value in env.belief_metrics(agent.belief).items():
                total[key] += value
        n_metric_steps += 1
        if not env.agents:
            break
        actions = {name: waypoint.action for name, waypoint in waypoints.items()}
        episode.actions.append(actions)
        observations, _, _, _, infos = env.step(actions)
    reporter = env.possible_agents[0]
    episode.episode_metrics = {key: infos[reporter]["episode_metrics"][key] for key in EPISODE_METRICS}
    episode.agent_metrics = [{key: total[key] / n_metric_steps for key in BELIEF_METRICS} for total in sums]
    return episode


def evaluate_message_loss(
    policies: Any, seeds: Sequence[int], drops: Sequence[float] = (0.0, 0.1, 0.3), **env_kwargs: Any
) -> list[dict[str, float]]:
    """What losing messages costs: one row per (drop, seed) with the agents' own Avg Unc and the env's metrics, and
    the mean and largest size of the messages broadcast (bytes).

    :param policies: as :func:`play_onboard_episode`
    :param seeds: the episodes
    :param drops: the fractions of messages lost
    :param env_kwargs: keywords of the env
    """
    for name, values in (("seeds", seeds), ("drops", drops)):
        if not is_list(values):
            raise ValueError(f"{name} must be a list, got {values!r}")
    for drop in drops:
        check_drop(drop)
    one_each = isinstance(policies, Sequence) and not isinstance(policies, (str, bytes))
    loaded = [load_policy(p) for p in policies] if one_each else load_policy(policies)
    rows = []
    for drop in drops:
        for seed in seeds:
            episode = play_onboard_episode(loaded, seed, drop, **env_kwargs)
            rows.append(
                {
                    "drop": float(drop),
                    "seed": seed,
                    "dropped": episode.dropped / max(episode.messages, 1),
                    "agent_avg_unc": episode.agent_mean("avg_unc"),
                    "agent_rmse": episode.agent_mean("rmse"),
                    "message_bytes": float(np.mean(episode.broadcast_bytes)),
                    "max_message_bytes": max(episode.broadcast_bytes),
                    **episode.episode_metrics,
                }
            )
    return rows
