"""Mergers that look at what the units compute on data: activation matching and RegMean.

Both see a robot's data only through its *probe*: ``probe(params) -> Trace`` runs a model with
``params`` over that robot's own sequences and returns what the merge needs (the units'
activations per permutation, the inputs of every linear map). In a fleet the probe runs on the
robot; only permutations, weights and the Gram matrices of the inputs leave it.

- :func:`activation_match` (Ainsworth et al. 2023's activation matching, for N recurrent models):
  each model's units are matched to a reference's by the correlation of their activations on the
  model's robot's data (an LSTM layer by its ``h`` and its ``c``, summed), one exact assignment per
  permutation; then the aligned models are averaged. Each permutation is solved alone: a unit's
  activations do not depend on how the other layers are ordered.
- :func:`regmean` (Jin et al. 2023, RegMean), after the same alignment: every 2-D weight ``W`` with
  its bias is the least-squares merge on its inputs ``x``, ``W* = (Σ wᵢ Wᵢ Gᵢ)(Σ wᵢ Gᵢ)⁻¹`` with
  ``Gᵢ`` the second moment of ``[x, 1]`` on robot ``i``'s data (for a recurrent layer, ``x_t`` for
  ``weight_ih`` and ``h_{t-1}`` for ``weight_hh``). The off-diagonal of each ``Gᵢ`` is shrunk by
  ``alpha`` (RegMean's regulariser) and a ridge towards the weighted average keeps the solve
  stable. Tensors that are no map's
  weight (``log_std``) are averaged.
- :func:`fleet_merge_regmean`: FLEET-MERGE's alignment (on the robots' data), then RegMean's solve.

In a fleet's rounds the robot does its half itself (:func:`align_to_anchor`: its update matched to
the broadcast on its own windows, and the Gram matrices of its inputs in the aligned order,
:func:`input_grams`), and the server only combines what the robots sent
(:func:`least_squares_merge`, after :func:`check_grams`). The merges above run the same functions
on the same numbers, so a round merged from the robots' halves equals the merger run on their
probes bit for bit.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from fleetmerge.merge.average import weighted_average
from fleetmerge.merge.fleet_merge import fleet_merge
from fleetmerge.merge.result import MergeInputError, MergeResult, check_models, normalise_weights
from fleetmerge.symmetry import moved_fraction
from fleetmerge.symmetry.spec import AxisPerm, Params, Perms, PermutationSpec, apply_permutation
from fleetmerge.threads import with_cpu_threads

__all__ = [
    "Probe", "RobotAlignment", "Trace", "activation_match", "align_to_anchor", "check_grams",
    "checked_probes", "fleet_merge_regmean", "gram", "input_grams", "least_squares_merge", "match_units",
    "on_cpu", "regmean",
]  # fmt: skip


@dataclass
class Trace:
    """What a probe saw of one model on one robot's data."""

    units: dict[str, list[torch.Tensor]]
    """Permutation name -> its units' signals, each ``(samples, units)`` (an LSTM layer: ``h`` and
    ``c``)."""
    inputs: dict[str, torch.Tensor] = field(default_factory=dict)
    """2-D weight key -> the inputs it multiplied, ``(samples, in_features)`` (RegMean)."""


REGMEAN_ALPHA = 0.9
"""RegMean's default off-diagonal weight, chosen on digits validation seeds 100-102 among 0.5, 0.9 and
1.0 (``docs/results/trained-apart-validation.md``)."""

Probe = Callable[[Params], Trace]
"""``probe(params) -> Trace``: a model run over one robot's own sequences."""


def match_units(
    reference: Sequence[torch.Tensor], model: Sequence[torch.Tensor], margin: float = 0.0
) -> tuple[torch.Tensor, float]:
    """The permutation ``p`` (``new unit j = old unit p[j]``) that matches ``model``'s units to
    ``reference``'s by the summed correlation of their signals, and the mean matched correlation;
    the identity where the matching raises the mean correlation over it by less than ``margin``."""
    if len(reference) != len(model) or not reference:
        raise ValueError(f"{len(reference)} reference signals for {len(model)} model signals")
    corr = sum(_correlation(a, b) for a, b in zip(reference, model, strict=True)) / len(reference)
    assert isinstance(corr, torch.Tensor)
    rows, cols = linear_sum_assignment(corr.numpy(), maximize=True)
    perm = torch.as_tensor(cols[np.argsort(rows)], dtype=torch.long)
    matched = float(corr[torch.arange(len(perm)), perm].mean())
    kept = float(corr.diagonal().mean())
    if matched - kept < margin:
        return torch.arange(len(perm)), kept
    return perm, matched


