"""Wall-clock cost of ``CompassPolicy`` decisions and of ``CompassPPO`` training, and the memory they take.

Three sections, every process held to one BLAS/OpenMP/torch thread:

1. **One team decision** at K = 200, M = 3, N = 8 (env defaults otherwise, training mode ``track_metrics=False``),
   on real observations of whole ``persistent_monitoring_v0`` episodes driven by the policy's own deterministic
   actions (the env step runs outside the timed regions). Per decision it times

   - ``model.act(observations)``: all M agents in one call (stacking, ``predict``, the returned dict),
   - the raw forward ``model.policy(obs_tensor)`` under ``torch.no_grad()`` on the team batch (M rows, one team:
     ``team_groups`` returns M, so the encoder runs once),
   - ``policy.logits_and_values`` on the team batch (grouped),
   - ``policy.logits_and_values`` on a batch of the same shape whose rows come from M different env steps (agent
     ``j`` of the decision ``j`` steps back), so that ``team_groups`` returns 1 and the encoder runs M times,
   - ``policy.logits_and_values`` on the team batch itself with the grouping switched off (``team_groups`` forced to
     1 on the instance), which also checks that grouped and ungrouped outputs agree.

   Medians are reported with the ungrouped / grouped ratios.
2. **Training throughput** of ``CompassPPO("CompassPolicy", make_vec_env(n_envs=16, ...), seed=0)`` with its
   defaults (n_steps, batch_size and n_epochs read off its signature): ``learn`` for two iterations, split by an
   SB3 callback into rollout (``_on_rollout_start`` to ``_on_rollout_end``) and update (rollout end to the next
   rollout start, or to the end of ``learn``). Rates count agent steps (``n_steps * num_envs`` per iteration,
   ``num_envs = n_envs * M``). The first iteration includes the warm-up; the second is the steady state.
3. **Memory**: the process's peak RSS (``ru_maxrss``) after training (and of its worker processes, if any), and the
   storage of the rollout buffer (every observation array plus actions, rewards, returns, values, log_probs,
   advantages, episode_starts).

With ``--compare`` it runs only a fourth section instead: the config block that real runs use
(``PersistentMonitoringCPU-v0`` of zoo_configs/compass.yml: 16 env copies, n_steps 100, batch_size 240, n_epochs 2,
d_model 64) trained for two learn iterations on the training implementation of commit 26f1584 (``Reference*`` below:
the same hyperparameters and network, computed as they were then) and on today's, alternating for
``--compare-rounds`` rounds in one process, with the rollout, update and overall rates of each and the ratio of the
overall rates (mean over rounds), and of the steady-state rates (last iterations: the reference's first training also
pays the process's warm-up). The load average is printed before each training. It then checks that both compute
the same: today's policy and the reference with the same weights on one minibatch of the last rollout (values,
log-probabilities, entropies and gradients in training, logits and values in the rollout's eval mode), and the
observations of the reference's and today's vector env over ``AGREEMENT_STEPS`` steps (bit for bit).

The 1-minute load average is printed before and after, to show whether the machine was busy. The default run takes
about a minute on 2 cores (63 s on 2026-12-17, nothing else running).

Run from the repository root::

    python benchmarks/bench_policy.py
    python benchmarks/bench_policy.py --decisions 200 --n-envs 16 --n-steps 100 --n-epochs 4 --batch-size 240
    python benchmarks/bench_policy.py --num-cpus 2
    python benchmarks/bench_policy.py --compare      # about 4 minutes
"""

from __future__ import annotations

import os

# One thread per process; this must happen before numpy (or anything importing it) is loaded.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import inspect  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from collections import deque  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import stable_baselines3  # noqa: E402
import torch  # noqa: E402
from machine import cpu_model  # noqa: E402  (benchmarks/machine.py, beside this script)
from stable_baselines3.common.buffers import DictRolloutBuffer  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm  # noqa: E402
from stable_baselines3.common.preprocessing import preprocess_obs  # noqa: E402
from supersuit.vector import ConcatVecEnv, MarkovVectorEnv  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402
from torch import nn  # noqa: E402

from compass_sb3 import make_vec_env  # noqa: E402
from compass_sb3.buffers import TeamDictRolloutBuffer  # noqa: E402
from compass_sb3.envs import persistent_monitoring_v0  # noqa: E402
from compass_sb3.episode import Observations, TeamPolicy, play_episode  # noqa: E402
from compass_sb3.experiment import DEFAULT_CONFIG, Experiment  # noqa: E402
from compass_sb3.policies import CompassPolicy  # noqa: E402
from compass_sb3.policies.compass_policy import TEAM_KEYS  # noqa: E402
from compass_sb3.policies.layout import LAPLACIAN_ENCODING_DIM  # noqa: E402
from compass_sb3.policies.networks import SpatioTemporalEncoder  # noqa: E402
from compass_sb3.ppo import CompassPPO  # noqa: E402
from compass_sb3.registration import PAPER_SETTING  # noqa: E402

