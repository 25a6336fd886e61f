"""A Flower run directory's files besides its ``state/``: ``config.json`` when a deployed ServerApp
starts, and ``summary.json``, ``metrics.jsonl``, ``report.md`` and ``plots/`` once every seed and
method has finished, the same as ``fleetmerge run`` writes (``fleetmerge flower simulate`` and a
ServerApp started by ``flwr run`` alike), read from the run's store."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fleetmerge.data import dataset_info
from fleetmerge.fleet.benchmark import Benchmark
from fleetmerge.fleet.config import FLOWER_METHODS, FleetConfig
from fleetmerge.fleet.store import RunStore
from fleetmerge.policies import RecurrentCore, write_json_atomic
from fleetmerge.runs.run import resolve_device, summarise, what_was_run, write_outputs
from fleetmerge.runs.rundir import config_differences, read_run_config, versions

__all__ = ["ensure_run_config", "flower_results", "round_rows", "write_summary"]


def ensure_run_config(out: Path, config: FleetConfig) -> None:
    """Write ``out/config.json`` if it is not there; refuse (``ValueError``) a directory that holds a
    run of another configuration. Every ``flwr run`` of a fleet (one seed and method each) shares it."""
    path = Path(out) / "config.json"
    if not path.exists():
        Path(out).mkdir(parents=True, exist_ok=True)
        write_json_atomic({"config": config.to_json(), "versions": versions(), "engine": "flower"}, path)
        return
    differ = config_differences(read_run_config(Path(out)), config)
    if differ:
        raise ValueError(
            f"{out} holds a run of another configuration (it differs in {differ}): give this run its own "
            "out, or the same fleet settings"
        )


def iterative(config: FleetConfig) -> list[str]:
    """The methods of ``config`` that Flower runs."""
    return [m for m in config.methods if m in FLOWER_METHODS]


def flower_results(store: RunStore, config: FleetConfig) -> dict[int, list[dict[str, Any]]]:
    """Seed -> the records of its methods that have finished on Flower (in ``config``'s order)."""
    out: dict[int, list[dict[str, Any]]] = {}
    for seed in config.seeds:
        records = [store.record(f"seed_{seed}/{m}/flower_result") for m in iterative(config)]
        out[seed] = [r for r in records if r is not None]
    return out


def round_rows(store: RunStore, config: FleetConfig, seed: int, method: str) -> list[dict[str, Any]]:
    """``metrics.jsonl`` rows of one seed and method (the in-process layout)."""
    rows = []
    for r in range(config.rounds):
        record = store.record(f"seed_{seed}/{method}/round_{r:04d}")
        if record is not None:
            rows.append({"method": method, "seed": seed, **record})
    return rows


def write_summary(
    out: Path,
    config: FleetConfig,
    benchmark: Benchmark,
    cache: Path,
    wall_s_total: float | None = None,
    pooling_bytes: int | None = None,
) -> dict[str, Any] | None:
    """The run's summary and report once every seed and iterative method has a result (``None``,
    nothing written, before that: ``fleetmerge report`` shows a partial one). ``wall_s_total``: the
    run's seconds (default: the sum of its methods' own). ``pooling_bytes``: what the robots' data
    would take to pool, as their nodes reported it (default: read from the fleet's files here)."""
    store = RunStore(Path(out))
    per_seed = flower_results(store, config)
    if any(len(rows) < len(iterative(config)) for rows in per_seed.values()):
        return None
    metrics = [
        row for seed in config.seeds for m in iterative(config) for row in round_rows(store, config, seed, m)
    ]
    if pooling_bytes is None:
        data = benchmark.prepare(Path(cache), config.seeds[-1])
        pooling_bytes = sum(dataset_info(d.path).raw_nbytes for d in data.robots)
    core = RecurrentCore(benchmark.policy_config())
    wall = sum(float(r.get("wall_s", 0.0)) for rows in per_seed.values() for r in rows)
    extra: dict[str, Any] = {
        "device": str(resolve_device(config.device)),
        "engine": "flower",
        "pooling_bytes": pooling_bytes,
        "param_bytes": sum(v.numel() * v.element_size() for v in core.state_dict().values()),
        "barriers": {str(seed): {} for seed in config.seeds},
        "wall_s_total": wall if wall_s_total is None else wall_s_total,
        **what_was_run(config, benchmark),
    }
    summary = summarise(config, per_seed, extra)
    write_outputs(Path(out), summary, metrics)
    return summary
