"""FLEET-MERGE (Wang et al., ICLR 2024): align N recurrent policies to a central anchor, then average.

Each model ``θ_i`` gets soft permutations ``S_i = sinkhorn(L_i)`` of free logits ``L_i`` (started at
the identity), optimised by AdamW with gradients by implicit differentiation. The objective is either

- data-free: ``||S_i(θ_i) - anchor_i||²`` over the permuted parameters (runs on the server), or
- on robot ``i``'s own data: ``loss_i((1 - λ) anchor + λ S_i(θ_i))`` with ``λ ~ U(0, 1)`` drawn each
  step, where ``loss_i`` closes over that robot's local data (runs on the robot; nothing is shared
  but weights).

The soft permutation is then projected to a hard one by linear assignment (the paper's ablation
shows this is necessary), the aligned models are averaged into the new anchor, and, optionally,
the alignment is repeated around the new anchor.

Anchor choice: with no given anchor, each model is aligned to the mean of the *others*
(leave-one-out, updated model by model as in MergeMany): an average that contains the model being
aligned pulls its alignment towards the identity (``SPEC.md`` §6; ``benchmarks/align_calibration.py``
measured it for the data objective too). With an anchor (the previous round's global policy, which
does not contain the fresh local models) every robot aligns to it, in parallel.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from fleetmerge.merge.average import weighted_average
from fleetmerge.merge.matching import weight_matching
from fleetmerge.merge.rebasin import _leave_one_out
from fleetmerge.merge.result import MergeResult, check_models, normalise_weights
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


@dataclass(frozen=True)
class AlignConfig:
    """Settings of one soft alignment (defaults of Peña et al. 2023 where they have one)."""

    steps: int = 100
    """AdamW steps on the Sinkhorn logits."""
    lr: float = 0.1
    """AdamW learning rate on the logits."""
    weight_decay: float = 0.0
    """AdamW weight decay on the logits."""
    tau: float = 1.0
    """Sinkhorn temperature."""
    sinkhorn_iters: int = 20
    """Row/column normalisation pairs per Sinkhorn call at most."""
    sinkhorn_tol: float = 1e-5
    """Each Sinkhorn call starts from the previous step's potentials and stops once the row potential
    moves by less than this (0: always ``sinkhorn_iters`` pairs from scratch)."""
    matmul: Literal["auto", "float32", "bfloat16"] = "auto"
    """Dtype of the soft-permutation products. ``auto``: bfloat16 on a CPU where it is at least twice
    as fast as float32 (matrix units, e.g. AMX) and the permutation has at least 128 units, else
    float32. The hard projection, the guard and every result stay float32."""
    init_diag: float = 0.1
    """Start ``(1 - β)·uniform + β·identity`` with this β: a soft identity (0.1 beat 0.5 and 0.02 in
    ``benchmarks/align_calibration.py``; a sharp start barely moves in 100 AdamW steps)."""
    init: Literal["identity", "weight_matching"] = "identity"
    """Where a model's first alignment starts: at the identity (the paper's), or at the weight-matching
    permutation onto its target (``(1 - β)·uniform + β·P`` with ``P`` from :func:`weight_matching`,
    data-free and cheap), which the data objective then refines. Warm starts (``logits``) win."""
    interpolate: bool = True
    """Data objective: evaluate ``loss_i`` at ``(1-λ)·anchor + λ·S(θ_i)``, λ~U(0,1); else at ``S(θ_i)``."""
    hard: bool = True
    """Project the soft permutation to a hard one before averaging (False only for the ablation)."""
    guard: bool = True
    """Keep the hard permutation only if it beats the identity at the point ``(1 - g)·anchor + g·P·θ``
    (``g = guard_at``) on the objective **and** brings ``θ`` closer to the anchor in weight space
    (the soft optimum, once projected, can be worse than not permuting; a permutation that helps
    the robot's own loss but moves its weights away from the anchor mixes units that the other
    robots did not swap — docs/merging.md)."""
    guard_at: float = 0.5
    """The guard's interpolation weight ``g`` (0.5: the midpoint of the path)."""

    def __post_init__(self) -> None:
        if self.steps < 0 or self.sinkhorn_iters < 1:
            raise ValueError("steps must be >= 0 and sinkhorn_iters >= 1")
        if not 0.0 < self.init_diag < 1.0:
            raise ValueError(f"init_diag must lie in (0, 1), got {self.init_diag}")
        if self.tau <= 0 or self.lr <= 0:
            raise ValueError("tau and lr must be positive")
        if self.matmul not in ("auto", "float32", "bfloat16"):
            raise ValueError(f"matmul must be auto, float32 or bfloat16, got {self.matmul!r}")
        if self.sinkhorn_tol < 0:
            raise ValueError(f"sinkhorn_tol must be >= 0, got {self.sinkhorn_tol}")
        if not 0.0 < self.guard_at <= 1.0:
            raise ValueError(f"guard_at must lie in (0, 1], got {self.guard_at}")
        if self.init not in ("identity", "weight_matching"):
            raise ValueError(f"init must be identity or weight_matching, got {self.init!r}")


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