N_NODES, N_AGENTS, N_TARGETS = (PAPER_SETTING[key] for key in ("n_nodes", "n_agents", "n_targets"))
ENV_KWARGS = dict(n_nodes=N_NODES, n_agents=N_AGENTS, n_targets=N_TARGETS)
# About 200 timed team decisions: 7 episodes of the default budget of 30 steps give 210.
DEFAULT_DECISIONS = 200
# Untimed decisions before measuring (imports, allocator, torch kernel selection).
WARMUP_DECISIONS = 10
# Episode seeds of the decision section start here (the warm-up uses the first one).
DECISION_SEED = 0
# The training configuration: CompassPPO's defaults, 16 env copies, two learn iterations.
DEFAULT_N_ENVS = 16
_PPO_DEFAULTS = inspect.signature(CompassPPO.__init__).parameters
DEFAULT_N_STEPS = _PPO_DEFAULTS["n_steps"].default
DEFAULT_N_EPOCHS = _PPO_DEFAULTS["n_epochs"].default
DEFAULT_BATCH_SIZE = _PPO_DEFAULTS["batch_size"].default
DEFAULT_NUM_CPUS = 0
TRAIN_ITERATIONS = 2
TRAIN_SEED = 0
# The comparison section trains the config block that real runs use, on today's implementation and on the reference.
COMPARE_BLOCK = "PersistentMonitoringCPU-v0"
DEFAULT_COMPARE_ROUNDS = 2
# Vector-env steps over which the reference's and today's observations are compared: past the end of the first
# episodes (the default budget ends them within about 30 steps), so that automatic resets are among them.
AGREEMENT_STEPS = 40
# A vector env of one copy for the decision section's model (its rollout buffer is never filled).
DECISION_MODEL_N_ENVS = 1
TORCH_THREADS = 1
NS_PER_MS = 1e6
NS_PER_S = 1e9
BYTES_PER_MB = 2**20
# ru_maxrss is in KiB on Linux.
MAXRSS_BYTES = 1024
BUFFER_ARRAYS = ("actions", "rewards", "returns", "values", "log_probs", "advantages", "episode_starts")


# ------------------------------------------------------------------------------------------- one team decision
@dataclass
class DecisionTimings:
    """Raw timings (nanoseconds) of the decision section, and the largest grouped/ungrouped output difference."""

    act_ns: list[int] = field(default_factory=list)
    forward_ns: list[int] = field(default_factory=list)
    grouped_ns: list[int] = field(default_factory=list)
    mixed_ns: list[int] = field(default_factory=list)
    forced_ns: list[int] = field(default_factory=list)
    max_logit_diff: float = 0.0
    max_value_diff: float = 0.0

    @staticmethod
    def median_ms(values: list[int]) -> float:
        """Median of ``values`` in milliseconds (NaN when empty)."""
        return float(np.median(values)) / NS_PER_MS if values else float("nan")


def team_batch(observations: Observations) -> dict[str, np.ndarray]:
    """The M agents' observations stacked in agent order, as ``CompassPPO.act`` stacks them."""
    agents = list(observations)
    return {key: np.stack([observations[agent][key] for agent in agents]) for key in observations[agents[0]]}


def mixed_batch(history: deque[Observations]) -> dict[str, np.ndarray]:
    """Row ``j``: agent ``j``'s observation ``j`` decisions back (``history[-1]`` is now); no two rows share nodes."""
    agents = list(history[-1])
    rows = [history[-1 - j][agent] for j, agent in enumerate(agents)]
    return {key: np.stack([row[key] for row in rows]) for key in rows[0]}


def timed_ns(function: Callable[[], Any]) -> tuple[int, Any]:
    """Run ``function()`` once; its wall time (ns) and its result."""
    start = time.perf_counter_ns()
    result = function()
    return time.perf_counter_ns() - start, result


