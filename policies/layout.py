"""The observation layout the COMPASS network reads, checked once against an observation space."""

from __future__ import annotations

from dataclasses import dataclass

from gymnasium import spaces

# Width of the Laplacian encoding in ``node_graph`` (coordinates 2, encoding 32, distance to the nearest agent 1).
# The env's envs/graph.py value, repeated so that the policy does not import the simulator (a test keeps them equal).
LAPLACIAN_ENCODING_DIM = 32
NODE_GRAPH_FEATURES = 2 + LAPLACIAN_ENCODING_DIM + 1
REQUIRED_KEYS = (
    "node_history",
    "history_mask",
    "node_graph",
    "graph_neighbors",
    "agent_id",
    "agent_node",
    "neighbors",
    "action_mask",
    "state",
)


def fit_problem(trained: tuple[int, int], given: tuple[int, int], source: str) -> str | None:
    """Why a network cannot read these observations, or None: another number of targets or of history slots.

    :param trained: (targets, history slots) the network was trained with
    :param given: (targets, history slots) of the observations
    :param source: what gives the observations ("env", "mission")
    """
    if trained == given:
        return None
    return (f"the model was trained with {trained[0]} targets and {trained[1]} history slots, the {source} gives "
            f"{given[0]} and {given[1]} (set n_targets, history and pool_stride as in training)")  # fmt: skip


def targets_from_node_features(n_features: int) -> int:
    """N from the width of a node-history frame, 4N + 1 (mean and std now and ahead per target, presence)."""
    return (n_features - 1) // 4


def agents_from_state(state_size: int, n_targets: int) -> int:
    """M from the width of the centralized state, 4N + 2M + 1."""
    return (state_size - 4 * n_targets - 1) // 2


@dataclass(frozen=True)
class ObservationLayout:
    """Sizes of the ``persistent_monitoring_v0`` observation (see its docs).

    :param n_nodes: K
    :param n_slots: H', pooled history slots
    :param n_targets: N
    :param n_agents: M
    :param n_actions: A
    :param state_size: size of the centralized ``state``
    """

    n_nodes: int
    n_slots: int
    n_targets: int
    n_agents: int
    n_actions: int
    state_size: int

    @property
    def gp_features(self) -> int:
        """Per-target GP features of a history frame: mean and std now and at t + horizon."""
        return 4 * self.n_targets

    @classmethod
    def from_space(cls, space: spaces.Space) -> ObservationLayout:
        """Read the sizes off ``space``; a space of another layout raises ``ValueError`` saying what differs."""
        where = "CompassPolicy needs the Dict observation of compass_sb3.envs.persistent_monitoring_v0"
        if not isinstance(space, spaces.Dict):
            raise ValueError(f"{where}; got {type(space).__name__}")
        missing = [key for key in REQUIRED_KEYS if key not in space.spaces]
        if missing:
            raise ValueError(f"{where}; the observation space lacks {missing}")
        shapes: dict[str, tuple[int, ...]] = {}
        for key in REQUIRED_KEYS:
            shape = space[key].shape
            if shape is None:  # a space of no fixed shape (Graph, Sequence, a nested Dict, ...)
                raise ValueError(f"{where}; {key} must be an array space, got {space[key]}")
            shapes[key] = shape
        history = shapes["node_history"]
        if len(history) != 3 or (history[2] - 1) % 4 != 0:
            raise ValueError(f"{where}; node_history must be (K, H', 4N + 1), got {history}")
        n_nodes, n_slots, n_features = history
        n_targets = targets_from_node_features(n_features)
        n_actions = shapes["action_mask"][0] if len(shapes["action_mask"]) == 1 else -1
        extra_state = shapes["state"][0] - 4 * n_targets - 1 if len(shapes["state"]) == 1 else -1
        expected = {
            "history_mask": (n_slots,),
            "node_graph": (n_nodes, NODE_GRAPH_FEATURES),
            "graph_neighbors": (n_nodes, n_actions),
            "agent_id": (1,),
            "agent_node": (1,),
            "neighbors": (n_actions,),
        }
        for key, shape in expected.items():
            if shapes[key] != shape:
                raise ValueError(f"{where}; {key} must have shape {shape}, got {shapes[key]}")
        if n_actions < 1 or extra_state < 2 or extra_state % 2:
            raise ValueError(f"{where}; state must be (4N + 2M + 1,) with N = {n_targets}, got {shapes['state']}")
        return cls(n_nodes, n_slots, n_targets, extra_state // 2, n_actions, shapes["state"][0])
