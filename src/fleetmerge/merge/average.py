"""Weighted averages and linear paths between models; FedAvg."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from fleetmerge.merge.result import MergeResult, check_models, normalise_weights
from fleetmerge.symmetry.spec import Params, PermutationSpec, identity_perms
from fleetmerge.threads import with_cpu_threads


def weighted_average(models: Sequence[Mapping[str, torch.Tensor]], weights: Sequence[float]) -> Params:
    """``sum_i weights[i] * models[i]`` key by key; non-float tensors are taken from the first model.

    ``weights`` must already sum to one.
    """
    out: Params = {}
    for key, first in models[0].items():
        if not first.is_floating_point():
            out[key] = first.clone()
            continue
        acc = torch.zeros_like(first)
        for weight, model in zip(weights, models, strict=True):
            acc.add_(model[key], alpha=weight)
        out[key] = acc
    return out


def distance(a: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor]) -> float:
    """The Euclidean distance from ``a`` to ``b`` over ``a``'s float tensors (summed in double)."""
    return math.sqrt(
        sum(float(((b[k] - v).double() ** 2).sum()) for k, v in a.items() if v.is_floating_point())
    )


def interpolate(a: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor], lam: float) -> Params:
    """The point ``(1 - lam) * a + lam * b`` on the linear path (non-float tensors from ``a``)."""
    return {
        key: torch.lerp(value, b[key], lam) if value.is_floating_point() else value.clone()
        for key, value in a.items()
    }


@with_cpu_threads
def fedavg(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None = None,
    **options: Any,
) -> MergeResult:
    """FedAvg (McMahan et al. 2017): the weighted average of the weights, with no alignment."""
    if options:
        raise TypeError(f"fedavg takes no options, got {sorted(options)}")
    check_models(spec, models)
    w = normalise_weights(weights, len(models))
    perms = [identity_perms(spec) for _ in models]
    return MergeResult(weighted_average(models, w), perms, {"method": "fedavg"})
