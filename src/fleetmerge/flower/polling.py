"""A Flower ``Grid`` that looks for replies soon after it sends.

Flower's in-memory grid (simulation) waits a fixed 0.1 s between its looks for replies, so every
message of a short round waits on average 0.05 s and up to 0.1 s longer than its node took.
:class:`PromptGrid` wraps any grid and answers ``send_and_receive`` with its own public
``push_messages`` / ``pull_messages``, looking after 2 ms and then twice as long each time up to
Flower's 0.1 s (so a deployment's SuperLink is asked no more often than Flower itself would once a
round takes long). Everything else is the wrapped grid's.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

from flwr.app import Message, RecordDict
from flwr.serverapp import Grid

__all__ = ["FIRST_LOOK", "LONGEST_WAIT", "PromptGrid"]

FIRST_LOOK = 0.002
"""Seconds before the first look for replies."""

LONGEST_WAIT = 0.1
"""The longest wait between two looks (Flower's own interval)."""


class PromptGrid(Grid):
    """``grid`` with a prompter ``send_and_receive`` (see the module)."""

    def __init__(self, grid: Grid) -> None:
        self.inner = grid

    def set_run(self, run: Any) -> None:  # Flower's Run
        self.inner.set_run(run)

    @property
    def run(self) -> Any:
        return self.inner.run

    def create_message(
        self,
        content: RecordDict,
        message_type: str,
        dst_node_id: int,
        group_id: str,
        ttl: float | None = None,
    ) -> Message:
        return self.inner.create_message(content, message_type, dst_node_id, group_id, ttl)

    def get_node_ids(self) -> Iterable[int]:
        return self.inner.get_node_ids()

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:
        return self.inner.push_messages(messages)

    def pull_messages(self, message_ids: Iterable[str]) -> Iterable[Message]:
        return self.inner.pull_messages(message_ids)

    def send_and_receive(
        self, messages: Iterable[Message], *, timeout: float | None = None
    ) -> Iterable[Message]:
        waiting = set(self.push_messages(messages))
        end = None if timeout is None else time.monotonic() + timeout
        replies: list[Message] = []
        wait = FIRST_LOOK
        while waiting:
            if end is not None and time.monotonic() >= end:
                break
            time.sleep(wait if end is None else max(0.0, min(wait, end - time.monotonic())))
            got = list(self.pull_messages(waiting))
            replies.extend(got)
            waiting -= {m.metadata.reply_to_message_id for m in got}
            wait = min(2 * wait, LONGEST_WAIT)
        return replies
