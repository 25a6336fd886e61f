"""Weights, round configurations, normalisers and updates to and from Flower records.

A train instruction carries exactly one ``ArrayRecord`` (``arrays``: the anchor) and one
``ConfigRecord`` (``config``: the round, the robot's seed, the pooled normalisers), so Flower's
client-side DP clipping mod can wrap the train handler. A train reply carries one ``ArrayRecord``
(the robot's weights, aligned to the anchor when asked), one ``MetricRecord`` (``num-examples``
and the robot's metrics) and one ``ConfigRecord`` (``robot``: its index); in a RegMean round, a
second ``ArrayRecord`` (``grams``: the Gram matrices of its inputs, float64).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

import numpy as np
import torch
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict

from fleetmerge.comm.settings import Compression
from fleetmerge.fleet.robot import RoundConfig, TrainConfig, Update
from fleetmerge.merge import AlignConfig
from fleetmerge.policies import Normalizer
from fleetmerge.symmetry.spec import Params

ARRAYS = "arrays"
CONFIG = "config"
METRICS = "metrics"
ROBOT = "robot"
GRAMS = "grams"
WEIGHT_KEY = "num-examples"
SCORE = "score"
"""An evaluate instruction with this key asks a node for the benchmark's score on its held-out
demos; the reply's ``score`` record holds ``robot``, ``tasks`` and their ``scores``."""


class MalformedReply(ValueError):
    """A reply that cannot be turned into an :class:`Update`; the message says why."""


def as_int(value: object) -> int:
    """A record's scalar as an ``int`` (``ValueError`` for anything that is not a number)."""
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise ValueError(f"expected a number, got {value!r}")
    return int(value)


def params_to_record(params: Mapping[str, torch.Tensor]) -> ArrayRecord:
    """A state dict as an ``ArrayRecord`` (CPU copies; dtypes and shapes kept exactly)."""
    return ArrayRecord({k: Array(np.ascontiguousarray(v.detach().cpu().numpy())) for k, v in params.items()})


def record_to_params(record: ArrayRecord) -> Params:
    """An ``ArrayRecord`` as a state dict; dtypes are kept so that validation can refuse a wrong one."""
    return {k: torch.from_numpy(np.array(v.numpy(), copy=True)) for k, v in record.items()}


def content_bytes(content: RecordDict) -> int:
    """The bytes of a message's content as Flower serialises it (protobuf: arrays with their
    headers, configs, metrics): what the message takes on the wire, framing aside."""
    from flwr.common.serde import recorddict_to_proto

    return int(recorddict_to_proto(content).ByteSize())


def compression_to_record(compression: Compression, base_round: int) -> dict[str, Any]:
    """A train instruction's compression entries: the codec and the broadcast round its arrays are a
    delta against (``-1``: the arrays are the float32 broadcast itself)."""
    return {f"compress.{k}": v for k, v in asdict(compression).items()} | {"compress.base-round": base_round}


def record_to_compression(record: Mapping[str, Any]) -> tuple[Compression, int] | None:
    """The inverse of :func:`compression_to_record` (``None``: the instruction is uncompressed)."""
    if "compress.codec" not in record:
        return None
    values = {k.split(".", 1)[1]: v for k, v in record.items() if k.startswith("compress.")}
    base = as_int(values.pop("base-round"))
    return Compression(**values), base


def round_config_to_record(config: RoundConfig) -> dict[str, Any]:
    """A :class:`RoundConfig` as flat ConfigRecord entries (``train.lr``, ``align.steps``, ...)."""
    flat: dict[str, Any] = {
        "method": config.method,
        "local-steps": config.local_steps,
        "align-on-robot": config.align_on_robot,
    }
    for prefix, section in (("train", config.train), ("align", config.align)):
        for name, value in asdict(section).items():
            if value is not None:
                flat[f"{prefix}.{name}"] = value
    return flat


