"""The result every merger returns, and the checks every merger runs on its inputs."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from fleetmerge.symmetry.spec import Params, Perms, PermutationSpec


class MergeInputError(ValueError):
    """A model handed to a merger is malformed; ``index`` says which one (or ``None``)."""

    def __init__(self, message: str, index: int | None = None) -> None:
        super().__init__(message)
        self.index = index


@dataclass(frozen=True)
class MergeResult:
    """What a merger returns.

    Attributes:
        params: the merged state dict.
        perms: one permutation dict per input model; applying ``perms[i]`` to model ``i`` gives the
            aligned model that went into the average (identity for FedAvg).
        info: diagnostics (objective values, iterations, seconds), JSON-serialisable.
    """

    params: Params
    perms: list[Perms]
    info: dict[str, Any] = field(default_factory=dict)


def check_models(spec: PermutationSpec, models: Sequence[Mapping[str, torch.Tensor]]) -> None:
    """Raise :class:`MergeInputError` naming the model and key if the models cannot be merged.

    Checked: at least one model; every model has exactly the spec's keys; shapes and dtypes agree
    with the first model and the spec; floating-point values are finite.
    """
    if not models:
        raise MergeInputError("no models to merge")
    first = models[0]
    for index, model in enumerate(models):
        _check_keys(spec, model, index)
        for key, entries in spec.axes.items():
            _check_tensor(key, model[key], first[key], entries, spec, index)


def _check_keys(spec: PermutationSpec, model: Mapping[str, torch.Tensor], index: int) -> None:
    missing = sorted(set(spec.axes) - set(model))
    extra = sorted(set(model) - set(spec.axes))
    if missing or extra:
        raise MergeInputError(
            f"model {index}: missing keys {missing[:5]}, unexpected keys {extra[:5]} "
            "(all models must come from the same architecture as the spec)",
            index,
        )


def _check_tensor(
    key: str,
    tensor: torch.Tensor,
    reference: torch.Tensor,
    entries: tuple[Any, ...],
    spec: PermutationSpec,
    index: int,
) -> None:
    if not isinstance(tensor, torch.Tensor):
        raise MergeInputError(f"model {index}: {key!r} is a {type(tensor).__name__}, not a tensor", index)
    if tensor.shape != reference.shape or tensor.dim() != len(entries):
        raise MergeInputError(
            f"model {index}: {key!r} has shape {tuple(tensor.shape)}, expected {tuple(reference.shape)}",
            index,
        )
    if tensor.dtype != reference.dtype:
        raise MergeInputError(
            f"model {index}: {key!r} has dtype {tensor.dtype}, expected {reference.dtype}", index
        )
    if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
        bad = int((~torch.isfinite(tensor)).sum())
        raise MergeInputError(f"model {index}: {key!r} has {bad} non-finite values (NaN/inf)", index)


def normalise_weights(weights: Sequence[float] | None, count: int) -> list[float]:
    """Weights that sum to one; uniform when ``None``."""
    if weights is None:
        return [1.0 / count] * count
    if len(weights) != count:
        raise MergeInputError(f"{len(weights)} weights for {count} models")
    if any(not math.isfinite(w) or w < 0 for w in weights) or sum(weights) <= 0:
        raise MergeInputError(f"weights must be finite, non-negative and not all zero, got {list(weights)}")
    total = float(sum(weights))
    return [float(w) / total for w in weights]
