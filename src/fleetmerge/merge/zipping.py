"""Partial merging within the robots' width, after ZipIt! (Stoica et al. 2024), for recurrent policies.

Permutation alignment gives every unit of a model exactly one partner in every other model. Policies
trained apart on different tasks need not have one: a unit may encode something only its robot
learned. :func:`zip_merge` groups the units of all models into as many *slots* as one policy has
units, so that the merged policy goes back to the robots at their own width:

- a slot may hold units of several models, which are averaged (the units that correspond);
- it may hold two units of one model, which that model had twice (redundant there): merging them
  frees a slot;
- and so a unit of one model may stay alone in its slot, kept as that model had it.

The models are zipped into the merge one at a time, the largest weight first. At each step the
current merge and the next model run over robots' data (their *probes*, as for activation
matching); per permutation, the correlation of their 2 H units is taken over the samples (an LSTM
layer: ``h`` and ``c``, averaged), and the most correlated features are joined first, across the
two and within either (ZipIt!'s greedy rule), until H groups remain; each group becomes a slot.
ZipIt! joins features in pairs; here a group may grow past two (its similarity to another is the
mean correlation of their members), so that two units of the merge and their partner in the model
can share one slot while a unit the merge lacks keeps a slot of its own. ``within=False`` allows
only pairs across the two, solved exactly: activation matching onto the growing merge.

The merged weights come from the slots: every model's tensor has its output rows averaged within a
slot and its inputs summed over the units a slot holds of it (ZipIt!'s merge and unmerge matrices,
block by block for gates); then each row is the weighted average over the models that hold a unit
in the row's slot. With ``renormalise``, each entry is averaged only over the models that also hold
a unit of its input slot (a feature only one model has is weighted by that model alone instead of
being diluted by the models that lack it). Axis 0 of a tensor is its outputs (PyTorch's layout of
``Linear``, recurrent weights and biases).

Where a model's units are a permutation of the merge's, the merge is that permutation's average:
permuted copies of one model zip back to it.

The defaults (:data:`ZIP_DEFAULTS`) were chosen on validation seeds, and the partial slots lost
there: by default a zip is activation matching onto the growing merge, with every robot's data;
``within=True`` is the partial zip.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from fleetmerge.merge.activations import Probe, Trace, checked_probes, on_cpu
from fleetmerge.merge.result import MergeInputError, MergeResult, check_models, normalise_weights
from fleetmerge.symmetry.spec import AxisPerm, Params, PermutationSpec, block_index
from fleetmerge.threads import with_cpu_threads

__all__ = ["ZIP_DATA", "ZIP_DEFAULTS", "zip_merge"]

ZipData = Literal["own", "all"]
ZIP_DATA: tuple[ZipData, ...] = ("own", "all")
"""Whose data a zip step's correlations pool over: the robot of the model being zipped in (``own``:
the merge goes down to one robot a step) or every robot (``all``: the merge and the model go down to
every robot, each sends its moments)."""

ZIP_DEFAULTS: dict[str, Any] = {"data": "all", "within": False, "renormalise": False}
"""Chosen on digits validation seeds 100-102 among 8 candidates (``docs/results/zip-validation.md``):
the partial slots (``within``) lost there (0.656 at best against 0.711 without), so by default a
zip pairs units across models only, pooling every robot's windows; ``renormalise`` changes nothing
without partial slots."""

Slots = dict[str, list[torch.Tensor | None]]
"""Permutation name -> per model, the slot of each of its units (``None``: not zipped in yet)."""


@with_cpu_threads
def zip_merge(
    spec: PermutationSpec,
    models: Sequence[Mapping[str, torch.Tensor]],
    weights: Sequence[float] | None = None,
    *,
    probes: Sequence[Probe] | None = None,
    data: ZipData = ZIP_DEFAULTS["data"],
    within: bool = ZIP_DEFAULTS["within"],
    renormalise: bool = ZIP_DEFAULTS["renormalise"],
) -> MergeResult:
    """Zip the models' units into one policy of their width (see the module).

    Args:
        spec: the models' permutation spec.
        models: state dicts of the same architecture.
        weights: merge weights (sample counts); uniform by default.
        probes: one per model: its robot's data behind ``probe(params) -> Trace``.
        data: whose data each step's correlations pool over (:data:`ZIP_DATA`).
        within: allow a slot to hold several units of one side (the partial zip, ZipIt!'s rule);
            off (the default): pairs across only.
        renormalise: average each weight over the models that hold both its slots.

    Returns:
        the merge; its ``perms`` are empty (a zip is no permutation of the models), its ``info``
        counts the slots of each kind per step and the bytes a fleet moves for the zip
        (``moved_bytes``: the merge, and with ``data="all"`` the model, down to each robot whose
        data is read; each of those robots' moments up, float32).
    """
    clock = time.perf_counter()
    if data not in ZIP_DATA:
        raise ValueError(f"zip_merge data must be one of {ZIP_DATA}, got {data!r}")
    check_models(spec, models)
    probes = checked_probes(probes, len(models), "zip_merge")
    device = next(iter(models[0].values())).device
    cpu = [on_cpu(m) for m in models]
    w = normalise_weights(weights, len(models))
    order = sorted(range(len(models)), key=lambda i: -w[i])  # stable: the first of a tie leads
    zipped = _Zip(spec, cpu, w, within, renormalise, order[0])
    model_bytes = sum(v.numel() * v.element_size() for v in cpu[0].values())
    steps: list[dict[str, Any]] = []
    moved = 0
    for m in order[1:]:
        merged = zipped.merged()
        robots = [m] if data == "own" else list(range(len(models)))
        kinds, sent = zipped.add(m, [probes[r](merged) for r in robots], [probes[r](cpu[m]) for r in robots])
        # the moments up; the merge down to every robot read, and to the others the model zipped in
        moved += sent + model_bytes * sum(1 if r == m else 2 for r in robots)
        steps.append({"model": m, "slots": kinds})
    info = {
        "order": order,
        "data": data,
        "within": within,
        "renormalise": renormalise,
        "steps": steps,
        "shared_slots": _shared(zipped.slots, len(models)),
        "moved_bytes": int(moved),
        "seconds": time.perf_counter() - clock,
    }
    return MergeResult({k: v.to(device) for k, v in zipped.merged().items()}, [], info)


@dataclass
class _Zip:
    """The zip so far: every model's slots (``None`` until it is zipped in) and the merge they give."""

    spec: PermutationSpec
    models: Sequence[Params]
    weights: Sequence[float]
    within: bool
    renormalise: bool
    first: int
    slots: Slots = field(init=False)
    visited: list[int] = field(init=False)
    sums: _Sums = field(init=False)

    def __post_init__(self) -> None:
        self.slots = {name: [None] * len(self.models) for name in self.spec.sizes}
        for name, size in self.spec.sizes.items():
            self.slots[name][self.first] = torch.arange(size)
        self.visited = [self.first]
        self.sums = _Sums(self.renormalise)
        self.sums.add(
            self.spec, self.models[self.first], self.weights[self.first], _slots_of(self.slots, self.first)
        )

    def merged(self) -> Params:
        """The zipped-in models averaged in their slots. Pairs across only keep every slot where it
        was, so the sums grow by one model a step; a slot joined within moves units of the models
        before, whose sums are then taken again."""
        if not self.within:
            return self.sums.merged(self.models[self.first])
        sums = _Sums(self.renormalise)
        for m in self.visited:
            sums.add(self.spec, self.models[m], self.weights[m], _slots_of(self.slots, m))
        return sums.merged(self.models[self.first])

    def add(
        self, m: int, merged: Sequence[Trace], model: Sequence[Trace]
    ) -> tuple[dict[str, dict[str, int]], int]:
        """Zip model ``m`` in from the traces of the current merge and of ``m`` on the same robots;
        returns the slots of each kind per permutation and the bytes of the robots' moments."""
        kinds, sent = {}, 0
        for name, size in self.spec.sizes.items():
            corr, moments = _pooled_correlation(
                [t.units.get(name) for t in merged], [t.units.get(name) for t in model], name
            )
            sent += moments
            kinds[name] = _rezip(self.slots[name], self.visited, m, _clusters(corr, size, self.within), size)
        self.visited.append(m)
        if not self.within:
            self.sums.add(self.spec, self.models[m], self.weights[m], _slots_of(self.slots, m))
        return kinds, sent


def _pooled_correlation(
    merged: Sequence[list[torch.Tensor] | None], model: Sequence[list[torch.Tensor] | None], name: str
) -> tuple[np.ndarray, int]:
    """The ``(2H, 2H)`` correlation of the merge's and the model's units over every robot's samples
    (their signals averaged), and the bytes of the moments the robots send (float32)."""
    total: list[tuple[float, torch.Tensor, torch.Tensor]] = []
    sent = 0
    for a, b in zip(merged, model, strict=True):
        if a is None or b is None:
            raise MergeInputError(f"a probe gives no activations for permutation {name!r}")
        for j, (sa, sb) in enumerate(zip(a, b, strict=True)):
            x = torch.cat([sa.double(), sb.double()], dim=1)
            count, first, second = float(len(x)), x.sum(0), x.T @ x
            sent += 4 * (1 + first.numel() + second.numel())
            if j < len(total):
                n0, f0, s0 = total[j]
                total[j] = (n0 + count, f0 + first, s0 + second)
            else:
                total.append((count, first, second))
    corrs = []
    for count, first, second in total:
        mean = first / max(count, 1.0)
        cov = second / max(count, 1.0) - torch.outer(mean, mean)
        scale = torch.sqrt(torch.diag(cov).clamp_min(0.0))
        live = scale > 1e-9
        corr = cov / torch.outer(scale, scale).clamp_min(1e-18)
        corr[~live, :] = 0.0  # a constant unit correlates with nothing
        corr[:, ~live] = 0.0
        corrs.append(corr)
    return (torch.stack(corrs).mean(0)).numpy(), sent


def _clusters(corr: np.ndarray, size: int, within: bool) -> list[list[int]]:
    """The ``2 size`` features (the merge's slots first, then the model's units) grouped into
    ``size`` clusters: the two most similar clusters joined first, their similarity the mean
    correlation of their members (average linkage), until ``size`` remain. ``within=False``: pairs
    across the two only, by the exact assignment."""
    if not within:
        rows, cols = linear_sum_assignment(corr[:size, size:], maximize=True)
        return [[int(i), int(j) + size] for i, j in zip(rows, cols, strict=True)]
    n = 2 * size
    sim = corr.astype(np.float64).copy()
    np.fill_diagonal(sim, -np.inf)
    counts = np.ones(n)
    members: list[list[int]] = [[i] for i in range(n)]
    alive = np.ones(n, dtype=bool)
    for _ in range(size):
        i, j = divmod(int(np.argmax(sim)), n)
        i, j = min(i, j), max(i, j)
        joined = (counts[i] * sim[i] + counts[j] * sim[j]) / (counts[i] + counts[j])
        sim[i, :], sim[:, i] = joined, joined
        sim[j, :], sim[:, j] = -np.inf, -np.inf
        sim[i, i] = -np.inf
        counts[i] += counts[j]
        members[i] += members[j]
        alive[j] = False
    return [members[i] for i in np.flatnonzero(alive)]


def _rezip(
    slots: list[torch.Tensor | None], visited: list[int], m: int, clusters: list[list[int]], size: int
) -> dict[str, int]:
    """Turn the clusters into the new slots (a cluster holding slots of the merge keeps the smallest
    of them; clusters of the model's units alone take the indices freed) and count the clusters'
    kinds: ``matched`` (the merge's and the model's), ``merge_only`` and ``model_only``."""
    old_to_new = torch.empty(size, dtype=torch.long)
    model_slot = torch.empty(size, dtype=torch.long)
    pending: list[list[int]] = []
    freed: list[int] = []
    kinds = {"matched": 0, "merge_only": 0, "model_only": 0}
    for cluster in clusters:
        olds = sorted(u for u in cluster if u < size)
        news = [u - size for u in cluster if u >= size]
        if not olds:
            pending.append(news)
            kinds["model_only"] += 1
            continue
        old_to_new[olds] = olds[0]
        freed.extend(olds[1:])
        model_slot[news] = olds[0]
        kinds["matched" if news else "merge_only"] += 1
    for news, position in zip(pending, sorted(freed), strict=True):
        model_slot[news] = position
    for v in visited:
        current = slots[v]
        assert current is not None
        slots[v] = old_to_new[current]
    slots[m] = model_slot
    return kinds


def _shared(slots: Slots, count: int) -> dict[str, float]:
    """Per permutation, the fraction of slots that hold a unit of every model."""
    out = {}
    for name, per_model in slots.items():
        size = len(per_model[0]) if per_model[0] is not None else 0
        held = torch.zeros(size, dtype=torch.long)
        for s in per_model:
            if s is not None:
                held += torch.bincount(s, minlength=size).clamp_max(1)
        out[name] = float((held == count).float().mean()) if size else 0.0
    return out


def _into_slots(
    tensor: torch.Tensor, axis: int, blocks: int, slot: torch.Tensor, average: bool
) -> torch.Tensor:
    """``tensor`` with axis ``axis`` (``blocks`` blocks of units) gathered into slots, block by block:
    each slot the sum (inputs: ZipIt!'s unmerge) or the mean (``average``, outputs: its merge) of the
    units in it."""
    size = len(slot)
    index = block_index(slot, blocks)
    out = torch.zeros_like(tensor).index_add_(axis, index, tensor)
    if average:
        counts = torch.bincount(slot, minlength=size).clamp_min(1).to(tensor.dtype).repeat(blocks)
        shape = [1] * tensor.dim()
        shape[axis] = counts.numel()
        out = out / counts.reshape(shape)
    return out


@dataclass
class _Sums:
    """Per key, the weighted sums of the zipped-in models' tensors mapped into their slots and of
    their weights: per row (``rows``) and, with ``renormalise``, per entry (``full``)."""

    renormalise: bool
    rows: dict[str, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)
    full: dict[str, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)

    def add(
        self, spec: PermutationSpec, model: Params, weight: float, slots: Mapping[str, torch.Tensor]
    ) -> None:
        """Add one model, its units in ``slots`` (permutation name -> each unit's slot)."""
        for key, value in model.items():
            t = value.double()
            rows = torch.full(t.shape, weight, dtype=torch.float64)
            full = rows.clone()
            for axis, entry in enumerate(spec.axes.get(key, (None,) * t.dim())):
                if entry is None:
                    continue
                assert isinstance(entry, AxisPerm)
                slot = slots[entry.name]
                held = (torch.bincount(slot, minlength=len(slot)) > 0).double().repeat(entry.blocks)
                shape = [1] * t.dim()
                shape[axis] = held.numel()
                t = _into_slots(t, axis, entry.blocks, slot, average=axis == 0)
                if axis == 0:
                    rows = rows * held.reshape(shape)
                    full = full * held.reshape(shape)
                elif self.renormalise:
                    full = full * held.reshape(shape)
            for sums, w in ((self.rows, rows), *(((self.full, full),) if self.renormalise else ())):
                num, den = sums.get(key, (torch.zeros_like(t), torch.zeros_like(t)))
                sums[key] = (num + w * t, den + w)

    def merged(self, like: Params) -> Params:
        """The weighted averages, in ``like``'s dtypes."""
        out: Params = {}
        for key, first in like.items():
            num, den = self.rows[key]
            value = num / den.clamp_min(1e-300)
            if self.renormalise:  # where no model holds both an entry's slots, the row's average
                full_num, full_den = self.full[key]
                value = torch.where(full_den > 0, full_num / full_den.clamp_min(1e-300), value)
            out[key] = value.to(first.dtype)
        return out


def _slots_of(slots: Slots, m: int) -> dict[str, torch.Tensor]:
    """Model ``m``'s slots per permutation (it must have been zipped in)."""
    out = {}
    for name, per_model in slots.items():
        slot = per_model[m]
        assert slot is not None
        out[name] = slot
    return out
