"""Rounds of FedAvg after a one-shot merge (``--rounds-after-merge R``): the method
``oneshot_<merger>+fedavg<R>``, whose record counts the merge's bytes and seconds too."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from fleetmerge.fleet.phases import BCRounds, Fleet, method_record
from fleetmerge.fleet.rounds import run_rounds
from fleetmerge.symmetry.spec import Params

__all__ = ["AfterMerge", "run_after_merge"]


@dataclass
class AfterMerge(BCRounds):
    """Rounds of FedAvg that start from a one-shot merge instead of a fresh initialisation; their
    record counts the merge's bytes and seconds too."""

    start: Params = field(default_factory=dict)
    merge_record: dict[str, Any] = field(default_factory=dict)

    def initial_params(self) -> Params:
        super().initial_params()
        return {k: v.detach().clone() for k, v in self.start.items()}

    def result(self, params: Params, comm: int, wall: float, rounds: int) -> dict[str, Any]:
        before = self.merge_record
        return method_record(
            self.label, self.fleet.evaluate(params), comm + int(before["comm_bytes"]),
            wall + float(before["wall_s"]), rounds=rounds, merged_by=before["method"],
        )  # fmt: skip


def run_after_merge(fleet: Fleet, method: str, merge_record: dict[str, Any]) -> dict[str, Any]:
    """``rounds_after_merge`` rounds of FedAvg from the one-shot merge of ``method`` (its stored
    weights), ``local_steps`` each: ``oneshot_<method>+fedavg<R>``."""
    cfg = fleet.config
    rounds = cfg.rounds_after_merge
    after = replace(fleet, config=replace(cfg, rounds=rounds, start="shared"))
    merged = fleet.store.params(fleet.key(f"oneshot_{method}", "result"), fleet.device)
    name = f"oneshot_{method}+fedavg{rounds}"
    loop = AfterMerge(
        after, "fedavg", len(fleet.robots), fleet.device, name, start=merged, merge_record=merge_record
    )
    return run_rounds(loop)[1]
