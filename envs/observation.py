"""What an agent observes, built from measurements and positions: the code the simulator and a robot share.

``persistent_monitoring_v0`` builds every agent's observation with this module, and so does an on-board agent
(``compass_sb3.onboard``) from its own sensing and its teammates' messages: fed the same measurements and positions,
both give the same belief and the same observation, bit for bit.

- :class:`SensorReading`: one agent's sensing in one step (where and when it sensed, which targets it detected and
  where they were).
- :func:`merge_readings`: several agents' readings of one step as one, in the order a belief records them.
- :func:`record_reading`: a reading's GP rows appended to a :class:`TargetBeliefs` (:func:`measurement_rows`).
- :class:`ObservationSettings`: the env keywords that shape an agent's belief and observation.
- :class:`NodeFeatures`: one view's pooled node history and node graph, from a belief's prediction at the nodes and
  the nodes where the agents it knows of stand.
- :func:`agent_observation`: the observation dict of one agent.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from compass_sb3.envs.belief import GP_JITTER, TargetBeliefs
from compass_sb3.envs.graph import Graph
from compass_sb3.envs.history import PooledHistory, to_dtype

# Shortest-path distances to the nearest agent are clipped here (about the side of the square).
AGENT_DISTANCE_CLIP = 1.0
OBS_DTYPES = {"float16": np.float16, "float32": np.float32}
# Rows, values and membership of GP observations (TargetBeliefs.add).
Rows = tuple[np.ndarray, np.ndarray, np.ndarray]


def read_only(array: np.ndarray) -> np.ndarray:
    """``array``, made read-only: observation arrays are shared between agents and with the env, never copied."""
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class SensorReading:
    """One agent's sensing in one step: S samples, in time order (at most one per instant).

    :param xy: (S, 2) where the agent sensed
    :param times: (S,) when, increasing
    :param detected: (S, N) bool, the targets each sample detects (those within the sensing radius)
    :param target_xy: (S, N, 2) where each detected target is (the sensor's fix of it); zero where not detected
    """

    xy: np.ndarray
    times: np.ndarray
    detected: np.ndarray
    target_xy: np.ndarray

    @classmethod
    def empty(cls, n_targets: int) -> SensorReading:
        """A reading of no samples (an agent that reached no sample point in the step)."""
        return cls(np.empty((0, 2)), np.empty(0), np.zeros((0, n_targets), dtype=bool), np.zeros((0, n_targets, 2)))

    @property
    def n_samples(self) -> int:
        return len(self.times)

    @property
    def n_targets(self) -> int:
        return self.detected.shape[1]

    def equals(self, other: SensorReading) -> bool:
        """Whether both hold the same samples, bit for bit."""
        fields = ("xy", "times", "detected", "target_xy")
        return all(np.array_equal(getattr(self, f), getattr(other, f)) for f in fields)


def merge_readings(parts: Sequence[tuple[int, int, SensorReading]]) -> SensorReading:
    """The readings of several agents in one step as one reading, in the order a belief records them.

    Samples are ordered by time, then by the node of the agent that took them (where it stands at the step's end),
    then by agent index: the same order whichever of the readings are given, and in whatever order.

    :param parts: (agent index, its node, its reading) for each agent whose reading is known
    """
    if not parts:
        raise ValueError("merge_readings needs at least one reading")
    readings = [reading for _, _, reading in parts]
    counts = [reading.n_samples for reading in readings]
    agents = np.repeat([m for m, _, _ in parts], counts)
    nodes = np.repeat([node for _, node, _ in parts], counts)
    times = np.concatenate([r.times for r in readings])
    order = np.lexsort((agents, nodes, times))
    return SensorReading(
        np.concatenate([r.xy for r in readings])[order],
        times[order],
        np.concatenate([r.detected for r in readings])[order],
        np.concatenate([r.target_xy for r in readings])[order],
    )


def measurement_rows(reading: SensorReading, detection_position: str) -> Rows:
    """GP rows, values and membership (:meth:`TargetBeliefs.add`) of a reading, in time order.

    At each instant: one miss row per distinct sample position (y = 0 for the targets it does not detect; samples at
    one place and time, agents sharing a node, make one row), then one detection row per target detected (y = 1 at
    the target's position, where the first sample of the instant that detects it places it), or with
    ``detection_position="agent"`` every sample's row carries its detections (y = 1 at the sample's position).

    :param reading: the samples (one agent's, or the team's merged by :func:`merge_readings`)
    :param detection_position: "target" or "agent" (the env keyword)
    """
    n_targets = reading.n_targets
    xy, times, detected, target_xy = reading.xy, reading.times, reading.detected, reading.target_xy
    if len(times) > 1:  # keep the first sample at each place and time (a stable sort brings equal ones together)
        order = np.lexsort((xy[:, 1], xy[:, 0], times))
        ordered_xy, ordered_times = xy[order], times[order]
        repeated = (ordered_times[1:] == ordered_times[:-1]) & (ordered_xy[1:] == ordered_xy[:-1]).all(1)
        if repeated.any():
            keep = np.ones(len(times), dtype=bool)
            keep[order[1:][repeated]] = False
            xy, times, detected, target_xy = xy[keep], times[keep], detected[keep], target_xy[keep]
    n_samples = len(times)
    if detection_position == "agent":
        rows = np.empty((n_samples, 3))
        rows[:, :2], rows[:, 2] = xy, times
        values = detected.T.astype(float)
        return rows, values, np.ones_like(values, dtype=bool)
    if n_samples == 0:
        return np.empty((0, 3)), np.empty((n_targets, 0)), np.empty((n_targets, 0), dtype=bool)
    # The samples are in time order, so each instant's are one run of them.
    new_instant = np.empty(n_samples, dtype=bool)
    new_instant[0] = True
    np.not_equal(times[1:], times[:-1], out=new_instant[1:])
    starts = np.flatnonzero(new_instant)
    # Per instant and target, the first sample that detects it (n_samples where none does); the detection rows of an
    # instant follow its miss rows, by target.
    first = np.minimum.reduceat(np.where(detected, np.arange(n_samples)[:, None], n_samples), starts, axis=0)
    hit_instant, hit_target = np.nonzero(first < n_samples)
    hit_sample = first[hit_instant, hit_target]
    if len(starts) == 1:
        miss_at: slice | np.ndarray = slice(0, n_samples)
    else:
        hits_before = np.searchsorted(hit_instant, np.arange(len(starts)))  # detection rows of earlier instants
        miss_at = np.arange(n_samples) + hits_before[np.cumsum(new_instant) - 1]
    ends = np.append(starts[1:], n_samples)
    hit_at = ends[hit_instant] + np.arange(len(hit_target))
    rows = np.empty((n_samples + len(hit_target), 3))
    rows[miss_at, :2], rows[miss_at, 2] = xy, times
    rows[hit_at, :2], rows[hit_at, 2] = target_xy[hit_sample, hit_target], times[hit_sample]
    member = np.zeros((n_targets, len(rows)), dtype=bool)
    member[:, miss_at] = ~detected.T
    member[hit_target, hit_at] = True
    values = np.zeros(member.shape)
    values[hit_target, hit_at] = 1.0
    return rows, values, member


def record_reading(belief: TargetBeliefs, reading: SensorReading, detection_position: str) -> None:
    """Append the GP rows of ``reading`` (:func:`measurement_rows`) to ``belief``."""
    belief.add(*measurement_rows(reading, detection_position))


@dataclass(frozen=True)
class ObservationSettings:
    """The keywords of ``persistent_monitoring_v0`` that shape an agent's belief and observation (see the env).

    :param n_agents: M (the width of ``state``)
    :param n_targets: N, one GP each
    :param history: H, frames in the node history
    :param pool_stride: s, frames pooled into one slot
    :param horizon: how far ahead the second prediction looks
    :param space_length_scale: spatial length scale of the GP kernel
    :param time_length_scale: temporal length scale of the GP kernel
    :param window_length_scales: rows older than this many temporal length scales are forgotten
    :param detection_position: where a detection is recorded, "target" or "agent"
    :param communication: "shared", "positions" or "none"
    :param obs_dtype: dtype of the node tensors, "float16" or "float32"
    """

    n_agents: int
    n_targets: int
    history: int
    pool_stride: int
    horizon: float
    space_length_scale: float
    time_length_scale: float
    window_length_scales: float
    detection_position: str
    communication: str
    obs_dtype: str

    @property
    def dtype(self) -> type:
        return OBS_DTYPES[self.obs_dtype]

    @property
    def n_slots(self) -> int:
        """Pooled slots of the node history: ``history / pool_stride``."""
        return self.history // self.pool_stride

    @property
    def state_size(self) -> int:
        return 4 * self.n_targets + 2 * self.n_agents + 1

    def new_belief(self) -> TargetBeliefs:
        """An empty belief with the settings' GP (its query points still to set: the graph's nodes)."""
        window = self.window_length_scales * self.time_length_scale
        return TargetBeliefs(self.n_targets, self.space_length_scale, self.time_length_scale, window, GP_JITTER)

    def node_prediction(self, belief: TargetBeliefs, time: float) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance (N, 2 K) of ``belief`` at the nodes at ``time`` and ``horizon`` later (time-major)."""
        return belief.predict_at_query_points([time, time + self.horizon])

    def new_node_features(self, n_nodes: int) -> NodeFeatures:
        """The node features of one view of a graph of ``n_nodes`` nodes."""
        return NodeFeatures(self.history, self.pool_stride, n_nodes, self.n_targets, self.dtype)


def static_node_graph(graph: Graph, dtype: type) -> np.ndarray:
    """(K, 35) the node graph's columns that do not change in an episode: coordinates, Laplacian encoding, and a
    zero column for the distance to the nearest agent."""
    columns = [graph.positions, graph.laplacian_encoding, np.zeros((graph.n_nodes, 1))]
    return to_dtype(np.concatenate(columns, 1), dtype)


def node_frame(mean: np.ndarray, var: np.ndarray, present: np.ndarray, n_nodes: int) -> np.ndarray:
    """(K, 4N + 1) one frame of node features: mean and std now and later, presence of the ``present`` nodes.

    :param mean: (N, 2 K) the GP mean at the nodes now and ``horizon`` later (time-major)
    :param var: (N, 2 K) the variance
    :param present: the nodes where the agents this view knows of stand
    :param n_nodes: K
    """
    k = n_nodes
    std = np.sqrt(var)
    presence = np.zeros(k)
    presence[present] = 1.0
    return np.concatenate([mean[:, :k].T, std[:, :k].T, mean[:, k:].T, std[:, k:].T, presence[:, None]], axis=1)


class NodeFeatures:
    """One view's node features: the pooled history of node frames and the node graph (with the nearest agent).

    :param history: H, frames covered by the history
    :param pool_stride: s, frames averaged into one slot
    :param n_nodes: K
    :param n_targets: N
    :param dtype: the observation's dtype of the node tensors
    """

    def __init__(self, history: int, pool_stride: int, n_nodes: int, n_targets: int, dtype: type) -> None:
        self.history = history
        self.pool_stride = pool_stride
        self.n_nodes = n_nodes
        self.n_targets = n_targets
        self.dtype = dtype
        self.pooled = PooledHistory(history, pool_stride, n_nodes, 4 * n_targets + 1, dtype)
        self._graph: Graph | None = None
        self._static: np.ndarray | None = None

    def reset(self, graph: Graph, static: np.ndarray | None = None) -> None:
        """Start an episode on ``graph`` (``static``: its :func:`static_node_graph`, if already computed)."""
        self._graph = graph
        self._static = static_node_graph(graph, self.dtype) if static is None else static
        self.pooled.reset()

    def update(
        self, prediction: tuple[np.ndarray, np.ndarray], observers: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Push this step's frame; return the (read-only) ``node_history``, ``history_mask`` and ``node_graph``.

        :param prediction: mean and variance (N, 2 K) of the view's belief at the nodes (``node_prediction``)
        :param observers: the nodes where the agents this view knows of stand (presence; the nearest agent)
        """
        assert self._graph is not None and self._static is not None, "reset() first"
        mean, var = prediction
        self.pooled.push(node_frame(mean, var, observers, self.n_nodes))
        node_history, history_mask = self.pooled.pooled()
        node_graph = self._static.copy()
        node_graph[:, -1] = np.minimum(self._graph.distances[observers].min(0), AGENT_DISTANCE_CLIP)
        return read_only(node_history), read_only(history_mask), read_only(node_graph)


def graph_neighbors(graph: Graph) -> np.ndarray:
    """(K, A) int16, read-only: every node's neighbours (the observation's ``graph_neighbors``)."""
    return read_only(graph.neighbors.astype(np.int16))


def agent_observation(
    graph: Graph,
    neighbors_table: np.ndarray,
    agent_index: int,
    node: int,
    view: tuple[np.ndarray, np.ndarray, np.ndarray],
    state: np.ndarray,
) -> dict[str, np.ndarray]:
    """The observation dict of agent ``agent_index`` standing at ``node`` (see the env's Observations).

    :param graph: the graph
    :param neighbors_table: its :func:`graph_neighbors`
    :param agent_index: m
    :param node: its node
    :param view: its ``node_history``, ``history_mask`` and ``node_graph`` (:meth:`NodeFeatures.update`)
    :param state: the centralized state (read only by a critic)
    """
    node_history, history_mask, node_graph = view
    return {
        "node_history": node_history,
        "history_mask": history_mask,
        "node_graph": node_graph,
        "graph_neighbors": neighbors_table,
        "agent_id": read_only(np.array([agent_index], dtype=np.int64)),
        "agent_node": read_only(np.array([node], dtype=np.int64)),
        "neighbors": read_only(graph.neighbors[node].astype(np.int64)),
        "action_mask": read_only(graph.neighbor_mask[node].astype(np.int8)),
        "state": state,
    }
