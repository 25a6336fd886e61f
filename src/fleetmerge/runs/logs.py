"""Experiment loggers fed from a run's own records (``fleetmerge run --log tensorboard``).

The records are the run's ``metrics.jsonl`` (one row per round of every iterative method and seed)
and ``summary.json``: every number a logger shows is one the run directory already holds. TensorBoard
gets one run per seed (``<out>/tensorboard/seed_<s>``) with each round's numbers under
``<method>/<key>`` at step = round + 1, and each method's final score per task under
``final/<method>/<task>``. It needs the ``tensorboard`` package (``pip install tensorboard``, or
the project's ``log`` extra); asking for it without the package is refused before the run starts.

Weights & Biases (``--log wandb``) gets the same numbers, offline: one W&B run per seed under
``<out>/wandb`` (grouped by the run directory's name, the run's resolved configuration as its
config), each round's numbers at step = round + 1 and the final scores in the run's summary.
Nothing goes over the network; ``wandb sync <out>/wandb/offline-run-*`` uploads them later, from a
machine that may. It needs the ``wandb`` package (the ``log`` extra).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["HINTS", "LOGGERS", "check_loggers", "write_logs"]

LOGGERS = ("tensorboard", "wandb")
"""The loggers ``--log`` takes."""

HINTS = {
    "tensorboard": "tensorboard --logdir {folder}",
    "wandb": "offline; upload with: wandb sync {folder}/offline-run-*",
}
"""How to open what each logger wrote (``{folder}``: its folder)."""


def check_loggers(kinds: Sequence[str]) -> None:
    """Refuse an unknown logger, or one whose package is not installed, saying what to do."""
    for kind in kinds:
        if kind not in LOGGERS:
            raise ValueError(f"--log {kind}: choose one of {list(LOGGERS)}")
        try:
            if kind == "tensorboard":
                from torch.utils.tensorboard import SummaryWriter  # noqa: F401
            else:
                import wandb  # noqa: F401
        except ImportError:
            raise ValueError(
                f"--log {kind} needs the {kind} package: pip install {kind} (or pip install -e '.[log]')"
            ) from None


def write_logs(out: Path, kinds: Sequence[str]) -> list[tuple[str, Path]]:
    """Write ``kinds`` of logs for the finished run in ``out`` from its records; returns each
    logger's name and folder."""
    check_loggers(kinds)
    written = []
    if "tensorboard" in kinds:
        written.append(("tensorboard", _tensorboard(out)))
    if "wandb" in kinds:
        written.append(("wandb", _wandb(out)))
    return written


def _records(out: Path, folder: str) -> tuple[list[dict[str, Any]], dict[str, Any], list[int], Path]:
    """The run's rows and summary, its seeds, and the logger's folder (emptied: a logger's files are
    written again from the records, with nothing stale beside them)."""
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    root = out / folder
    if root.exists():
        shutil.rmtree(root)
    seeds = sorted({int(s) for s in summary.get("seeds", [])} | {int(r["seed"]) for r in rows})
    return rows, summary, seeds, root


def _numbers(row: dict[str, Any]) -> dict[str, float]:
    """A row's numbers under ``<method>/<key>`` (not its seed, round, method or flags)."""
    return {
        f"{row['method']}/{key}": float(value)
        for key, value in row.items()
        if key not in ("seed", "round", "method")
        and not isinstance(value, bool)
        and isinstance(value, int | float)
    }


def _finals(summary: dict[str, Any], seed: int) -> dict[str, float]:
    """Each method's final score on ``seed``, under ``final/<method>/score_mean``."""
    out = {}
    for method, result in summary.get("methods", {}).items():
        per_seed = dict(zip(result.get("seeds", summary.get("seeds", [])), result.get("per_seed", []),
                            strict=False))  # fmt: skip
        if seed in per_seed:
            out[f"final/{method}/score_mean"] = float(per_seed[seed])
    return out


def _wandb(out: Path) -> Path:
    import wandb

    rows, summary, seeds, root = _records(out, "wandb")
    root.mkdir(parents=True)
    config_path = out / "config.json"
    config = json.loads(config_path.read_text()) if config_path.exists() else {}
    settings = wandb.Settings(silent=True, console="off", x_disable_stats=True)
    for seed in seeds:
        run = wandb.init(project="fleetmerge", dir=str(root), mode="offline", group=out.name,
                         name=f"{out.name}-seed_{seed}", config=config, settings=settings)  # fmt: skip
        try:
            steps: dict[int, dict[str, float]] = {}
            for row in (r for r in rows if int(r["seed"]) == seed):
                steps.setdefault(int(row["round"]) + 1, {}).update(_numbers(row))
            for step in sorted(steps):
                run.log(steps[step], step=step)
            for key, value in _finals(summary, seed).items():
                run.summary[key] = value
        finally:
            run.finish()
    return root / "wandb"


def _tensorboard(out: Path) -> Path:
    from torch.utils.tensorboard import SummaryWriter

    rows, summary, seeds, root = _records(out, "tensorboard")
    for seed in seeds:
        writer = SummaryWriter(log_dir=str(root / f"seed_{seed}"))
        try:
            for row in (r for r in rows if int(r["seed"]) == seed):
                for key, value in _numbers(row).items():
                    writer.add_scalar(key, value, int(row["round"]) + 1)
            for key, value in _finals(summary, seed).items():
                writer.add_scalar(key, value, 0)
        finally:
            writer.close()
    return root
