"""The server step: validate robots' updates, merge the accepted ones into the next anchor.

A pure function of serialisable inputs (the anchor, the updates, the method) used by the
in-process fleet and by the Flower strategy alike.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from fleetmerge.fleet.robot import Update
from fleetmerge.merge import AlignConfig, MergeInputError, check_models, fedavg, fleet_merge, git_rebasin
from fleetmerge.symmetry import PermutationSpec
from fleetmerge.symmetry.spec import Params

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Rejection:
    """An update the server refused, and why."""

    robot: int
    reason: str


@dataclass
class ServerResult:
    params: Params
    accepted: list[int]
    rejected: list[Rejection]
    info: dict[str, Any] = field(default_factory=dict)


def round_record(
    r: int, chosen: Sequence[int], updates: Sequence[Update], result: ServerResult, size: int
) -> dict[str, Any]:
    """The per-round metrics every fleet loop records: who took part, rejections, bytes, losses."""
    record: dict[str, Any] = {
        "round": r,
        "robots": list(chosen),
        "accepted": result.accepted,
        "rejected": [{"robot": x.robot, "reason": x.reason} for x in result.rejected],
        "comm/bytes_down": len(chosen) * size,
        "comm/bytes_up": len(updates) * size,
    }
    for key in ("align/moved_fraction", "align/guard_rejected"):
        values = [u.metrics[key] for u in updates if key in u.metrics]
        if values:
            record[key] = sum(values) / len(values)
    return record


def validate_update(spec: PermutationSpec, anchor: Mapping[str, torch.Tensor], update: Update) -> str | None:
    """``None`` if ``update`` can be merged with ``anchor``, else the reason (keys, shapes, dtypes, NaN)."""
    if not isinstance(update.num_samples, int) or update.num_samples <= 0:
        return f"robot {update.robot}: num_samples must be a positive integer, got {update.num_samples!r}"
    try:
        check_models(spec, [anchor, update.params])
    except MergeInputError as err:
        return f"robot {update.robot}: {str(err).removeprefix('model 1: ')}"
    return None


def merge_updates(
    method: str,
    spec: PermutationSpec,
    anchor: Mapping[str, torch.Tensor],
    updates: Sequence[Update],
    *,
    align: AlignConfig = AlignConfig(),
    align_on_robot: bool = True,
    seed: int = 0,
) -> ServerResult:
    """Merge the valid updates; an invalid one is rejected with a logged reason, the rest go on.

    ``fleet_merge`` with ``align_on_robot``: the robots already aligned their weights to the
    anchor on their own data, so the server takes the sample-weighted average. Without it, the
    server runs data-free FLEET-MERGE around the anchor. ``git_rebasin`` merges the updates by
    MergeMany weight matching; ``fedavg`` averages.
    """
    good, rejected = [], []
    for update in updates:
        reason = validate_update(spec, anchor, update)
        if reason is None:
            good.append(update)
        else:
            log.warning("rejected update: %s", reason)
            rejected.append(Rejection(update.robot, reason))
    if not good:
        return ServerResult({k: v.clone() for k, v in anchor.items()}, [], rejected, {"skipped": True})
    models = [u.params for u in good]
    weights = [float(u.num_samples) for u in good]
    if method in ("fedavg", "fleet_merge") and (method == "fedavg" or align_on_robot):
        result = fedavg(spec, models, weights)
    elif method == "fleet_merge":
        result = fleet_merge(spec, models, weights, anchor=anchor, config=align, seed=seed)
    elif method == "git_rebasin":
        result = git_rebasin(spec, models, weights, seed=seed)
    else:
        raise ValueError(f"unknown merge method {method!r}; choose fedavg, git_rebasin or fleet_merge")
    return ServerResult(result.params, [u.robot for u in good], rejected, {"merge": result.info})