def _correlation(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(units_a, units_b)`` Pearson correlations over samples; a constant unit correlates 0."""
    if a.shape != b.shape or a.dim() != 2:
        raise ValueError(
            f"signals of shapes {tuple(a.shape)} and {tuple(b.shape)}: expected one (samples, units)"
        )
    a, b = a.double(), b.double()
    a, b = a - a.mean(0), b - b.mean(0)
    a = a / a.norm(dim=0).clamp_min(1e-12)
    b = b / b.norm(dim=0).clamp_min(1e-12)
    return a.T @ b


def _aligned_perms(
    spec: PermutationSpec,
    traces: Sequence[Trace],
    probes: Sequence[Probe],
    reference: Mapping[str, torch.Tensor],
    own: int | None,
    margin: float = 0.0,
) -> tuple[list[Perms], list[float]]:
    """Each model's permutations onto ``reference`` (model ``own`` is the reference: identity),
    solved on its own robot's data (``traces[i]``: model ``i`` on it; :func:`match_units` with
    ``margin``), and each model's mean matched correlation."""
    perms, scores = [], []
    for i, (mine, probe) in enumerate(zip(traces, probes, strict=True)):
        if i == own:
            perms.append({n: torch.arange(size) for n, size in spec.sizes.items()})
            scores.append(1.0)
            continue
        theirs = probe(dict(reference))
        missing = sorted(set(spec.sizes) - set(theirs.units))
        if missing:
            raise MergeInputError(
                f"the probe of model {i} gives no activations for permutations {missing}", i
            )
        matched = {name: match_units(theirs.units[name], mine.units[name], margin) for name in spec.sizes}
        perms.append({name: p for name, (p, _) in matched.items()})
        scores.append(float(np.mean([c for _, c in matched.values()])) if matched else 1.0)  # none to match
    return perms, scores


@dataclass
class RobotAlignment:
    """A robot's half of a probe merger's round: its update aligned to the anchor on its own data."""

    params: Params
    """Its model with its units in the anchor's order (on the CPU)."""
    perms: Perms
    correlation: float
    """The mean matched correlation over its permutations."""
    grams: dict[str, torch.Tensor]
    """2-D weight key -> the Gram matrix of its inputs and a constant, in the aligned order
    (:func:`input_grams`, float64); empty unless asked for (RegMean)."""


def align_to_anchor(
    spec: PermutationSpec,
    model: Mapping[str, torch.Tensor],
    anchor: Mapping[str, torch.Tensor],
    probe: Probe,
    *,
    grams: bool = False,
    margin: float = 0.0,
) -> RobotAlignment:
    """Match ``model``'s units to ``anchor``'s on the robot's own data (``probe``), as
    :func:`activation_match` and :func:`regmean` do for one model around an anchor (a layer keeps
    its order unless matching gains ``margin`` in mean correlation), and with ``grams`` the Gram
    matrices a least-squares merge needs from this robot."""
    check_models(spec, [model, anchor])
    mine = on_cpu(model)
    trace = probe(dict(mine))
    (perms,), (score,) = _aligned_perms(spec, [trace], [probe], on_cpu(anchor), None, margin)
    aligned = apply_permutation(spec, perms, mine)
    found = input_grams(spec, trace.inputs, perms, mine) if grams else {}
    return RobotAlignment(aligned, perms, score, found)


def _reference(
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: list[float],
    anchor: Mapping[str, torch.Tensor] | None,
) -> tuple[Mapping[str, torch.Tensor], int | None]:
    """The anchor when given, else the model with the largest weight (the first of a tie)."""
    if anchor is not None:
        return anchor, None
    own = int(np.argmax(weights))
    return models[own], own


