"""torch's CPU threads while fleetmerge works: one by default, from Python as from the command line.

Small recurrent policies and merges run fastest on one thread per process: on a busy 2-core machine
a digits training step took 6 ms with one thread and 549 ms with two, and the README's ``fleet_merge``
of five LSTM models 8 s against 65 s (``docs/fleet.md``, "Threads"). ``fleetmerge run`` has always
set one thread; the merges and :func:`fleetmerge.runs.run.run_fleet` called from Python now do the
same for the time they run and give the caller's setting back afterwards.

``set_threads(n)`` changes the count (``FLEETMERGE_THREADS`` sets it for a process);
``set_threads(None)`` leaves torch's own setting alone.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import ParamSpec, TypeVar

__all__ = ["cpu_threads", "get_threads", "set_threads", "with_cpu_threads"]

P = ParamSpec("P")
R = TypeVar("R")


def _from_environment() -> int | None:
    value = os.environ.get("FLEETMERGE_THREADS", "1").strip().lower()
    if value in ("", "torch", "none"):
        return None
    try:
        count = int(value)
    except ValueError:
        raise ValueError(
            f"FLEETMERGE_THREADS={value!r}: give a thread count (e.g. 1) or 'torch' for torch's own"
        ) from None
    if count < 1:
        raise ValueError(f"FLEETMERGE_THREADS={value!r}: the thread count must be at least 1")
    return count


_THREADS: int | None = _from_environment()


def set_threads(count: int | None) -> None:
    """The torch CPU threads fleetmerge's merges and fleet runs use; ``None``: torch's own setting."""
    global _THREADS
    if count is not None and count < 1:
        raise ValueError(f"threads must be at least 1 (or None for torch's own setting), got {count}")
    _THREADS = count


def get_threads() -> int | None:
    """The count :func:`set_threads` (or ``FLEETMERGE_THREADS``) chose; ``None``: torch's own."""
    return _THREADS


@contextmanager
def cpu_threads(count: int | None = None) -> Iterator[None]:
    """Run the block with ``count`` torch threads (default :func:`get_threads`), then restore."""
    import torch

    wanted = get_threads() if count is None else count
    before = torch.get_num_threads()
    if wanted is None or wanted == before:
        yield
        return
    torch.set_num_threads(wanted)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def with_cpu_threads(fn: Callable[P, R]) -> Callable[P, R]:
    """``fn`` run under :func:`cpu_threads` (for the library's entry points)."""

    @functools.wraps(fn)
    def wrapped(*args: P.args, **kwargs: P.kwargs) -> R:
        with cpu_threads():
            return fn(*args, **kwargs)

    return wrapped
