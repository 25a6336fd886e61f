"""Soft alignment of one model to an anchor: Sinkhorn permutations learned on an objective, started at
weight matching's permutation, projected to a hard permutation and checked by the guard.

``soft_align`` is FLEET-MERGE's per-robot step (:mod:`fleetmerge.merge.fleet_merge` runs it for N
models); the objective is either the data-free weight distance to the anchor or a robot's own loss
at ``lerp(anchor, S(θ), λ)``. Settings are :class:`AlignConfig`; the guard and the skip are
documented there and in ``docs/merging.md``.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from fleetmerge.merge.guard import guard, mean_of_calls, permuted_keys, same_perms
from fleetmerge.merge.matching import weight_matching
from fleetmerge.merge.settings import AlignConfig
from fleetmerge.merge.sinkhorn import SinkhornWarmStart, implicit_grad, sinkhorn
from fleetmerge.symmetry.soft import SoftDistance, apply_soft_permutation, perm_to_matrix
from fleetmerge.symmetry.spec import (
    Params,
    Perms,
    PermutationSpec,
    apply_permutation,
    identity_perms,
    moved_fraction,
)

log = logging.getLogger(__name__)

LossFn = Callable[[Params], torch.Tensor]
"""A robot's alignment loss: merged-candidate parameters -> scalar (closes over its local data)."""


@dataclass
class Alignment:
    """One model's alignment: hard permutations, the logits (to warm-start later), diagnostics."""

    perms: Perms
    logits: dict[str, torch.Tensor]
    soft: dict[str, torch.Tensor]
    info: dict[str, Any] = field(default_factory=dict)


def identity_logits(
    spec: PermutationSpec,
    init_diag: float,
    tau: float,
    device: torch.device | str = "cpu",
    perms: Mapping[str, torch.Tensor] | None = None,
) -> dict[str, torch.Tensor]:
    """Logits of ``(1 - β)·uniform + β·identity`` (``β = init_diag``), a fixed point of Sinkhorn; with
    ``perms``, of ``(1 - β)·uniform + β·P`` for each permutation ``P`` (whose hard projection is ``P``)."""
    out = {}
    for name, n in spec.sizes.items():
        off = (1.0 - init_diag) / n
        strength = math.log((off + init_diag) / off) * tau
        if perms is None:
            out[name] = torch.eye(n, device=device) * strength
        else:
            out[name] = perm_to_matrix(perms[name].to(device)) * strength
    return out


@functools.cache
def _bf16_is_fast() -> bool:
    """Whether a bfloat16 CPU matmul beats float32 by 2x here (timed once per process, ~20 ms)."""
    a, b = torch.randn(1024, 256), torch.randn(256, 256)
    timings = {}
    for dtype in (torch.float32, torch.bfloat16):
        x, y = a.to(dtype), b.to(dtype)
        x @ y  # warm up
        start = time.perf_counter()
        for _ in range(5):
            x @ y
        timings[dtype] = time.perf_counter() - start
    return timings[torch.bfloat16] * 2 <= timings[torch.float32]


def matmul_dtype(config: AlignConfig, spec: PermutationSpec, device: torch.device) -> torch.dtype:
    """The dtype of the soft-permutation products that ``config.matmul`` resolves to."""
    if config.matmul == "bfloat16":
        return torch.bfloat16
    if config.matmul == "float32" or device.type != "cpu" or max(spec.sizes.values(), default=0) < 128:
        return torch.float32
    return torch.bfloat16 if _bf16_is_fast() else torch.float32


def hard_projection(soft: torch.Tensor) -> torch.Tensor:
    """The permutation ``p`` maximising ``sum_j soft[j, p[j]]`` (exact linear assignment)."""
    rows, cols = linear_sum_assignment(soft.detach().double().cpu().numpy(), maximize=True)
    perm = np.empty_like(cols)
    perm[rows] = cols
    return torch.from_numpy(perm).long().to(soft.device)


Gradient = Callable[[int], float | None]
"""One alignment step's gradient: sets ``.grad`` of every logit, returns the objective (or None)."""


