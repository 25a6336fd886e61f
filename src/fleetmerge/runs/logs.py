"""Experiment loggers fed from a run's own records (``fleetmerge run --log tensorboard``).

The records are the run's ``metrics.jsonl`` (one row per round of every iterative method and seed)
and ``summary.json``: every number a logger shows is one the run directory already holds. TensorBoard
gets one run per seed (``<out>/tensorboard/seed_<s>``) with each round's numbers under
``<method>/<key>`` at step = round + 1, and each method's final score per task under
``final/<method>/<task>``. It needs the ``tensorboard`` package (``pip install tensorboard``, or
the project's ``log`` extra); asking for it without the package is refused before the run starts.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["LOGGERS", "check_loggers", "write_logs"]

LOGGERS = ("tensorboard",)
"""The loggers ``--log`` takes."""


def check_loggers(kinds: Sequence[str]) -> None:
    """Refuse an unknown logger, or one whose package is not installed, saying what to do."""
    for kind in kinds:
        if kind not in LOGGERS:
            raise ValueError(f"--log {kind}: choose one of {list(LOGGERS)}")
        try:
            from torch.utils.tensorboard import SummaryWriter  # noqa: F401
        except ImportError:
            raise ValueError(
                "--log tensorboard needs the tensorboard package: pip install tensorboard "
                "(or pip install -e '.[log]')"
            ) from None


def write_logs(out: Path, kinds: Sequence[str]) -> list[Path]:
    """Write ``kinds`` of logs for the finished run in ``out`` from its records; returns the folders."""
    check_loggers(kinds)
    written = []
    if "tensorboard" in kinds:
        written.append(_tensorboard(out))
    return written


def _tensorboard(out: Path) -> Path:
    from torch.utils.tensorboard import SummaryWriter

    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    root = out / "tensorboard"
    if root.exists():  # written again from the records: no stale events beside the new ones
        shutil.rmtree(root)
    seeds = sorted({int(s) for s in summary.get("seeds", [])} | {int(r["seed"]) for r in rows})
    for seed in seeds:
        writer = SummaryWriter(log_dir=str(root / f"seed_{seed}"))
        try:
            for row in (r for r in rows if int(r["seed"]) == seed):
                for key, value in row.items():
                    if key in ("seed", "round", "method") or isinstance(value, bool):
                        continue
                    if isinstance(value, int | float):
                        writer.add_scalar(f"{row['method']}/{key}", value, int(row["round"]) + 1)
            for method, result in summary.get("methods", {}).items():
                per_seed = dict(zip(result.get("seeds", summary.get("seeds", [])), result.get("per_seed", []),
                                    strict=False))  # fmt: skip
                if seed in per_seed:
                    writer.add_scalar(f"final/{method}/score_mean", per_seed[seed], 0)
        finally:
            writer.close()
    return root
