"""``compass fleet``: one episode played by M robot processes and a simulator process over ZeroMQ (docs/onboard.md).

::

    compass fleet --model models/compass_k200_m3.zip --seed 0
    compass fleet --model policy.onnx --seed 3 --env-kwargs n_nodes:100 --drop 0.1

The command's own process is the simulator (``persistent_monitoring_v0``); it starts M robot processes, each an
:class:`~compass_sb3.onboard.OnboardAgent` with its own copy of the policy. All endpoints are local: ``ipc://`` in
Linux's abstract socket namespace (no files), named per run.

- Simulator to robot m (ROUTER to DEALER, addressed by robot): ``start`` (the graph and the observation settings),
  then every step ``sense`` (the clock, which robots are live, and robot m's own position and sensing as a
  :class:`~compass_sb3.messages.MeasurementMessage`), and ``end``.
- Robot m to the simulator (DEALER to ROUTER): ``ready`` once it hears every teammate, then its ``move`` each step.
- Robot to robot (PUB/SUB; each robot binds a PUB and subscribes to every teammate's): the measurement messages.
  Before the episode each robot publishes ``ping`` until the simulator starts it, and reports ``ready`` once it has
  heard a ping from every teammate, so that no measurement message is published before every subscription is made.

Every receive has a timeout. A robot whose process ends, or that sends no valid waypoint within ``move_timeout_s``,
is *lost*: the simulator reports it, ends its process if it still runs, and the episode goes on to its end. A lost
robot's vehicle holds its place as closely as the graph allows (the env has no "stay" move): it moves to its node's
nearest neighbour and back, alternately, for the rest of the episode. Its sensor still records into the simulator's
team belief (the metrics), but nothing it senses reaches its teammates. A robot waits at most ``bus_timeout_s`` for
the messages of its live teammates, then decides without the missing ones. Robots end with the simulator
(:func:`compass_sb3.process.end_with_process`), also when it is killed.

The printed metrics are those ``compass eval`` reports for an episode (the env's ``episode_metrics`` with
``track_metrics=True``), of an episode played with every robot's most likely move.
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing
import os
import secrets
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from compass_sb3.envs.graph import Graph
from compass_sb3.envs.observation import ObservationSettings
from compass_sb3.envs.persistent_monitoring_v0 import EPISODE_METRICS, parallel_env
from compass_sb3.messages import MeasurementMessage, decode
from compass_sb3.onboard import OnboardAgent, check_drop, load_policy, message_dropped
from compass_sb3.process import end_with_process, limit_blas_threads
from compass_sb3.validation import MAX_SEED, is_seed

# Frames of the protocol (the first frame of every multipart message).
START, SENSE, END, READY, MOVE, PING, MEASUREMENT = b"start", b"sense", b"end", b"ready", b"move", b"ping", b"meas"
CLOCK = struct.Struct("<d")  # the sense frame's clock
# the move frame: step, action, and how many live teammates' messages of the step did not come in time
WAYPOINT = struct.Struct("<IHH")
ROBOT_ID = struct.Struct("<H")  # the ping frame: sender
# Waits, in seconds. A robot's start loads its policy (torch or onnxruntime) on a machine that may be busy.
STARTUP_TIMEOUT_S = 180.0
BUS_TIMEOUT_S = 5.0
# Covers a robot's wait for its teammates' messages and its decision.
MOVE_TIMEOUT_S = 30.0
# How long a robot waits for the simulator's next frame before it gives up.
SIMULATOR_TIMEOUT_S = 60.0
JOIN_TIMEOUT_S = 10.0
# How often the waiting loops look at the processes and publish pings.
POLL_MS = 50


def graph_to_bytes(graph: Graph) -> bytes:
    """The graph's arrays as an ``.npz`` (no pickles): what the simulator gives every robot at the start."""
    buffer = io.BytesIO()
    np.savez(buffer, **{f.name: getattr(graph, f.name) for f in fields(Graph)})
    return buffer.getvalue()


def graph_from_bytes(data: bytes) -> Graph:
    """The graph of :func:`graph_to_bytes`."""
    with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
        return Graph(**{f.name: arrays[f.name] for f in fields(Graph)})


@dataclass(frozen=True)
class Endpoints:
    """The run's ZeroMQ endpoints: the simulator's control socket and each robot's publisher.

    :param control: where the simulator's ROUTER binds
    :param bus: where robot m's PUB binds, one per robot
    """

    control: str
    bus: tuple[str, ...]

    @classmethod
    def local(cls, n_robots: int) -> Endpoints:
        """Fresh ``ipc://`` endpoints in the abstract namespace (Linux; nothing on disk), named for this run."""
        base = f"ipc://@compass-fleet-{os.getpid()}-{secrets.token_hex(6)}"
        return cls(f"{base}/control", tuple(f"{base}/robot{m}" for m in range(n_robots)))