def _data_free_gradient(
    spec: PermutationSpec,
    params: dict[str, torch.Tensor],
    normalise: Callable[[str, torch.Tensor], torch.Tensor],
    frozen: Params,
    centre: Params,
    config: AlignConfig,
    dtype: torch.dtype,
) -> Gradient:
    """The weight distance's gradient in closed form (no autograd graph); its value only on the
    first and last step (diagnostics)."""
    distance = SoftDistance(spec, frozen, centre, dtype)

    @torch.no_grad()
    def gradient(step: int) -> float | None:
        soft = {n: normalise(n, x) for n, x in params.items()}
        value, soft_grads = distance(soft, value=step in (0, config.steps - 1))
        for n, x in params.items():
            x.grad = implicit_grad(soft[n], soft_grads[n], config.tau).to(x.dtype)
        return value

    return gradient


def _data_gradient(
    spec: PermutationSpec,
    params: dict[str, torch.Tensor],
    normalise: Callable[[str, torch.Tensor], torch.Tensor],
    frozen: Params,
    centre: Params,
    loss_fn: LossFn,
    config: AlignConfig,
    dtype: torch.dtype,
    generator: torch.Generator | None,
) -> Gradient:
    """The robot loss at ``lerp(anchor, S(θ), λ)`` (λ ~ U(0, 1)), differentiated through Sinkhorn."""
    moved = set(permuted_keys(spec))
    frozen_lp = {  # the model in the product dtype, cast once
        k: v.to(dtype) if v.is_floating_point() and k in moved else v for k, v in frozen.items()
    }

    def gradient(step: int) -> float | None:
        soft = {n: normalise(n, x) for n, x in params.items()}
        candidate = apply_soft_permutation(spec, soft, frozen_lp, dtype)
        if config.interpolate:
            lam = float(torch.rand((), generator=generator))
            candidate = {
                k: torch.lerp(centre[k], v, lam) if v.is_floating_point() else v for k, v in candidate.items()
            }
        loss = loss_fn(candidate)
        for x in params.values():
            x.grad = None
        loss.backward()
        return float(loss.detach())

    return gradient


def start_perms(
    spec: PermutationSpec,
    anchor: Mapping[str, torch.Tensor],
    model: Mapping[str, torch.Tensor],
    config: AlignConfig,
    seed: int = 0,
) -> Perms:
    """Where ``config.init`` starts ``model``'s alignment onto ``anchor``: the identity, or the
    weight-matching permutation (computed on the CPU, returned on the model's device)."""
    device = next(iter(model.values())).device
    if config.init != "weight_matching":
        return identity_perms(spec, device)
    cpu = [{k: v.detach().cpu() for k, v in m.items()} for m in (anchor, model)]
    perms = weight_matching(spec, cpu[0], cpu[1], seed=seed)
    return {n: p.to(device) for n, p in perms.items()}


