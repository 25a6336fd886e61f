"""A whole fleet run: every seed and method, checkpointed; the summary, metrics and report on disk.

A run directory holds ``config.json`` (resolved configuration and versions, written first),
``state/`` (checkpoints and per-step records), and — only once every seed has finished —
``metrics.jsonl``, ``summary.json``, ``report.md`` and ``plots/``. A directory without
``summary.json`` is an unfinished run: ``--resume`` continues it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fleetmerge.fleet.after_merge import run_after_merge
from fleetmerge.fleet.benchmark import Benchmark
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.phases import (
    Fleet,
    UpdateHook,
    build_fleet,
    local_result,
    run_finetune,
    run_iterative,
    run_joint,
    run_local,
    run_oneshot,
)
from fleetmerge.fleet.rounds import round_metrics
from fleetmerge.fleet.seed import STARTED, Phases, run_methods, score_line
from fleetmerge.fleet.store import RunStore
from fleetmerge.policies import save_policy, write_json_atomic, write_text_atomic
from fleetmerge.runs.extend import earlier_wall_s, prepare_extension
from fleetmerge.runs.processes import bound_cpu_heap, run_seeds_in_processes, seed_progress
from fleetmerge.runs.rundir import (
    RunDirError,
    config_differences,
    earlier_processes_s,
    prepare_run_dir,
    read_run_config,
    record_process,
    resolve_device,
    run_dir_lock,
    run_finished,
    versions,
)
from fleetmerge.symmetry.spec import Params
from fleetmerge.threads import with_cpu_threads

__all__ = [  # the run-directory helpers live in fleet.rundir; importing them from here still works
    "RunDirError",
    "config_differences",
    "prepare_run_dir",
    "read_run_config",
    "resolve_device",
    "run_fleet",
    "run_seed",
    "summarise",
    "versions",
    "what_was_run",
    "write_outputs",
]


def run_seed(fleet: Fleet) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Any]]:
    """Every method of one seed: results, per-round metrics, barriers."""
    from fleetmerge.eval.barriers import fleet_barriers

    metrics: list[dict[str, Any]] = []

    def after_iterative(method: str, params: Params, record: dict[str, Any]) -> list[dict[str, Any]]:
        metrics.extend(round_metrics(fleet, method))
        if method == "fleet_merge" and fleet.config.finetune_steps > 0:
            return [run_finetune(fleet, method, params, record["comm_bytes"])]
        return []

    phases = Phases(
        local=lambda: run_local(fleet),
        local_result=lambda locals_: local_result(fleet, locals_),
        oneshot=lambda method, locals_: run_oneshot(fleet, method, locals_),
        after_oneshot=lambda method, record: (
            [run_after_merge(fleet, method, record)] if fleet.config.rounds_after_merge else []
        ),
        iterative=lambda method: run_iterative(fleet, method),
        joint=lambda: run_joint(fleet),
        after_iterative=after_iterative,
        finished=lambda record: fleet.progress(score_line(fleet.seed, record)),
    )
    fleet.progress(STARTED)
    done = run_methods(fleet.config.methods, phases)
    results, locals_, merged = done.results, done.locals_, done.merged
    save_final_policies(fleet, results, locals_, merged)
    barriers: dict[str, Any] = {}
    if len(locals_) >= 2 and fleet.config.barrier_points:
        barriers = fleet.store.computed(
            fleet.key("barriers", "result"), lambda: fleet_barriers(fleet, locals_, merged)
        )
    return results, metrics, barriers


def final_params(fleet: Fleet, method: str, merged: dict[str, Params]) -> Params | None:
    """The weights a method of this seed ended with: its last round, its one-shot merge, or joint
    training's model (``None`` for a method that leaves one copy per robot)."""
    if method in merged:
        return merged[method]
    store = fleet.store
    for name in (
        fleet.key(method, "result"),
        fleet.key(method, f"round_{fleet.config.rounds_after_merge - 1:04d}"),
    ):
        if (store.root / f"{name}.safetensors").exists():
            return store.params(name, fleet.device)
    return None