def record_to_round_config(record: Mapping[str, Any]) -> RoundConfig:
    """The inverse of :func:`round_config_to_record`."""

    def section(prefix: str) -> dict[str, Any]:
        return {k.split(".", 1)[1]: v for k, v in record.items() if k.startswith(prefix + ".")}

    return RoundConfig(
        method=str(record["method"]),
        local_steps=int(record["local-steps"]),
        train=TrainConfig(**section("train")),
        align=AlignConfig(**section("align")),
        align_on_robot=bool(record["align-on-robot"]),
    )


def normalizer_to_record(prefix: str, norm: Normalizer | None) -> dict[str, Any]:
    """A normaliser's moments as float lists (float32 -> float64 -> float32 is exact)."""
    if norm is None:
        return {}
    return {
        f"{prefix}.mean": [float(x) for x in norm.mean.tolist()],
        f"{prefix}.var": [float(x) for x in norm.var.tolist()],
        f"{prefix}.count": int(norm.count),
    }


def record_to_normalizer(prefix: str, record: Mapping[str, Any]) -> Normalizer | None:
    if f"{prefix}.mean" not in record:
        return None
    mean = torch.tensor(record[f"{prefix}.mean"], dtype=torch.float32)
    var = torch.tensor(record[f"{prefix}.var"], dtype=torch.float32)
    return Normalizer(mean, var, int(record[f"{prefix}.count"]))


def update_to_content(update: Update) -> RecordDict:
    """A robot's :class:`Update` as the content of its train reply."""
    metrics = {k: float(v) for k, v in update.metrics.items() if math.isfinite(v)}
    records: dict[str, Any] = {
        ARRAYS: params_to_record(update.params),
        METRICS: MetricRecord({WEIGHT_KEY: int(update.num_samples), **metrics}),
        ROBOT: ConfigRecord({"robot": int(update.robot)}),
    }
    if update.grams:
        records[GRAMS] = params_to_record(update.grams)
    return RecordDict(records)


def reply_to_update(reply: Message, robot: int | None) -> Update:
    """The :class:`Update` in a train reply; :class:`MalformedReply` says why it is not one.

    ``robot`` is the index the server expects from the replying node (``None``: take the reply's).
    Shapes, dtypes and finiteness are checked later, against the anchor, by ``validate_update``.
    """
    node = reply.metadata.src_node_id
    if reply.has_error():
        raise MalformedReply(f"node {node} replied with an error: {reply.error.reason!s}")
    content = reply.content
    arrays = dict(content.array_records)
    gram_record = arrays.pop(GRAMS, None)
    if len(arrays) != 1 or len(content.metric_records) != 1:
        raise MalformedReply(
            f"node {node}: expected one ArrayRecord of weights (and at most one of Gram matrices, "
            f"'{GRAMS}') and one MetricRecord, got {len(content.array_records)} and "
            f"{len(content.metric_records)}"
        )
    metrics = dict(next(iter(content.metric_records.values())))
    weight = metrics.pop(WEIGHT_KEY, None)
    if isinstance(weight, bool) or not isinstance(weight, int | float) or weight != int(weight):
        raise MalformedReply(f"node {node}: '{WEIGHT_KEY}' must be a whole number, got {weight!r}")
    sender = content.config_records.get(ROBOT, ConfigRecord()).get("robot", robot)
    if robot is not None and sender != robot:
        raise MalformedReply(f"node {node}: holds robot {robot} but replied as robot {sender!r}")
    if not isinstance(sender, int):
        raise MalformedReply(f"node {node}: the reply names no robot")
    try:
        params = record_to_params(next(iter(arrays.values())))
        grams = {} if gram_record is None else record_to_params(gram_record)
    except (ValueError, TypeError) as err:
        raise MalformedReply(f"node {node}: unreadable arrays ({err})") from err
    floats = {k: float(v) for k, v in metrics.items() if isinstance(v, int | float)}
    return Update(sender, params, int(weight), floats, grams)
