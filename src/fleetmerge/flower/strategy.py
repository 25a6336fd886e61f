"""FLEET-MERGE (and every fleetmerge merger) as a Flower strategy.

:class:`FleetMergeStrategy` subclasses Flower's ``FedAvg``: node sampling, message construction and
the round loop (``Strategy.start``) are Flower's; the strategy keeps the broadcast global weights
as the anchor, samples the same robots the in-process fleet would, gives every robot its own seed,
and in ``aggregate_train`` turns the replies into :class:`Update`\\ s and runs the in-process
fleet's server half of a round on them (:func:`fleetmerge.fleet.rounds.server_merge`: the screens,
the merge, the server optimiser) and its round record (:func:`fleetmerge.fleet.server.round_record`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from flwr.app import ArrayRecord, ConfigRecord, Message, MessageType, MetricRecord, RecordDict
from flwr.serverapp import Grid
from flwr.serverapp.strategy import FedAvg

from fleetmerge.comm.channel import Channel, server_decode
from fleetmerge.comm.codec import MalformedPayload, Payload
from fleetmerge.comm.settings import Compression
from fleetmerge.fleet.config import MergeSettings
from fleetmerge.fleet.direction import ScreenMemory
from fleetmerge.fleet.methods import fleet_method
from fleetmerge.fleet.probes import round_probe_seed
from fleetmerge.fleet.robot import RoundConfig, Update, derive_seed
from fleetmerge.fleet.rounds import choose_robots, server_merge
from fleetmerge.fleet.server import Rejection, ServerOptimiser, round_record
from fleetmerge.flower.codec import (
    ARRAYS,
    CONFIG,
    WEIGHT_KEY,
    MalformedReply,
    compression_to_record,
    content_bytes,
    normalizer_to_record,
    params_to_record,
    record_to_params,
    reply_to_update,
    round_config_to_record,
)
from fleetmerge.policies import Normalizer
from fleetmerge.symmetry import PermutationSpec
from fleetmerge.symmetry.spec import Params

log = logging.getLogger(__name__)


@dataclass
class RoundState:
    """What the strategy knows about the round in flight (for the ServerApp's checkpoint)."""

    round: int
    robots: list[int]
    sent: dict[int, int]
    """node id -> robot index of every train instruction sent."""
    started: float
    record: dict[str, Any] = field(default_factory=dict)
    down: dict[int, int] = field(default_factory=dict)
    """Robot -> the bytes of its train instruction, as Flower serialises it."""


class FleetMergeStrategy(FedAvg):
    """``FedAvg`` whose aggregation is any fleetmerge merger around the current global anchor.

    Args:
        spec: permutation spec of the policy core (validation and alignment).
        round_config: what every robot is asked to do (method, local steps, alignment).
        seed: the fleet run's seed; robot seeds and server seeds derive from it as in-process.
        num_robots: robots in the fleet (sampling is over robot indices, not node ids).
        fraction: fraction of robots sampled per round.
        robot_of_node: node id -> robot index (filled by :func:`discover_robots`).
        normalizers: the pooled (observation, action) normalisers broadcast to every robot.
        round_offset: rounds already done before this ``start`` (resume): Flower's round 1 is
            fleet round ``round_offset``.
        min_robots: fewest valid updates that make a merge; with fewer the anchor is kept.
        server: the server optimiser applied to each merge (``None``: the merge is the next anchor).
        known_samples: robot -> the sample count it reported before round 1; an update claiming more
            is refused (``fleet.server.screen_updates``).
        merge: how the server merges (``FleetConfig.merge_settings``); by default the mean, the
            default screens and ``round_config``'s alignment.
        compression: how the instructions and replies carry weights (``FleetConfig.compress``;
            ``None``: float32 weights). The strategy keeps the server's side of the in-process
            :class:`~fleetmerge.comm.channel.Channel`; the nodes keep theirs in ``Context.state``.
        memory: the direction screen's running means of each robot's changes, or of every pair's
            cosines under the agreement rule (``fleet.direction``), checkpointed every round.
    """

    def __init__(
        self,
        spec: PermutationSpec,
        round_config: RoundConfig,
        *,
        seed: int,
        num_robots: int,
        fraction: float = 1.0,
        robot_of_node: Mapping[int, int] | None = None,
        normalizers: tuple[Normalizer, Normalizer | None] | None = None,
        round_offset: int = 0,
        min_robots: int = 1,
        fraction_evaluate: float = 0.0,
        server: ServerOptimiser | None = None,
        known_samples: Mapping[int, int] | None = None,
        merge: MergeSettings | None = None,
        compression: Compression | None = None,
        memory: ScreenMemory | None = None,
    ) -> None:
        super().__init__(
            fraction_train=fraction,
            fraction_evaluate=fraction_evaluate,
            min_train_nodes=1,
            min_evaluate_nodes=1 if fraction_evaluate > 0 else 0,
            min_available_nodes=1,
            weighted_by_key=WEIGHT_KEY,
        )
        self.spec = spec
        self.round_config = round_config
        self.seed = seed
        self.num_robots = num_robots
        self.fraction = fraction
        self.robot_of_node = dict(robot_of_node or {})
        self.normalizers = normalizers
        self.round_offset = round_offset
        self.min_robots = min_robots
        self.server = server
        self.memory = memory
        self.known_samples = dict(known_samples) if known_samples is not None else None
        self.merge = merge or MergeSettings(round_config.align, round_config.align_on_robot)
        self.anchor: ArrayRecord | None = None
        self.current: RoundState | None = None
        self.channel = Channel(compression, 0) if compression is not None and compression.active else None

    def fleet_round(self, server_round: int) -> int:
        """Flower's 1-based ``server_round`` as the fleet's 0-based round index."""
        return self.round_offset + server_round - 1

    def robot_config(self, r: int, robot: int) -> ConfigRecord:
        """The ConfigRecord of robot ``robot``'s train instruction in fleet round ``r``."""
        values: dict[str, Any] = {
            **round_config_to_record(self.round_config),
            "server-round": r + 1,
            "robot": robot,
            "robot-seed": derive_seed(self.seed, "round", r, robot),
        }
        if fleet_method(self.round_config.method).robot_round:  # the windows the robot aligns on
            values["probe-seed"] = round_probe_seed(self.seed, robot)
        if self.normalizers is not None:
            values |= normalizer_to_record("obs", self.normalizers[0])
            values |= normalizer_to_record("act", self.normalizers[1])
        return ConfigRecord(values)

    def configure_train(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Keep ``arrays`` as the anchor; one instruction per sampled robot that is connected."""
        r = self.fleet_round(server_round)
        self.anchor = arrays
        chosen = choose_robots(self.seed, self.num_robots, self.fraction, r)
        node_of_robot = {robot: node for node, robot in self.robot_of_node.items()}
        online = set(grid.get_node_ids())
        sent = {node_of_robot[i]: i for i in chosen if node_of_robot.get(i) in online}
        for robot in sorted(set(chosen) - set(sent.values())):
            log.warning("round %d: robot %d is sampled but not connected; it sits this round out", r, robot)
        self.current = RoundState(r, chosen, sent, time.perf_counter())
        payload, previous = (
            self.channel.advance(r, record_to_params(arrays)) if self.channel else (None, None)
        )
        forms = self.broadcast_forms(arrays, payload)
        messages = []
        for node, robot in sent.items():
            record = self.robot_config(r, robot)
            record.update(config)
            record["server-round"] = r + 1
            base = -1
            if self.channel is not None:  # the delta to a robot that holds the last broadcast
                base = self.channel.send(robot, r, payload, previous)
                record.update(compression_to_record(self.channel.compression, base))
            content = RecordDict({ARRAYS: forms[base >= 0], CONFIG: record})
            self.current.down[robot] = content_bytes(content)
            messages.append(Message(content=content, dst_node_id=node, message_type=MessageType.TRAIN))
        return messages

    def broadcast_forms(self, arrays: ArrayRecord, payload: Payload | None) -> dict[bool, ArrayRecord]:
        """What an instruction carries, by whether it is a delta: the global model itself without
        compression; under it, the float32 broadcast and the delta's payload (made once a round)."""
        if self.channel is None:
            return {False: arrays}
        assert self.channel.broadcast is not None
        forms = {False: params_to_record(self.channel.broadcast)}
        return forms if payload is None else forms | {True: params_to_record(payload)}

    def configure_evaluate(
        self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid
    ) -> Iterable[Message]:
        """Flower's evaluation sampling, with the pooled normalisers the robots need."""
        if self.normalizers is not None:
            config.update(normalizer_to_record("obs", self.normalizers[0]))
            config.update(normalizer_to_record("act", self.normalizers[1]))
        return super().configure_evaluate(server_round, arrays, config, grid)

    def decode_replies(self, replies: Iterable[Message]) -> tuple[list[Update], list[Rejection]]:
        """Updates from the replies; error replies and unreadable ones become rejections."""
        updates: list[Update] = []
        rejected: list[Rejection] = []
        for reply in replies:
            node = reply.metadata.src_node_id
            robot = self.robot_of_node.get(node, -1)
            if robot < 0 and self.robot_of_node:  # a node the fleet's query never mapped to a robot
                reason = f"node {node} holds none of the fleet's robots (it did not answer the query)"
                log.warning("dropped reply: %s", reason)
                rejected.append(Rejection(robot, reason))
                continue
            try:
                updates.append(reply_to_update(reply, robot if robot >= 0 else None))
            except MalformedReply as err:
                log.warning("dropped reply: %s", err)
                rejected.append(Rejection(robot, str(err)))
        return sorted(updates, key=lambda u: u.robot), rejected

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        """The server's half of the round, the in-process fleet's own
        (:func:`fleetmerge.fleet.rounds.server_merge`), on the decoded replies."""
        if self.anchor is None:
            raise RuntimeError("aggregate_train before configure_train: no anchor")
        r = self.fleet_round(server_round)
        replies = list(replies)
        updates, dropped = self.decode_replies(replies)
        anchor = record_to_params(self.anchor)
        broadcast = anchor
        if self.channel is not None:
            updates, dropped, broadcast = self.decoded(updates, dropped)
        params, result = server_merge(
            self.round_config.method, self.spec, r, self.seed, broadcast, updates,
            self.merge, self.server, known_samples=self.known_samples, min_robots=self.min_robots,
            dropped=dropped, base=anchor, memory=self.memory,
        )  # fmt: skip
        state = self.current or RoundState(r, [], {}, time.perf_counter())
        loss = [u.metrics.get("train/loss", np.nan) for u in updates]
        state.record = round_record(r, state.robots, updates, result, 0)
        state.record["comm/bytes_down"] = sum(state.down.values())
        up = {self.robot_of_node.get(m.metadata.src_node_id, -1): content_bytes(m.content)
              for m in replies if not m.has_error()}  # fmt: skip
        state.record["comm/bytes_up"] = sum(up.values())
        state.record["comm/per_robot"] = {
            str(i): {"down": state.down.get(i, 0), "up": up.get(i, 0)}
            for i in sorted(state.down.keys() | up.keys())
        }
        if self.channel is not None:
            state.record["comm/codec"] = self.channel.compression.label
        state.record["train/loss"] = float(np.mean(loss)) if loss else float("nan")
        self.current = state
        metrics = MetricRecord({"accepted": len(result.accepted), "rejected": len(result.rejected)})
        return params_to_record(params), metrics

    def decoded(
        self, updates: list[Update], dropped: list[Rejection]
    ) -> tuple[list[Update], list[Rejection], Params]:
        """The compressed replies' weights around the round's broadcast, the rejections with the
        payloads that do not decode, and the broadcast; a robot whose reply failed is sent the whole
        broadcast next round (its node may not hold this one)."""
        assert self.channel is not None and self.channel.broadcast is not None
        broadcast, compression = self.channel.broadcast, self.channel.compression
        asked = set(self.current.sent.values()) if self.current is not None else set()
        for robot in asked - {u.robot for u in updates}:
            self.channel.synced.pop(robot, None)
        out = []
        for update in updates:
            try:
                out.append(replace(update, params=server_decode(update.params, broadcast, compression)))
            except MalformedPayload as err:
                log.warning("dropped reply of robot %d: %s", update.robot, err)
                dropped = [*dropped, Rejection(update.robot, f"malformed compressed update: {err}")]
                self.channel.synced.pop(update.robot, None)
        return out, dropped, broadcast
