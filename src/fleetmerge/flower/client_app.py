"""The robot as a Flower ``ClientApp``: train = :func:`robot_step` on the node's own data.

A node says which data it holds through its node config:

- ``dataset="/path/robot_3.hdf5" robot=3``: a real robot's HDF5 file (the project's format; with
  ``--benchmark hdf5``, a robomimic-layout file or LeRobot dataset read with the run's keys, filters
  and held-out demos, prepared in the node's ``cache=DIR``, default ``~/.cache/fleetmerge``);
- ``partition-id=3``: robot 3 of the run's benchmark, prepared in the run's cache (simulation and
  loopback tests; Flower's simulation engine sets ``partition-id`` itself).

Message types: ``query`` (the robot's index and normalisation moments, asked once before round
1), ``train`` (local training from the anchor, then FLEET-MERGE's or activation matching's alignment
to the anchor on the same data, with RegMean's Gram matrices of the inputs: raw data never leaves
the node), ``evaluate`` (the global model's loss on local data; with ``score`` in its
configuration, the benchmark's score on the node's held-out demos, for a fleet whose robots hold
their files).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import torch
from flwr.app import ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from fleetmerge.comm.channel import compact_grams, robot_encode, server_decode
from fleetmerge.comm.settings import Compression
from fleetmerge.data import dataset_info
from fleetmerge.fleet.benchmark import Benchmark, FleetData, RobotDataset
from fleetmerge.fleet.methods import fleet_method
from fleetmerge.fleet.probes import robot_probe
from fleetmerge.fleet.robot import (
    Robot,
    Update,
    benchmark_robot,
    check_fleet_data,
    derive_seed,
    local_moments,
    read_normalised,
    robot_step,
)
from fleetmerge.flower.codec import (
    ARRAYS,
    CONFIG,
    METRICS,
    SCORE,
    WEIGHT_KEY,
    as_int,
    normalizer_to_record,
    params_to_record,
    record_to_compression,
    record_to_normalizer,
    record_to_params,
    record_to_round_config,
    update_to_content,
)
from fleetmerge.flower.settings import FlowerSettings
from fleetmerge.policies import RecurrentCore, RecurrentPolicy
from fleetmerge.runs.run import resolve_device
from fleetmerge.symmetry.spec import Params
from fleetmerge.threads import with_cpu_threads

log = logging.getLogger(__name__)

T = TypeVar("T")


@dataclass
class NodeData:
    """What a node holds: its robot index, dataset, and the benchmark describing the policy."""

    robot: int
    dataset: RobotDataset
    benchmark: Benchmark
    settings: FlowerSettings
    prepared: FleetData | None = None
    """The node's own fleet of one robot (an hdf5 node's file read with the run's options), which
    its held-out scoring reads; ``None`` for a file in the project's format."""


def node_data(context: Context, settings: FlowerSettings | None) -> NodeData:
    """The node's data from its node config (``dataset``+``robot``, or ``partition-id``)."""
    from fleetmerge.benchmarks.files import source_stamp
    from fleetmerge.benchmarks.hdf5 import HDF5Fleet
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.data.cache import default_cache

    settings = settings or FlowerSettings.from_user_config(context.run_config)
    benchmark = make_benchmark(settings.config)
    node = context.node_config
    if "dataset" in node:
        robot = int(node.get("robot", -1))
        if robot < 0:
            raise ValueError("a node with dataset=... also needs robot=<index> in its node config")
        path = Path(str(node["dataset"])).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"node config dataset={path} does not exist on this node")
        if not isinstance(benchmark, HDF5Fleet):
            return NodeData(robot, RobotDataset(robot, path, ()), benchmark, settings)
        own = benchmark.for_node(path, robot)  # the run's keys, filters and held-out demos
        cache = Path(str(node["cache"])).expanduser() if "cache" in node else default_cache()
        key: tuple[Any, ...] = (
            "node",
            str(path),
            json.dumps(source_stamp(path)),
            robot,
            str(cache),
            settings.seed,
            repr(own),
        )
        prepared = remembered(PREPARED, key, lambda: own.prepare(cache, settings.seed))
        return NodeData(robot, prepared.robots[0], own, settings, prepared)
    if "partition-id" not in node:
        raise ValueError("node config needs dataset=<file> robot=<index>, or partition-id=<index>")
    robot = int(node["partition-id"])
    key = (settings.cache, settings.seed, json.dumps(settings.config.to_json(), sort_keys=True, default=str))
    data = remembered(PREPARED, key, lambda: benchmark.prepare(Path(settings.cache), settings.seed))
    return NodeData(robot, data.robots[robot], benchmark, settings)


NODE_CACHE = 8
"""Prepared fleets and normalised robots a node process keeps between messages (each at most)."""