def time_forwards(model: CompassPPO, history: deque[Observations], timings: DecisionTimings | None) -> None:
    """Time the raw forwards on the newest team batch and on the mixed batch; record unless ``timings`` is None."""
    policy = model.policy
    obs_tensor, _ = policy.obs_to_tensor(team_batch(history[-1]))
    mixed_tensor, _ = policy.obs_to_tensor(mixed_batch(history)) if len(history) == N_AGENTS else (None, None)
    with torch.no_grad():
        if policy.team_groups(obs_tensor) != N_AGENTS:
            raise RuntimeError("the team batch is not grouped: the M agents' node tensors differ")
        forward_ns, _ = timed_ns(lambda: policy(obs_tensor, deterministic=True))
        grouped_ns, (logits, values) = timed_ns(lambda: policy.logits_and_values(obs_tensor))
        policy.team_groups = lambda obs: 1  # instance attribute: the same batch, one encoding per row
        try:
            forced_ns, (forced_logits, forced_values) = timed_ns(lambda: policy.logits_and_values(obs_tensor))
        finally:
            del policy.team_groups
        mixed_ns = None
        if mixed_tensor is not None:
            if policy.team_groups(mixed_tensor) != 1:
                raise RuntimeError("the mixed batch is grouped: rows of different env steps share node tensors")
            mixed_ns, _ = timed_ns(lambda: policy.logits_and_values(mixed_tensor))
    if timings is None:
        return
    timings.forward_ns.append(forward_ns)
    timings.grouped_ns.append(grouped_ns)
    timings.forced_ns.append(forced_ns)
    if mixed_ns is not None:
        timings.mixed_ns.append(mixed_ns)
    valid = obs_tensor["action_mask"] > 0.5  # masked logits are the same constant either way
    timings.max_logit_diff = max(timings.max_logit_diff, float((logits - forced_logits)[valid].abs().max()))
    timings.max_value_diff = max(timings.max_value_diff, float((values - forced_values).abs().max()))


class TimedTeamPolicy(TeamPolicy):
    """The model's deterministic team decisions, each timed (after ``WARMUP_DECISIONS`` untimed ones) with its forwards.

    :param model: the model that decides
    :param timings: where the timings go
    """

    def __init__(self, model: CompassPPO, timings: DecisionTimings) -> None:
        self.model = model
        self.timings = timings
        self.done = -WARMUP_DECISIONS
        self.history: deque[Observations] = deque(maxlen=N_AGENTS)

    def reset(self, observations: Observations, seed: int | None = None) -> None:
        """A new episode: mixed batches stay within one episode."""
        self.history.clear()

    def act(self, observations: Observations) -> dict[str, int]:
        """Decide, timing the decision and the forwards on its batch."""
        record = self.timings if self.done >= 0 else None
        self.history.append(observations)
        act_ns, actions = timed_ns(lambda: self.model.act(observations, deterministic=True))
        time_forwards(self.model, self.history, record)
        if record is not None:
            record.act_ns.append(act_ns)
        self.done += 1
        return actions


def benchmark_decisions(n_decisions: int) -> DecisionTimings:
    """Time at least ``n_decisions`` team decisions (whole episodes) of a freshly built model."""
    vec_env = make_vec_env(n_envs=DECISION_MODEL_N_ENVS, env_kwargs=ENV_KWARGS, seed=TRAIN_SEED)
    model = CompassPPO("CompassPolicy", vec_env, seed=TRAIN_SEED, torch_threads=TORCH_THREADS)
    model.policy.set_training_mode(False)
    env = persistent_monitoring_v0.parallel_env(**ENV_KWARGS, track_metrics=False)
    policy = TimedTeamPolicy(model, DecisionTimings())
    seed = DECISION_SEED
    while policy.done < n_decisions:
        play_episode(env, policy, seed)
        seed += 1
    env.close()
    vec_env.close()
    return policy.timings


def decision_table(t: DecisionTimings) -> str:
    """The decision section as a Markdown table."""
    grouped = t.median_ms(t.grouped_ns)
    rows = [
        ("`model.act(observations)` (M agents, one call)", t.act_ns, ""),
        ("`model.policy(obs_tensor)`, team batch (grouped)", t.forward_ns, ""),
        ("`logits_and_values`, team batch (grouped, 1 encoding)", t.grouped_ns, "1.00x"),
        ("`logits_and_values`, rows of M different steps (ungrouped, M encodings)", t.mixed_ns,
         f"{t.median_ms(t.mixed_ns) / grouped:.2f}x"),
        ("`logits_and_values`, team batch, grouping forced off (M encodings)", t.forced_ns,
         f"{t.median_ms(t.forced_ns) / grouped:.2f}x"),
    ]  # fmt: skip
    lines = [
        f"| call (K={N_NODES}, M={N_AGENTS}, N={N_TARGETS}, batch of M rows) | median (ms) | timed calls | / grouped |",
        "|---|---:|---:|---:|",
    ]
    for name, values, ratio in rows:
        lines.append(f"| {name} | {t.median_ms(values):.3f} | {len(values)} | {ratio} |")
    return "\n".join(lines)


