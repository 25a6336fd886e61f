"""The Flower grid that looks for replies soon after it sends (``fleetmerge.flower.polling``).

The real path is every Flower simulation test (the ServerApp runs its rounds through it); here its
timing: a reply that is ready after 20 ms is returned within a few looks, not after Flower's
0.1 s interval, and a timeout is kept when a node never answers.
"""

from __future__ import annotations

import time
from types import SimpleNamespace
from typing import Any

from fleetmerge.flower.polling import LONGEST_WAIT, PromptGrid


class SlowGrid:
    """Replies to message ``i`` appear ``delay`` seconds after the push (never for ``silent`` ids)."""

    def __init__(self, delay: float, silent: set[str] | None = None) -> None:
        self.delay, self.silent, self.pulls, self.sent = delay, silent or set(), 0, 0.0

    def push_messages(self, messages: Any) -> list[str]:
        self.sent = time.monotonic()
        return [str(m) for m in messages]

    def pull_messages(self, ids: Any) -> list[Any]:
        self.pulls += 1
        if time.monotonic() - self.sent < self.delay:
            return []
        return [
            SimpleNamespace(metadata=SimpleNamespace(reply_to_message_id=i))
            for i in ids
            if i not in self.silent
        ]


def test_replies_are_picked_up_soon_after_they_are_ready() -> None:
    inner = SlowGrid(0.02)
    start = time.monotonic()
    replies = list(PromptGrid(inner).send_and_receive([1, 2, 3], timeout=5))  # type: ignore[arg-type]
    took = time.monotonic() - start
    assert sorted(r.metadata.reply_to_message_id for r in replies) == ["1", "2", "3"]
    assert took < LONGEST_WAIT  # sooner than Flower's own loop, which looks again only after 0.1 s
    assert inner.pulls <= 8


def test_a_silent_node_ends_the_wait_at_the_timeout() -> None:
    inner = SlowGrid(0.0, silent={"2"})
    start = time.monotonic()
    replies = list(PromptGrid(inner).send_and_receive([1, 2], timeout=0.3))  # type: ignore[arg-type]
    took = time.monotonic() - start
    assert [r.metadata.reply_to_message_id for r in replies] == ["1"]
    assert 0.3 <= took < 0.3 + LONGEST_WAIT
