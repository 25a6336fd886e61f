"""Robust aggregation of (aligned) models: the step after alignment that one bad robot cannot steer.

A merger aligns the models and averages them; :func:`robust_average` replaces that average with a
rule that a minority of bad models cannot move far (issue 31):

- ``mean``: the sample-weighted mean (what every merger does; the default);
- ``median``: the coordinate-wise median (unweighted: a weight is what a bad robot would claim);
- ``trimmed``: the coordinate-wise mean after dropping the ``trim`` fraction of largest and of
  smallest values (at least one each side from three models on; unweighted, as the median);
- ``clip``: every model's difference from the anchor scaled down to at most the median norm of
  those differences (norm bounding relative to the fleet), then the sample-weighted mean.

Alignment comes first: ``aligned_models`` applies each model's permutations from a
:class:`~fleetmerge.merge.result.MergeResult`, so the rule compares unit with unit.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from fleetmerge.merge.average import distance, weighted_average
from fleetmerge.merge.result import MergeResult, normalise_weights
from fleetmerge.merge.settings import AGGREGATION_RULES
from fleetmerge.symmetry.spec import Params, PermutationSpec, apply_permutation


def aligned_models(
    spec: PermutationSpec, models: Sequence[Mapping[str, torch.Tensor]], result: MergeResult
) -> list[Params]:
    """Each model with its permutations from ``result`` applied: what went into the merge's average."""
    if len(result.perms) != len(models):
        raise ValueError(f"{len(result.perms)} permutation sets for {len(models)} models")
    return [apply_permutation(spec, perms, model) for perms, model in zip(result.perms, models, strict=True)]


def robust_average(
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None = None,
    *,
    rule: str = "mean",
    anchor: Mapping[str, torch.Tensor] | None = None,
    trim: float = 0.2,
) -> tuple[Params, dict[str, Any]]:
    """The models combined by ``rule`` (see the module), and what the rule did (``info``).

    ``clip`` needs ``anchor``; ``trimmed`` takes ``trim`` in ``[0, 0.5)``. Non-float tensors come
    from the first model.
    """
    if rule not in AGGREGATION_RULES:
        raise ValueError(f"unknown aggregation rule {rule!r}; choose one of {list(AGGREGATION_RULES)}")
    if not models:
        raise ValueError("no models to aggregate")
    w = normalise_weights(weights, len(models))
    if rule == "clip":
        if anchor is None:
            raise ValueError("the clip rule needs the anchor the models moved from")
        return _clipped_mean(models, w, anchor)
    if rule == "mean":
        return weighted_average(models, w), {"rule": "mean"}
    if rule == "trimmed" and not 0.0 <= trim < 0.5:
        raise ValueError(f"trim must lie in [0, 0.5), got {trim}")
    cut = 0 if rule != "trimmed" else max(1 if len(models) >= 3 else 0, math.floor(trim * len(models)))
    out: Params = {}
    for key, first in models[0].items():
        if not first.is_floating_point():
            out[key] = first.clone()
            continue
        stacked = torch.stack([m[key] for m in models])
        if rule == "median":
            out[key] = _median(stacked)
        else:
            ordered = stacked.sort(dim=0).values
            out[key] = ordered[cut : len(models) - cut].mean(0)
    return out, {"rule": rule, **({"trimmed_each_side": cut} if rule == "trimmed" else {})}


def _median(stacked: torch.Tensor) -> torch.Tensor:
    """The coordinate-wise median; for an even count, the mean of the two middle values."""
    ordered = stacked.sort(dim=0).values
    n = stacked.shape[0]
    return ordered[n // 2] if n % 2 else (ordered[n // 2 - 1] + ordered[n // 2]) / 2


def _clipped_mean(
    models: Sequence[Mapping[str, torch.Tensor]], weights: list[float], anchor: Mapping[str, torch.Tensor]
) -> tuple[Params, dict[str, Any]]:
    keys = [k for k, v in anchor.items() if v.is_floating_point()]
    deltas = [{k: m[k] - anchor[k] for k in keys} for m in models]
    norms = [distance(anchor, m) for m in models]
    bound = statistics.median(norms)
    scale = [1.0 if n <= bound or n == 0 else bound / n for n in norms]
    out: Params = {k: v.clone() for k, v in anchor.items()}
    for k in keys:
        out[k] = anchor[k] + sum(
            (wi * si * d[k] for wi, si, d in zip(weights, scale, deltas, strict=True)),
            torch.zeros_like(anchor[k]),
        )
    return out, {"rule": "clip", "bound": bound, "clipped": sum(s < 1.0 for s in scale)}