def decision_lines(t: DecisionTimings) -> list[str]:
    """The gain from encoding once per team, and the grouped/ungrouped agreement."""
    grouped, mixed, forced = (t.median_ms(v) for v in (t.grouped_ns, t.mixed_ns, t.forced_ns))
    return [
        f"Grouped {grouped:.3f} ms, ungrouped {mixed:.3f} ms (different steps) / {forced:.3f} ms (grouping off): "
        f"ratio {mixed / grouped:.2f}x / {forced / grouped:.2f}x",
        f"Grouped vs grouping-off outputs, max abs difference: logits {t.max_logit_diff:.2e}, "
        f"values {t.max_value_diff:.2e}",
    ]


# --------------------------------------------------------------------------------------------------- training
class PhaseTimer(BaseCallback):
    """Timestamps (``perf_counter_ns``) of every rollout's start and end, for splitting ``learn`` into phases."""

    def __init__(self) -> None:
        super().__init__()
        self.rollout_starts: list[int] = []
        self.rollout_ends: list[int] = []

    def _on_rollout_start(self) -> None:
        self.rollout_starts.append(time.perf_counter_ns())

    def _on_rollout_end(self) -> None:
        self.rollout_ends.append(time.perf_counter_ns())

    def _on_step(self) -> bool:
        return True


@dataclass
class Iteration:
    """One learn iteration: its agent steps and its rollout and update wall times (seconds)."""

    agent_steps: int
    rollout_s: float
    update_s: float


@dataclass
class TrainingResult:
    """The learn iterations, the time before the first rollout, and the trained model (for the memory section)."""

    iterations: list[Iteration]
    setup_s: float
    learn_s: float
    model: CompassPPO


@dataclass(frozen=True)
class TrainingSettings:
    """The training section's configuration (the command line's flags)."""

    n_envs: int = DEFAULT_N_ENVS
    n_steps: int = DEFAULT_N_STEPS
    n_epochs: int = DEFAULT_N_EPOCHS
    batch_size: int = DEFAULT_BATCH_SIZE
    num_cpus: int = DEFAULT_NUM_CPUS


def benchmark_training(settings: TrainingSettings) -> TrainingResult:
    """Build the vector env and model of the chosen config and time ``TRAIN_ITERATIONS`` learn iterations."""
    vec_env = make_vec_env(n_envs=settings.n_envs, env_kwargs=ENV_KWARGS, seed=TRAIN_SEED, num_cpus=settings.num_cpus)
    model = CompassPPO(
        "CompassPolicy",
        vec_env,
        n_steps=settings.n_steps,
        batch_size=settings.batch_size,
        n_epochs=settings.n_epochs,
        seed=TRAIN_SEED,
        torch_threads=TORCH_THREADS,
    )
    return timed_learn(model, vec_env)


def timed_learn(model: CompassPPO, vec_env: Any) -> TrainingResult:
    """``TRAIN_ITERATIONS`` learn iterations of ``model``, split into rollout and update; closes ``vec_env``."""
    timer = PhaseTimer()
    steps_per_iteration = model.n_steps * model.n_envs
    start = time.perf_counter_ns()
    model.learn(total_timesteps=TRAIN_ITERATIONS * steps_per_iteration, callback=timer)
    end = time.perf_counter_ns()
    next_starts = [*timer.rollout_starts[1:], end]
    iterations = [
        Iteration(steps_per_iteration, (r_end - r_start) / NS_PER_S, (u_end - r_end) / NS_PER_S)
        for r_start, r_end, u_end in zip(timer.rollout_starts, timer.rollout_ends, next_starts, strict=True)
    ]
    vec_env.close()
    return TrainingResult(iterations, (timer.rollout_starts[0] - start) / NS_PER_S, (end - start) / NS_PER_S, model)