def save_final_policies(
    fleet: Fleet, results: list[dict[str, Any]], locals_: list[Params], merged: dict[str, Params]
) -> None:
    """Every method's final policy as a loadable policy directory (``fleetmerge.policies.load_policy``):
    ``policies/seed_<s>/<method>/`` and each robot's own ``policies/seed_<s>/local/robot_<i>/`` (with
    its sample count, which ``fleetmerge merge`` weighs it by), with the fleet's normalisers."""
    root = fleet.store.root.parent / "policies" / f"seed_{fleet.seed}"
    about = {"benchmark": fleet.config.benchmark, "seed": fleet.seed}
    for robot, own in zip(fleet.robots, locals_, strict=False):
        where = root / "local" / f"robot_{robot.robot}"
        meta = {**about, "method": "local", "robot": robot.robot, "num_samples": robot.num_samples}
        save_policy(fleet.policy(own), where, meta)
    for record in results:
        method = record["method"]
        params = None if method == "local" else final_params(fleet, method, merged)
        if params is not None:
            save_policy(fleet.policy(params), root / method, {**about, "method": method})


def summarise(
    config: FleetConfig, per_seed: dict[int, list[dict[str, Any]]], extra: dict[str, Any]
) -> dict[str, Any]:
    """Mean and std over seeds of every method's score, per task, bytes and seconds (a method finished
    on only some seeds, in a partial run, over those: its ``seeds`` name them)."""
    methods: dict[str, Any] = {}
    names = list(dict.fromkeys(r["method"] for results in per_seed.values() for r in results))
    for name in names:
        seeds = [seed for seed, results in per_seed.items() if any(r["method"] == name for r in results)]
        rows = [next(r for r in per_seed[seed] if r["method"] == name) for seed in seeds]
        tasks = sorted(rows[0]["per_task"])
        methods[name] = {
            "score_mean": float(np.mean([r["score_mean"] for r in rows])),
            "score_std": float(np.std([r["score_mean"] for r in rows])),
            "per_task": {t: float(np.mean([r["per_task"][t] for r in rows])) for t in tasks},
            "per_task_std": {t: float(np.std([r["per_task"][t] for r in rows])) for t in tasks},
            "comm_bytes": float(np.mean([r["comm_bytes"] for r in rows])),
            "wall_s": float(np.mean([r["wall_s"] for r in rows])),
            "per_seed": [r["score_mean"] for r in rows],
        }
        if len(seeds) < len(per_seed):  # a partial run's method, finished on some seeds only
            methods[name]["seeds"] = seeds
    return {
        "benchmark": config.benchmark,
        "preset": config.preset,
        "seeds": list(config.seeds),
        "methods": methods,
        **extra,
    }


@with_cpu_threads
def what_was_run(config: FleetConfig, benchmark: Benchmark) -> dict[str, Any]:
    """The summary's words on what a run compared (its start, and what its score is), shared by every
    way of running a fleet (in process, on Flower), which ``fleetmerge.eval.reading`` explains."""
    return {"start": config.start, "score": getattr(benchmark, "score_name", None)}


def run_fleet(
    config: FleetConfig,
    benchmark: Benchmark,
    out: Path,
    *,
    cache_dir: Path,
    resume: bool = False,
    progress: Callable[[str], None] | None = None,
    update_hook: UpdateHook | None = None,
    jobs: int = 1,
    extend: bool = False,
) -> dict[str, Any]:
    """Run every seed and method of ``config``; write the run directory; return the summary.

    ``jobs > 1`` runs that many seeds at once, each in its own spawned process writing its own
    ``state/seed_<s>`` (docs/fleet.md, "Seeds in parallel"); the data of every seed is prepared
    first, one seed after another, in this process, so no two processes fill the cache at once.
    ``update_hook`` needs ``jobs == 1`` (it is a callable of this process). ``extend`` continues the
    run in ``out`` for ``config.rounds`` rounds, more than it ran (:mod:`fleetmerge.runs.extend`).
    """
    out = Path(out)
    bound_cpu_heap()
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    if jobs > 1 and update_hook is not None:
        raise ValueError("an update_hook runs in this process only: use jobs=1 with it")
    if extend:  # a run in out, given more rounds
        prepare_extension(out, config)
    with run_dir_lock(out, create=not (resume or extend)):  # one process per run directory
        prepare_run_dir(out, config, resume or extend)
        if resume and not extend and run_finished(out):  # nothing to resume: the run is left as it is
            return dict(json.loads((out / "summary.json").read_text()))
        return _run_prepared(config, benchmark, out, cache_dir, progress, update_hook, jobs)