PREPARED: dict[tuple[Any, ...], Any] = {}
ROBOTS: dict[tuple[Any, ...], Robot] = {}


def remembered(store: dict[tuple[Any, ...], T], key: tuple[Any, ...], make: Callable[[], T]) -> T:
    """``store[key]``, made once: a node reads and normalises its data for its first message, not
    for every round (the reading was 93 % of a digits robot's round on Flower; docs/flower.md)."""
    if key not in store:
        if len(store) >= NODE_CACHE:
            store.pop(next(iter(store)))
        store[key] = make()
    return store[key]


def file_stamp(path: Path) -> tuple[int, int]:
    """A file's modification time and size: a dataset that changed on disk is read again."""
    stat = path.stat()
    return stat.st_mtime_ns, stat.st_size


def load_robot(data: NodeData, config: ConfigRecord, device: torch.device) -> Robot:
    """The node's robot, its data normalised with the fleet-wide moments the server broadcast."""
    obs_norm = record_to_normalizer("obs", config)
    if obs_norm is None:
        raise ValueError("the train instruction carries no 'obs' normaliser")
    act_norm = record_to_normalizer("act", config)
    b = data.benchmark
    path = Path(data.dataset.path)
    moments = [config[k] for k in sorted(config) if k[:4] in ("obs.", "act.")]
    key = (
        str(path),
        file_stamp(path),
        data.robot,
        b.window,
        b.window_starts,
        b.loss_kind,
        repr(moments),
        str(device),
        data.settings.config.screen,
    )

    def make() -> Robot:  # an episode out of scale is left out (and logged) as in process
        episodes, _ = read_normalised(data.dataset, obs_norm, act_norm, screen=data.settings.config.screen)
        return benchmark_robot(b, data.robot, episodes, device)

    return remembered(ROBOTS, key, make)


def query(msg: Message, context: Context, settings: FlowerSettings | None) -> Message:
    """The robot's index, its local normalisation moments (count, mean, var), the widths of its
    policy, its tasks and the bytes its training data would take to pool."""
    data = node_data(context, settings)
    policy = data.benchmark.policy_config()
    check_fleet_data([data.dataset], policy, data.benchmark.loss_kind)
    obs, act = local_moments(data.dataset)
    values: dict[str, Any] = {"robot": data.robot, "num-samples": int(obs.count)}
    values |= {"obs-dim": policy.obs_dim, "action-dim": policy.action_dim}
    values |= {"pooling-bytes": dataset_info(data.dataset.path).raw_nbytes}
    if data.dataset.tasks:  # a record's list is never empty
        values["tasks"] = list(data.dataset.tasks)
    values |= normalizer_to_record("obs", obs) | normalizer_to_record("act", act)
    return Message(RecordDict({"robot": ConfigRecord(values)}), reply_to=msg)


def train(msg: Message, context: Context, settings: FlowerSettings | None) -> Message:
    """The in-process fleet's robot step, run on this node's data."""
    data = node_data(context, settings)
    config = msg.content.config_records[CONFIG]
    if as_int(config["robot"]) != data.robot:
        raise ValueError(f"instruction for robot {config['robot']!r} reached the node of robot {data.robot}")
    device = resolve_device(data.settings.config.device)
    robot = load_robot(data, config, device)
    core = RecurrentCore(data.benchmark.policy_config()).to(device)
    arrays = {k: v.to(device) for k, v in record_to_params(msg.content.array_records[ARRAYS]).items()}
    compressed = record_to_compression(config)
    anchor = (
        arrays
        if compressed is None
        else held_broadcast(context, arrays, *compressed, as_int(config["server-round"]) - 1)
    )
    round_config = record_to_round_config(config)
    probe = None
    if fleet_method(round_config.method).robot_round:  # the same windows as in process, every round
        probe = robot_probe(robot, data.benchmark.policy_config(), device, as_int(config["probe-seed"]))
    update = robot_step(
        robot, core, core.permutation_spec(), anchor, round_config, as_int(config["robot-seed"]), probe
    )
    if compressed is not None:
        update = encoded_update(context, update, anchor, compressed[0])
    return Message(update_to_content(update), reply_to=msg)


BROADCAST, HELD, RESIDUAL = "fleetmerge.broadcast", "fleetmerge.held", "fleetmerge.residual"
"""Where a node keeps, across rounds, the broadcast it holds, its round, and its residual (its
``Context.state``, which Flower keeps for the run)."""