@dataclass(frozen=True)
class RobotConfig:
    """What a robot process is started with (everything else comes from the simulator).

    :param index: its index m
    :param endpoints: the run's endpoints
    :param policy: its policy file (``.zip`` or ``.onnx``)
    :param seed: the episode's seed (of the message losses)
    :param drop: the fraction of incoming messages lost
    :param parent: the simulator's pid: the robot ends with it
    :param bus_timeout_s: its wait for its teammates' messages each step
    """

    index: int
    endpoints: Endpoints
    policy: str
    seed: int
    drop: float
    parent: int
    bus_timeout_s: float = BUS_TIMEOUT_S


def robot_main(config: RobotConfig) -> None:
    """A robot process: load the policy, meet the teammates, then sense, message, decide and move until the end."""
    end_with_process(config.parent)
    limit_blas_threads()
    import zmq

    context = zmq.Context()
    try:
        _robot_loop(config, context)
    finally:
        context.destroy(linger=0)


def _robot_loop(config: RobotConfig, context: Any) -> None:
    import zmq

    m, endpoints = config.index, config.endpoints
    control = context.socket(zmq.DEALER)
    control.setsockopt(zmq.IDENTITY, ROBOT_ID.pack(m))
    control.connect(endpoints.control)
    publisher = context.socket(zmq.PUB)
    publisher.bind(endpoints.bus[m])
    subscriber = context.socket(zmq.SUB)
    subscriber.setsockopt(zmq.SUBSCRIBE, b"")
    teammates = [j for j in range(len(endpoints.bus)) if j != m]
    for j in teammates:
        subscriber.connect(endpoints.bus[j])
    policy = load_policy(config.policy)
    poller = zmq.Poller()
    poller.register(control, zmq.POLLIN)
    poller.register(subscriber, zmq.POLLIN)

    # Meet the teammates: ping until the simulator starts the episode; ready once every teammate is heard. A teammate
    # started before this robot may already publish its first measurements: they wait in pending.
    pending: dict[int, dict[int, bytes]] = {}  # step -> sender -> message, as they arrive
    heard: set[int] = set()
    ready = False
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    start = None
    while start is None:
        if time.monotonic() > deadline:
            raise SystemExit(f"robot {m}: no start from the simulator within {STARTUP_TIMEOUT_S:g} s")
        publisher.send_multipart([PING, ROBOT_ID.pack(m)])
        events = dict(poller.poll(POLL_MS))
        while subscriber in events and subscriber.poll(0):
            frames = subscriber.recv_multipart()
            if frames[0] == PING and len(frames) == 2:
                heard.add(ROBOT_ID.unpack(frames[1])[0])
            else:
                _keep(frames, pending)
        if not ready and heard.issuperset(teammates):
            control.send_multipart([READY])
            ready = True
        if control in events:
            frames = control.recv_multipart()
            if frames[0] == START:
                start = frames
    graph = graph_from_bytes(start[1])
    settings = ObservationSettings(**json.loads(start[2]))
    agent = OnboardAgent(graph, m, policy, settings)
    while True:
        if not control.poll(int(1000 * SIMULATOR_TIMEOUT_S)):
            raise SystemExit(f"robot {m}: nothing from the simulator within {SIMULATOR_TIMEOUT_S:g} s")
        frames = control.recv_multipart()
        if frames[0] == END:
            return
        _, clock, live, own = frames
        sensed = decode(own)
        message = agent.measure(sensed.step, CLOCK.unpack(clock)[0], sensed.node, sensed.reading)
        publisher.send_multipart([MEASUREMENT, message.encode()])
        expected = {j for j in teammates if live[j]}
        inbox = _collect(subscriber, pending, sensed.step, expected, config.bus_timeout_s)
        lost_here = {sender for sender in inbox if message_dropped(config.seed, m, sender, sensed.step, config.drop)}
        received = [decode(data) for sender, data in inbox.items() if sender in teammates and sender not in lost_here]
        # a message this robot cannot record (a node off its graph, say) is lost like a dropped one
        waypoint = agent.decide([message for message in received if agent.message_problem(message) is None])
        missing = len(expected.difference(inbox))
        control.send_multipart([MOVE, WAYPOINT.pack(sensed.step, waypoint.action, missing)])


def _collect(
    subscriber: Any, pending: dict[int, dict[int, bytes]], step: int, expected: set[int], timeout_s: float
) -> dict[int, bytes]:
    """The messages of ``step`` from the ``expected`` senders, waiting at most ``timeout_s`` for the missing ones;
    messages of later steps wait in ``pending``, earlier ones and pings are let go."""
    deadline = time.monotonic() + timeout_s
    while not expected.issubset(pending.get(step, {})):
        left_ms = int(1000 * (deadline - time.monotonic()))
        if left_ms <= 0 or not subscriber.poll(left_ms):
            break
        _keep(subscriber.recv_multipart(), pending, step)
    return pending.pop(step, {})