def _permuted_keys(spec: PermutationSpec) -> list[str]:
    return [k for k, entries in spec.axes.items() if any(e is not None for e in entries)]


def _distance(spec: PermutationSpec, anchor: Mapping[str, torch.Tensor]) -> LossFn:
    permuted = _permuted_keys(spec)

    def loss(params: Params) -> torch.Tensor:
        return sum((params[k] - anchor[k]).square().sum() for k in permuted)  # type: ignore[return-value]

    return loss


def soft_align(
    spec: PermutationSpec,
    anchor: Mapping[str, torch.Tensor],
    model: Mapping[str, torch.Tensor],
    *,
    loss_fn: LossFn | None = None,
    config: AlignConfig = AlignConfig(),
    logits: Mapping[str, torch.Tensor] | None = None,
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
        logits: warm start (e.g. the previous round's); identity-like by default.
        generator: draws the interpolation weights λ (CPU generator).
        guard_fn: deterministic objective for the guard (e.g. the robot's loss on fixed batches);
            by default the mean of 4 ``loss_fn`` calls (data-free: none, the weight condition
            of the guard already decides).

    Returns:
        :class:`Alignment` whose ``perms`` satisfy: ``apply_permutation(spec, perms, model)`` is
        ``model`` aligned to ``anchor``.
    """
    start = time.perf_counter()
    device = next(iter(model.values())).device
    frozen = {k: v.detach() for k, v in model.items()}
    centre = {k: v.detach() for k, v in anchor.items()}
    params = {
        k: v.detach().clone().requires_grad_(True)
        for k, v in (logits or identity_logits(spec, config.init_diag, config.tau, device)).items()
    }
    optimiser = torch.optim.AdamW(list(params.values()), lr=config.lr, weight_decay=config.weight_decay)
    losses: list[float] = []
    warm = {n: SinkhornWarmStart() for n in params}
    dtype = matmul_dtype(config, spec, device)

    def normalise(name: str, x: torch.Tensor) -> torch.Tensor:
        return sinkhorn(x, config.tau, config.sinkhorn_iters, warm=warm[name], tol=config.sinkhorn_tol)

    if loss_fn is None:  # data-free: the distance's gradient in closed form, no autograd graph
        distance = SoftDistance(spec, frozen, centre, dtype)

        @torch.no_grad()
        def gradient(step: int) -> float | None:
            soft = {n: normalise(n, x) for n, x in params.items()}
            # the value is diagnostics only: computed on the first and the last step
            value, soft_grads = distance(soft, value=step in (0, config.steps - 1))
            for n, x in params.items():
                x.grad = implicit_grad(soft[n], soft_grads[n], config.tau).to(x.dtype)
            return value

    else:
        permuted_keys = set(_permuted_keys(spec))
        frozen_lp = {  # the model in the product dtype, cast once
            k: v.to(dtype) if v.is_floating_point() and k in permuted_keys else v for k, v in frozen.items()
        }

        def gradient(step: int) -> float | None:
            soft = {n: normalise(n, x) for n, x in params.items()}
            candidate = apply_soft_permutation(spec, soft, frozen_lp, dtype)
            if config.interpolate:
                lam = float(torch.rand((), generator=generator))
                candidate = {
                    k: torch.lerp(centre[k], v, lam) if v.is_floating_point() else v
                    for k, v in candidate.items()
                }
            loss = loss_fn(candidate)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            return float(loss.detach())

    for step in range(config.steps):
        value = gradient(step)
        if value is not None:
            losses.append(value)
        optimiser.step()
    with torch.no_grad():
        soft = {n: normalise(n, x) for n, x in params.items()}
    perms = {n: hard_projection(s) for n, s in soft.items()}
    proposed = moved_fraction(perms)
    judge = guard_fn or (_mean_of_calls(loss_fn) if loss_fn is not None else None)
    rejected = _guard_rejects(spec, centre, frozen, perms, judge, config, proposed)
    if rejected:
        perms = identity_perms(spec, device)
    info = {
        "proposed_fraction": proposed,
        "guard_rejected": rejected,
        "loss_first": losses[0] if losses else None,
        "loss_last": losses[-1] if losses else None,
        "steps": config.steps,
        "sinkhorn_iterations": float(np.mean([i for w in warm.values() for i in w.iterations] or [0])),
        "matmul": str(dtype).removeprefix("torch."),
        "seconds": time.perf_counter() - start,
    }
    return Alignment(perms, {n: x.detach() for n, x in params.items()}, soft, info)


def _guard_rejects(
    spec: PermutationSpec,
    centre: Params,
    frozen: Params,
    perms: Perms,
    judge: Callable[[Params], float] | None,
    config: AlignConfig,
    proposed: float,
) -> bool:
    """Whether the guard refuses the projected ``perms`` (then the robot keeps the identity).

    Only a hard projection that moves some unit is judged: the identity has nothing to be judged
    against, so it is never counted as refused.
    """
    if not (config.guard and config.hard and proposed > 0):
        return False
    return not _beats_identity(spec, centre, frozen, perms, judge, config.guard_at)


def _mean_of_calls(objective: LossFn, calls: int = 4) -> Callable[[Params], float]:
    """The default data judge: the mean of a few calls of the (stochastic) robot loss."""
    return lambda candidate: float(np.mean([float(objective(candidate)) for _ in range(calls)]))


@torch.no_grad()
def _beats_identity(
    spec: PermutationSpec,
    centre: Params,
    model: Params,
    perms: Perms,
    judge: Callable[[Params], float] | None,
    at: float,
) -> bool:
    """True when ``P·θ`` lies closer to ``centre`` than ``θ`` does (squared distance of the permuted
    tensors) and, given a ``judge``, ``lerp(centre, P·θ, at)`` scores lower than ``lerp(centre, θ, at)``.
    (Data-free, the judge would be the distance itself, which the first test already decides:
    ``|lerp(c, x, g) - c|² = g²·|x - c|²``.)"""
    permuted = apply_permutation(spec, perms, model)
    distance = _distance(spec, centre)
    if float(distance(permuted)) >= float(distance(model)):
        return False
    if judge is None:
        return True

    def point(params: Params) -> Params:
        return {k: torch.lerp(centre[k], v, at) if v.is_floating_point() else v for k, v in params.items()}

    return judge(point(permuted)) < judge(point(model))


def aligned_model(
    spec: PermutationSpec, alignment: Alignment, model: Mapping[str, torch.Tensor], hard: bool = True
) -> Params:
    """The model after its alignment: hard-permuted (function-preserving) or, for ablations, soft."""
    if hard:
        return apply_permutation(spec, alignment.perms, model)
    with torch.no_grad():
        return apply_soft_permutation(spec, alignment.soft, model)


def _start_logits(
    spec: PermutationSpec,
    target: Mapping[str, torch.Tensor],
    model: Mapping[str, torch.Tensor],
    config: AlignConfig,
    seed: int,
) -> dict[str, torch.Tensor] | None:
    """A model's first logits: ``None`` (soft_align's identity start) or, with
    ``config.init="weight_matching"``, those of weight matching's permutation onto ``target``."""
    if config.init != "weight_matching":
        return None
    cpu = [{k: v.detach().cpu() for k, v in m.items()} for m in (target, model)]
    perms = weight_matching(spec, cpu[0], cpu[1], seed=seed)
    device = next(iter(model.values())).device
    return identity_logits(spec, config.init_diag, config.tau, device, perms)


def fleet_merge(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None = None,
    *,
    anchor: Mapping[str, torch.Tensor] | None = None,
    loss_fns: Sequence[LossFn] | None = None,
    guard_fns: Sequence[Callable[[Params], float]] | None = None,
    anchor_mode: Literal["auto", "anchor", "leave_one_out"] = "auto",
    iterations: int = 1,
    config: AlignConfig = AlignConfig(),
    seed: int = 0,
) -> MergeResult:
    """Merge N models at once around a central anchor (FLEET-MERGE).

    Args:
        spec: the models' permutation spec.
        models: state dicts of the same architecture.
        weights: merge weights (e.g. sample counts); uniform by default.
        anchor: the central policy (e.g. last round's global model); the weighted naive average
            of ``models`` by default.
        loss_fns: one local loss per model (the data objective); ``None`` = data-free.
        guard_fns: one deterministic judge per model for ``config.guard`` (see :func:`soft_align`).
        anchor_mode: ``"anchor"`` aligns every model to the same anchor (what robots do in parallel);
            ``"leave_one_out"`` aligns each model in turn to the mean of the others (already
            aligned); ``"auto"``: leave-one-out when no anchor is given, else ``"anchor"``. The
            paper's one-shot variant, every model aligned to the naive average, is
            ``anchor_mode="anchor"`` with no anchor.
        iterations: re-anchoring rounds: after each, the merged model becomes the anchor and every
            model is aligned again (warm-started from its logits).
        config: soft-alignment settings.
        seed: draws of the interpolation weights and visiting order.
    """
    check_models(spec, models)
    if anchor is not None:
        check_models(spec, [models[0], anchor])
    if loss_fns is not None and len(loss_fns) != len(models):
        raise ValueError(f"{len(loss_fns)} loss functions for {len(models)} models")
    w = normalise_weights(weights, len(models))
    mode = anchor_mode
    if mode == "auto":
        mode = "leave_one_out" if anchor is None and len(models) > 1 else "anchor"
    start = time.perf_counter()
    generator = torch.Generator().manual_seed(seed)
    centre = dict(anchor) if anchor is not None else weighted_average(models, w)
    alignments: list[Alignment | None] = [None] * len(models)
    aligned = [dict(m) for m in models]
    for iteration in range(iterations):
        total = weighted_average(aligned, w)
        for i in np.random.default_rng(seed + iteration).permutation(len(models)):
            target = centre if mode == "anchor" else _leave_one_out(total, aligned[i], w[i])
            previous = alignments[i]
            if previous is not None:
                logits: dict[str, torch.Tensor] | None = previous.logits
            else:
                logits = _start_logits(spec, target, models[i], config, seed + int(i))
            alignments[i] = soft_align(
                spec,
                target,
                models[i],
                loss_fn=None if loss_fns is None else loss_fns[i],
                config=config,
                logits=logits,
                generator=generator,
                guard_fn=None if guard_fns is None else guard_fns[i],
            )
            updated = aligned_model(spec, alignments[i], models[i], config.hard)
            if mode == "leave_one_out":
                for key, value in total.items():
                    if value.is_floating_point():
                        value.add_(updated[key] - aligned[i][key], alpha=w[i])
            aligned[i] = updated
        centre = weighted_average(aligned, w)
        log.debug("fleet_merge iteration %d/%d done", iteration + 1, iterations)
    done = [a for a in alignments if a is not None]
    info = {
        "method": "fleet_merge",
        "anchor_mode": mode,
        "objective": "data" if loss_fns is not None else "weights",
        "iterations": iterations,
        "seconds": time.perf_counter() - start,
        "align": [a.info for a in done],
    }
    return MergeResult(centre, [a.perms for a in done], info)
