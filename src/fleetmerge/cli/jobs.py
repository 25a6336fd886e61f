"""``--jobs`` and ``--threads``: how many seeds run at once, each in its own process, and on how many
torch threads (torch-free to import, for the parser)."""

from __future__ import annotations

import argparse

__all__ = ["jobs_option", "resolve_jobs", "set_threads", "usable_cores"]


def jobs_option(text: str) -> int | None:
    """``--jobs``: ``auto`` (``None``: :func:`resolve_jobs` decides) or a count of at least 1."""
    if text.strip().lower() == "auto":
        return None
    try:
        count = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--jobs takes a count or auto, not {text!r}") from None
    if count < 1:
        raise argparse.ArgumentTypeError(f"--jobs must be at least 1 (or auto), got {count}")
    return count


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity where the system says, else all)."""
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on every platform
        return os.cpu_count() or 1


def resolve_jobs(jobs: int | None, seeds: int, threads: int = 1) -> int:
    """Seeds run at once: ``jobs`` when given, else as many as the seeds and the cores allow (each
    process uses ``threads`` torch threads)."""
    if jobs is not None:
        return jobs
    return max(1, min(seeds, usable_cores() // max(1, threads)))


def set_threads(args: argparse.Namespace) -> None:
    """``--threads``: torch's CPU threads in this process (imports torch, so only when work starts)."""
    if getattr(args, "threads", None):
        import torch

        from fleetmerge.threads import set_threads as library_threads

        torch.set_num_threads(args.threads)
        library_threads(args.threads)  # the merges and run_fleet keep to it too
