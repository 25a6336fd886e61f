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

from fleetmerge.data import dataset_info
from fleetmerge.fleet.benchmark import Benchmark
from fleetmerge.fleet.config import MERGE_METHODS, FleetConfig
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower.settings import FlowerSettings
from fleetmerge.policies import RecurrentCore
from fleetmerge.runs.run import prepare_run_dir, resolve_device, summarise, what_was_run, write_outputs
from fleetmerge.runs.rundir import run_dir_lock

log = logging.getLogger(__name__)


def check_methods(config: FleetConfig) -> tuple[str, ...]:
    """The iterative methods of ``config``; anything else raises with what to do instead."""
    others = [m for m in config.methods if m not in MERGE_METHODS]
    if others:
        raise ValueError(
            f"flower simulate runs the iterative methods {list(MERGE_METHODS)}; {others} are "
            "single-machine baselines: pass --methods with iterative ones, or use `fleetmerge run`"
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


def round_rows(store: RunStore, settings: FlowerSettings) -> list[dict[str, Any]]:
    """``metrics.jsonl`` rows of one seed and method (the in-process layout)."""
    rows = []
    for r in range(settings.config.rounds):
        record = store.record(settings.key(settings.method, f"round_{r:04d}"))
        if record is not None:
            rows.append({"method": settings.method, "seed": settings.seed, **record})
    return rows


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
    with run_dir_lock(out, create=not resume):  # one process per run directory
        prepare_run_dir(out, config, resume)
        store, start = RunStore(out), time.perf_counter()
        per_seed: dict[int, list[dict[str, Any]]] = {}
        metrics: list[dict[str, Any]] = []
        for seed in config.seeds:
            per_seed[seed] = []
            for method in methods:
                settings = FlowerSettings(config, seed, method, str(out), str(cache_dir), **options)
                per_seed[seed].append(
                    simulate_one(settings, cpus_per_robot=cpus_per_robot, gpus_per_robot=gpus_per_robot)
                )
                metrics += round_rows(store, settings)
                (progress or (lambda _: None))(f"{method} seed {seed}")
        data = benchmark.prepare(cache_dir, config.seeds[-1])
        core = RecurrentCore(benchmark.policy_config())
        extra: dict[str, Any] = {
            "device": str(resolve_device(config.device)),
            "engine": "flower",
            "pooling_bytes": sum(dataset_info(d.path).raw_nbytes for d in data.robots),
            "param_bytes": sum(v.numel() * v.element_size() for v in core.state_dict().values()),
            "barriers": {str(seed): {} for seed in config.seeds},
            "wall_s_total": time.perf_counter() - start,
            **what_was_run(config, benchmark),
        }
        summary = summarise(config, per_seed, extra)
        write_outputs(out, summary, metrics)
        return summary
