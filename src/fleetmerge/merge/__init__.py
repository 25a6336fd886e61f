"""How models are aligned and combined: plain functions over state dicts.

Every merger has the signature ``merger(spec, models, weights=None, **options) -> MergeResult``.
"""

from collections.abc import Callable, Mapping

from fleetmerge.merge.alignment import AlignConfig, Alignment, LossFn, aligned_model, soft_align, start_perms
from fleetmerge.merge.average import fedavg, interpolate, weighted_average
from fleetmerge.merge.barrier import BarrierCurve, barrier
from fleetmerge.merge.fleet_merge import fleet_merge
from fleetmerge.merge.matching import matching_objective, weight_matching
from fleetmerge.merge.rebasin import git_rebasin
from fleetmerge.merge.result import MergeInputError, MergeResult, check_models
from fleetmerge.merge.sinkhorn import SinkhornWarmStart, sinkhorn, sinkhorn_unrolled

Merger = Callable[..., MergeResult]

MERGERS: Mapping[str, Merger] = {
    "fedavg": fedavg,
    "git_rebasin": git_rebasin,
    "fleet_merge": fleet_merge,
}
"""The one registry: merger name -> function, used at the configuration boundary."""


def get_merger(name: str) -> Merger:
    """The merger called ``name``; an unknown name lists the valid ones."""
    try:
        return MERGERS[name]
    except KeyError:
        raise ValueError(f"unknown merger {name!r}; choose one of {sorted(MERGERS)}") from None


__all__ = [
    "MERGERS",
    "AlignConfig",
    "Alignment",
    "BarrierCurve",
    "LossFn",
    "MergeInputError",
    "MergeResult",
    "Merger",
    "SinkhornWarmStart",
    "aligned_model",
    "barrier",
    "check_models",
    "fedavg",
    "fleet_merge",
    "get_merger",
    "git_rebasin",
    "interpolate",
    "matching_objective",
    "sinkhorn",
    "sinkhorn_unrolled",
    "soft_align",
    "start_perms",
    "weight_matching",
    "weighted_average",
]