def checked_probes(probes: Sequence[Probe] | None, count: int, merger: str) -> Sequence[Probe]:
    """``probes``, one per model, or :class:`MergeInputError` naming ``merger``."""
    if probes is None or len(probes) != count:
        raise MergeInputError(
            f"{0 if probes is None else len(probes)} probes for {count} models: {merger} needs one "
            "probe per model (its robot's data behind a callable)"
        )
    return probes


def on_cpu(model: Mapping[str, torch.Tensor]) -> Params:
    """``model`` on the CPU, where the assignments and the least-squares solves run."""
    return {k: v.detach().cpu() for k, v in model.items()}


def _on(device: torch.device, result: MergeResult) -> MergeResult:
    """``result`` with its weights on ``device`` (the models' own)."""
    return MergeResult({k: v.to(device) for k, v in result.params.items()}, result.perms, result.info)


@dataclass
class _Prepared:
    """A probe merger's inputs, checked and on the CPU, and where its result goes back to."""

    models: list[Params]
    anchor: Params | None
    probes: Sequence[Probe]
    weights: list[float]
    traces: list[Trace]
    """Each model on its own robot's data (traced once, for the matching and the solve)."""
    device: torch.device


def _prepared(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None,
    probes: Sequence[Probe] | None,
    anchor: Mapping[str, torch.Tensor] | None,
) -> _Prepared:
    check_models(spec, [*models, *([anchor] if anchor is not None else [])])
    probes = checked_probes(probes, len(models), "activation matching")
    device = next(iter(models[0].values())).device
    cpu = [on_cpu(m) for m in models]
    traces = [probe(dict(model)) for probe, model in zip(probes, cpu, strict=True)]
    centre = None if anchor is None else on_cpu(anchor)
    return _Prepared(cpu, centre, probes, normalise_weights(weights, len(models)), traces, device)


@with_cpu_threads
def activation_match(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None = None,
    *,
    probes: Sequence[Probe] | None = None,
    anchor: Mapping[str, torch.Tensor] | None = None,
    margin: float = 0.0,
) -> MergeResult:
    """Align every model to a reference by the correlation of its units' activations on its own
    robot's data, then take the weighted average (see the module).

    Args:
        spec: the models' permutation spec.
        models: state dicts of the same architecture.
        weights: merge weights (sample counts); uniform by default.
        probes: one per model: its robot's data behind ``probe(params) -> Trace``.
        anchor: the reference every model is aligned to (the broadcast model); by default the model
            with the largest weight, which keeps its own order.
        margin: a layer's units keep their order unless matching raises their mean correlation
            with the reference's by at least this (0: always the best matching).
    """
    clock = time.perf_counter()
    given = _prepared(spec, models, weights, probes, anchor)
    reference, own = _reference(given.models, given.weights, given.anchor)
    perms, scores = _aligned_perms(spec, given.traces, given.probes, reference, own, margin)
    aligned = [apply_permutation(spec, p, m) for p, m in zip(perms, given.models, strict=True)]
    info = _info(spec, perms, scores, own, clock)
    return _on(given.device, MergeResult(weighted_average(aligned, given.weights), perms, info))


def _info(
    spec: PermutationSpec, perms: list[Perms], scores: list[float], own: int | None, clock: float
) -> dict[str, Any]:
    moved = [moved_fraction(p) for p in perms] if spec.sizes else [0.0]
    return {
        "reference": "anchor" if own is None else own,
        "matched_correlation": scores,
        "moved_fraction": float(np.mean(moved)),
        "seconds": time.perf_counter() - clock,
    }


def gram(inputs: torch.Tensor) -> torch.Tensor:
    """The second moment of ``[x, 1]`` over the samples of ``inputs`` ``(samples, d)``: ``(d+1, d+1)``,
    float64 (what a robot sends for RegMean)."""
    x = torch.cat([inputs.double(), torch.ones(len(inputs), 1, dtype=torch.float64)], dim=1)
    return x.T @ x / max(1, len(x))


def _input_index(spec: PermutationSpec, key: str, perms: Perms, width: int) -> torch.Tensor:
    """Where each aligned input of ``key`` (and its bias column) was in the model's own order."""
    entry = spec.axes[key][1]
    if entry is None:
        index = torch.arange(width)
    else:
        assert isinstance(entry, AxisPerm)
        p = perms[entry.name]
        size = len(p)
        index = torch.cat([b * size + p for b in range(entry.blocks)])
    return torch.cat([index, torch.tensor([width])])