def _keep(frames: list[bytes], pending: dict[int, dict[int, bytes]], step: int = 0) -> None:
    """File a measurement message under its step and sender (the first copy), unless it is older than ``step``;
    anything else on the bus (pings, malformed messages) is let go."""
    if frames[0] != MEASUREMENT or len(frames) != 2:
        return
    try:
        message = decode(frames[1])
    except ValueError:
        return
    if message.step >= step:
        pending.setdefault(message.step, {}).setdefault(message.sender, frames[1])


@dataclass
class FleetResult:
    """What a fleet episode gave.

    :param episode_metrics: the env's metrics of the episode (as ``compass eval``)
    :param lost: robot index -> (the step at which it was lost, why)
    :param late: how many times a robot decided without a live teammate's message (not there within the bus timeout)
    :param steps: decision steps played
    :param n_robots: M
    """

    episode_metrics: dict[str, float] = field(default_factory=dict)
    lost: dict[int, tuple[int, str]] = field(default_factory=dict)
    late: int = 0
    steps: int = 0
    n_robots: int = 0


def hold_move(graph: Graph, home: int, node: int) -> int:
    """The move of a lost robot's vehicle: from ``home`` to its nearest neighbour, and from there back home."""
    if node == home:
        return 0
    return int(np.flatnonzero(graph.neighbors[node] == home)[0])


def run_fleet(
    policy: str | os.PathLike,
    seed: int,
    drop: float = 0.0,
    env_kwargs: dict[str, Any] | None = None,
    move_timeout_s: float = MOVE_TIMEOUT_S,
    bus_timeout_s: float = BUS_TIMEOUT_S,
    log: Callable[[str], None] | None = None,
) -> FleetResult:
    """Play one episode with one process per robot (see the module docstring); this process simulates.

    :param policy: the policy file every robot loads (a ``CompassPPO`` ``.zip`` or an exported ``.onnx``)
    :param seed: the env's reset seed, and the seed of the message losses
    :param drop: the fraction of messages lost on the way to each teammate
    :param env_kwargs: keywords of ``persistent_monitoring_v0`` (built with ``track_metrics=True``)
    :param move_timeout_s: how long the simulator waits for a robot's waypoint before it counts the robot lost
    :param bus_timeout_s: how long a robot waits for its teammates' messages
    :param log: called with progress lines (robot pids, steps, losses)
    """
    import zmq

    drop = check_drop(drop)
    path = Path(policy)
    if path.suffix not in (".zip", ".onnx") or not path.is_file():
        raise ValueError(f"model must be an existing .zip or .onnx file, got {path}")
    env = parallel_env(**(env_kwargs or {}), track_metrics=True)
    n_robots = env.n_agents
    endpoints = Endpoints.local(n_robots)
    context = zmq.Context()
    spawn = multiprocessing.get_context("spawn")
    robots: list[Any] = []
    finished = False
    try:
        control = context.socket(zmq.ROUTER)
        control.bind(endpoints.control)
        for m in range(n_robots):
            config = RobotConfig(m, endpoints, str(path), seed, drop, os.getpid(), bus_timeout_s)
            robots.append(spawn.Process(target=robot_main, args=(config,), name=f"robot{m}", daemon=True))
            robots[-1].start()
            if log:
                log(f"robot {m}: pid {robots[-1].pid}")
        _wait_ready(control, robots)
        observations, _ = env.reset(seed=seed)
        settings = json.dumps(asdict(env.observation_settings())).encode()
        graph = graph_to_bytes(env.graph)
        for m in range(n_robots):
            control.send_multipart([ROBOT_ID.pack(m), START, graph, settings])
        result = FleetResult(n_robots=n_robots)
        home: dict[int, int] = {}
        while env.agents:
            readings = env.sensor_readings()
            live = bytes(m not in result.lost for m in range(n_robots))
            for m, name in enumerate(env.possible_agents):
                if live[m]:
                    own = MeasurementMessage(m, env.steps, int(env.agent_nodes[m]), readings[name]).encode()
                    control.send_multipart([ROBOT_ID.pack(m), SENSE, CLOCK.pack(env.time), live, own])
            moves = _collect_moves(control, robots, env, live, move_timeout_s, result)
            for m, name in enumerate(env.possible_agents):
                if m in result.lost:
                    home.setdefault(m, int(env.agent_nodes[m]))
                    moves[name] = hold_move(env.graph, home[m], int(env.agent_nodes[m]))
            if log:
                log(f"step {env.steps}")
            observations, _, _, _, infos = env.step(moves)
        for m in range(n_robots):
            if m not in result.lost:
                control.send_multipart([ROBOT_ID.pack(m), END])
        result.episode_metrics = {key: infos[env.possible_agents[0]]["episode_metrics"][key] for key in EPISODE_METRICS}
        result.steps = env.steps
        finished = True
        return result
    finally:
        # after the end frame the robots stop on their own; after an error they are stopped
        deadline = time.monotonic() + (JOIN_TIMEOUT_S if finished else 0.0)
        for robot in robots:
            robot.join(max(deadline - time.monotonic(), 0.0))
            if robot.is_alive():
                robot.kill()
                robot.join()
        context.destroy(linger=0)
        env.close()


