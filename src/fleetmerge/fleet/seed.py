"""The methods of one seed, in one order for every fleet: local training (when a method needs it),
one-shot merges, iterative merging, joint training. Behaviour cloning (:func:`fleetmerge.runs.run`)
and online RL (:mod:`fleetmerge.fleet.rl.loop`) supply their phases; each phase is resumable on its
own (it stores what it finished), so the order is only what a run computes first."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from fleetmerge.fleet.config import ITERATIVE_METHODS, MERGE_METHODS, PROBE_MERGERS
from fleetmerge.symmetry.spec import Params

Record = dict[str, Any]


class Note(str):
    """A progress event that is not a step done: the bar does not count it."""


class ScoreLine(Note):
    """A line to print: a method of a seed finished, and its score."""


class Started(Note):
    """A seed's training starts (its data is ready): the bar's rate is measured from the first one."""


STARTED = Started("started")


def score_line(seed: int, record: Record) -> ScoreLine:
    """``seed 0  fedavg  0.575  (14 s)``: what a finished method of a seed scored."""
    return ScoreLine(
        f"seed {seed}  {record['method']:<20} {record['score_mean']:.3f}  ({record['wall_s']:.0f} s)"
    )


@dataclass(frozen=True)
class Phases:
    """A fleet's phases of one seed."""

    local: Callable[[], list[Params]]
    """Every robot trained alone: its local policy."""
    local_result: Callable[[list[Params]], Record]
    oneshot: Callable[[str, list[Params]], Record]
    """``(merger, local policies) -> record``: the local policies merged once."""
    iterative: Callable[[str], tuple[Params, Record]]
    """``merger -> (final global model, record)``: rounds of merging."""
    joint: Callable[[], tuple[Params | None, Record]]
    """One policy trained on what every robot has (the reference)."""
    after_oneshot: Callable[[str, Record], list[Record]] = lambda method, record: []
    """What the fleet adds after a one-shot merge (rounds of FedAvg from it)."""
    after_iterative: Callable[[str, Params, Record], list[Record]] = lambda method, params, record: []
    """What the fleet adds after an iterative method (its round metrics, a fine-tuning)."""
    finished: Callable[[Record], None] = lambda record: None
    """Told each method's record as it is done (the command line prints its score)."""


@dataclass
class SeedResults:
    results: list[Record]
    locals_: list[Params]
    merged: dict[str, Params]
    """The final model of each iterative method, and of joint training when it returns one."""


def run_methods(methods: Sequence[str], phases: Phases) -> SeedResults:
    """Run ``methods`` of one seed in the fleets' order; returns their records and models."""
    results: list[Record] = []
    merged: dict[str, Params] = {}

    def add(*records: Record) -> None:
        for record in records:
            results.append(record)
            phases.finished(record)

    needs_local = "local" in methods or any(m.startswith("oneshot_") for m in methods)
    locals_ = phases.local() if needs_local else []
    if "local" in methods:
        add(phases.local_result(locals_))
    for method in (*MERGE_METHODS, *PROBE_MERGERS):
        if f"oneshot_{method}" in methods:
            record = phases.oneshot(method, locals_)
            add(record, *phases.after_oneshot(method, record))
    for method in ITERATIVE_METHODS:
        if method in methods:
            params, record = phases.iterative(method)
            merged[method] = params
            add(record)
            add(*phases.after_iterative(method, params, record))
    if "joint" in methods:
        params_joint, record = phases.joint()
        if params_joint is not None:
            merged["joint"] = params_joint
        add(record)
    return SeedResults(results, locals_, merged)
