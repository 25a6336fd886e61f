"""Permutation specs as data, and the hard permutations that act on state dicts.

A :class:`PermutationSpec` says, for every key of a model's ``state_dict``, which permutation (if
any) acts on each axis of that tensor. An axis entry is ``None`` (never permuted) or an
:class:`AxisPerm` naming a permutation and the number of gate *blocks* the axis is made of: an LSTM's
``weight_ih_l0`` has ``4 * H`` rows ``[i, f, g, o]``, each block of ``H`` rows permuted by the same
``P``, so its row axis is ``AxisPerm("lstm.l0", blocks=4)``.

Direction convention, used everywhere in fleetmerge: a permutation is a ``LongTensor`` ``p`` of
shape ``(n,)`` and applying it to an axis is ``w.index_select(axis, p)`` (block by block), i.e. the
new unit ``j`` is the old unit ``p[j]``. Producers (rows) and consumers (input columns) of a hidden
layer are indexed by the same ``p``, which is what keeps the network's function unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

Params = dict[str, torch.Tensor]
Perms = dict[str, torch.Tensor]


class SpecError(ValueError):
    """A permutation spec does not fit the model or parameters it is used with."""


@dataclass(frozen=True)
class AxisPerm:
    """One permuted axis: ``blocks`` consecutive blocks, each permuted by permutation ``name``."""

    name: str
    blocks: int = 1


AxisEntry = AxisPerm | None


@dataclass(frozen=True)
class PermutationSpec:
    """Which permutation acts on which axis of which parameter.

    Attributes:
        sizes: permutation name -> number of units ``n`` it permutes.
        axes: state-dict key -> one entry per tensor axis (``None`` or :class:`AxisPerm`). Every key
            of the model appears, unpermuted ones with all-``None`` entries, so a missing key fails
            loudly instead of being silently averaged.
    """

    sizes: Mapping[str, int]
    axes: Mapping[str, tuple[AxisEntry, ...]]
    perm_to_axes: Mapping[str, tuple[tuple[str, int], ...]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        inverse: dict[str, list[tuple[str, int]]] = {name: [] for name in self.sizes}
        for key, entries in self.axes.items():
            for axis, entry in enumerate(entries):
                if entry is None:
                    continue
                if entry.name not in inverse:
                    raise SpecError(f"{key!r} axis {axis} names unknown permutation {entry.name!r}")
                if entry.blocks < 1:
                    raise SpecError(f"{key!r} axis {axis}: blocks must be >= 1, got {entry.blocks}")
                inverse[entry.name].append((key, axis))
        unused = [name for name, where in inverse.items() if not where]
        if unused:
            raise SpecError(f"permutations {unused} act on no parameter")
        object.__setattr__(self, "perm_to_axes", {name: tuple(where) for name, where in inverse.items()})

    @property
    def perm_names(self) -> tuple[str, ...]:
        return tuple(self.sizes)

    def restrict(self, keys: set[str] | frozenset[str]) -> PermutationSpec:
        """The spec on a subset of keys (permutations that then act on nothing are dropped)."""
        axes = {k: v for k, v in self.axes.items() if k in keys}
        used = {e.name for entries in axes.values() for e in entries if e is not None}
        return PermutationSpec({n: s for n, s in self.sizes.items() if n in used}, axes)


def validate_spec(spec: PermutationSpec, params: Mapping[str, torch.Tensor]) -> None:
    """Check that ``spec`` describes exactly the tensors in ``params``.

    Raises:
        SpecError: naming the key: keys missing on either side, wrong number of axes, or an axis
            whose length is not ``blocks * size`` of its permutation.
    """
    missing = sorted(set(spec.axes) - set(params))
    extra = sorted(set(params) - set(spec.axes))
    if missing or extra:
        raise SpecError(
            f"spec and parameters disagree: keys only in the spec {missing}, keys only in the "
            f"parameters {extra}; rebuild the spec with spec_for(model) for this model"
        )
    for key, entries in spec.axes.items():
        shape = tuple(params[key].shape)
        if len(entries) != len(shape):
            raise SpecError(f"{key!r}: spec has {len(entries)} axes, tensor has shape {shape}")
        for axis, entry in enumerate(entries):
            if entry is not None and shape[axis] != entry.blocks * spec.sizes[entry.name]:
                raise SpecError(
                    f"{key!r} axis {axis} has length {shape[axis]}, but permutation "
                    f"{entry.name!r} ({spec.sizes[entry.name]} units) x {entry.blocks} blocks "
                    f"needs {entry.blocks * spec.sizes[entry.name]}"
                )


def block_index(perm: torch.Tensor, blocks: int) -> torch.Tensor:
    """Expand a permutation of ``n`` units to an index over ``blocks * n`` entries, block by block."""
    n = perm.numel()
    offsets = torch.arange(blocks, device=perm.device).unsqueeze(1) * n
    return (offsets + perm.unsqueeze(0)).reshape(-1)


def permute_tensor(
    tensor: torch.Tensor, entries: tuple[AxisEntry, ...], perms: Mapping[str, torch.Tensor]
) -> torch.Tensor:
    """Apply ``perms`` to every permuted axis of one tensor."""
    out = tensor
    for axis, entry in enumerate(entries):
        if entry is None:
            continue
        index = block_index(perms[entry.name].to(out.device), entry.blocks)
        out = out.index_select(axis, index)
    return out


def apply_permutation(
    spec: PermutationSpec, perms: Mapping[str, torch.Tensor], params: Mapping[str, torch.Tensor]
) -> Params:
    """Return ``params`` with every permutation applied (new unit ``j`` = old unit ``perms[name][j]``).

    The result computes the same function as ``params``; its hidden state is permuted by the same
    ``perms`` (``h_new[..., j] = h_old[..., perms[name][j]]``).
    """
    missing = [name for name in spec.sizes if name not in perms]
    if missing:
        raise SpecError(f"no permutation given for {missing}")
    unknown = sorted(set(params) - set(spec.axes))
    if unknown:
        raise SpecError(f"parameters {unknown} are not in the spec; rebuild it with spec_for(model)")
    return {key: permute_tensor(value, spec.axes[key], perms) for key, value in params.items()}


def identity_perms(spec: PermutationSpec, device: torch.device | str = "cpu") -> Perms:
    """The identity permutation for every permutation of ``spec``."""
    return {name: torch.arange(n, device=device) for name, n in spec.sizes.items()}


def moved_fraction(perms: Perms) -> float:
    """The fraction of units that ``perms`` move (0 for the identity)."""
    units = sum(len(p) for p in perms.values())
    moved = sum(int((p != torch.arange(len(p), device=p.device)).sum()) for p in perms.values())
    return moved / max(units, 1)


def random_perms(spec: PermutationSpec, generator: torch.Generator | None = None) -> Perms:
    """Uniformly random permutations, reproducible through ``generator``."""
    return {name: torch.randperm(n, generator=generator) for name, n in spec.sizes.items()}


def inverse_perms(perms: Mapping[str, torch.Tensor]) -> Perms:
    """``q`` with ``apply(q, apply(p, θ)) == θ``, i.e. ``p[q] == q[p] == arange``."""
    return {name: torch.argsort(p) for name, p in perms.items()}


def compose_perms(first: Mapping[str, torch.Tensor], then: Mapping[str, torch.Tensor]) -> Perms:
    """One permutation equal to applying ``first`` and then ``then``: ``first[then]``."""
    return {name: first[name][then[name]] for name in first}


def is_identity(perms: Mapping[str, torch.Tensor]) -> bool:
    """True when every permutation is the identity."""
    return all(bool(torch.equal(p, torch.arange(p.numel(), device=p.device))) for p in perms.values())
