"""Loss and score barriers of a fleet: between two local policies, and a local one and a merge."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

import numpy as np
import torch

from fleetmerge.fleet.phases import Fleet
from fleetmerge.fleet.robot import derive_seed
from fleetmerge.merge import barrier, weight_matching
from fleetmerge.symmetry import apply_permutation
from fleetmerge.symmetry.spec import Params


def _loss_evaluator(fleet: Fleet, robots: tuple[int, ...]) -> Any:
    """Mean BC loss on fixed batches of the given robots' data."""
    generator = torch.Generator().manual_seed(derive_seed(fleet.seed, "barrier"))
    batches = [(fleet.robots[r], fleet.robots[r].sample(256, generator)) for r in robots]
    core = fleet.new_core("barrier")

    def evaluate(params: Params) -> float:
        with torch.no_grad():
            return float(np.mean([float(robot.loss(core, params, batch)) for robot, batch in batches]))

    return evaluate


def _score_evaluator(fleet: Fleet, robots: tuple[int, ...]) -> Any:
    tasks = [t for t in fleet.tasks if fleet.data.task_owner[t] in robots]

    def evaluate(params: Params) -> float:
        return float(np.mean(list(fleet.evaluate(params, tasks).values())))

    return evaluate


def fleet_barriers(fleet: Fleet, locals_: list[Params], merged: Mapping[str, Params]) -> dict[str, Any]:
    """Barrier curves: local 0 ↔ local 1 (raw and weight-matched), local 0 ↔ each merged policy."""
    pair = (0, 1)
    loss = _loss_evaluator(fleet, pair)
    score = _score_evaluator(fleet, pair)
    points = fleet.config.barrier_points
    score_points = max(3, points // 2 + 1)
    perms = weight_matching(fleet.spec, locals_[0], locals_[1])
    aligned = apply_permutation(fleet.spec, perms, locals_[1])
    out: dict[str, Any] = {
        "loss/local0-local1/raw": asdict(barrier(loss, locals_[0], locals_[1], points=points)),
        "loss/local0-local1/aligned": asdict(barrier(loss, locals_[0], aligned, points=points)),
        "score/local0-local1/raw": asdict(
            barrier(score, locals_[0], locals_[1], points=score_points, kind="score")
        ),
        "score/local0-local1/aligned": asdict(
            barrier(score, locals_[0], aligned, points=score_points, kind="score")
        ),
    }
    for method, params in merged.items():
        out[f"loss/local0-{method}"] = asdict(barrier(loss, locals_[0], params, points=points))
    return out