def _wait_ready(control: Any, robots: list[Any]) -> None:
    """Wait until every robot reports ready; ``RuntimeError`` if one ends or the startup takes too long."""
    waiting = set(range(len(robots)))
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while waiting:
        ended = [m for m in waiting if not robots[m].is_alive()]
        if ended:
            raise RuntimeError(f"robot {ended[0]} ended before the episode (exit code {robots[ended[0]].exitcode})")
        if time.monotonic() > deadline:
            raise RuntimeError(f"robots {sorted(waiting)} not ready within {STARTUP_TIMEOUT_S:g} s")
        if control.poll(POLL_MS):
            identity, kind, *_ = control.recv_multipart()
            if kind == READY:
                waiting.discard(ROBOT_ID.unpack(identity)[0])


def _collect_moves(
    control: Any, robots: list[Any], env: Any, live: bytes, timeout_s: float, result: FleetResult
) -> dict[str, int]:
    """The live robots' moves of this step; a robot that ends, is silent past ``timeout_s`` or sends an invalid
    move is lost (recorded in ``result.lost``, its process ended)."""
    step, moves = env.steps, {}
    waiting = {m for m in range(len(robots)) if live[m]}
    deadline = time.monotonic() + timeout_s

    def lose(m: int, why: str) -> None:
        result.lost[m] = (step, why)
        waiting.discard(m)
        if robots[m].is_alive():
            robots[m].kill()

    while waiting:
        for m in sorted(waiting):
            if not robots[m].is_alive():
                lose(m, f"its process ended (exit code {robots[m].exitcode})")
        if time.monotonic() > deadline:
            for m in sorted(waiting):
                lose(m, f"no waypoint within {timeout_s:g} s")
        if not waiting or not control.poll(POLL_MS):
            continue
        frames = control.recv_multipart()
        m = ROBOT_ID.unpack(frames[0])[0]
        if m not in waiting or frames[1] != MOVE:
            continue
        sent_step, action, late = WAYPOINT.unpack(frames[2])
        node = env.agent_nodes[m]
        if sent_step != step or not (action < env.n_actions and env.graph.neighbor_mask[node, action]):
            lose(m, f"it sent an invalid move (step {sent_step}, action {action} from node {node})")
            continue
        moves[env.possible_agents[m]] = int(action)
        result.late += late
        waiting.discard(m)
    return moves


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="compass fleet", description=__doc__.splitlines()[0].split(": ", 1)[1])
    parser.add_argument("--model", type=Path, required=True, help="a CompassPPO .zip or an exported .onnx")
    parser.add_argument("--seed", type=int, required=True, help="the episode's seed")
    parser.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE", help="env keywords")
    parser.add_argument("--drop", type=float, default=0.0, help="fraction of measurement messages lost (0 to 1)")
    parser.add_argument("--verbose", action="store_true", help="robot pids and every step on stderr")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    log = (lambda line: print(line, file=sys.stderr, flush=True)) if args.verbose else None
    try:
        if not is_seed(args.seed):
            raise ValueError(f"--seed must be an integer in [0, {MAX_SEED}], got {args.seed}")
        env_kwargs: dict[str, Any] = {}
        if args.env_kwargs:
            from compass_sb3.config_files import parse_override

            env_kwargs = parse_override(args.env_kwargs, "--env-kwargs")
        result = run_fleet(args.model, args.seed, args.drop, env_kwargs, log=log)
    except (ValueError, RuntimeError) as error:
        raise SystemExit(f"compass fleet: error: {error}") from None
    print(f"compass fleet: {result.n_robots} robots, seed {args.seed}, drop {args.drop:g}, {result.steps} steps")
    for m, (step, why) in sorted(result.lost.items()):
        print(f"robot {m} lost at step {step}: {why}; its vehicle held its place for the rest of the episode")
    if result.late:
        print(f"{result.late} decisions without a live teammate's message (none within {BUS_TIMEOUT_S:g} s)")
    for key, value in result.episode_metrics.items():
        print(f"{key} {value!r}")


if __name__ == "__main__":
    main()