def training_table(result: TrainingResult) -> str:
    """The training section as a Markdown table: each iteration, and all of them together."""
    lines = [
        "| iterations | agent steps | rollout (s) | update (s) | total (s) | agent-steps/s overall "
        "| rollout-only agent-steps/s | update-only agent-steps/s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    its = result.iterations
    labelled = [(f"{i + 1}{' (warm-up)' if i == 0 else ' (steady state)'}", [it]) for i, it in enumerate(its)]
    labelled.append((f"all {len(its)}", its))
    for label, group in labelled:
        steps = sum(it.agent_steps for it in group)
        rollout = sum(it.rollout_s for it in group)
        update = sum(it.update_s for it in group)
        lines.append(
            f"| {label} | {steps} | {rollout:.2f} | {update:.2f} | {rollout + update:.2f} "
            f"| {steps / (rollout + update):.0f} | {steps / rollout:.0f} | {steps / update:.0f} |"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------ training: reference implementation
# The implementation of training before the speed-ups of issue 30 (commit 26f1584), kept here only for the side-by-side
# comparison: the same hyperparameters and the same network, computed as it was then. Each class restores one
# difference; the library itself no longer has these paths.
class ReferenceEncoder(SpatioTemporalEncoder):
    """The encoder as it was: every history slot embedded (two GP layers, coordinates and presence summed, the
    presence by a matrix product) before the temporal attention forms keys and values per slot."""

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        node_graph = obs["node_graph"]
        coordinates = node_graph[..., :2]
        laplacian = node_graph[..., 2 : 2 + LAPLACIAN_ENCODING_DIM]
        nearest_agent = node_graph[..., -1:]
        projection = self.input_projection
        node_history = obs["node_history"]
        history = projection.gp(node_history[..., : projection.gp_features])
        history = history + projection.coordinates(coordinates).unsqueeze(2)
        if projection.presence_flag is not None:
            history = history + projection.presence_flag(node_history[..., projection.gp_features :])
        nodes = self.temporal(history, obs["history_mask"]) + self.laplacian(laplacian)
        if self.presence_embedding is not None:
            nodes = nodes + self.presence_embedding((nearest_agent[..., 0] == 0).long())
        nodes = self.spatial(nodes)  # the default "graph" scope and spatial attention
        if self.nearest_agent_distance:
            nodes = torch.cat([nodes, nearest_agent], dim=-1)
        return self.output(nodes)


class ReferencePolicy(CompassPolicy):
    """The policy as it was: every row converted to float32 before the team check, which compared float values,
    torch's own Transformer layer (its attention's backward fills zero tensors for the packed projection), and every
    node embedded through the last spatial layer and the output layer before the heads pick the nodes they read."""

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        for network in self.networks:
            encoder = network.encoder
            encoder.__class__ = ReferenceEncoder
            for layer in encoder.spatial.layers:
                layer.__class__ = nn.TransformerEncoderLayer

    def team_groups(self, obs: dict[str, torch.Tensor]) -> int:
        m = self.layout.n_agents
        batch = obs["node_history"].shape[0]
        if m == 1 or batch % m:
            return 1
        for key in TEAM_KEYS:
            grouped = obs[key].reshape(batch // m, m, -1)
            if not torch.equal(grouped, grouped[:, :1].expand_as(grouped)):
                return 1
        return m

    def logits_and_values(self, obs: Any, with_values: bool = True) -> Any:
        obs = preprocess_obs(obs, self.observation_space, normalize_images=False)
        network = self._network(0)
        group = self.team_groups(obs)
        nodes = network.encoder({key: obs[key][::group] for key in TEAM_KEYS})
        values = network.critic(nodes, obs, group) if with_values else None
        return network.actor(nodes, obs, group), values


class ReferenceBuffer(TeamDictRolloutBuffer):
    """The buffer as it was: SB3's ``add`` (two copies of each observation), SB3's copy of the whole buffer into
    env-major order, then two copies per minibatch."""

    add = DictRolloutBuffer.add

    def get(self, batch_size: int | None = None) -> Any:
        n_samples = self.buffer_size * self.n_envs
        teams = np.random.permutation(n_samples // self.team_size)  # noqa: NPY002 - SB3 seeds the global RNG
        copy, step = np.divmod(teams, self.buffer_size)
        first_agent = copy * self.team_size
        indices = ((first_agent[:, None] + np.arange(self.team_size)) * self.buffer_size + step[:, None]).ravel()
        if not self.generator_ready:
            for key, obs in self.observations.items():
                self.observations[key] = self.swap_and_flatten(obs)
            for name in ("actions", "values", "log_probs", "advantages", "returns"):
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
            self.generator_ready = True
        batch_size = n_samples if batch_size is None else batch_size
        for start in range(0, n_samples, batch_size):
            yield DictRolloutBuffer._get_samples(self, indices[start : start + batch_size])


class ReferencePPO(CompassPPO):
    """CompassPPO as it was: SB3's rollout loop, which bootstraps truncated episodes one agent at a time."""

    def collect_rollouts(self, env: Any, callback: BaseCallback, rollout_buffer: Any, n_rollout_steps: int) -> bool:
        env.set_weights(self.current_reward_weights())
        env.reward_scale = self.reward_scale
        return OnPolicyAlgorithm.collect_rollouts(self, env, callback, rollout_buffer, n_rollout_steps)


def use_reference_concatenation(vec_env: Any) -> None:
    """Join the observations of ``vec_env`` (a one-process ``CompassVecEnv``) as SuperSuit does, as it was: each copy
    and then the vector fill zeroed buffers, iterating over every index's observation."""
    concat = vec_env.venv
    concat.concat_obs = types.MethodType(ConcatVecEnv.concat_obs, concat)
    for copy in concat.vec_envs:
        copy.concat_obs = types.MethodType(MarkovVectorEnv.concat_obs, copy)


def benchmark_block(implementation: str) -> TrainingResult:
    """``TRAIN_ITERATIONS`` learn iterations of ``COMPARE_BLOCK`` (zoo_configs/compass.yml) on ``implementation``."""
    experiment = Experiment.from_config(DEFAULT_CONFIG, COMPARE_BLOCK, seed=TRAIN_SEED)
    config = experiment.hyperparameters
    vec_env = experiment.make_vec_env()
    if implementation == "reference":
        use_reference_concatenation(vec_env)
        buffer_kwargs = {"team_size": N_AGENTS}  # (CompassPPO sets it for its own buffer class only)
        model: CompassPPO = ReferencePPO(ReferencePolicy, vec_env, seed=TRAIN_SEED, torch_threads=TORCH_THREADS,
                                         rollout_buffer_class=ReferenceBuffer, rollout_buffer_kwargs=buffer_kwargs,
                                         **config.algo_kwargs)  # fmt: skip
    else:
        model = CompassPPO(config.policy, vec_env, seed=TRAIN_SEED, torch_threads=TORCH_THREADS, **config.algo_kwargs)
    return timed_learn(model, vec_env)


def observation_agreement(steps: int) -> str:
    """Step two vector envs of ``COMPARE_BLOCK`` alike (random valid moves), one joining observations as SuperSuit
    does (the reference), and say whether every observation array is equal, dtype and bits, at every step."""
    experiment = Experiment.from_config(DEFAULT_CONFIG, COMPARE_BLOCK, seed=TRAIN_SEED)
    envs = [experiment.make_vec_env() for _ in range(2)]
    use_reference_concatenation(envs[0])
    rng = np.random.default_rng(TRAIN_SEED)
    observations = [env.reset() for env in envs]
    differing: set[str] = set()
    resets = 0
    for _ in range(steps):
        reference, new = observations
        differing |= {key for key in reference if reference[key].dtype != new[key].dtype
                      or not np.array_equal(reference[key], new[key])}  # fmt: skip
        moves = np.array([rng.choice(np.flatnonzero(mask)) for mask in reference["action_mask"]])
        steps_of_both = [env.step(moves) for env in envs]
        observations = [observation for observation, *_ in steps_of_both]
        resets += int(steps_of_both[0][2].sum()) // N_AGENTS
    for env in envs:
        env.close()
    verdict = f"differ in {sorted(differing)}" if differing else "are equal (dtype and bits)"
    return (f"Observations of the reference's and today's vector env over {steps} steps of random moves "
            f"({resets} episode ends among them): {verdict}")  # fmt: skip


def max_relative_difference(ours: list[torch.Tensor], theirs: list[torch.Tensor]) -> float:
    """The largest ``|ours - theirs| / |theirs|`` (Frobenius norms) over pairs of tensors."""
    pairs = zip(ours, theirs, strict=True)
    return max(float((a - b).norm() / b.norm().clamp(min=torch.finfo(b.dtype).tiny)) for a, b in pairs)


def agreement_lines(model: CompassPPO) -> list[str]:
    """Today's policy against the reference (``ReferencePolicy``) with the same weights, on one minibatch of
    ``model``'s last rollout: ``evaluate_actions`` (values, log-probabilities, entropies) and the gradients of PPO's
    loss in training mode, and the rollout's logits and values (eval mode, no gradients)."""
    policy = model.policy
    reference = ReferencePolicy(**policy._get_constructor_parameters())
    reference.load_state_dict(policy.state_dict())
    samples = next(model.rollout_buffer.get(model.batch_size))
    actions = samples.actions.long().flatten()
    valid = samples.observations["action_mask"] > 0
    outputs = []
    for network in (policy, reference):
        network.set_training_mode(True)
        network.zero_grad()
        values, log_prob, entropy = network.evaluate_actions(samples.observations, actions)
        ratio = torch.exp(log_prob - samples.old_log_prob)
        value_loss = ((samples.returns - values.flatten()) ** 2).mean()
        loss = -(samples.advantages * ratio).mean() + model.vf_coef * value_loss - model.ent_coef * entropy.mean()
        loss.backward()
        gradients = [parameter.grad.clone() for parameter in network.parameters() if parameter.grad is not None]
        network.set_training_mode(False)
        with torch.no_grad():
            logits, rollout_values = network.logits_and_values(samples.observations)
        outputs.append((values.detach(), log_prob.detach(), entropy.detach(), gradients, logits[valid], rollout_values))
    ours, theirs = outputs
    largest = [float((a - b).abs().max()) for a, b in zip(ours[:3] + ours[4:], theirs[:3] + theirs[4:], strict=True)]
    return [
        f"Today's policy against the reference, same weights, one minibatch ({len(actions)} rows) of the last rollout, "
        f"max abs difference: training values {largest[0]:.1e}, log-probabilities {largest[1]:.1e}, entropies "
        f"{largest[2]:.1e}; rollout (eval, no gradients) logits of the valid moves {largest[3]:.1e}, values "
        f"{largest[4]:.1e}; gradients of the loss, max relative difference per parameter "
        f"{max_relative_difference(ours[3], theirs[3]):.1e} ({len(ours[3])} parameters)"
    ]


def comparison_lines(results: dict[str, list[TrainingResult]], loads: dict[str, list[str]]) -> list[str]:
    """Each implementation's rates per round, and the ratio of the new to the reference."""
    lines = [
        "| implementation | round | load before (1, 5, 15 min) | rollout agent-steps/s | update agent-steps/s "
        "| overall agent-steps/s (all iterations) | overall, steady state (last iteration) |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    overall: dict[str, list[float]] = {}
    steady: dict[str, list[float]] = {}
    for name, runs in results.items():
        for index, (result, load) in enumerate(zip(runs, loads[name], strict=True)):
            its = result.iterations
            steps = sum(it.agent_steps for it in its)
            rollout, update = sum(it.rollout_s for it in its), sum(it.update_s for it in its)
            last = its[-1]
            overall.setdefault(name, []).append(steps / (rollout + update))
            steady.setdefault(name, []).append(last.agent_steps / (last.rollout_s + last.update_s))
            lines.append(
                f"| {name} | {index + 1} | {load} | {steps / rollout:.0f} | {steps / update:.0f} "
                f"| {steps / (rollout + update):.0f} | {last.agent_steps / (last.rollout_s + last.update_s):.0f} |"
            )
    reference, new = (float(np.mean(overall[name])) for name in ("reference", "new"))
    lines += ["", f"Overall agent-steps/s, mean over rounds: reference {reference:.0f}, new {new:.0f}, "
              f"ratio {new / reference:.2f}x"]  # fmt: skip
    # The first training of the process (the reference's first round) also pays the process's warm-up.
    reference, new = (float(np.mean(steady[name])) for name in ("reference", "new"))
    lines += [f"Steady state (last iteration of each training), mean over rounds: reference {reference:.0f}, new "
              f"{new:.0f}, ratio {new / reference:.2f}x"]  # fmt: skip
    return lines


# ----------------------------------------------------------------------------------------------------- memory
def buffer_mb(model: CompassPPO) -> tuple[float, float]:
    """Rollout-buffer storage in MB: (observation arrays, observations plus the other arrays)."""
    buffer = model.rollout_buffer
    observations = sum(array.nbytes for array in buffer.observations.values())
    others = sum(getattr(buffer, name).nbytes for name in BUFFER_ARRAYS)
    return observations / BYTES_PER_MB, (observations + others) / BYTES_PER_MB


def peak_rss_mb(who: int) -> float:
    """Peak resident set size in MB of ``resource.RUSAGE_SELF`` or the largest of ``RUSAGE_CHILDREN``."""
    return resource.getrusage(who).ru_maxrss * MAXRSS_BYTES / BYTES_PER_MB


def memory_table(model: CompassPPO, rss_after_decisions_mb: float) -> str:
    """The memory section as a Markdown table."""
    buffer = model.rollout_buffer
    obs_mb, total_mb = buffer_mb(model)
    lines = [
        "| quantity | MB |",
        "|---|---:|",
        f"| peak RSS of this process after the decision section | {rss_after_decisions_mb:.1f} |",
        f"| peak RSS of this process after training | {peak_rss_mb(resource.RUSAGE_SELF):.1f} |",
        f"| peak RSS of the largest worker process (num_cpus > 1 only) | {peak_rss_mb(resource.RUSAGE_CHILDREN):.1f} |",
        f"| rollout buffer: observations ({buffer.buffer_size} steps x {buffer.n_envs} envs) | {obs_mb:.1f} |",
        f"| rollout buffer: observations + {', '.join(BUFFER_ARRAYS)} | {total_mb:.1f} |",
    ]
    for key, array in buffer.observations.items():
        lines.append(f"| &nbsp;&nbsp;`{key}` {array.dtype} {tuple(array.shape)} | {array.nbytes / BYTES_PER_MB:.2f} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------------- main
def load_average() -> str:
    """The 1, 5 and 15 minute load averages."""
    return ", ".join(f"{load:.2f}" for load in os.getloadavg())


def header(decisions: int, settings: TrainingSettings) -> str:
    """One line with library versions, CPU and the run's settings."""
    return (
        f"torch {torch.__version__} | stable-baselines3 {stable_baselines3.__version__} | numpy {np.__version__} | "
        f"Python {platform.python_version()} | CPU: {cpu_model()} ({os.cpu_count()} logical CPUs) | "
        f"{TORCH_THREADS} thread | K={N_NODES}, M={N_AGENTS}, N={N_TARGETS}, decisions={decisions}, "
        f"n_envs={settings.n_envs}, n_steps={settings.n_steps}, n_epochs={settings.n_epochs}, "
        f"batch_size={settings.batch_size}, num_cpus={settings.num_cpus}"
    )


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line arguments."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--decisions", type=int, default=DEFAULT_DECISIONS, help="timed team decisions")
    parser.add_argument("--n-envs", type=int, default=DEFAULT_N_ENVS, help="env copies of the training run")
    parser.add_argument("--n-steps", type=int, default=DEFAULT_N_STEPS, help="rollout length per env index")
    parser.add_argument("--n-epochs", type=int, default=DEFAULT_N_EPOCHS, help="epochs over each rollout")
    parser.add_argument("--batch-size", type=int, default=DEFAULT_BATCH_SIZE, help="minibatch size, a multiple of M")
    parser.add_argument("--num-cpus", type=int, default=DEFAULT_NUM_CPUS, help="make_vec_env worker processes")
    parser.add_argument(
        "--compare",
        action="store_true",
        help=f"only train {COMPARE_BLOCK} on the reference implementation and on today's, alternating",
    )
    parser.add_argument("--compare-rounds", type=int, default=DEFAULT_COMPARE_ROUNDS, help="rounds of --compare")
    args = parser.parse_args(argv)
    for name in ("decisions", "n_envs", "n_steps", "n_epochs", "batch_size", "compare_rounds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.batch_size % N_AGENTS:
        parser.error(f"--batch-size must be a multiple of M = {N_AGENTS}")
    if args.num_cpus < 0:
        parser.error("--num-cpus must be >= 0")
    return args


def compare(rounds: int) -> None:
    """The comparison section: ``COMPARE_BLOCK`` trained on the reference implementation and on today's, alternating."""
    block = Experiment.from_config(DEFAULT_CONFIG, COMPARE_BLOCK, seed=TRAIN_SEED).hyperparameters
    print(
        f"torch {torch.__version__} | stable-baselines3 {stable_baselines3.__version__} | CPU: {cpu_model()} "
        f"({os.cpu_count()} logical CPUs) | {TORCH_THREADS} thread | block {COMPARE_BLOCK} of {DEFAULT_CONFIG.name}: "
        f"n_envs={block.n_envs}, {block.algo_kwargs}, env_kwargs={block.env_kwargs} | {TRAIN_ITERATIONS} learn "
        f"iterations per training, {rounds} rounds (reference, then new)"
    )
    start = time.perf_counter()
    results: dict[str, list[TrainingResult]] = {"reference": [], "new": []}
    loads: dict[str, list[str]] = {"reference": [], "new": []}
    with threadpool_limits(limits=1):
        for _ in range(rounds):
            for name in results:
                loads[name].append(load_average())
                results[name].append(benchmark_block(name))
    print()
    print(f"## Training throughput of {COMPARE_BLOCK}: reference (commit 26f1584) and new implementation")
    print()
    print("\n".join(comparison_lines(results, loads)))
    print()
    print("\n".join(agreement_lines(results["new"][-1].model)))
    print(observation_agreement(AGREEMENT_STEPS))
    print()
    print(f"Load average after (1, 5, 15 min): {load_average()}; whole comparison {time.perf_counter() - start:.0f} s")


def main(argv: list[str] | None = None) -> None:
    """Run the three sections and print the header and one Markdown table per section."""
    args = parse_args(argv)
    settings = TrainingSettings(args.n_envs, args.n_steps, args.n_epochs, args.batch_size, args.num_cpus)
    torch.set_num_threads(TORCH_THREADS)
    if args.compare:
        compare(args.compare_rounds)
        return
    print(header(args.decisions, settings))
    print(f"Load average before (1, 5, 15 min): {load_average()}")
    start = time.perf_counter()
    with threadpool_limits(limits=1):
        decisions = benchmark_decisions(args.decisions)
        rss_after_decisions_mb = peak_rss_mb(resource.RUSAGE_SELF)
        print()
        print("## One team decision")
        print()
        print(decision_table(decisions))
        print()
        print("\n".join(decision_lines(decisions)))
        training = benchmark_training(settings)
    print()
    print(f"## Training throughput ({TRAIN_ITERATIONS} learn iterations)")
    print()
    print(training_table(training))
    print()
    print(
        f"Before the first rollout (learn's setup, first reset): {training.setup_s:.2f} s; "
        f"whole learn call: {training.learn_s:.2f} s"
    )
    print()
    print("## Memory")
    print()
    print(memory_table(training.model, rss_after_decisions_mb))
    print()
    print(f"Load average after (1, 5, 15 min): {load_average()}; whole benchmark {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
