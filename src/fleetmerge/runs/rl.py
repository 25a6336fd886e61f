"""An online-RL run directory: every seed of an RL configuration through the RL fleet
(:mod:`fleetmerge.fleet.rl.loop`), in the run-directory format of :func:`fleetmerge.runs.run.run_fleet`."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.rl.agent import RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.family import EnvFamily
from fleetmerge.fleet.rl.loop import RLFleet, UpdateHook, check_config, pooling_bytes, run_rl_seed
from fleetmerge.fleet.store import RunStore
from fleetmerge.runs.rl_report import write_rl_report
from fleetmerge.runs.run import prepare_run_dir, summarise, write_outputs
from fleetmerge.runs.rundir import run_dir_lock, run_finished


def add_returns(summary: dict[str, Any], per_seed: dict[int, list[dict[str, Any]]]) -> None:
    """Beside each method's score: ``return_mean``/``return_std`` over seeds and ``per_task_return``."""
    for name, method in summary["methods"].items():
        rows = [next(r for r in results if r["method"] == name) for results in per_seed.values()]
        method["return_mean"] = float(np.mean([r["return_mean"] for r in rows]))
        method["return_std"] = float(np.std([r["return_mean"] for r in rows]))
        tasks = sorted(rows[0]["per_task_return"])
        method["per_task_return"] = {
            t: float(np.mean([r["per_task_return"][t] for r in rows])) for t in tasks
        }
        method["per_task_return_std"] = {
            t: float(np.std([r["per_task_return"][t] for r in rows])) for t in tasks
        }


def run_rl_fleet(
    config: FleetConfig,
    out: Path,
    *,
    resume: bool = False,
    progress: Callable[[str], None] | None = None,
    update_hook: UpdateHook | None = None,
) -> dict[str, Any]:
    """Run every seed and method of an RL ``config``; write the run directory; return the summary."""
    family, rl = check_config(config)
    out = Path(out)
    with run_dir_lock(out, create=not resume):  # one process per run directory
        return _run_locked(config, family, rl, out, resume, progress, update_hook)


def _run_locked(
    config: FleetConfig,
    family: EnvFamily,
    rl: RLConfig,
    out: Path,
    resume: bool,
    progress: Callable[[str], None] | None,
    update_hook: UpdateHook | None,
) -> dict[str, Any]:
    """:func:`run_rl_fleet` in its locked run directory."""
    prepare_run_dir(out, config, resume)
    if resume and run_finished(out):  # nothing to resume: the run is left as it is
        return dict(json.loads((Path(out) / "summary.json").read_text()))
    store = RunStore(out)
    start = time.perf_counter()
    spec = RecurrentActorCritic(family.agent_config(rl)).permutation_spec()
    per_seed, metrics, variants = {}, [], {}
    try:
        for seed in config.seeds:
            drawn = family.variants(config.robots, seed)
            fleet = RLFleet(
                config, rl, family, drawn, spec, seed, store, progress or (lambda _: None), update_hook
            )
            per_seed[seed], rows = run_rl_seed(fleet)
            metrics += rows
            variants[str(seed)] = [v.to_json() for v in drawn]
    finally:
        family.close()
    extra = {
        "device": "cpu",
        "score": family.score_name,
        "rl": rl.to_json(),
        "env": family.to_json(),
        "variants": variants,
        "param_bytes": fleet.param_bytes,
        "pooling_bytes": pooling_bytes(config, rl, family),
        "wall_s_total": time.perf_counter() - start,
    }
    summary = summarise(config, per_seed, extra)
    add_returns(summary, per_seed)
    write_rl_report(out, summary, metrics)
    write_outputs(out, summary, metrics)
    return summary
