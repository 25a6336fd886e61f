"""Compressed rounds on Flower: the strategy's instructions, a node's held broadcast and residual
(``Context.state``), a node that lost its broadcast, a malformed payload, and the measured bytes."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("flwr")

from flwr.app import ConfigRecord, Context, Message, RecordDict

from fleetmerge.comm.channel import Channel
from fleetmerge.comm.settings import Compression
from fleetmerge.fleet.robot import RoundConfig, Update
from fleetmerge.flower.client_app import encoded_update, held_broadcast
from fleetmerge.flower.codec import (
    ARRAYS,
    CONFIG,
    as_int,
    content_bytes,
    record_to_compression,
    record_to_params,
    update_to_content,
)
from fleetmerge.flower.strategy import FleetMergeStrategy
from fleetmerge.merge import AlignConfig
from fleetmerge.policies import PolicyConfig, RecurrentCore
from flower_fakes import FakeGrid, task_identity  # noqa: F401  (task_identity: autouse)

pytestmark = pytest.mark.flower

INT8 = Compression("int8", block=16)


def _setup() -> tuple[FleetMergeStrategy, dict[str, torch.Tensor]]:
    torch.manual_seed(0)
    core = RecurrentCore(PolicyConfig(3, 2, encoder=(4,), hidden=5, activation="relu"))
    strategy = FleetMergeStrategy(
        core.permutation_spec(), RoundConfig("fedavg", 3, align=AlignConfig(steps=2)), seed=7, num_robots=2,
        robot_of_node={101: 0, 102: 1}, compression=INT8,
    )  # fmt: skip
    return strategy, {k: v.detach().clone() for k, v in core.state_dict().items()}


def _node() -> Context:
    return Context(1, 0, {}, RecordDict(), {})


def _robot(context: Context, message: Message, robot: int, shift: float) -> Message:
    """A node's side of a round: the broadcast it now holds, trained (moved by ``shift``), encoded."""
    config = message.content.config_records[CONFIG]
    compressed = record_to_compression(config)
    assert compressed is not None
    arrays = record_to_params(message.content.array_records[ARRAYS])
    anchor = held_broadcast(context, arrays, *compressed, as_int(config["server-round"]) - 1)
    trained = {k: v + shift * (1 + torch.arange(v.numel()).reshape(v.shape) % 3) for k, v in anchor.items()}
    update = encoded_update(context, Update(robot, trained, 10), anchor, compressed[0])
    return Message(update_to_content(update), reply_to=message)


def _send(
    strategy: FleetMergeStrategy, server_round: int, model: dict[str, torch.Tensor]
) -> dict[int, Message]:
    from fleetmerge.flower.codec import params_to_record

    messages = strategy.configure_train(
        server_round, params_to_record(model), ConfigRecord(), FakeGrid([101, 102])
    )
    return {m.metadata.dst_node_id: m for m in messages}


def test_nodes_hold_the_servers_broadcast_and_the_merge_is_the_in_process_channels() -> None:
    strategy, model = _setup()
    nodes = {101: _node(), 102: _node()}
    reference = Channel(INT8, 0)  # the in-process fleet's channel, robot side included
    for server_round, shift in ((1, 0.01), (2, -0.02), (3, 0.03)):
        sent = _send(strategy, server_round, model)
        config = sent[101].content.config_records[CONFIG]
        assert config["compress.base-round"] == (-1 if server_round == 1 else server_round - 2)
        if server_round > 1:  # a delta: codes and scales, a quarter of the float32 size
            assert any(k.endswith("|q") for k in sent[101].content.array_records[ARRAYS])
        replies = [_robot(nodes[n], sent[n], robot, shift * (robot + 1)) for n, robot in ((101, 0), (102, 1))]
        arrays, _ = strategy.aggregate_train(server_round, replies)
        assert arrays is not None and strategy.current is not None
        record = strategy.current.record
        assert record["accepted"] == [0, 1] and record["comm/codec"] == "int8"
        assert record["comm/bytes_down"] == sum(content_bytes(m.content) for m in sent.values())
        assert record["comm/bytes_up"] == sum(content_bytes(m.content) for m in replies)
        # the same round in process
        broadcast, _ = reference.down(server_round - 1, model, [0, 1])
        held = record_to_params(nodes[101].state["fleetmerge.broadcast"])
        assert all(torch.equal(held[k], broadcast[k]) for k in broadcast)
        trained = [
            Update(i, {k: v + shift * (i + 1) * (1 + torch.arange(v.numel()).reshape(v.shape) % 3)
                       for k, v in broadcast.items()}, 10)
            for i in (0, 1)
        ]  # fmt: skip
        decoded, _ = reference.up(trained, broadcast)
        mean = {k: (decoded[0].params[k] + decoded[1].params[k]) / 2 for k in broadcast}
        expected = {k: model[k] + (mean[k] - broadcast[k]) for k in model}
        model = record_to_params(arrays)
        assert all(
            torch.allclose(model[k], expected[k], atol=1e-6) for k in model
        )  # the weighted mean's rounding


def test_a_node_that_lost_its_broadcast_says_so_and_gets_the_whole_one_next_round() -> None:
    strategy, model = _setup()
    nodes = {101: _node(), 102: _node()}
    sent = _send(strategy, 1, model)
    strategy.aggregate_train(1, [_robot(nodes[n], sent[n], r, 0.01) for n, r in ((101, 0), (102, 1))])
    sent = _send(strategy, 2, model)
    with pytest.raises(ValueError, match="a delta against round 0's, and this node holds none"):
        _robot(_node(), sent[102], 1, 0.01)  # node 102 restarted: its state is gone
    strategy.aggregate_train(2, [_robot(nodes[101], sent[101], 0, 0.01)])  # its reply is an error
    sent = _send(strategy, 3, model)
    assert sent[102].content.config_records[CONFIG]["compress.base-round"] == -1
    assert sent[101].content.config_records[CONFIG]["compress.base-round"] == 1
    _robot(_node(), sent[102], 1, 0.01)  # a fresh node can start from it


def test_a_malformed_compressed_reply_is_refused_with_the_entry_it_lacks() -> None:
    strategy, model = _setup()
    sent = _send(strategy, 1, model)
    good = _robot(_node(), sent[101], 0, 0.01)
    bad = _robot(_node(), sent[102], 1, 0.01)
    arrays = bad.content.array_records[ARRAYS]
    del arrays[next(k for k in arrays if k.endswith("|s"))]
    strategy.aggregate_train(1, [good, bad])
    assert strategy.current is not None
    rejected = strategy.current.record["rejected"]
    assert [r["robot"] for r in rejected] == [1] and "malformed compressed update: entry" in rejected[0][
        "reason"
    ]
    assert "is missing" in rejected[0]["reason"]
