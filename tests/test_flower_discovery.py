"""The server's first query: which robot each node holds, asked again of nodes that did not answer.

The grid here answers as Flower's in-memory grid does (the replies that arrived before the timeout),
and loses the messages a test tells it to; the real grid is exercised by the slow simulation tests.
"""

from __future__ import annotations

from collections.abc import Iterable

import pytest
import torch

pytest.importorskip("flwr")

from flwr.app import ConfigRecord, Message, RecordDict

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.flower.codec import normalizer_to_record
from fleetmerge.flower.server_app import QUERY_ATTEMPTS, ask_nodes, discover_robots
from fleetmerge.flower.settings import FlowerSettings
from fleetmerge.policies import Normalizer

pytestmark = pytest.mark.flower

ROBOT_OF_NODE = {101: 0, 102: 1, 103: 2}


@pytest.fixture(autouse=True)
def task_identity(monkeypatch: pytest.MonkeyPatch) -> None:
    """Flower stamps messages with the running task's ids; outside a run, set them by hand."""
    from flwr.supercore.task_identity import TaskIdentity

    for name, value in (("_run_id", 1), ("_node_id", 0), ("_task_id", 1)):
        monkeypatch.setattr(TaskIdentity, name, value)


class LossyGrid:
    """Answers each query with its node's robot, except the first ``drops[node]`` queries to it."""

    def __init__(self, drops: dict[int, int]) -> None:
        self.drops = dict(drops)
        self.asked: list[int] = []

    def get_node_ids(self) -> list[int]:
        return list(ROBOT_OF_NODE)

    def send_and_receive(self, messages: Iterable[Message], *, timeout: float | None = None) -> list[Message]:
        replies = []
        for msg in messages:
            node = msg.metadata.dst_node_id
            self.asked.append(node)
            if self.drops.get(node, 0) > 0:
                self.drops[node] -= 1
                continue
            robot = ROBOT_OF_NODE[node]
            norm = Normalizer(torch.full((3,), float(robot)), torch.ones(3), 10)
            values = {"robot": robot, "num-samples": 10, "obs-dim": 3, "action-dim": 3, "pooling-bytes": 240}
            values |= normalizer_to_record("obs", norm) | normalizer_to_record("act", norm)
            replies.append(Message(RecordDict({"robot": ConfigRecord(values)}), reply_to=msg))
        return replies


def _settings() -> FlowerSettings:
    config = resolve_config("digits", "smoke", {"robots": 3, "seeds": (0,)})
    return FlowerSettings(config, 0, "fedavg", "out", "cache", connect_timeout=1.0)


def test_a_node_that_lost_the_first_query_is_asked_again_and_joins() -> None:
    grid = LossyGrid({102: 1})
    replies = ask_nodes(grid, [101, 102, 103], timeout=1.0)  # type: ignore[arg-type]
    assert [r.metadata.src_node_id for r in replies] == [101, 102, 103]
    assert grid.asked == [101, 102, 103, 102]  # only the silent node is asked twice
    robot_of_node, norms, _, _ = discover_robots(LossyGrid({102: 1}), _settings(), "mse")  # type: ignore[arg-type]
    assert robot_of_node == ROBOT_OF_NODE
    assert norms is not None and torch.allclose(
        norms[0].mean, torch.full((3,), 1.0)
    )  # pooled: robots 0, 1, 2


def test_a_node_that_never_answers_fails_round_one_with_what_to_do() -> None:
    grid = LossyGrid({103: QUERY_ATTEMPTS})
    with pytest.raises(
        RuntimeError, match=r"robots \[2\] did not answer the query \(2 tries of 1 s\).*--connect-timeout"
    ):
        discover_robots(grid, _settings(), "mse")  # type: ignore[arg-type]
    assert grid.asked.count(103) == QUERY_ATTEMPTS


def test_timeouts_must_be_positive() -> None:
    config = resolve_config("digits", "smoke", {"seeds": (0,)})
    with pytest.raises(ValueError, match="connect_timeout and round_timeout must be positive"):
        FlowerSettings(config, 0, "fedavg", "out", "cache", connect_timeout=0.0)
