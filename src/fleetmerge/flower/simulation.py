"""``fleetmerge flower simulate``: the fleet's iterative methods on Flower's simulation engine.

The run directory is the one ``fleetmerge run`` writes (``config.json``, ``state/``,
``metrics.jsonl``, ``summary.json``, ``report.md``, ``plots/``), built with the same
:func:`~fleetmerge.runs.run.summarise` and report code; only iterative merge methods run on
Flower (local, one-shot and joint training are single-machine baselines: use ``fleetmerge run``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fleetmerge.fleet.benchmark import Benchmark
from fleetmerge.fleet.config import FLOWER_METHODS, FleetConfig
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower.settings import FlowerSettings
from fleetmerge.flower.summary import write_summary
from fleetmerge.runs.run import prepare_run_dir
from fleetmerge.runs.rundir import run_dir_lock

log = logging.getLogger(__name__)


def check_methods(config: FleetConfig) -> tuple[str, ...]:
    """The iterative methods of ``config``; anything else raises with what to do instead."""
    others = [m for m in config.methods if m not in FLOWER_METHODS]
    if others:
        raise ValueError(
            f"flower simulate runs the iterative methods {list(FLOWER_METHODS)}; {others} run on one "
            "machine (the baselines; the zip, whose steps move models within a round): pass --methods "
            "with iterative ones, or use `fleetmerge run`"
        )
    return config.methods


def check_resources(cpus_per_robot: float, gpus_per_robot: float) -> None:
    """Refuse resources Ray cannot give (``ValueError`` saying what to change)."""
    if not cpus_per_robot > 0:
        raise ValueError(f"--cpus-per-robot must be > 0 (a fraction shares a core), got {cpus_per_robot}")
    if gpus_per_robot < 0:
        raise ValueError(f"--gpus-per-robot must be >= 0, got {gpus_per_robot}")
    if gpus_per_robot > 0:
        import torch

        if not torch.cuda.is_available():
            raise ValueError(
                f"--gpus-per-robot {gpus_per_robot:g} asks for a GPU share per robot, and torch sees no CUDA "
                "device on this machine: drop the option (the robots train on the CPU)"
            )


def simulate_one(
    settings: FlowerSettings, *, cpus_per_robot: float = 1.0, gpus_per_robot: float = 0.0
) -> dict[str, Any]:
    """One seed and method on Flower's simulation engine (Ray): one virtual SuperNode per robot, each
    with ``cpus_per_robot`` cores and ``gpus_per_robot`` of a GPU (Ray runs as many robots at once as
    the machine has room for)."""
    from flwr.simulation import run_simulation

    from fleetmerge.flower.client_app import make_client_app
    from fleetmerge.flower.server_app import make_server_app

    store = RunStore(Path(settings.out))
    name = settings.key(settings.method, "flower_result")
    if store.record(name) is None:
        run_simulation(
            server_app=make_server_app(settings),
            client_app=make_client_app(settings),
            num_supernodes=settings.config.robots,
            backend_config={"client_resources": {"num_cpus": cpus_per_robot, "num_gpus": gpus_per_robot}},
        )
    record = store.record(name)
    if record is None:
        raise RuntimeError(f"the Flower run of {settings.method} seed {settings.seed} left no result")
    return record


def simulate_fleet(
    config: FleetConfig,
    benchmark: Benchmark,
    out: Path,
    *,
    cache_dir: Path,
    resume: bool = False,
    progress: Callable[[str], None] | None = None,
    cpus_per_robot: float = 1.0,
    gpus_per_robot: float = 0.0,
    **options: Any,
) -> dict[str, Any]:
    """Every seed and iterative method of ``config`` on Flower; write the run directory; return the summary.

    ``options`` are further :class:`FlowerSettings` fields (``min_robots``, ``dp_noise``, ...).
    """
    methods = check_methods(config)
    check_resources(cpus_per_robot, gpus_per_robot)
    out = Path(out)
    # every Flower option is checked (a negative --reply-poll, --min-robots 0) before the directory is made
    FlowerSettings(config, config.seeds[0], methods[0], str(out), str(cache_dir), **options)
    with run_dir_lock(out, create=not resume):  # one process per run directory
        prepare_run_dir(out, config, resume)
        start = time.perf_counter()
        for seed in config.seeds:
            for method in methods:
                settings = FlowerSettings(config, seed, method, str(out), str(cache_dir), **options)
                simulate_one(settings, cpus_per_robot=cpus_per_robot, gpus_per_robot=gpus_per_robot)
                (progress or (lambda _: None))(f"{method} seed {seed}")
        summary = write_summary(out, config, benchmark, cache_dir, wall_s_total=time.perf_counter() - start)
        if summary is None:
            raise RuntimeError(f"{out}: a seed or method left no Flower result")
        return summary