def held_broadcast(context: Context, arrays: Params, compression: Compression, base: int, r: int) -> Params:
    """Round ``r``'s broadcast: ``arrays`` itself (``base`` -1), or the broadcast of round ``base``
    the node holds with the delta ``arrays`` applied; kept in the node's state for the next round."""
    state = context.state
    if base >= 0:
        held = as_int(state[HELD]["round"]) if HELD in state else None
        if held != base or BROADCAST not in state:
            raise ValueError(
                f"round {r}'s broadcast is a delta against round {base}'s, and this node holds "
                f"{'none' if held is None else f'round {held}'}s; the server sends the whole broadcast "
                "to a node whose reply failed"
            )
        device = next(iter(arrays.values())).device
        previous = {k: v.to(device) for k, v in record_to_params(state[BROADCAST]).items()}  # type: ignore[arg-type]
        arrays = server_decode(arrays, previous, compression)
    state[BROADCAST] = params_to_record(arrays)
    state[HELD] = ConfigRecord({"round": r})
    return arrays


def encoded_update(context: Context, update: Update, anchor: Params, compression: Compression) -> Update:
    """``update`` with its weights as the encoded delta against ``anchor``; the node's residual
    (error feedback) kept in its state."""
    state = context.state
    residual = record_to_params(state[RESIDUAL]) if RESIDUAL in state else None  # type: ignore[arg-type]
    payload, residual = robot_encode(update.params, anchor, residual, compression)
    if residual is not None:
        state[RESIDUAL] = params_to_record(residual)
    return replace(update, params=payload, grams=compact_grams(update.grams))


def evaluate(msg: Message, context: Context, settings: FlowerSettings | None) -> Message:
    """Mean BC loss of the broadcast weights on up to 8 local batches (fixed seed); with
    :data:`SCORE` in the instruction, the benchmark's score on the node's held-out demos."""
    data = node_data(context, settings)
    config = msg.content.config_records[CONFIG]
    if SCORE in config:
        return Message(RecordDict({SCORE: held_out_scores(data, msg)}), reply_to=msg)
    robot = load_robot(data, config, torch.device("cpu"))
    core = RecurrentCore(data.benchmark.policy_config())
    params = record_to_params(msg.content.array_records[ARRAYS])
    generator = torch.Generator().manual_seed(derive_seed(data.settings.seed, "evaluate", data.robot))
    batch_size = data.settings.config.train.batch_size
    with torch.no_grad():
        losses = [float(robot.loss(core, params, robot.sample(batch_size, generator))) for _ in range(8)]
    metrics = MetricRecord({WEIGHT_KEY: robot.num_samples, "eval/loss": sum(losses) / len(losses)})
    return Message(RecordDict({METRICS: metrics}), reply_to=msg)


def held_out_scores(data: NodeData, msg: Message) -> ConfigRecord:
    """The broadcast policy's score on each of the node's tasks, on its held-out demos."""
    if data.prepared is None:
        raise ValueError(
            "this node holds a file in the project's format, which has no held-out demos to score on; "
            "its fleet is scored on the server (central evaluation)"
        )
    config = msg.content.config_records[CONFIG]
    obs_norm = record_to_normalizer("obs", config)
    if obs_norm is None:
        raise ValueError("the score instruction carries no 'obs' normaliser")
    core = RecurrentCore(data.benchmark.policy_config())
    core.load_state_dict(record_to_params(msg.content.array_records[ARRAYS]))
    core.eval()
    policy = RecurrentPolicy(core, obs_norm, record_to_normalizer("act", config))
    tasks = sorted(data.prepared.task_owner)
    scores = data.benchmark.evaluate(policy, tasks, data.prepared)
    return ConfigRecord({"robot": data.robot, "tasks": tasks, "scores": [float(scores[t]) for t in tasks]})


def make_client_app(settings: FlowerSettings | None = None) -> ClientApp:
    """A ``ClientApp``; ``settings=None`` reads them from the run config (deployment).

    Each handler runs on fleetmerge's torch threads (one unless ``FLEETMERGE_THREADS`` says otherwise,
    :mod:`fleetmerge.threads`), as ``fleetmerge run`` does: a deployed SuperNode's ClientApp process
    would otherwise take torch's default, every core, which on a busy robot computer slows a small
    policy's step many times over (``docs/flower.md``, "Measured here")."""
    app = ClientApp()

    @app.query()
    @with_cpu_threads
    def _query(msg: Message, context: Context) -> Message:
        return query(msg, context, settings)

    @app.train()
    @with_cpu_threads
    def _train(msg: Message, context: Context) -> Message:
        return train(msg, context, settings)

    @app.evaluate()
    @with_cpu_threads
    def _evaluate(msg: Message, context: Context) -> Message:
        return evaluate(msg, context, settings)

    return app


app = make_client_app()
"""The deployment ``ClientApp`` (``fleetmerge.flower.client_app:app``)."""
