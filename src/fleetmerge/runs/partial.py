"""What an unfinished run has finished: a summary of its finished seeds and methods, marked partial.

A run writes ``summary.json`` only when every seed has finished, but each method of each seed stores
its record (``state/seed_<s>/<method>/result.json``) the moment it is done. ``fleetmerge report``
and ``fleetmerge results`` read those records from a run that was interrupted or is still running,
so a seed that finished is seen without waiting for the others. Nothing of the run is changed but
its ``report.md`` and ``plots/``, which the finished run writes again.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fleetmerge.eval.order import ordered
from fleetmerge.eval.report import finished_summary, resume_hint
from fleetmerge.fleet.store import RunStore
from fleetmerge.runs.run import summarise
from fleetmerge.runs.rundir import earlier_processes_s, read_run_config

__all__ = ["load_run", "partial_summary"]

NOT_METHODS = ("barriers", "evaluations")
"""Folders of a seed's state that hold no method's record."""


def partial_summary(run_dir: Path) -> dict[str, Any]:
    """The summary of what ``run_dir`` has finished, with ``partial`` saying what is missing.

    ``FileNotFoundError`` for a directory that is missing, not a run, or has finished no method yet.
    """
    run_dir = Path(run_dir)
    if (run_dir / "summary.json").exists() or not (run_dir / "config.json").exists():
        finished_summary(run_dir)  # says what the directory is: missing, not a run
    store = RunStore(run_dir)
    found: dict[int, list[dict[str, Any]]] = {}
    for folder in sorted((run_dir / "state").glob("seed_*")):
        names = [p.name for p in folder.iterdir() if p.is_dir() and p.name not in NOT_METHODS]
        records = (  # a Flower run's methods store theirs as flower_result
            store.record(f"{folder.name}/{name}/result")
            or store.record(f"{folder.name}/{name}/flower_result")
            for name in names
        )
        found[int(folder.name.removeprefix("seed_"))] = [r for r in records if r and "score_mean" in r]
    if not any(found.values()):
        raise FileNotFoundError(
            f"{run_dir} has not finished (no summary.json yet), nor any method of any seed: "
            f"{resume_hint(run_dir)}"
        )
    config = read_run_config(run_dir)
    done = {seed: found[seed] for seed in config.seeds if found.get(seed)}
    for seed, rows in done.items():
        order = ordered(dict.fromkeys(r["method"] for r in rows))
        done[seed] = sorted(rows, key=lambda r: order.index(r["method"]))
    missing = []
    for seed in config.seeds:
        have = {r["method"] for r in found.get(seed, [])}
        if left := [m for m in config.methods if m not in have]:
            missing.append(f"seed {seed}: {', '.join(left)}")
    wall = earlier_processes_s(run_dir)
    extra = {
        "device": config.device,
        "barriers": {},
        "wall_s_total": wall or 0.0,
        "start": config.start,
        "partial": {"seeds": sorted(done), "missing": missing, "resume": resume_hint(run_dir)},
    }
    summary = summarise(config, done, extra)
    summary["seeds"] = list(config.seeds)
    return summary


def load_run(run_dir: Path) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """``(name, summary, config.json)`` of a run: its ``summary.json`` when finished, else the
    :func:`partial_summary` of what it has finished."""
    run_dir = Path(run_dir)
    path = run_dir / "summary.json"
    summary = json.loads(path.read_text()) if path.exists() else partial_summary(run_dir)
    return run_dir.name, summary, json.loads((run_dir / "config.json").read_text())
