"""What the Flower strategy tests build by hand: just enough of a Grid, and the task identity that
Flower stamps on instructions inside a run."""

from __future__ import annotations

from collections.abc import Iterable

import pytest


class FakeGrid:
    """Just enough of a Grid for ``configure_train``: the connected node ids."""

    def __init__(self, nodes: Iterable[int]) -> None:
        self.nodes = list(nodes)

    def get_node_ids(self) -> list[int]:
        return self.nodes


@pytest.fixture(autouse=True)
def task_identity(monkeypatch: pytest.MonkeyPatch) -> None:
    """Flower stamps instructions with the running task's ids; outside a run, set them by hand
    (autouse in every test module that imports it)."""
    from flwr.supercore.task_identity import TaskIdentity

    for name, value in (("_run_id", 1), ("_node_id", 0), ("_task_id", 1)):
        monkeypatch.setattr(TaskIdentity, name, value)
