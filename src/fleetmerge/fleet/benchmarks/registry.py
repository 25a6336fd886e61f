"""The one registry of fleet benchmarks: a run's configuration -> its constructed benchmark."""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from fleetmerge.fleet.benchmarks.base import Benchmark
from fleetmerge.fleet.config import FleetConfig


def make_benchmark(config: FleetConfig) -> Benchmark:
    """The benchmark ``config`` names, built with its options; an unknown name or option raises
    ``ValueError`` listing the valid ones."""
    from fleetmerge.fleet.benchmarks.digits import DigitsFleet
    from fleetmerge.fleet.benchmarks.linear import LinearFleet
    from fleetmerge.fleet.benchmarks.metaworld import MetaWorldFleet
    from fleetmerge.fleet.benchmarks.tools import ToolsFleet

    registry: dict[str, Any] = {
        "linear": LinearFleet,
        "digits": DigitsFleet,
        "metaworld": MetaWorldFleet,
        "tools": ToolsFleet,
    }
    if config.benchmark not in registry:
        raise ValueError(f"unknown benchmark {config.benchmark!r}; choose one of {sorted(registry)}")
    cls = registry[config.benchmark]
    known = {f.name for f in fields(cls) if f.init}
    bad = sorted(set(config.options) - known)
    if bad:
        valid = sorted(k for k in known if not k.startswith("_") and k != "robots")
        raise ValueError(f"{config.benchmark} has no options {bad}; it knows {valid}")
    benchmark: Benchmark = cls(robots=config.robots, **dict(config.options))
    return benchmark
