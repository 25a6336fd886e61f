"""The one registry of fleet benchmarks: a run's configuration -> its constructed benchmark."""

from __future__ import annotations

from typing import Any

from fleetmerge.fleet.benchmark import Benchmark
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.options import check_options


def make_benchmark(config: FleetConfig) -> Benchmark:
    """The benchmark ``config`` names, built with its options; an unknown name or option raises
    ``ValueError`` listing the valid ones."""
    from fleetmerge.benchmarks.digits import DigitsFleet
    from fleetmerge.benchmarks.hdf5 import HDF5Fleet
    from fleetmerge.benchmarks.linear import LinearFleet
    from fleetmerge.benchmarks.metaworld import MetaWorldFleet
    from fleetmerge.benchmarks.tools import ToolsFleet

    registry: dict[str, Any] = {
        "linear": LinearFleet,
        "digits": DigitsFleet,
        "metaworld": MetaWorldFleet,
        "tools": ToolsFleet,
        "hdf5": HDF5Fleet,
    }
    if config.benchmark not in registry:
        raise ValueError(f"unknown benchmark {config.benchmark!r}; choose one of {sorted(registry)}")
    cls = registry[config.benchmark]
    check_options(cls, config.options, config.benchmark, fixed=("robots",))
    benchmark: Benchmark = cls(robots=config.robots, **dict(config.options))
    return benchmark


def local_benchmark(benchmark: Benchmark) -> Benchmark:
    """``benchmark``, refused (``ValueError``) when its data is not on this machine: an hdf5 fleet
    without ``--data``, whose robots hold their files, runs only on Flower's SuperNodes."""
    from fleetmerge.benchmarks.hdf5 import ON_ROBOTS, HDF5Fleet

    if isinstance(benchmark, HDF5Fleet) and benchmark.on_robots:
        raise ValueError(ON_ROBOTS)
    return benchmark