def soft_align(
    spec: PermutationSpec,
    anchor: Mapping[str, torch.Tensor],
    model: Mapping[str, torch.Tensor],
    *,
    loss_fn: LossFn | None = None,
    config: AlignConfig = AlignConfig(),
    logits: Mapping[str, torch.Tensor] | None = None,
    start: Perms | None = None,
    generator: torch.Generator | None = None,
    guard_fn: Callable[[Params], float] | None = None,
) -> Alignment:
    """Align ``model`` to ``anchor`` with learned soft permutations, then project them to hard ones.

    Args:
        spec: the models' permutation spec.
        anchor: the central policy (not modified).
        model: the policy to align (not modified).
        loss_fn: the robot's local loss; ``None`` uses the data-free weight distance to ``anchor``.
        config: optimiser and Sinkhorn settings.
        logits: warm start (e.g. the previous round's); by default those of ``start``.
        start: the permutation the alignment starts from and the guard weighs the projection
            against; by default :func:`start_perms` (``config.init``), or the identity when
            ``logits`` are given (a warm start carries its own position).
        generator: draws the interpolation weights λ (CPU generator).
        guard_fn: deterministic objective for the guard (e.g. the robot's loss on fixed batches);
            by default the mean of 4 ``loss_fn`` calls (data-free: the weight distance).

    Returns:
        :class:`Alignment` whose ``perms`` satisfy: ``apply_permutation(spec, perms, model)`` is
        ``model`` aligned to ``anchor``. ``info["skipped"]`` says when no soft step ran.
    """
    clock = time.perf_counter()
    device = next(iter(model.values())).device
    frozen = {k: v.detach() for k, v in model.items()}
    centre = {k: v.detach() for k, v in anchor.items()}
    if start is None:
        start = start_perms(spec, centre, frozen, config) if logits is None else identity_perms(spec, device)
    matched = config.init == "weight_matching" and moved_fraction(start) == 0
    if logits is None and config.skip_matched and matched:
        return _unmoved(spec, start, config, device, clock)
    params = {
        k: v.detach().clone().requires_grad_(True)
        for k, v in (logits or identity_logits(spec, config.init_diag, config.tau, device, start)).items()
    }
    optimiser = torch.optim.AdamW(list(params.values()), lr=config.lr, weight_decay=config.weight_decay)
    warm = {n: SinkhornWarmStart() for n in params}
    dtype = matmul_dtype(config, spec, device)

    def normalise(name: str, x: torch.Tensor) -> torch.Tensor:
        return sinkhorn(x, config.tau, config.sinkhorn_iters, warm=warm[name], tol=config.sinkhorn_tol)

    if loss_fn is None:
        gradient = _data_free_gradient(spec, params, normalise, frozen, centre, config, dtype)
    else:
        gradient = _data_gradient(spec, params, normalise, frozen, centre, loss_fn, config, dtype, generator)
    losses = [v for v in (_step(gradient, optimiser, s) for s in range(config.steps)) if v is not None]
    with torch.no_grad():
        soft = {n: normalise(n, x) for n, x in params.items()}
    projected = {n: hard_projection(s) for n, s in soft.items()}
    judge = guard_fn or (mean_of_calls(loss_fn) if loss_fn is not None else None)
    perms, kept = (
        guard(spec, centre, frozen, projected, start, judge, config.guard_at)
        if config.guard and config.hard
        else (projected, "projection")
    )
    info = {
        "proposed_fraction": moved_fraction(projected),
        "start_fraction": moved_fraction(start),
        "guard_rejected": kept != "projection" and not same_perms(projected, perms),
        "kept": kept,
        "skipped": None,
        "loss_first": losses[0] if losses else None,
        "loss_last": losses[-1] if losses else None,
        "steps": config.steps,
        "sinkhorn_iterations": float(np.mean([i for w in warm.values() for i in w.iterations] or [0])),
        "matmul": str(dtype).removeprefix("torch."),
        "seconds": time.perf_counter() - clock,
    }
    return Alignment(perms, {n: x.detach() for n, x in params.items()}, soft, info)


def _step(gradient: Gradient, optimiser: torch.optim.Optimizer, step: int) -> float | None:
    value = gradient(step)
    optimiser.step()
    return value


def _unmoved(
    spec: PermutationSpec, start: Perms, config: AlignConfig, device: torch.device, clock: float
) -> Alignment:
    """The alignment of a model whose weight-matching start is the identity (``skip_matched``)."""
    logits = identity_logits(spec, config.init_diag, config.tau, device)
    soft = {n: torch.eye(len(p), device=device) for n, p in start.items()}
    info = {
        "proposed_fraction": 0.0,
        "start_fraction": 0.0,
        "guard_rejected": False,
        "kept": "start",
        "skipped": "weight matching found the identity",
        "loss_first": None,
        "loss_last": None,
        "steps": 0,
        "sinkhorn_iterations": 0.0,
        "matmul": "none",
        "seconds": time.perf_counter() - clock,
    }
    return Alignment(dict(start), logits, soft, info)


def aligned_model(
    spec: PermutationSpec, alignment: Alignment, model: Mapping[str, torch.Tensor], hard: bool = True
) -> Params:
    """The model after its alignment: hard-permuted (function-preserving) or, for ablations, soft."""
    if hard:
        return apply_permutation(spec, alignment.perms, model)
    with torch.no_grad():
        return apply_soft_permutation(spec, alignment.soft, model)