def _run_prepared(
    config: FleetConfig,
    benchmark: Benchmark,
    out: Path,
    cache_dir: Path,
    progress: Callable[[str], None] | None,
    update_hook: UpdateHook | None,
    jobs: int,
) -> dict[str, Any]:
    """:func:`run_fleet` in its prepared (and locked) run directory."""
    before = earlier_processes_s(out)  # every earlier process on this run (None: not recorded)
    spent = earlier_wall_s(out) if before is None else before
    device = resolve_device(config.device)
    start = time.perf_counter()
    parallel = jobs > 1 and len(config.seeds) > 1
    finished = False
    try:
        outcomes = _run_seeds(config, benchmark, out, cache_dir, device, progress, update_hook, jobs)
        finished = True
    finally:
        elapsed = time.perf_counter() - start
        record_process(out, elapsed, finished)
    per_seed, metrics, barriers, notes = {}, [], {}, {}
    for seed in config.seeds:  # in the configuration's order, however the seeds were run
        results, rows, barriers[str(seed)], data_bytes, param_bytes, seed_notes = outcomes[seed]
        per_seed[seed] = results
        metrics += rows
        if seed_notes:
            notes[str(seed)] = seed_notes
    extra = {
        "device": str(device),
        "pooling_bytes": data_bytes,
        "param_bytes": param_bytes,
        "barriers": barriers,
        "wall_s_total": spent + elapsed,
        **what_was_run(config, benchmark),
    }
    if parallel:  # recorded only when seeds shared the machine
        extra["jobs"] = min(jobs, len(config.seeds))
    if notes:  # what the data checks changed (a robot left out of the pooled moments), by seed
        extra["data_notes"] = notes
    summary = summarise(config, per_seed, extra)
    write_outputs(out, summary, metrics)
    return summary


def _run_seeds(
    config: FleetConfig,
    benchmark: Benchmark,
    out: Path,
    cache_dir: Path,
    device: torch.device,
    progress: Callable[[str], None] | None,
    update_hook: UpdateHook | None,
    jobs: int,
) -> dict[int, SeedOutcome]:
    """Every seed of ``config``: in this process, or ``jobs`` at once in their own processes."""
    emit = progress or (lambda _: None)
    if jobs > 1 and len(config.seeds) > 1:
        return run_seeds_in_processes(config, benchmark, out, cache_dir, device, jobs, emit, _seed_in_process)
    outcomes = {}
    store = RunStore(out)
    for seed in config.seeds:
        fleet = build_fleet(config, benchmark, seed, cache_dir=cache_dir, store=store, device=device)
        fleet.progress = emit
        fleet.update_hook = update_hook
        outcomes[seed] = (*run_seed(fleet), fleet.pooling_bytes, fleet.param_bytes, fleet.notes)
    return outcomes


SeedOutcome = tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Any], int, int, list[str]]
"""One seed's results, metric rows, barriers, pooled-data bytes, parameter bytes and data notes."""


def _seed_in_process(
    config: FleetConfig, benchmark: Benchmark, seed: int, out: Path, cache_dir: Path, device: str
) -> SeedOutcome:
    """One seed of a run, in a worker process (its own ``state/seed_<s>``; nothing else is shared)."""
    fleet = build_fleet(
        config, benchmark, seed, cache_dir=cache_dir, store=RunStore(out), device=torch.device(device)
    )
    fleet.progress = seed_progress(seed)
    results, rows, barriers = run_seed(fleet)
    return results, rows, barriers, fleet.pooling_bytes, fleet.param_bytes, fleet.notes


def write_outputs(out: Path, summary: dict[str, Any], metrics: list[dict[str, Any]]) -> None:
    """A finished run's files: ``summary.json``, ``metrics.jsonl``, ``report.md`` and ``plots/``."""
    from fleetmerge.eval.report import write_report

    rows = "".join(json.dumps(row, sort_keys=True) + "\n" for row in metrics)
    write_text_atomic(rows, out / "metrics.jsonl")
    write_report(out, summary, metrics)
    write_json_atomic(summary, out / "summary.json")  # last: its presence marks a finished run
