"""FLEET-MERGE's guard: of the identity, weight matching's start and the soft alignment's projection,
keep the permutation that serves the robot best (:func:`guard`), and the data-free distance it
falls back on (:func:`weight_distance`).

An alignment that moves a unit must bring the model closer to the anchor than the identity does;
of the admissible candidates the lowest judge at ``lerp(anchor, P·θ, at)`` wins (a robot's own
loss; data-free, the closest). ``docs/merging.md`` has the measurements behind it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch

from fleetmerge.symmetry.spec import Params, Perms, PermutationSpec, apply_permutation, identity_perms

Judge = Callable[[Params], float]
"""A deterministic score of candidate parameters (lower is better)."""


def permuted_keys(spec: PermutationSpec) -> list[str]:
    """The parameters a permutation of ``spec`` moves."""
    return [k for k, entries in spec.axes.items() if any(e is not None for e in entries)]


def weight_distance(
    spec: PermutationSpec, anchor: Mapping[str, torch.Tensor]
) -> Callable[[Params], torch.Tensor]:
    """``params -> |params - anchor|²`` over the permuted parameters (the data-free objective)."""
    permuted = permuted_keys(spec)

    def loss(params: Params) -> torch.Tensor:
        return sum((params[k] - anchor[k]).square().sum() for k in permuted)  # type: ignore[return-value]

    return loss


def same_perms(a: Perms, b: Perms) -> bool:
    """Whether two permutations of one spec are equal group by group."""
    return all(torch.equal(a[n], b[n]) for n in a)


def guard(
    spec: PermutationSpec,
    centre: Params,
    frozen: Params,
    projected: Perms,
    start: Perms,
    judge: Judge | None,
    at: float,
) -> tuple[Perms, str]:
    """The permutation the guard keeps, and which it was (``identity``, ``start`` or ``projection``).

    The candidates are the identity, the start and the projection (each once); one that moves a
    unit must bring ``frozen`` closer to ``centre`` than the identity does; of those, the lowest
    ``judge`` at ``lerp(centre, P·θ, at)`` wins, data-free the closest. Ties keep the earlier one.
    """
    device = next(iter(frozen.values())).device
    candidates = {"identity": identity_perms(spec, device)}
    for name, perms in (("start", start), ("projection", projected)):
        if not any(same_perms(perms, seen) for seen in candidates.values()):
            candidates[name] = perms
    if len(candidates) == 1:
        return projected, "projection"
    scores = guard_scores(spec, centre, frozen, candidates, judge, at)
    best = min(scores, key=lambda name: scores[name])
    return candidates[best], best


@torch.no_grad()
def guard_scores(
    spec: PermutationSpec,
    centre: Params,
    model: Params,
    candidates: Mapping[str, Perms],
    judge: Judge | None,
    at: float,
) -> dict[str, float]:
    """Each admissible candidate's score: ``judge(lerp(centre, P·θ, at))`` (data-free: the squared
    distance ``|P·θ - centre|²``, which decides the same as ``|lerp(c, P·θ, g) - c|² = g²·|P·θ - c|²``).
    The identity is always admissible; another only when ``P·θ`` lies closer to ``centre``."""
    distance = weight_distance(spec, centre)
    base = float(distance(model))
    scores: dict[str, float] = {}
    for name, perms in candidates.items():
        permuted = model if name == "identity" else apply_permutation(spec, perms, model)
        gap = base if name == "identity" else float(distance(permuted))
        if name != "identity" and gap >= base:
            continue
        if judge is None:
            scores[name] = gap
        else:
            point = {
                k: torch.lerp(centre[k], v, at) if v.is_floating_point() else v for k, v in permuted.items()
            }
            scores[name] = judge(point)
    return scores


def mean_of_calls(objective: Callable[[Params], torch.Tensor], calls: int = 4) -> Judge:
    """The default data judge: the mean of a few calls of the (stochastic) robot loss."""
    return lambda candidate: float(np.mean([float(objective(candidate)) for _ in range(calls)]))
