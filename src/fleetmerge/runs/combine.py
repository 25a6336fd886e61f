"""Combine finished runs of one configuration on different seeds into one run (``fleetmerge combine``).

Seeds are independent: a 3-seed study can run seed 0 on one machine and seeds 1 and 2 on another, or
add seeds to a finished run later. ``combine_runs`` checks that the runs were started with the same
configuration apart from their seeds, and that no seed is in two of them, then writes a run directory
on all their seeds: each seed's ``state/seed_<s>`` (hard links where the file system allows, copies
otherwise; every file in a run directory is written atomically, by replacing, so a linked file is
never changed in place), its metric rows and barriers, and ``summary.json``, ``report.md`` and
``plots/`` built from the seeds' own records by the same :func:`~fleetmerge.runs.run.summarise` and
report code a run uses. Nothing is trained or evaluated again, and no data is read, so a combined run
has exactly the scores its seeds had; ``fleetmerge results``, ``report`` and ``evaluate`` read it as
any other run. ``config.json`` names the runs it came from, with the versions each recorded.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from fleetmerge.eval.report import read_metrics, resume_hint
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.store import RunStore
from fleetmerge.policies import write_json_atomic
from fleetmerge.runs.run import (
    RunDirError,
    config_differences,
    read_run_config,
    summarise,
    versions,
    write_outputs,
)

SOURCE_KEYS = ("engine",)
"""Summary entries the runs must agree on to be combined (which engine ran them: in-process or Flower)."""


def _finished(run_dir: Path) -> tuple[FleetConfig, dict[str, Any], dict[str, Any]]:
    config = read_run_config(run_dir)  # says what is wrong with a directory that is not a run
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        raise RunDirError(
            f"{run_dir} has not finished (no summary.json yet): {resume_hint(run_dir)}, then combine"
        )
    raw = json.loads((run_dir / "config.json").read_text())
    return config, json.loads(summary_path.read_text()), raw


def _check_compatible(runs: Sequence[tuple[Path, FleetConfig, dict[str, Any], dict[str, Any]]]) -> None:
    first_dir, first, first_summary, _ = runs[0]
    seen: dict[int, Path] = {}
    for run_dir, config, summary, _ in runs:
        differ = config_differences(config, first, ignore=("seeds",))
        if differ:
            raise RunDirError(
                f"{run_dir} and {first_dir} were started with different configurations (differ in "
                f"{differ}): only runs that differ in their seeds alone can be combined"
            )
        for key in SOURCE_KEYS:
            if summary.get(key) != first_summary.get(key):
                raise RunDirError(
                    f"{run_dir} ran with {key} {summary.get(key)!r} and {first_dir} with "
                    f"{first_summary.get(key)!r}: combine runs of one {key}"
                )
        for seed in config.seeds:
            if seed in seen:
                raise RunDirError(
                    f"seed {seed} is in both {seen[seed]} and {run_dir}: each seed may come from one run "
                    "only (start the other with different --seeds)"
                )
            seen[seed] = run_dir


def _link_or_copy(source: str, target: str) -> None:
    try:
        os.link(source, target)
    except OSError:  # another file system, or one without hard links
        shutil.copy2(source, target)


def combine_runs(run_dirs: Sequence[Path], out: Path) -> dict[str, Any]:
    """Write run directory ``out`` on every seed of ``run_dirs`` (finished runs of one configuration,
    on disjoint seeds; the seeds in the order given) and return its summary."""
    if len(run_dirs) < 2:
        raise ValueError("combine needs at least two run directories")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise RunDirError(f"{out} exists and is not empty: choose another --out")
    runs = [(Path(d), *_finished(Path(d))) for d in run_dirs]
    _check_compatible(runs)
    seeds = [seed for _, config, _, _ in runs for seed in config.seeds]
    config = replace(runs[0][1], seeds=tuple(seeds))
    per_seed: dict[int, list[dict[str, Any]]] = {}
    metrics: list[dict[str, Any]] = []
    barriers: dict[str, Any] = {}
    for run_dir, run_config, summary, _ in runs:
        store = RunStore(run_dir)
        for seed in run_config.seeds:
            records = [store.record(f"seed_{seed}/{method}/result") for method in summary["methods"]]
            missing = [m for m, r in zip(summary["methods"], records, strict=True) if r is None]
            if missing:
                raise RunDirError(
                    f"{run_dir}/state/seed_{seed} lacks the results of {missing} although the run "
                    "finished: its state was changed or partly deleted; it cannot be combined"
                )
            per_seed[seed] = [r for r in records if r is not None]
            barriers[str(seed)] = summary.get("barriers", {}).get(str(seed), {})
        metrics += [row for row in read_metrics(run_dir) if row.get("seed") in run_config.seeds]
    out.mkdir(parents=True, exist_ok=True)
    for run_dir, run_config, _, _ in runs:
        for seed in run_config.seeds:
            source = run_dir / "state" / f"seed_{seed}"
            if source.exists():
                shutil.copytree(source, out / "state" / f"seed_{seed}", copy_function=_link_or_copy)
    sources = [
        {
            "run": str(run_dir.resolve()),
            "seeds": list(run_config.seeds),
            "wall_s_total": summary.get("wall_s_total"),
            "device": summary.get("device"),
            "versions": raw.get("versions", {}),
        }
        for run_dir, run_config, summary, raw in runs
    ]
    write_json_atomic(
        {"config": config.to_json(), "versions": versions(), "combined_from": sources}, out / "config.json"
    )
    first = runs[0][2]
    devices = sorted({str(s["device"]) for s in sources})
    extra: dict[str, Any] = {
        "device": devices[0] if len(devices) == 1 else ", ".join(devices),
        **{key: first[key] for key in SOURCE_KEYS if key in first},
        "pooling_bytes": first.get("pooling_bytes", 0),
        "param_bytes": first.get("param_bytes", 0),
        "barriers": barriers,
        "wall_s_total": sum(float(s["wall_s_total"] or 0.0) for s in sources),
        "combined_from": [{"run": s["run"], "seeds": s["seeds"]} for s in sources],
        **{key: first[key] for key in ("start", "score") if key in first},  # what_was_run's words
    }
    summary = summarise(config, per_seed, extra)
    write_outputs(out, summary, metrics)
    return summary
