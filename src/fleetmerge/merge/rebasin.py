"""Git Re-Basin for N models (Ainsworth et al. 2023): weight matching, then averaging."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
import torch

from fleetmerge.merge.average import weighted_average
from fleetmerge.merge.matching import weight_matching
from fleetmerge.merge.result import MergeResult, check_models, normalise_weights
from fleetmerge.symmetry.spec import Params, Perms, PermutationSpec, apply_permutation, identity_perms
from fleetmerge.threads import with_cpu_threads


def leave_one_out_mean(total: Params, model: Mapping[str, torch.Tensor], weight: float) -> Params:
    """The weighted mean of all models but one, from the weighted sum ``total``."""
    rest = 1.0 - weight
    return {k: (v - weight * model[k]) / rest if v.is_floating_point() else v for k, v in total.items()}


@with_cpu_threads
def git_rebasin(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None = None,
    *,
    mode: Literal["merge_many", "reference"] = "merge_many",
    reference: int = 0,
    max_sweeps: int = 10,
    max_iter: int = 100,
    seed: int = 0,
    tol_changed: float = 0.01,
) -> MergeResult:
    """Align every model by weight matching, then take the weighted average.

    Args:
        mode: ``"merge_many"`` (default): repeatedly align each model, in random order, to the
            weighted mean of the others (already aligned) until no permutation changes or
            ``max_sweeps`` sweeps; ``"reference"``: align every model to ``models[reference]`` once.
        reference: index of the reference model in ``"reference"`` mode.
        max_iter: coordinate-descent sweeps inside each weight matching.
        seed: visiting orders.
        tol_changed: MergeMany stops after a sweep that moved fewer than this fraction of all
            units (measured on 10 LSTM(256) policies: the sweeps after the first moved 0.6 %,
            then 0.2 %, then nothing; each sweep of N=50 costs ~50 weight matchings).
    """
    check_models(spec, models)
    w = normalise_weights(weights, len(models))
    start = time.perf_counter()
    if mode == "reference":
        perms, sweeps = _align_to_reference(spec, models, reference, max_iter, seed), 1
    elif mode == "merge_many":
        perms, sweeps = merge_many(spec, models, w, max_sweeps, max_iter, seed, tol_changed)
    else:
        raise ValueError(f"mode must be 'merge_many' or 'reference', got {mode!r}")
    aligned = [apply_permutation(spec, p, m) for p, m in zip(perms, models, strict=True)]
    info: dict[str, Any] = {
        "method": "git_rebasin",
        "mode": mode,
        "sweeps": sweeps,
        "seconds": time.perf_counter() - start,
    }
    return MergeResult(weighted_average(aligned, w), perms, info)


def _align_to_reference(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    reference: int,
    max_iter: int,
    seed: int,
) -> list[Perms]:
    if not 0 <= reference < len(models):
        raise ValueError(f"reference index {reference} is out of range for {len(models)} models")
    return [
        identity_perms(spec)
        if i == reference
        else weight_matching(spec, models[reference], m, max_iter=max_iter, seed=seed + i)
        for i, m in enumerate(models)
    ]


def merge_many(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: list[float],
    max_sweeps: int = 10,
    max_iter: int = 100,
    seed: int = 0,
    tol_changed: float = 0.01,
) -> tuple[list[Perms], int]:
    """MergeMany's permutations: each model in turn, in random order, matched to the weighted mean of
    the others (already aligned), until a sweep moves at most ``tol_changed`` of the units or after
    ``max_sweeps`` sweeps. Returns one permutation per model and the sweeps it took."""
    perms = [identity_perms(spec) for _ in models]
    if len(models) == 1:
        return perms, 0
    aligned = [dict(m) for m in models]
    total = weighted_average(aligned, weights)
    rng = np.random.default_rng(seed)
    sweeps = 0
    units = len(models) * sum(spec.sizes.values())
    for sweeps in range(1, max_sweeps + 1):
        changed = 0
        for i in rng.permutation(len(models)):
            target = leave_one_out_mean(total, aligned[i], weights[i])
            start = perms[i] if sweeps > 1 else None  # first visit: greedy layer-by-layer start
            new = weight_matching(
                spec, target, models[i], init_perms=start, max_iter=max_iter, seed=seed,
                permuted=aligned[i] if start is not None else None,
            )  # fmt: skip
            moved = sum(int((new[n] != perms[i][n]).sum()) for n in new)
            if moved == 0:
                continue
            changed += moved
            updated = apply_permutation(spec, new, models[i])
            for key, value in total.items():
                if value.is_floating_point():
                    value.add_(updated[key] - aligned[i][key], alpha=weights[i])
            perms[i], aligned[i] = new, updated
        if sweeps > 1 and changed <= tol_changed * units:
            break
    return perms, sweeps
