"""The smallest fleet the end-to-end tests run: 3 robots, 2 rounds of 5 steps, one seed."""

from __future__ import annotations

from typing import Any

from fleetmerge.fleet.robot import TrainConfig
from fleetmerge.merge import AlignConfig

TINY_FLEET: dict[str, Any] = {
    "robots": 3,
    "rounds": 2,
    "local_steps": 5,
    "seeds": (0,),
    "align": AlignConfig(steps=5),
    "barrier_points": 3,
    "train": TrainConfig(batch_size=16),
}
"""Overrides of a benchmark's ``smoke`` preset (``resolve_config(benchmark, "smoke", ...)``)."""


def without_times(value: Any) -> Any:
    """``value`` (a summary, record or metric rows) without its wall-clock entries (``wall_s``, the
    robots' own seconds ``time/...``, and ``...seconds``): they differ between any two runs, so runs
    that must agree are compared without them."""
    if isinstance(value, dict):
        return {k: without_times(v) for k, v in value.items() if not _timed(k)}
    if isinstance(value, list):
        return [without_times(v) for v in value]
    return value


def _timed(key: str) -> bool:
    return "wall" in key or "seconds" in key or key.startswith("time/")
