"""
# Persistent Monitoring

```python
from compass_sb3.envs import persistent_monitoring_v0

env = persistent_monitoring_v0.parallel_env(n_nodes=200, n_agents=3, n_targets=8, render_mode="rgb_array")
observations, infos = env.reset(seed=0)
```

| | |
|---|---|
| Actions | Discrete, masked (`action_mask`) |
| Parallel API | Yes |
| Agents | `agent_0` ... `agent_{M-1}` |
| Action space | `Discrete(A)`, `A = min(K - 1, 2 k)` |
| Observation space | `Dict` (below) |
| State | `Box(4 N + 2 M + 1)` |

M agents on a k-nearest-neighbour graph of K nodes in the unit square keep a belief over N moving targets (the
COMPASS paper, Section III). Each target has its own Gaussian process over (x, y, t); every agent's detections and
misses are broadcast, so one belief serves the whole team (`communication="shared"`, the default). With
`communication="none"` (the paper's STAMP* baseline) each agent also keeps a belief of its own measurements and acts
on that alone, and with `communication="positions"` (ours) the agents broadcast where they stand but not what they
measure; the team's belief still records everything, for the reward and the metrics (Communication).

## Time model
Agents move at unit speed along edges; targets at `target_speed` times that speed. One action step moves every
agent to a neighbour of its node; the step lasts as long as the longest of these moves, and agents that arrive
earlier wait at their new node until it ends. Targets move continuously; the agents sense along the way (Sensing),
and the observations and reward are those at the step's end. There is no "stay" action (the paper's action set is the
neighbour set).

## Sensing and belief
An agent detects a target within `sensing_radius` of where it senses: every `sample_spacing` time units wherever it
is, moving or waiting (`sampling="clock"`, default, as the authors' code), every `sample_spacing` of its own travel
(`"travel"`), or at its node at the end of each step (`"step_end"`); each sample is stamped with its own time, and a
visit is an instant at which some agent detects the target. With `detection_position="target"` (default, as the
authors' code) a detection is recorded as y = 1 at the target's position and a miss as y = 0 where the sample was
taken; with `"agent"` (the paper's literal wording) both are recorded where the sample was taken. Rows older than
`window_length_scales * time_length_scale` are forgotten. The defaults are the authors' GP and sensing, calibrated
against the paper's Table I (docs/calibration.md); `parallel_env(**SHORT_MEMORY_REGIME)` gives our earlier regime
(temporal length scale 0.4, one sample per step end), in which a belief forgets within a few steps.
`sensor_readings()` gives each agent's own samples of the last reset or step (a `SensorReading`: positions, times,
detections and the detected targets' positions): what an on-board agent is fed (`compass_sb3.onboard`). The team's
and each agent's belief record readings, and every observation is built from beliefs and positions, through
`compass_sb3.envs.observation`, the code an on-board agent runs too.
GP: Matérn nu = 1.5, length scales (`space_length_scale`, `space_length_scale`,
`time_length_scale`), prior variance 1, jitter 1e-6.

## Observations (per agent, a Dict)
- `node_history` (K, H', 4N + 1): pooled history (`history` frames, pooled by `pool_stride`, H' = history /
  pool_stride, newest last) of per node: GP mean of each target at t, GP std at t, mean at t + horizon, std at
  t + horizon, agent presence (1 where an agent stands).
- `history_mask` (H',) int8: 1 where the pooled slot holds data.
- `node_graph` (K, 35): node coordinates, 32-dimensional Laplacian eigenvector encoding (times sqrt(K)),
  shortest-path distance to the nearest agent (clipped at 1).
- `graph_neighbors` (K, A) int16: every node's neighbours, nearest first, padded with the node's own index (the
  graph for a policy that pools over neighbours).
- `agent_id` (1,): this agent's index m (for policies with one network per agent); `agent_node` (1,): its node;
  `neighbors` (A,): its neighbours, nearest first, padded with its own node;
  `action_mask` (A,) int8.
- `state` (4N + 2M + 1,) float32, for a centralized critic: true target positions, true target velocities,
  all agents' coordinates, remaining budget as a fraction.

`node_history` and `node_graph` are float16 by default (`obs_dtype="float32"` on request).

## Communication
`communication="shared"`: every agent observes the team's belief and every agent's position (presence, distance to
the nearest agent). `communication="none"`: agent m's `node_history` holds the GP of its own detections and misses
only, its presence column marks only its own node and its `node_graph` distance is to itself.
`communication="positions"` (ours): agent m's belief is its own, as with "none", but its presence column and distance
are the team's, as with "shared" (the actor knows where its teammates stand but not what they measured). In all three
the reward, `state`, the metrics and the picture use the team's belief of all measurements (what the mission has
gathered, as in the evaluation of every method). With one agent the three are the same.

## Rewards
One team reward, the same for every agent: `R = w_info * IG - w_cov * CP - w_path * PP` (paper, Section IV-B).
IG: the reduction of GP variance that this step's observations bring, summed over targets. With
`info_gain_at="nodes"` (default, the paper) it is averaged over the graph's nodes; with `info_gain_at="targets"` it
is taken at each target's true position, which is where the paper's Avg Unc metric looks. The second is a
privileged training signal (the true positions are also in `state`, which only the critic reads): the node-averaged
IG mostly rewards misses in empty regions, and a policy trained on it gained about 1.6 times Auction's return with an
Avg Unc close to Random's (docs/research_log.md).
CP: for each agent, one minus the mean variance (over targets) at its node before the step's observations (observing
where the belief is already certain is redundant), and 1 for an agent that ends on the node of an earlier agent of
the same step; averaged over agents. PP: the distance travelled by all agents.
The three terms are in every step's `info` (`info_gain`, `coverage_penalty`, `path_penalty`); the weights default to
the paper's end-of-curriculum values (rho = 1: 1.5, 0.4, 0.1), and a training curriculum recombines the terms.

## Episode end
After `budget` action steps. With `mission_end="truncation"` (the default) this is a *truncation*
(`truncations[agent] = True`, `terminations[agent] = False`): monitoring would go on, and a learner bootstraps from
the last state. With `mission_end="termination"` the mission is over (`terminations[agent] = True`): the budget is
part of the task, as in the paper, and the return counts only the budget's steps. The remaining budget is in
`state()`, so a centralized critic can tell how far the end is either way.
The last step's `info` holds `episode_metrics` (Avg Unc, JSD, RMSE, Min/Avg Visits); with `track_metrics=True`
every step's info also holds that step's `metrics`, and the episode values average over all steps. Without it the
grid metrics of `episode_metrics` come from the final step alone (`metric_steps` says how many steps they average).

## Limits and API edges
Every keyword has a range that keeps the arithmetic finite and the memory bounded (docs/environment.md, Limits);
outside it construction raises one ``ValueError`` line. Methods that read an episode raise ``RuntimeError`` before
``reset``; a bad action raises one ``ValueError`` line (in the AEC env at the agent's own step); observation arrays
and ``state()`` are read-only.

## Arguments
See :class:`PersistentMonitoringEnv`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle, seeding
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from compass_sb3.envs.belief import TargetBeliefs
from compass_sb3.envs.graph import (
    FEASIBILITY_TRIES,
    LAPLACIAN_ENCODING_DIM,
    Graph,
    graph_is_feasible,
    max_degree,
    sample_knn_graph,
)
from compass_sb3.envs.metrics import belief_metrics, metric_grid
from compass_sb3.envs.observation import (
    OBS_DTYPES,
    ObservationSettings,
    SensorReading,
    agent_observation,
    graph_neighbors,
    merge_readings,
    read_only,
    record_reading,
    static_node_graph,
)
from compass_sb3.envs.rendering import MAP_RESOLUTION, Scene, draw
from compass_sb3.envs.targets import ARC_STEP, TargetRoutes
from compass_sb3.validation import is_choice, is_integer, is_real, require

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# The paper's reward weights at the end of its curriculum (rho = 1): alpha_info, alpha_cov, alpha_path.
PAPER_FINAL_REWARD_WEIGHTS = (1.5, 0.4, 0.1)
# The authors' code's GP (docs/calibration.md): temporal length scale 3.0, and a window of 1.993 length scales, where
# the Matern nu=1.5 correlation falls to 1%.
AUTHORS_TIME_LENGTH_SCALE = 3.0
AUTHORS_WINDOW_LENGTH_SCALES = 1.993
DETECTION_POSITIONS = ("target", "agent")
# When agents sense: at the step's end (ours), every fixed distance of own travel, or every fixed time (see Sensing).
SAMPLINGS = ("step_end", "travel", "clock")
# The authors' code records a sample every 0.1 of travel (at unit speed, every 0.1 time units).
AUTHORS_SAMPLE_SPACING = 0.1
# The defaults are the regime calibrated against the paper's Table I, training-free (docs/calibration.md): the
# authors' GP and sensing (a sample every 0.1 time units, for every agent, also while it waits). The regime of our
# releases before it (a belief that forgets within a few steps, one sample per step end) stays reachable:
# ``parallel_env(**SHORT_MEMORY_REGIME)``.
SHORT_MEMORY_REGIME: dict[str, Any] = {
    "time_length_scale": 0.4,
    "window_length_scales": 2.0,
    "sampling": "step_end",
}
# Where the information gain is measured: over the graph's nodes (paper) or at the targets' true positions (ours).
INFO_GAIN_SITES = ("nodes", "targets")
# How the budget's last step ends an episode: a truncation (bootstrapped by learners) or a termination (not).
MISSION_ENDS = ("truncation", "termination")
# What an agent's observation is built from: the team's measurements and positions, only its own measurements with
# the team's positions (ours), or only its own measurements and position (the paper's STAMP*).
COMMUNICATIONS = ("shared", "positions", "none")
# The paper's metrics in info["episode_metrics"] (which also holds "metric_steps", the steps they average over).
EPISODE_METRICS = ("avg_unc", "jsd", "rmse", "min_visits", "avg_visits")
# A clock instant this close (in units of sample_spacing) to a step's end still falls in the step.
CLOCK_TOLERANCE = 1e-9
# Limits of the keywords (docs/environment.md, Limits), each with its reason.
# The largest graph: every reset builds dense K x K matrices (adjacency, all-pairs shortest paths, the normalised
# Laplacian and its eigendecomposition), 8 K^2 bytes each and O(K^3) time; 4096 is ten times the paper's largest
# graph (400) and runs here. (Node indices also travel as int16, which would allow 32767.)
MAX_NODES = 4096
# Kernel length scales and time spans (horizon, window, sample spacing): within these the squared scaled distances
# (|dp|^2 / l^2 and dt^2 / l^2 over any mission's times) stay far inside float64; beyond them the kernel is at its
# limit already (every row independent of the others, or all rows identical up to the jitter).
MIN_SCALE, MAX_SCALE = 1e-6, 1e6
# The unit square's diagonal: the longest edge, hence the longest step (unit speed), and the sensing radius beyond
# which every sample detects every target.
DIAGONAL = float(np.sqrt(2.0))
# A target faster than this many times the agents crosses the square several times in one step.
MAX_TARGET_SPEED = 100.0
# One GP per target: the belief's per-target matrices and the 4N + 1 node features grow with N (paper: 8).
MAX_TARGETS = 256
# The trajectories keep every step's nodes for the picture; 10^6 steps are 3 * 10^4 times the paper's budget.
MAX_BUDGET = 10**6
# IG <= n_targets, CP <= 1 and PP <= n_agents * DIAGONAL, so rewards stay far inside float32 (SB3's buffers).
MAX_REWARD_WEIGHT = 1e6
# Memory (the machine has 24 GB). The GP's shared rows (the misses, up to M per sample instant) that the window can
# hold: their inverse kernel matrix is n^2 float64, 2 GiB at the bound.
MAX_WINDOW_ROWS = 2**14
# The targets' route tables (a point every ARC_STEP of the longest mission, 16 bytes each): 1 GiB at the bound.
MAX_ROUTE_POINTS = 2**26
# The node histories (views x K x H' x (4N + 1) entries, held about three times: history, pooled copy, frame):
# 512 MiB each in float32 at the bound.
MAX_NODE_HISTORY_ENTRIES = 2**27
# What reset and step return per agent: observations and infos.
Observations = dict[str, dict[str, np.ndarray]]
Infos = dict[str, dict[str, Any]]


def env(**kwargs: Any) -> AECEnv:
    """The AEC version of the environment (PettingZoo's ``parallel_to_aec``, checking each move at its own step)."""
    return OrderEnforcingWrapper(MoveCheckingAECEnv(parallel_env(**kwargs)))


def parallel_env(**kwargs: Any) -> PersistentMonitoringEnv:
    """The parallel environment; keywords as :class:`PersistentMonitoringEnv`."""
    return PersistentMonitoringEnv(**kwargs)


raw_env = parallel_env


def _in_range(value: Any, low: float, high: float, low_open: bool = False) -> bool:
    """Whether ``value`` is a finite number in ``[low, high]`` (``(low, high]`` with ``low_open``)."""
    return is_real(value) and (value > low if low_open else value >= low) and value <= high


class PersistentMonitoringEnv(ParallelEnv, EzPickle):
    """Cooperative persistent monitoring of moving targets on a k-NN graph (see the module docstring).

    :param n_nodes: K, nodes sampled uniformly in the unit square (paper: 200)
    :param k_neighbors: k of the k-NN graph (paper: 10); graphs are resampled until connected
    :param n_agents: M, number of agents (paper: 3)
    :param n_targets: N, number of targets (paper: 8)
    :param sensing_radius: r_sense, detection radius around where an agent senses (paper: 0.1)
    :param target_speed: target speed as a fraction of the agents' speed (paper: 0.6)
    :param budget: B, action steps per agent per episode (paper: 30)
    :param history: H, frames kept in each node's feature history (ours: 8)
    :param pool_stride: s, frames averaged into one pooled history slot; must divide ``history`` (ours: 2)
    :param horizon: delta, how far ahead (time units) the second GP prediction looks (ours: 0.2)
    :param reward_weights: (w_info, w_cov, w_path) of the team reward (paper's final weights: 1.5, 0.4, 0.1)
    :param detection_position: where a detection is recorded, "target" (authors' code) or "agent" (paper's text)
    :param info_gain_at: where IG measures the variance reduction: "nodes" (paper: averaged over the graph's nodes)
        or "targets" (at each target's true position, a privileged training signal; see the Rewards section)
    :param space_length_scale: spatial length scale of the GP kernel (authors' code: 0.1)
    :param time_length_scale: temporal length scale of the GP kernel, time units (authors' code: 3.0)
    :param window_length_scales: rows older than this many temporal length scales are forgotten (authors' code: 1.993)
    :param sampling: when the agents sense: "clock" (every ``sample_spacing`` time units, the same instants for all
        agents, moving or waiting; the authors' code, default), "travel" (every ``sample_spacing`` of each agent's own
        travel; a waiting agent senses nothing) or "step_end" (once, at the node each reaches, at the step's end)
    :param sample_spacing: the distance (``"travel"``) or time (``"clock"``) between samples (authors' code: 0.1)
    :param mission_end: how the budget's last step ends an episode, "truncation" or "termination" (Episode end)
    :param communication: what an agent observes, the team's belief and positions ("shared"), its own measurements
        with the team's positions ("positions", ours) or only its own measurements and position ("none", the
        paper's STAMP*; see Communication)
    :param obs_dtype: dtype of the node tensors, "float16" or "float32"
    :param track_metrics: compute the grid metrics at every step (evaluation), not only at the last one
    :param render_mode: None, "human" or "rgb_array"
    :param render_target: target whose GP std the picture shows; None shows the mean std over all targets
    """

    metadata: dict[str, Any] = {
        "name": "persistent_monitoring_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        n_nodes: int = 200,
        k_neighbors: int = 10,
        n_agents: int = 3,
        n_targets: int = 8,
        sensing_radius: float = 0.1,
        target_speed: float = 0.6,
        budget: int = 30,
        history: int = 8,
        pool_stride: int = 2,
        horizon: float = 0.2,
        reward_weights: tuple[float, float, float] = PAPER_FINAL_REWARD_WEIGHTS,
        detection_position: str = "target",
        info_gain_at: str = "nodes",
        space_length_scale: float = 0.1,
        time_length_scale: float = AUTHORS_TIME_LENGTH_SCALE,
        window_length_scales: float = AUTHORS_WINDOW_LENGTH_SCALES,
        sampling: str = "clock",
        sample_spacing: float = AUTHORS_SAMPLE_SPACING,
        mission_end: str = "truncation",
        communication: str = "shared",
        obs_dtype: str = "float16",
        track_metrics: bool = False,
        render_mode: str | None = None,
        render_target: int | None = None,
    ) -> None:
        EzPickle.__init__(
            self, n_nodes=n_nodes, k_neighbors=k_neighbors, n_agents=n_agents, n_targets=n_targets,
            sensing_radius=sensing_radius, target_speed=target_speed, budget=budget, history=history,
            pool_stride=pool_stride, horizon=horizon, reward_weights=reward_weights,
            detection_position=detection_position, info_gain_at=info_gain_at, space_length_scale=space_length_scale,
            time_length_scale=time_length_scale, window_length_scales=window_length_scales,
            sampling=sampling, sample_spacing=sample_spacing, mission_end=mission_end, communication=communication,
            obs_dtype=obs_dtype, track_metrics=track_metrics, render_mode=render_mode, render_target=render_target,
        )  # fmt: skip
        require("n_nodes", n_nodes, is_integer(n_nodes) and 3 <= n_nodes <= MAX_NODES,
                f"an integer in [3, {MAX_NODES}]")  # fmt: skip
        require("k_neighbors", k_neighbors, is_integer(k_neighbors) and 1 <= k_neighbors < n_nodes,
                f"an integer in [1, n_nodes - 1] = [1, {n_nodes - 1}]")  # fmt: skip
        require("n_agents", n_agents, is_integer(n_agents) and 1 <= n_agents <= n_nodes,
                f"an integer in [1, n_nodes] = [1, {n_nodes}]")  # fmt: skip
        require("n_targets", n_targets, is_integer(n_targets) and 1 <= n_targets <= MAX_TARGETS,
                f"an integer in [1, {MAX_TARGETS}]")  # fmt: skip
        require("sensing_radius", sensing_radius, _in_range(sensing_radius, 0, DIAGONAL, low_open=True),
                f"a number in (0, {DIAGONAL:.6g}] (the unit square's diagonal)")  # fmt: skip
        require("target_speed", target_speed, _in_range(target_speed, 0, MAX_TARGET_SPEED),
                f"a number in [0, {MAX_TARGET_SPEED:g}]")  # fmt: skip
        require("budget", budget, is_integer(budget) and 1 <= budget <= MAX_BUDGET, f"an integer in [1, {MAX_BUDGET}]")
        require("history", history, is_integer(history) and history >= 1, "an integer >= 1")
        require("pool_stride", pool_stride, is_integer(pool_stride) and pool_stride >= 1 and history % pool_stride == 0,
                f"an integer >= 1 that divides history ({history})")  # fmt: skip
        require("horizon", horizon, _in_range(horizon, 0, MAX_SCALE), f"a number in [0, {MAX_SCALE:g}]")
        require("reward_weights", reward_weights,
                isinstance(reward_weights, (list, tuple)) and len(reward_weights) == 3
                and all(_in_range(w, 0, MAX_REWARD_WEIGHT) for w in reward_weights),
                f"three numbers in [0, {MAX_REWARD_WEIGHT:g}] (w_info, w_cov, w_path)")  # fmt: skip
        require("detection_position", detection_position, is_choice(detection_position, DETECTION_POSITIONS),
                f"one of {DETECTION_POSITIONS}")  # fmt: skip
        require("info_gain_at", info_gain_at, is_choice(info_gain_at, INFO_GAIN_SITES), f"one of {INFO_GAIN_SITES}")
        scales = f"a number in [{MIN_SCALE:g}, {MAX_SCALE:g}]"
        require("space_length_scale", space_length_scale, _in_range(space_length_scale, MIN_SCALE, MAX_SCALE), scales)
        require("time_length_scale", time_length_scale, _in_range(time_length_scale, MIN_SCALE, MAX_SCALE), scales)
        require("window_length_scales", window_length_scales,
                _in_range(window_length_scales, MIN_SCALE, MAX_SCALE), scales)  # fmt: skip
        require("sampling", sampling, is_choice(sampling, SAMPLINGS), f"one of {SAMPLINGS}")
        require("sample_spacing", sample_spacing, _in_range(sample_spacing, MIN_SCALE, MAX_SCALE), scales)
        require("mission_end", mission_end, is_choice(mission_end, MISSION_ENDS), f"one of {MISSION_ENDS}")
        require("communication", communication, is_choice(communication, COMMUNICATIONS), f"one of {COMMUNICATIONS}")
        require("obs_dtype", obs_dtype, is_choice(obs_dtype, OBS_DTYPES), f"one of {tuple(OBS_DTYPES)}")
        require("track_metrics", track_metrics, isinstance(track_metrics, bool), "True or False")
        render_modes = self.metadata["render_modes"]
        require("render_mode", render_mode, render_mode is None or is_choice(render_mode, render_modes),
                f"None or one of {render_modes}")  # fmt: skip
        require("render_target", render_target,
                render_target is None or (is_integer(render_target) and 0 <= render_target < n_targets),
                f"None or an integer in [0, n_targets - 1] = [0, {n_targets - 1}]")  # fmt: skip

        self.n_nodes = n_nodes
        self.k_neighbors = k_neighbors
        self.n_agents = n_agents
        self.n_targets = n_targets
        self.sensing_radius = float(sensing_radius)
        self.target_speed = float(target_speed)
        self.budget = budget
        self.history = history
        self.pool_stride = pool_stride
        self.horizon = float(horizon)
        self.reward_weights = tuple(float(w) for w in reward_weights)
        self.detection_position = detection_position
        self.info_gain_at = info_gain_at
        self.space_length_scale = float(space_length_scale)
        self.time_length_scale = float(time_length_scale)
        self.window_length_scales = float(window_length_scales)
        self.sampling = sampling
        self.sample_spacing = float(sample_spacing)
        self.mission_end = mission_end
        self.communication = communication
        self.obs_dtype = obs_dtype
        self.track_metrics = track_metrics
        self.render_mode = render_mode
        self.render_target = render_target

        require(
            "k_neighbors",
            k_neighbors,
            graph_is_feasible(n_nodes, k_neighbors),
            f"large enough to connect {n_nodes} nodes (no connected graph in {FEASIBILITY_TRIES} samples)",
        )

        self._check_memory()

        self.possible_agents = [f"agent_{m}" for m in range(n_agents)]
        self.agents: list[str] = []
        self.n_actions = max_degree(n_nodes, k_neighbors)
        self.n_node_features = 4 * n_targets + 1
        self.n_graph_features = 2 + LAPLACIAN_ENCODING_DIM + 1
        self.state_size = 4 * n_targets + 2 * n_agents + 1
        self._build_spaces()
        settings = self.observation_settings()
        self._belief = settings.new_belief()
        # Unless measurements are shared, agent m observes its own belief and history; if they are, all the team's.
        own_beliefs = communication != "shared"
        n_views = n_agents if own_beliefs else 1
        self._agent_beliefs = [settings.new_belief() for _ in range(n_agents)] if own_beliefs else []
        self._node_features = [settings.new_node_features(n_nodes) for _ in range(n_views)]
        self._readings: list[SensorReading] = []
        self._metric_grid = metric_grid()
        self._np_random: np.random.Generator | None = None
        self._figure: Figure | None = None
        self._has_episode = False  # set by a completed reset(); the methods that read an episode need one

    def _check_memory(self) -> None:
        """Refuse keyword combinations whose GP rows, target routes or node histories would not fit in memory."""
        k, m, n = self.n_nodes, self.n_agents, self.n_targets
        # Upper bounds, whatever the graph: the window holds at most the mission's samples, and with "travel" or
        # "clock" at most the window's (plus the step being recorded, at most DIAGONAL long) per sample_spacing.
        if self.sampling == "step_end":
            require("budget", self.budget, m * (self.budget + 1) <= MAX_WINDOW_ROWS,
                    f"at most {MAX_WINDOW_ROWS // m - 1} with n_agents={m} and sampling='step_end' (the window may "
                    f"keep all n_agents x (budget + 1) samples as GP rows, at most {MAX_WINDOW_ROWS})")  # fmt: skip
        else:
            window = self.window_length_scales * self.time_length_scale
            span = min(window + DIAGONAL, self.budget * DIAGONAL)
            require("sample_spacing", self.sample_spacing, m * (span / self.sample_spacing + 1) <= MAX_WINDOW_ROWS,
                    f"at least {span / (MAX_WINDOW_ROWS / m - 1):.3g} with n_agents={m}, budget={self.budget} and a "
                    f"window of {window:.3g} time units (n_agents x (min(window + sqrt(2), budget sqrt(2)) / "
                    f"sample_spacing + 1) GP rows, at most {MAX_WINDOW_ROWS})")  # fmt: skip
        route_points = n * (self.target_speed * self.budget * DIAGONAL / ARC_STEP + 3)
        fastest = (MAX_ROUTE_POINTS / n - 3) * ARC_STEP / (self.budget * DIAGONAL)
        require("target_speed", self.target_speed, route_points <= MAX_ROUTE_POINTS,
                f"at most {fastest:.3g} with n_targets={n} and budget={self.budget} (the routes: n_targets x "
                f"target_speed x budget x sqrt(2) / {ARC_STEP} points, at most {MAX_ROUTE_POINTS})")  # fmt: skip
        views = 1 if self.communication == "shared" else m
        per_slot = views * k * (4 * n + 1)
        require("history", self.history, per_slot * (self.history // self.pool_stride) <= MAX_NODE_HISTORY_ENTRIES,
                f"at most {MAX_NODE_HISTORY_ENTRIES // per_slot} pooled slots (history / pool_stride) with "
                f"n_nodes={k}, n_targets={n} and {views} node histories (views x n_nodes x history / pool_stride x "
                f"(4 n_targets + 1) entries, at most {MAX_NODE_HISTORY_ENTRIES})")  # fmt: skip

    def observation_settings(self) -> ObservationSettings:
        """The keywords that shape an agent's belief and observation: what an on-board agent needs besides the graph
        (``compass_sb3.onboard``)."""
        return ObservationSettings(
            n_agents=self.n_agents,
            n_targets=self.n_targets,
            history=self.history,
            pool_stride=self.pool_stride,
            horizon=self.horizon,
            space_length_scale=self.space_length_scale,
            time_length_scale=self.time_length_scale,
            window_length_scales=self.window_length_scales,
            detection_position=self.detection_position,
            communication=self.communication,
            obs_dtype=self.obs_dtype,
        )

    # ----------------------------------------------------------------------------------------------- spaces
    def _build_spaces(self) -> None:
        dtype = OBS_DTYPES[self.obs_dtype]
        n_slots = self.history // self.pool_stride
        self._observation_space = spaces.Dict(
            {
                "node_history": spaces.Box(-np.inf, np.inf, (self.n_nodes, n_slots, self.n_node_features), dtype),
                "history_mask": spaces.Box(0, 1, (n_slots,), np.int8),
                "node_graph": spaces.Box(-np.inf, np.inf, (self.n_nodes, self.n_graph_features), dtype),
                "graph_neighbors": spaces.Box(0, self.n_nodes - 1, (self.n_nodes, self.n_actions), np.int16),
                "agent_id": spaces.Box(0, self.n_agents - 1, (1,), np.int64),
                "agent_node": spaces.Box(0, self.n_nodes - 1, (1,), np.int64),
                "neighbors": spaces.Box(0, self.n_nodes - 1, (self.n_actions,), np.int64),
                "action_mask": spaces.Box(0, 1, (self.n_actions,), np.int8),
                "state": spaces.Box(-np.inf, np.inf, (self.state_size,), np.float32),
            }
        )
        self._action_space = spaces.Discrete(self.n_actions)
        self.state_space = spaces.Box(-np.inf, np.inf, (self.state_size,), np.float32)

    def observation_space(self, agent: str) -> gymnasium.Space:
        # All agents share one space object; PettingZoo asks for the same object on every call.
        return self._observation_space

    def action_space(self, agent: str) -> gymnasium.Space:
        return self._action_space

    # ------------------------------------------------------------------------------------------------- API
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[Observations, Infos]:
        require("seed", seed, seed is None or (is_integer(seed) and seed >= 0), "None or an integer >= 0")
        if seed is not None or self._np_random is None:
            self._np_random, _ = seeding.np_random(None if seed is None else int(seed))
        rng = self._np_random
        self._has_episode = False
        self.agents = self.possible_agents[:]
        self.graph: Graph = sample_knn_graph(rng, self.n_nodes, self.k_neighbors)
        self.routes = TargetRoutes(rng, self.n_targets, self.target_speed, self.budget * self.graph.max_edge_length)
        self.agent_nodes = rng.choice(self.n_nodes, self.n_agents, replace=False)
        self.time = 0.0
        self.steps = 0
        self.trajectories = [[int(v)] for v in self.agent_nodes]
        self.visits = np.zeros(self.n_targets, dtype=np.int64)
        # sampling="travel": distance each agent has travelled since its last sample (its start node is one);
        # sampling="clock": the index k of the next sample instant k * sample_spacing (t = 0 is one).
        self._since_sample = np.zeros(self.n_agents)
        self._next_instant = 1
        self._metric_sums = dict.fromkeys(("avg_unc", "jsd", "rmse"), 0.0)
        self._metric_steps = 0
        static = static_node_graph(self.graph, OBS_DTYPES[self.obs_dtype])
        self._graph_neighbors = graph_neighbors(self.graph)
        for belief in (self._belief, *self._agent_beliefs):
            belief.reset()
            belief.set_query_points(self.graph.positions)
        for features in self._node_features:
            features.reset(self.graph, static)
        self._record_observations()
        shared = self.communication == "shared"
        self._update_features(self._node_prediction(self._belief) if shared else None)
        self._has_episode = True
        infos: Infos = {agent: {} for agent in self.agents}
        if self.track_metrics:
            metrics = self._accumulate_metrics()
            for info in infos.values():
                info["metrics"] = dict(metrics)
        if self.render_mode == "human":
            self.render()
        return self._observations(), infos

    def step(self, actions: Any) -> tuple[Observations, dict[str, float], dict[str, bool], dict[str, bool], Infos]:
        self._require_episode("step")
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        moves = self._validated_moves(actions)
        origins = self.agent_nodes
        start_time = self.time
        destinations = self.graph.neighbors[origins, moves]
        move_lengths = self.graph.edge_lengths[origins, moves]

        self.agent_nodes = destinations
        self.time += float(move_lengths.max())  # agents move at unit speed; the step ends when the last arrives
        self.steps += 1
        for path, node in zip(self.trajectories, destinations, strict=True):
            path.append(int(node))

        belief = self._belief
        for each in (belief, *self._agent_beliefs):
            each.forget_before(self.time - each.window)
        n_kept = belief.n_rows
        target_var_before = self._variance_at_targets() if self.info_gain_at == "targets" else None
        self._record_observations(origins, move_lengths, start_time)
        # The team belief's prediction feeds the shared features and the node-averaged IG; skipped if neither needs it.
        team_prediction = None
        if self.communication == "shared" or self.info_gain_at == "nodes":
            team_prediction = self._node_prediction(belief)
        self._update_features(team_prediction)
        # The variance before this step's observations, derived from the prediction after them (cheaper than a
        # prediction before them).
        _, var_before = belief.predict_without_newest(belief.n_rows - n_kept, [self.time])

        if self.info_gain_at == "targets":
            info_gain = float((target_var_before - self._variance_at_targets()).sum())
        else:
            assert team_prediction is not None  # predicted above whenever info_gain_at == "nodes"
            var_after = team_prediction[1][:, : self.n_nodes]
            info_gain = float((var_before - var_after).sum(0).mean())
        # An agent's observation is redundant where the belief is already certain; an agent that ends on the node of
        # an earlier agent of the same step observes nothing new at all and pays the full penalty.
        redundancy = 1.0 - var_before[:, destinations].mean(0)
        shared = np.zeros(self.n_agents, dtype=bool)
        ended_on: set[int] = set()
        for m, node in enumerate(destinations.tolist()):
            shared[m] = node in ended_on
            ended_on.add(node)
        coverage_penalty = float(np.where(shared, 1.0, redundancy).mean())
        path_penalty = float(move_lengths.sum())
        w_info, w_cov, w_path = self.reward_weights
        reward = w_info * info_gain - w_cov * coverage_penalty - w_path * path_penalty
        step_info: dict[str, float | dict[str, float]] = {
            "info_gain": info_gain,
            "coverage_penalty": coverage_penalty,
            "path_penalty": path_penalty,
        }
        if self.track_metrics:
            step_info["metrics"] = self._accumulate_metrics()

        ended = self.steps >= self.budget
        if ended:
            step_info["episode_metrics"] = self.episode_metrics()
        observations = self._observations()
        rewards = {agent: reward for agent in self.agents}
        terminated = ended and self.mission_end == "termination"
        terminations = {agent: terminated for agent in self.agents}
        truncations = {agent: ended and not terminated for agent in self.agents}
        infos = {agent: {key: (dict(v) if isinstance(v, dict) else v) for key, v in step_info.items()}
                 for agent in self.agents}  # fmt: skip
        if ended:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The centralized state: true target positions and velocities, agent coordinates, remaining budget.

        Read-only (as every observation array): ``state().copy()`` gives one to write.
        """
        self._require_episode("state")
        return self._state

    def render(self) -> np.ndarray | None:
        self._require_episode("render")
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; set render_mode at construction")
            return None
        scene = self.scene()
        if self.render_mode == "rgb_array":
            return draw(scene)
        import matplotlib.pyplot as plt

        if self._figure is None:
            self._figure = plt.figure(figsize=(6, 6))
        draw(scene, self._figure)
        plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None

    # --------------------------------------------------------------------------------------------- metrics
    def current_metrics(self) -> dict[str, float]:
        """Avg Unc, JSD and RMSE of the belief now (40 x 40 grid), and the visits counted so far."""
        self._require_episode("current_metrics")
        return {**self.belief_metrics(self._belief), **self._visit_metrics()}

    def belief_metrics(self, belief: TargetBeliefs) -> dict[str, float]:
        """Avg Unc, JSD and RMSE (40 x 40 grid) of any belief against the true targets now: the team's
        (:meth:`current_metrics`) or one an on-board agent holds (``compass_sb3.onboard``)."""
        self._require_episode("belief_metrics")
        mean, var = belief.predict(self._metric_grid, self.time)
        return belief_metrics(self._metric_grid, self.routes.positions(self.time), mean, np.sqrt(var))

    def sensor_readings(self) -> dict[str, SensorReading]:
        """Each agent's sensing in the last ``reset`` or ``step``: what its own sensor gave it (the hook that feeds
        an on-board agent, ``compass_sb3.onboard``; the team belief records all of them, merged)."""
        self._require_episode("sensor_readings")
        return dict(zip(self.possible_agents, self._readings, strict=True))

    def episode_metrics(self) -> dict[str, float]:
        """Grid metrics averaged over the steps they were computed at (all with ``track_metrics``), and visits."""
        self._require_episode("episode_metrics")
        if self.track_metrics:
            averages = {key: total / self._metric_steps for key, total in self._metric_sums.items()}
            return {**averages, **self._visit_metrics(), "metric_steps": self._metric_steps}
        return {**self.current_metrics(), "metric_steps": 1}

    def _accumulate_metrics(self) -> dict[str, float]:
        metrics = self.current_metrics()
        for key in self._metric_sums:
            self._metric_sums[key] += metrics[key]
        self._metric_steps += 1
        return metrics

    def _visit_metrics(self) -> dict[str, float]:
        return {"min_visits": float(self.visits.min()), "avg_visits": float(self.visits.mean())}

    # ------------------------------------------------------------------------------------------- internals
    def _require_episode(self, method: str) -> None:
        if not self._has_episode:
            raise RuntimeError(f"{method}() called before reset(); call reset() first")

    def _validated_moves(self, actions: Any) -> np.ndarray:
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict of one action per live agent, got {type(actions).__name__}")
        missing = [agent for agent in self.agents if agent not in actions]
        unknown = [agent for agent in actions if agent not in self.agents]
        if missing or unknown:
            raise ValueError(f"actions must name every live agent once: missing {missing}, unknown {unknown}")
        return np.array([self._validated_move(agent, actions[agent]) for agent in self.agents], dtype=np.int64)

    def _validated_move(self, agent: str, action: Any) -> int:
        """``action`` of the live ``agent`` as an int; ``ValueError`` unless its ``action_mask`` allows that move."""
        if type(action) is int or isinstance(action, np.integer):  # the common case, without an array
            a = int(action)
        else:
            try:
                array = np.asarray(action)
            except ValueError:  # a ragged sequence
                array = np.asarray(None)
            if array.size != 1 or array.dtype.kind not in "iu":
                raise ValueError(f"action of {agent} must be one integer, got {action!r}")
            a = int(array.reshape(()))
        if not 0 <= a < self.n_actions:
            raise ValueError(f"action of {agent} must be an integer in [0, {self.n_actions - 1}], got {a}")
        node = self.agent_nodes[self.possible_agents.index(agent)]
        if not self.graph.neighbor_mask[node, a]:
            valid = np.flatnonzero(self.graph.neighbor_mask[node]).tolist()
            raise ValueError(f"action {a} of {agent} is not a valid move from node {node}; valid actions: {valid}")
        return a

    def _variance_at_targets(self) -> np.ndarray:
        """(N,) the GP variance of each target at its own true position now."""
        return self._belief.variance_of_each_at(self.routes.positions(self.time), self.time)

    def _record_observations(
        self, origins: np.ndarray | None = None, move_lengths: np.ndarray | None = None, start_time: float = 0.0
    ) -> None:
        """Sense from this step's samples (:meth:`_samples`); record the team's observations and each agent's own.

        Each agent's samples become its :class:`SensorReading` (:meth:`sensor_readings`); the team belief records
        them merged (``merge_readings``), each agent's own belief its own, by the code an on-board agent runs.

        :param origins: (M,) the nodes the agents left in this step (None at reset: sense at the start nodes)
        :param move_lengths: (M,) the lengths of their moves
        :param start_time: the time the step began
        """
        owner, xy, times = self._samples(origins, move_lengths, start_time)
        if len(times) == 0:  # no agent reached its next sample point in this step
            self._readings = [SensorReading.empty(self.n_targets) for _ in range(self.n_agents)]
            return
        if times[0] == times[-1] and (times == times[0]).all():  # one instant (sampling "step_end", often "clock")
            sample_target_xy = self.routes.positions(float(times[0]))[None]  # (1, N, 2)
        else:
            instants, at_instant = np.unique(times, return_inverse=True)
            sample_target_xy = np.stack([self.routes.positions(t) for t in instants.tolist()])[at_instant]  # (S, N, 2)
        offset = xy[:, None] - sample_target_xy
        detected = np.sqrt(offset[..., 0] ** 2 + offset[..., 1] ** 2) <= self.sensing_radius  # (S, N)
        # A visit is an instant at which some sample detects the target (at most one per instant).
        if len(sample_target_xy) == 1:
            self.visits += detected.any(0)
        else:
            seen_at = np.zeros((len(instants), self.n_targets), dtype=bool)
            sample, target = np.nonzero(detected)
            seen_at[at_instant[sample], target] = True
            self.visits += seen_at.sum(0)
        fixes = np.where(detected[:, :, None], sample_target_xy, 0.0)  # a sensor fixes only what it detects
        if (np.diff(owner) < 0).any():  # sampling "clock" interleaves the agents: one run per agent (stable sort)
            by_agent = np.argsort(owner, kind="stable")
            owner, xy, times, detected, fixes = (a[by_agent] for a in (owner, xy, times, detected, fixes))
        bounds = np.searchsorted(owner, np.arange(self.n_agents + 1)).tolist()
        self._readings = [
            SensorReading(xy[a:b], times[a:b], detected[a:b], fixes[a:b])
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]
        nodes = self.agent_nodes.tolist()
        team = merge_readings([(m, nodes[m], r) for m, r in enumerate(self._readings)])
        record_reading(self._belief, team, self.detection_position)
        for belief, reading in zip(self._agent_beliefs, self._readings, strict=False):
            record_reading(belief, reading, self.detection_position)

    def _samples(
        self, origins: np.ndarray | None, move_lengths: np.ndarray | None, start_time: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where and when the agents sense in this step: owner agent (S,), positions (S, 2), times (S,).

        - ``"step_end"``: every agent once, at its node at the step's end (at reset, at its start node).
        - ``"travel"``: agent m senses wherever its travelled distance since the episode began is a multiple of
          ``sample_spacing``: at distance ``d`` along its edge of length L, at the point ``d / L`` of the way, at time
          ``start_time + d`` (unit speed); an agent that has arrived and waits senses nothing.
        - ``"clock"``: every agent senses at each instant ``k * sample_spacing`` of the step, where it is then: on
          its edge at the point ``(tau - start_time) / L`` of the way, or at its new node once it has arrived.

        At reset every agent senses at its start node at t = 0. Each agent's samples are in time order (the team's
        order is ``merge_readings``'s).
        """
        if origins is None or self.sampling == "step_end":
            agents = np.arange(self.n_agents)
            return agents, self.graph.positions[self.agent_nodes], np.full(self.n_agents, self.time)
        assert move_lengths is not None  # given with origins
        spacing = self.sample_spacing
        if self.sampling == "clock":
            last = int(np.floor(self.time / spacing + CLOCK_TOLERANCE))
            instants = spacing * np.arange(self._next_instant, last + 1)
            self._next_instant = max(self._next_instant, last + 1)
            owner = np.tile(np.arange(self.n_agents), len(instants))
            times = np.repeat(instants, self.n_agents)
            along = np.minimum(times - start_time, move_lengths[owner])
        else:
            reach = self._since_sample + move_lengths
            counts = np.floor(reach / spacing).astype(np.int64)
            owner = np.repeat(np.arange(self.n_agents), counts)
            # the k-th sample of agent m lies k * spacing - (distance since its last sample) along its edge
            k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts) + 1
            along = k * spacing - self._since_sample[owner]
            self._since_sample = reach - counts * spacing
            times = start_time + along
        start_xy = self.graph.positions[origins[owner]]
        end_xy = self.graph.positions[self.agent_nodes[owner]]
        fraction = along / move_lengths[owner]
        xy = start_xy + fraction[:, None] * (end_xy - start_xy)
        return owner, xy, times

    def _node_prediction(self, belief: TargetBeliefs) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance (N, 2 K) of ``belief`` at the nodes now and ``horizon`` later (time-major)."""
        return belief.predict_at_query_points([self.time, self.time + self.horizon])

    def _update_features(self, team_prediction: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Push this step's node features to the history and refresh the per-step observation parts.

        :param team_prediction: mean and variance (N, 2 K) of the team belief at the nodes now and ``horizon``
            later (time-major); read only when the team's measurements are shared (None otherwise)
        """
        if self.communication == "shared":
            assert team_prediction is not None  # reset and step predict whenever the measurements are shared
            predictions = [team_prediction]
            observers = [self.agent_nodes]
        else:
            predictions = [self._node_prediction(belief) for belief in self._agent_beliefs]
            if self.communication == "positions":
                observers = [self.agent_nodes] * self.n_agents
            else:
                observers = [self.agent_nodes[m : m + 1] for m in range(self.n_agents)]
        self._views = [
            features.update(prediction, nodes)
            for features, prediction, nodes in zip(self._node_features, predictions, observers, strict=True)
        ]
        self._state = read_only(
            np.concatenate(
                [
                    self.routes.positions(self.time).ravel(),
                    self.routes.velocities(self.time).ravel(),
                    self.graph.positions[self.agent_nodes].ravel(),
                    [1.0 - self.steps / self.budget],
                ]
            ).astype(np.float32)
        )

    def _observations(self) -> dict[str, dict[str, np.ndarray]]:
        return {
            agent: agent_observation(
                self.graph,
                self._graph_neighbors,
                m,
                int(self.agent_nodes[m]),
                self._views[m if self._agent_beliefs else 0],
                self._state,
            )
            for m, agent in enumerate(self.agents)
        }

    def scene(self) -> Scene:
        """What a picture of the current step shows (see ``compass_sb3.envs.rendering``)."""
        self._require_episode("scene")
        grid = metric_grid(MAP_RESOLUTION)
        _, var = self._belief.predict(grid, self.time)
        std = np.sqrt(var)
        shown = std.mean(0) if self.render_target is None else std[self.render_target]
        resolution = int(round(np.sqrt(len(grid))))
        which = "mean over targets" if self.render_target is None else f"target {self.render_target}"
        return Scene(
            positions=self.graph.positions,
            neighbors=self.graph.neighbors,
            neighbor_mask=self.graph.neighbor_mask,
            trajectories=self.trajectories,
            target_positions=self.routes.positions(self.time),
            uncertainty=shown.reshape(resolution, resolution),
            sensing_radius=self.sensing_radius,
            title=f"step {self.steps}/{self.budget}, t = {self.time:.2f}, GP std ({which})",
        )


class MoveCheckingAECEnv(parallel_to_aec_wrapper):
    """PettingZoo's ``parallel_to_aec`` wrapper, refusing an invalid move at the agent's own step.

    The parallel env sees the moves of a round only at its last agent's step; this checks each live agent's action
    when it is given (``ValueError``, nothing changed), so that the error names the agent that made it.

    :param parallel_env: the persistent-monitoring parallel env
    """

    env: PersistentMonitoringEnv

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if not (self.terminations[agent] or self.truncations[agent]):
            self.env._validated_move(agent, action)
        super().step(action)
