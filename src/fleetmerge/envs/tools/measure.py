"""Measure the expert's success rate per task (and why failures happened).

    python -m fleetmerge.envs.tools.measure --episodes 60 --out runs/tools_expert.json

Episodes cycle over the tool instances (episode ``i`` uses instance ``i % NUM_INSTANCES`` and
seed ``seed0 + i``), so every tool is covered. The result is written as JSON.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Literal

from .collect import collect_episode
from .env import CONTROL_DT, ToolsEnv
from .tasks import TASKS
from .toolgen import NUM_INSTANCES

log = logging.getLogger(__name__)


@dataclass
class ExpertReport:
    """Success of the expert on one task."""

    task: str
    episodes: int
    successes: int
    success_rate: float
    failures: dict[str, int] = field(default_factory=dict)
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0
    real_time_factor: float = 0.0
    per_instance: dict[int, list[int]] = field(default_factory=dict)


def expert_success(
    task: str, episodes: int, seed0: int = 0, point_cloud: Literal["sampled", "rendered"] = "sampled"
) -> ExpertReport:
    """Run ``episodes`` expert episodes of ``task`` and count successes."""
    successes, sim = 0, 0.0
    failures: Counter[str] = Counter()
    per_instance: dict[int, list[int]] = {}
    envs = {k: ToolsEnv(task, k, point_cloud=point_cloud) for k in range(NUM_INSTANCES)}
    start = time.perf_counter()
    for i in range(episodes):
        instance = i % NUM_INSTANCES
        arrays, ok, reason = collect_episode(task, instance, seed0 + i, env=envs[instance])
        successes += ok
        sim += len(arrays["action"]) * CONTROL_DT
        tally = per_instance.setdefault(instance, [0, 0])
        tally[0], tally[1] = tally[0] + ok, tally[1] + 1
        if not ok:
            failures[reason.split(":")[0].split(" (")[0]] += 1
            log.info("%s episode %d (tool %d) discarded: %s", task, i, instance, reason)
    wall = time.perf_counter() - start
    return ExpertReport(
        task,
        episodes,
        successes,
        successes / max(episodes, 1),
        dict(failures),
        sim,
        wall,
        sim / max(wall, 1e-9),
        per_instance,
    )


def main(argv: list[str] | None = None) -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--seed0", type=int, default=0)
    parser.add_argument("--out", default="runs/tools_expert.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    reports = []
    for task in args.tasks:
        report = expert_success(task, args.episodes, args.seed0)
        log.info(
            "%s: %d/%d = %.3f  RTF %.2f  failures %s",
            task,
            report.successes,
            report.episodes,
            report.success_rate,
            report.real_time_factor,
            report.failures,
        )
        reports.append(asdict(report))
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"episodes_per_task": args.episodes, "seed0": args.seed0, "reports": reports}, f, indent=2)


if __name__ == "__main__":
    main()
