"""FLEET-MERGE (Wang et al., ICLR 2024): align N recurrent policies to a central anchor, then average.

Each model ``θ_i`` gets soft permutations ``S_i = sinkhorn(L_i)`` of free logits ``L_i`` (started at
weight matching's permutation, MergeMany's with leave-one-out anchors, or at the identity with
``AlignConfig.init="identity"``; :mod:`fleetmerge.merge.alignment`), optimised by AdamW with gradients
by implicit differentiation. The objective is either

- data-free: ``||S_i(θ_i) - anchor_i||²`` over the permuted parameters (runs on the server), or
- on robot ``i``'s own data: ``loss_i((1 - λ) anchor + λ S_i(θ_i))`` with ``λ ~ U(0, 1)`` drawn each
  step, where ``loss_i`` closes over that robot's local data (runs on the robot; nothing is shared
  but weights).

The soft permutation is then projected to a hard one by linear assignment (the paper's ablation
shows this is necessary), the guard keeps the best of the identity, the start and the projection,
the aligned models are averaged into the new anchor, and, optionally, the alignment is repeated
around the new anchor.

Anchor choice: with no given anchor, each model is aligned to the mean of the *others*
(leave-one-out, updated model by model as in MergeMany): an average that contains the model being
aligned pulls its alignment towards the identity (``SPEC.md`` §6; ``perf/align_calibration.py``
measured it for the data objective too). With an anchor (the previous round's global policy, which
does not contain the fresh local models) every robot aligns to it, in parallel.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from fleetmerge.merge.alignment import (
    AlignConfig,
    Alignment,
    LossFn,
    aligned_model,
    soft_align,
    start_perms,
)
from fleetmerge.merge.average import weighted_average
from fleetmerge.merge.rebasin import leave_one_out_mean, merge_many
from fleetmerge.merge.result import MergeResult, check_models, normalise_weights
from fleetmerge.symmetry.spec import Params, Perms, PermutationSpec, apply_permutation
from fleetmerge.threads import with_cpu_threads

log = logging.getLogger(__name__)


@with_cpu_threads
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
    clock = time.perf_counter()
    centre = dict(anchor) if anchor is not None else weighted_average(models, w)
    starts = _first_starts(spec, models, w, mode, config, seed)
    sweep = _Sweep(spec, models, w, mode, config, loss_fns, guard_fns, starts, seed)
    for iteration in range(iterations):
        sweep.run(iteration, centre)
        centre = weighted_average(sweep.aligned, w)
        log.debug("fleet_merge iteration %d/%d done", iteration + 1, iterations)
    done = [a for a in sweep.alignments if a is not None]
    info = {
        "method": "fleet_merge",
        "anchor_mode": mode,
        "objective": "data" if loss_fns is not None else "weights",
        "iterations": iterations,
        "seconds": time.perf_counter() - clock,
        "align": [a.info for a in done],
    }
    return MergeResult(centre, [a.perms for a in done], info)


@dataclass
class _Sweep:
    """One merge's models, aligned in turn: each sweep visits every model once (in a random order)
    and aligns it to the anchor, or to the mean of the others already aligned (leave-one-out)."""

    spec: PermutationSpec
    models: Sequence[Mapping[str, torch.Tensor]]
    weights: list[float]
    mode: str
    config: AlignConfig
    loss_fns: Sequence[LossFn] | None
    guard_fns: Sequence[Callable[[Params], float]] | None
    starts: list[Perms | None]
    seed: int
    aligned: list[Params] = field(init=False)
    alignments: list[Alignment | None] = field(init=False)
    generator: torch.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.generator = torch.Generator().manual_seed(self.seed)
        self.alignments = [None] * len(self.models)
        self.aligned = [
            dict(m) if s is None else apply_permutation(self.spec, s, m)
            for s, m in zip(self.starts, self.models, strict=True)
        ]

    def run(self, iteration: int, centre: Params) -> None:
        """Align every model once, around ``centre`` (mode ``anchor``) or the others' mean."""
        w, total = self.weights, weighted_average(self.aligned, self.weights)
        for i in np.random.default_rng(self.seed + iteration).permutation(len(self.models)):
            target = centre if self.mode == "anchor" else leave_one_out_mean(total, self.aligned[i], w[i])
            self.alignments[i] = self.align(int(i), target)
            updated = aligned_model(self.spec, self.alignments[i], self.models[i], self.config.hard)
            if self.mode == "leave_one_out":
                for key, value in total.items():
                    if value.is_floating_point():
                        value.add_(updated[key] - self.aligned[i][key], alpha=w[i])
            self.aligned[i] = updated

    def align(self, i: int, target: Params) -> Alignment:
        """Model ``i`` soft-aligned to ``target``: from its first start, or warm-started from its last
        alignment when re-anchoring (and weighed against the permutation it had)."""
        previous = self.alignments[i]
        if previous is not None:
            begin = previous.perms
        else:
            found = self.starts[i]
            begin = (
                found
                if found is not None
                else start_perms(self.spec, target, self.models[i], self.config, self.seed + i)
            )
        return soft_align(
            self.spec,
            target,
            self.models[i],
            loss_fn=None if self.loss_fns is None else self.loss_fns[i],
            config=self.config,
            logits=None if previous is None else previous.logits,
            start=begin,
            generator=self.generator,
            guard_fn=None if self.guard_fns is None else self.guard_fns[i],
        )


def _first_starts(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: list[float],
    mode: str,
    config: AlignConfig,
    seed: int,
) -> list[Perms | None]:
    """Leave-one-out with ``init="weight_matching"``: every model's start from MergeMany weight
    matching of all models (a model's first target is then the mean of the others already matched,
    not of models whose units do not correspond yet); otherwise ``None`` each (a model's start is
    found against its target when it is visited)."""
    if mode != "leave_one_out" or config.init != "weight_matching" or len(models) < 2:
        return [None] * len(models)
    cpu = [{k: v.detach().cpu() for k, v in m.items()} for m in models]
    perms, _ = merge_many(spec, cpu, weights, seed=seed)
    device = next(iter(models[0].values())).device
    return [{n: p.to(device) for n, p in q.items()} for q in perms]