@with_cpu_threads
def regmean(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None = None,
    *,
    probes: Sequence[Probe] | None = None,
    anchor: Mapping[str, torch.Tensor] | None = None,
    align: bool = True,
    alpha: float = REGMEAN_ALPHA,
    ridge: float = 1e-4,
    iterations: int = 1,
    perms: Sequence[Perms] | None = None,
    margin: float = 0.0,
) -> MergeResult:
    """Activation matching (unless ``align`` is off), then every 2-D weight and its bias merged by
    least squares on its inputs (see the module).

    Args:
        alpha: the weight kept on the off-diagonal of each Gram matrix (1: plain least squares,
            0: a per-input weighted average).
        iterations: passes of alignment and solve; after the first, every model is matched to the
            last merge instead of the reference.
        perms: each model's permutations from another alignment (e.g. FLEET-MERGE's); then no
            activations are matched.
        ridge: added to the merged Gram's diagonal, relative to its mean diagonal, pulling the
            solution towards the weighted average where the inputs do not determine it.
        margin: as :func:`activation_match`'s.
    """
    clock = time.perf_counter()
    if not 0.0 <= alpha <= 1.0 or ridge < 0 or iterations < 1:
        raise ValueError(
            f"regmean needs alpha in [0, 1], ridge >= 0 and iterations >= 1, got alpha={alpha}, "
            f"ridge={ridge}, iterations={iterations}"
        )
    given = _prepared(spec, models, weights, probes, anchor)
    inputs = [trace.inputs for trace in given.traces]
    match = align and perms is None
    if match:
        reference, own = _reference(given.models, given.weights, given.anchor)
    else:
        own, scores = None, [float("nan")] * len(models)
        fixed = perms or [{n: torch.arange(size) for n, size in spec.sizes.items()} for _ in models]
        if len(fixed) != len(models):
            raise MergeInputError(f"{len(fixed)} permutation sets for {len(models)} models")
    for _ in range(iterations if match else 1):
        if match:
            chosen, scores = _aligned_perms(spec, given.traces, given.probes, reference, own, margin)
        else:
            chosen = list(fixed)
        merged, solved = _solve(spec, given.models, chosen, inputs, given.weights, alpha, ridge)
        reference, own = merged, None  # the next pass matches every model to the merge
    info = _info(spec, chosen, scores, own, clock) | {"least_squares": solved, "iterations": iterations}
    info["seconds"] = time.perf_counter() - clock
    return _on(given.device, MergeResult(merged, chosen, info))


@with_cpu_threads
def fleet_merge_regmean(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None = None,
    *,
    probes: Sequence[Probe] | None = None,
    alpha: float = REGMEAN_ALPHA,
    ridge: float = 1e-4,
    **align: Any,
) -> MergeResult:
    """FLEET-MERGE's alignment (``align``: its options, the robots' losses included), then RegMean's
    least-squares solve on the aligned models instead of their average."""
    aligned = fleet_merge(spec, models, weights, **align)
    result = regmean(spec, models, weights, probes=probes, alpha=alpha, ridge=ridge, perms=aligned.perms)
    return MergeResult(result.params, result.perms, {"fleet_merge": aligned.info, **result.info})


def _solve(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    perms: list[Perms],
    inputs: list[dict[str, torch.Tensor]],
    weights: list[float],
    alpha: float,
    ridge: float,
) -> tuple[Params, list[str]]:
    """The aligned models' average with every 2-D weight that every probe saw solved by least squares."""
    aligned = [apply_permutation(spec, p, m) for p, m in zip(perms, models, strict=True)]
    grams = [input_grams(spec, x, p, m) for x, p, m in zip(inputs, perms, models, strict=True)]
    return least_squares_merge(spec, aligned, grams, weights, alpha=alpha, ridge=ridge)


