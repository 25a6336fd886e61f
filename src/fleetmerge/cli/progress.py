"""The progress bar of a run: its steps weighed by the training they stand for, so the ETA holds.

A run's progress events differ in cost by orders of magnitude: a one-shot FedAvg is a mean of
weights, a robot's local training is thousands of steps. Counted one each, the bar's rate swung
with the mix of recent events (a newcomer's ETA went from 20 min to 1 h 28 min in one run). Each
event now advances the bar by the robot training steps it stands for (:func:`event_work`), and the
ETA is the mean rate since the start, not a recent average.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fleetmerge.fleet.config import ITERATIVE_METHODS, FleetConfig

__all__ = [
    "event_work",
    "expected_steps",
    "expected_work",
    "progress_bar",
    "rounds_done",
    "run_bar",
    "seed_events",
]

_SEED = re.compile(r"^seed \d+: ")


def seed_events(config: FleetConfig) -> list[str]:
    """The progress labels one seed of a run emits, in order (score lines and notes aside)."""
    methods = config.methods
    events = []
    if "local" in methods or any(m.startswith("oneshot_") for m in methods):
        events += [f"local robot {r}" for r in range(config.robots)]
    after = config.rounds_after_merge
    for m in (m for m in methods if m.startswith("oneshot_")):
        events += [f"one-shot {m.removeprefix('oneshot_')}"]
        events += [f"{m}+fedavg{after} round {r + 1}/{after}" for r in range(after)]
    for method in (m for m in methods if m in ITERATIVE_METHODS):
        events += [f"{method} round {r + 1}/{config.rounds}" for r in range(config.rounds)]
    return events + ["joint"] * ("joint" in methods)


def expected_steps(config: FleetConfig) -> int:
    """Progress events one run emits (score lines and notes aside)."""
    return len(seed_events(config)) * len(config.seeds)


def round_work(config: FleetConfig) -> int:
    """Robot training steps of one round of iterative merging (the robots that take part)."""
    return max(1, round(config.robots * config.fraction) * config.local_steps)


def event_work(config: FleetConfig, label: str) -> int:
    """The robot training steps the progress event ``label`` stands for (at least 1).

    A one-shot merge trains nothing; it counts as one round, about what scoring the merged policy
    costs, and FLEET-MERGE's adds its alignment steps on every robot.
    """
    label = _SEED.sub("", label)
    if label.startswith("local robot"):
        return max(1, config.resolved_oneshot_steps)
    if label == "joint":
        return max(1, config.resolved_joint_steps)
    if label.startswith("one-shot "):
        aligning = label.endswith("fleet_merge")
        return round_work(config) + (config.robots * config.align.steps if aligning else 0)
    return round_work(config)  # "<method> round r/R"


def expected_work(config: FleetConfig) -> int:
    """The bar's total: every event of the run weighed by :func:`event_work`."""
    return sum(event_work(config, label) for label in seed_events(config)) * len(config.seeds)


def rounds_done(out: Path, config: FleetConfig) -> int:
    """The rounds of ``config``'s iterative merges already finished in ``out``: a resumed or extended
    run does not report them again, so its bar starts there (the other steps report when reused)."""
    done = 0
    for seed in config.seeds:
        for method in (m for m in config.methods if m in ITERATIVE_METHODS):
            rounds = out / "state" / f"seed_{seed}" / method
            done += sum((rounds / f"round_{r:04d}.json").exists() for r in range(config.rounds))
    return done


def progress_bar(
    desc: str,
    total: int | None = None,
    unit: str = "step",
    initial: int = 0,
    work: Callable[[str], int] = lambda label: 1,
) -> tuple[Any, Callable[[str], None]]:
    """A tqdm bar over progress events, and the callback that advances it by ``work(label)``,
    labelled by the event; a score line (:class:`fleetmerge.fleet.seed.ScoreLine`) is printed above it.
    The rate, and so the ETA, is measured from the first :class:`~fleetmerge.fleet.seed.Started`
    event on, so that preparing the data (before any training) does not stretch the estimate."""
    from tqdm import tqdm

    from fleetmerge.fleet.seed import Note, ScoreLine, Started

    bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, initial=initial, smoothing=0)
    started = False

    def progress(label: str) -> None:
        nonlocal started
        if isinstance(label, Started):  # the first seed's data is ready: the rate counts from here
            if not started:
                started = True
                bar.unpause()  # the clock skips the preparation; the steps already done stay done
            return
        if isinstance(label, ScoreLine):  # a method of a seed finished: its score above the bar
            bar.write(str(label), file=sys.stderr)
            return
        if isinstance(label, Note):
            return
        bar.set_postfix_str(label, refresh=False)
        bar.update(work(label))

    return bar, progress


def run_bar(config: FleetConfig, out: Path, resumed: bool) -> tuple[Any, Callable[[str], None]]:
    """The bar of ``fleetmerge run``: robot training steps, from the rounds a resumed run kept."""
    done = rounds_done(out, config) * round_work(config) if resumed else 0
    return progress_bar(
        f"{config.benchmark}/{config.preset}",
        expected_work(config),
        unit="step",
        initial=done,
        work=lambda label: event_work(config, label),
    )
