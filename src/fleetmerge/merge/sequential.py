"""RegMean solved map by map on the merged policy's own inputs (issue 28).

RegMean (:func:`fleetmerge.merge.activations.regmean`) merges each linear map on the inputs each
robot's *own* policy gives it. The merged policy does not give its maps those inputs: every map
before it is a compromise, so its errors reach the later maps, and in a recurrent layer the earlier
time steps. Measured on digits (``docs/results/trained-apart-limits.md``), RegMean's head reproduces
its robots' head to 0.07 of its output variance on their own inputs, but 0.62 on the merged policy's.

:func:`regmean_sequential` starts from RegMean's merge (its alignment and solve) and then, in the
order the policy applies them, solves every 2-D weight ``W`` with its bias again, for the inputs
the merged policy as it stands gives that map on each robot's data, ``x̃ᵢ = [x'ᵢ, 1]``, against what
the robot's own aligned map gives on its own inputs, ``yᵢ``:

    W* = argmin Σᵢ wᵢ ‖x̃ᵢ Wᵀ − yᵢ‖² + λ ‖W − W₀‖²,   λ = ridge · mean diag(Σᵢ wᵢ x̃ᵢᵀx̃ᵢ / nᵢ),

with ``W₀`` the map before the step (RegMean's), so a map whose inputs do not determine it keeps
RegMean's weights. A map's step changes the inputs of the maps after it, which are solved on the new
ones. A recurrent layer's input map is solved before its recurrent map; the recurrent map's inputs,
the layer's previous hidden states, are those of the layer with the recurrent map before its step
(one pass does not iterate that fixed point; ``passes`` runs the whole sequence again).

In a fleet each step is a round trip: the robot gets the merged policy as it stands, runs it and
its own policy over its windows, and sends ``Σ x̃ᵢᵀx̃ᵢ / n`` and ``Σ x̃ᵢᵀyᵢ / n`` (float64, ``(d+1)²``
and ``(d+1) × out`` numbers); no window leaves it. ``info["moved_bytes"]`` counts those steps (the
policy down, the moments up, for every robot and map); RegMean's own start moves what RegMean moves.
It runs in process and one-shot only (a round of the fleet's loop, in process or on Flower, is one
round trip; this merge is one per map).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import torch

from fleetmerge.merge.activations import REGMEAN_ALPHA, Probe, checked_probes, on_cpu, regmean
from fleetmerge.merge.result import MergeResult, normalise_weights
from fleetmerge.symmetry.spec import Params, PermutationSpec, apply_permutation
from fleetmerge.threads import with_cpu_threads

__all__ = ["map_moments", "map_output", "regmean_sequential", "solve_map"]


def _with_bias(params: Mapping[str, torch.Tensor], key: str) -> str | None:
    bias = key.replace("weight", "bias")
    return bias if bias != key and bias in params else None


def map_output(params: Mapping[str, torch.Tensor], key: str, inputs: torch.Tensor) -> torch.Tensor:
    """Map ``key`` of ``params`` (with its bias, where it has one) on ``inputs`` ``(samples, in)``,
    float64 on the CPU."""
    y = inputs.double() @ params[key].detach().cpu().double().T
    bias = _with_bias(params, key)
    return y if bias is None else y + params[bias].detach().cpu().double()


def map_moments(
    key: str, own: Mapping[str, torch.Tensor], own_inputs: torch.Tensor, merged_inputs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """What one robot sends for map ``key``'s step: ``(x̃ᵀx̃ / n, x̃ᵀy / n)``, float64, with ``x̃`` the
    merged policy's inputs to the map on the robot's windows (a constant appended where the map has a
    bias) and ``y`` the robot's own map on its own policy's inputs (the same windows and steps)."""
    x = merged_inputs.double()
    bias = _with_bias(own, key)
    if bias is not None:
        x = torch.cat([x, torch.ones(len(x), 1, dtype=torch.float64)], dim=1)
    y = map_output(own, key, own_inputs)
    n = max(1, len(x))
    return x.T @ x / n, x.T @ y / n


def solve_map(
    key: str,
    current: Mapping[str, torch.Tensor],
    moments: Sequence[tuple[torch.Tensor, torch.Tensor]],
    weights: Sequence[float],
    ridge: float,
) -> Params:
    """Map ``key`` (and its bias) solved on the robots' :func:`map_moments`, pulled towards its
    ``current`` weights by the ridge."""
    bias = _with_bias(current, key)
    lhs = sum(w * g for w, (g, _) in zip(weights, moments, strict=True))
    rhs = sum(w * c for w, (_, c) in zip(weights, moments, strict=True))
    assert isinstance(lhs, torch.Tensor) and isinstance(rhs, torch.Tensor)
    now = current[key].detach().cpu().double()
    if bias is not None:
        now = torch.cat([now, current[bias].detach().cpu().double()[:, None]], dim=1)
    scale = float(torch.diagonal(lhs).mean())
    if scale == 0.0:  # no robot's windows reach this map: it keeps its weights
        return {}
    lam = ridge * scale
    eye = torch.eye(len(lhs), dtype=torch.float64)
    solved = torch.linalg.solve(lhs + lam * eye, rhs + lam * now.T).T
    width = current[key].shape[1]
    out = {key: solved[:, :width].to(current[key].dtype)}
    if bias is not None:
        out[bias] = solved[:, width].to(current[bias].dtype)
    return out


@with_cpu_threads
def regmean_sequential(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None = None,
    *,
    probes: Sequence[Probe] | None = None,
    anchor: Mapping[str, torch.Tensor] | None = None,
    alpha: float = REGMEAN_ALPHA,
    ridge: float = 1e-4,
    passes: int = 1,
    margin: float = 0.0,
) -> MergeResult:
    """RegMean's merge, then every 2-D weight and its bias solved again on the merged policy's own
    inputs, map by map (see the module).

    Args:
        alpha, margin: RegMean's (its start).
        ridge: as RegMean's, relative to the mean diagonal of the merged second moment, pulling each
            step towards the map's weights before it.
        passes: times the whole sequence of maps is solved.
    """
    clock = time.perf_counter()
    if passes < 1 or ridge < 0:
        raise ValueError(f"regmean_sequential needs passes >= 1 and ridge >= 0, got {passes} and {ridge}")
    probes = checked_probes(probes, len(models), "regmean_sequential")
    start = regmean(
        spec, models, weights, probes=probes, anchor=anchor, alpha=alpha, ridge=ridge, margin=margin
    )
    device = next(iter(models[0].values())).device
    w = normalise_weights(weights, len(models))
    aligned = [apply_permutation(spec, p, on_cpu(m)) for p, m in zip(start.perms, models, strict=True)]
    own = [probe(a).inputs for probe, a in zip(probes, aligned, strict=True)]  # each robot's targets
    merged = on_cpu(start.params)
    maps = [k for k in own[0] if k in spec.axes and merged[k].dim() == 2]
    policy_bytes = sum(v.numel() * v.element_size() for v in merged.values())
    moved = 0
    for _ in range(passes):
        for key in maps:
            now = [probe(merged).inputs[key] for probe in probes]  # the policy as it stands, on each robot
            moments = [map_moments(key, a, o[key], x) for a, o, x in zip(aligned, own, now, strict=True)]
            merged.update(solve_map(key, merged, moments, w, ridge))
            sent = sum(g.numel() * 8 + c.numel() * 8 for g, c in moments)
            moved += len(models) * policy_bytes + sent
    info = {
        **start.info,
        "method": "regmean_sequential",
        "regmean": {k: start.info[k] for k in ("least_squares", "seconds") if k in start.info},
        "sequential_maps": maps,
        "passes": passes,
        "moved_bytes": int(moved),
        "seconds": time.perf_counter() - clock,
    }
    return MergeResult({k: v.to(device) for k, v in merged.items()}, start.perms, info)