def input_grams(
    spec: PermutationSpec,
    inputs: Mapping[str, torch.Tensor],
    perms: Perms,
    model: Mapping[str, torch.Tensor],
) -> dict[str, torch.Tensor]:
    """Weight key -> the Gram matrix (:func:`gram`) of what that 2-D weight of ``model`` multiplied
    (``inputs``, from a probe) and a constant, its rows and columns put in the order the model takes
    once permuted by ``perms``: ``(in_features + 1, in_features + 1)``, the constant last."""
    out = {}
    for key, x in inputs.items():
        if key not in spec.axes or model[key].dim() != 2:
            continue
        width = model[key].shape[1]
        if x.shape[1] != width:
            raise MergeInputError(
                f"{key}: a probe gave {x.shape[1]} input features, the weight takes {width}"
            )
        index = _input_index(spec, key, perms, width)
        out[key] = gram(x)[index][:, index]
    return out


def check_grams(anchor: Mapping[str, torch.Tensor], grams: Mapping[str, torch.Tensor]) -> str | None:
    """Why ``grams`` (what one robot sent) cannot enter a least-squares merge of models shaped like
    ``anchor``, or ``None``: every key a 2-D weight of it, every matrix float64 (float32 in a
    compressed round), square over its inputs and a constant, finite and symmetric."""
    for key, g in grams.items():
        weight = anchor.get(key)
        if weight is None or weight.dim() != 2:
            return f"a Gram matrix for {key!r}, which is no 2-D weight of the policy"
        side = weight.shape[1] + 1
        if g.dtype not in (torch.float64, torch.float32) or tuple(g.shape) != (side, side):
            return (
                f"the Gram matrix of {key} is {g.dtype} {tuple(g.shape)}, expected float64 or float32 "
                f"({side}, {side})"
            )
        if not bool(torch.isfinite(g).all()):
            return f"the Gram matrix of {key} holds NaN or inf"
        if not torch.allclose(g, g.T, rtol=1e-5, atol=1e-7 * float(g.abs().max())):
            return f"the Gram matrix of {key} is not symmetric"
    return None


def least_squares_merge(
    spec: PermutationSpec,
    aligned: Sequence[Mapping[str, torch.Tensor]],
    grams: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float],
    *,
    alpha: float = REGMEAN_ALPHA,
    ridge: float = 1e-4,
) -> tuple[Params, list[str]]:
    """RegMean's solve on models already aligned: their weighted average, with every 2-D weight
    that each model's ``grams`` (:func:`input_grams`) cover merged by least squares on its inputs.
    Returns the merge and the keys solved."""
    merged = weighted_average(aligned, list(weights))
    solved = []
    for key in sorted(set.intersection(*(set(g) for g in grams))):
        if key not in spec.axes or merged[key].dim() != 2:
            continue
        merged.update(_least_squares(key, aligned, [g[key] for g in grams], weights, alpha, ridge))
        solved.append(key)
    return merged, solved


def _least_squares(
    key: str,
    aligned: Sequence[Mapping[str, torch.Tensor]],
    grams: Sequence[torch.Tensor],
    weights: Sequence[float],
    alpha: float,
    ridge: float,
) -> Params:
    """The least-squares merge of weight ``key`` (and its bias) on each model's input Gram matrix."""
    bias_key = key.replace("weight", "bias")
    has_bias = bias_key != key and bias_key in aligned[0]
    width = aligned[0][key].shape[1]
    lhs_terms, rhs_terms, mean_terms = [], [], []
    for model, g, wi in zip(aligned, grams, weights, strict=True):
        g = g.double()  # a compressed round's Gram matrices travel in float32
        if not has_bias:
            g = g[:-1, :-1]  # no bias: no constant input
        g = alpha * g + (1 - alpha) * torch.diag(torch.diag(g))
        full = model[key].double()
        if has_bias:
            full = torch.cat([full, model[bias_key].double()[:, None]], dim=1)
        lhs_terms.append(wi * g)
        rhs_terms.append(wi * full @ g)
        mean_terms.append(wi * full)
    lhs, rhs, mean = (torch.stack(t).sum(0) for t in (lhs_terms, rhs_terms, mean_terms))
    # the ridge pulls towards the weighted average (so copies of one model merge to it exactly)
    shrink = ridge * float(torch.diag(lhs).mean())
    lhs = lhs + shrink * torch.eye(len(lhs), dtype=torch.float64)
    solved = torch.linalg.solve(lhs, (rhs + shrink * mean).T).T  # lhs is symmetric
    dtype = aligned[0][key].dtype
    out = {key: solved[:, :width].to(dtype)}
    if has_bias:
        out[bias_key] = solved[:, width].to(dtype)
    return out
