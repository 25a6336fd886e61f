"""Git Re-Basin weight matching with exact linear assignment, made safe for recurrent layers.

The objective is the inner product ``sum_key <reference[key], apply(perms, other)[key]>``. Coordinate
descent solves one permutation at a time with ``scipy.optimize.linear_sum_assignment`` on its linear
part, holding every other axis at its current permutation. A recurrent ``weight_hh`` carries the
same permutation on both axes, which makes the true objective quadratic in that permutation: the
linear step is only an approximation there, so a new permutation is kept only if the exact
objective improves. The objective therefore never decreases.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from fleetmerge.symmetry.spec import (
    AxisPerm,
    Perms,
    PermutationSpec,
    block_index,
    identity_perms,
    permute_tensor,
)


def _units_first(tensor: torch.Tensor, axis: int, blocks: int) -> torch.Tensor:
    """Reshape so that rows are the ``n`` units of ``axis``: ``(n, blocks * rest)``."""
    moved = tensor.movedim(axis, 0)
    n = moved.shape[0] // blocks
    return moved.reshape(blocks, n, -1).transpose(0, 1).reshape(n, -1)


def _permute_except(
    tensor: torch.Tensor, entries: tuple[AxisPerm | None, ...], skip: int, perms: Mapping[str, torch.Tensor]
) -> torch.Tensor:
    kept = tuple(None if axis == skip else entry for axis, entry in enumerate(entries))
    return permute_tensor(tensor, kept, perms)


def assignment_matrix(
    spec: PermutationSpec,
    name: str,
    reference: Mapping[str, torch.Tensor],
    other: Mapping[str, torch.Tensor],
    perms: Mapping[str, torch.Tensor],
    known: set[str] | None = None,
) -> torch.Tensor:
    """``A[j, k]`` = gain of placing unit ``k`` of ``other`` at position ``j``, shape ``(n, n)``.

    With ``known``, only tensors whose other permuted axes all belong to ``known`` contribute.
    """
    n = spec.sizes[name]
    total = torch.zeros(n, n, dtype=torch.float64)
    for key, axis in spec.perm_to_axes[name]:
        entries = spec.axes[key]
        entry = entries[axis]
        assert entry is not None
        others = {e.name for i, e in enumerate(entries) if e is not None and i != axis}
        if known is not None and not others <= known:
            continue
        ref = _units_first(reference[key].double(), axis, entry.blocks)
        oth = _units_first(_permute_except(other[key].double(), entries, axis, perms), axis, entry.blocks)
        total += ref @ oth.T
    return total


def _blocks(tensor: torch.Tensor, axis: int, blocks: int) -> torch.Tensor:
    """A view ``(blocks, n, rest)`` of ``tensor`` with the units of ``axis`` in the middle."""
    moved = tensor.movedim(axis, 0)
    return moved.reshape(blocks, moved.shape[0] // blocks, -1)


class _Matcher:
    """Coordinate-descent state for one ``(reference, other)`` pair (float64 tensors).

    Keeps ``other`` permuted by the current permutations, so that an assignment matrix is one
    product per tensor (``B = ref · permuted^T``, then ``A = B[:, π^-1]``), computed in float32:
    it only proposes a candidate. Whether the candidate is kept is decided in float64 and exactly:
    terms linear in the permutation contribute ``sum_j A[j, cand_j] - A[j, π_j]`` (only the rows
    that change, each a dot product), and tensors on which the permutation acts twice
    (``weight_hh``) are evaluated with the candidate applied.
    """

    def __init__(
        self,
        spec: PermutationSpec,
        reference: Mapping[str, torch.Tensor],
        permuted: Mapping[str, torch.Tensor],
        perms: dict[str, torch.Tensor],
    ) -> None:
        """``permuted``: the other model with ``perms`` already applied (any float dtype)."""
        self.spec, self.perms = spec, perms
        keys = list(spec.axes)
        self.reference = {k: reference[k].double() for k in keys}
        self.reference32 = {k: reference[k].float() for k in keys}
        self.permuted = {k: permuted[k].double() for k in keys}
        self.permuted32 = {k: permuted[k].float() for k in keys}
        self.inner = {k: float((self.reference[k] * self.permuted[k]).sum()) for k in keys}
        self.linear: dict[str, list[tuple[str, int]]] = {}
        self.quadratic: dict[str, list[tuple[str, int]]] = {}
        self.related: dict[str, tuple[str, ...]] = {}
        for name, where in spec.perm_to_axes.items():
            twice = {key for key, _ in where if sum(key == k for k, _ in where) > 1}
            self.linear[name] = [(k, a) for k, a in where if k not in twice]
            self.quadratic[name] = [(k, a) for k, a in where if k in twice]
            names = {e.name for key, _ in where for e in spec.axes[key] if e is not None}
            self.related[name] = tuple(sorted(names))
        # Versions of the permutations (bumped when one is kept): a term of an assignment matrix
        # depends only on the permutations of the tensor's other axes, so it is recomputed only
        # when one of them changed, and a permutation whose matrix cannot have changed since its
        # last proposal is not proposed again.
        self.version = dict.fromkeys(spec.sizes, 0)
        self.terms: dict[tuple[str, int], tuple[tuple[int, ...], torch.Tensor]] = {}
        self.proposed: dict[str, tuple[int, ...]] = {}

    def _repermute(self, tensor: torch.Tensor, key: str, name: str, candidate: torch.Tensor) -> torch.Tensor:
        """``tensor`` (permuted by the current permutations) with ``name`` changed to ``candidate``."""
        relative = torch.argsort(self.perms[name])[candidate]
        for axis, entry in enumerate(self.spec.axes[key]):
            if entry is not None and entry.name == name:
                tensor = tensor.index_select(axis, block_index(relative, entry.blocks))
        return tensor

    def _blocks_of(self, tensors: Mapping[str, torch.Tensor], key: str, axis: int) -> torch.Tensor:
        entry = self.spec.axes[key][axis]
        assert entry is not None
        return _blocks(tensors[key], axis, entry.blocks)

    def stale(self, name: str) -> bool:
        """False when ``name``'s matrix is the one it was last proposed from (nothing to gain)."""
        return self.proposed.get(name) != tuple(self.version[m] for m in self.related[name])

    def matrix(self, name: str) -> torch.Tensor:
        """The float32 assignment matrix of ``name`` at the current permutations (columns = units of
        ``other``; the quadratic terms linearised at the current permutation)."""
        n = self.spec.sizes[name]
        total = torch.zeros(n, n)
        inverse: torch.Tensor | None = None
        for key, axis in (*self.linear[name], *self.quadratic[name]):
            entries = self.spec.axes[key]
            deps = tuple(self.version[e.name] for i, e in enumerate(entries) if e is not None and i != axis)
            cached = self.terms.get((key, axis))
            if cached is None or cached[0] != deps:
                if inverse is None:
                    inverse = torch.argsort(self.perms[name])
                ref = self._blocks_of(self.reference32, key, axis)
                term = torch.einsum("bjr,bkr->jk", ref, self._blocks_of(self.permuted32, key, axis))
                cached = self.terms[(key, axis)] = (deps, term[:, inverse])
            total += cached[1]
        self.proposed[name] = tuple(self.version[m] for m in self.related[name])
        return total

    def objectives(self, name: str, candidate: torch.Tensor) -> tuple[float, float]:
        """The exact (float64) part of the objective that depends on ``name``: now, and with
        ``name = candidate``."""
        current = self.perms[name]
        before = after = 0.0
        rows = torch.nonzero(candidate != current).squeeze(1)
        source = torch.argsort(current)[candidate[rows]]  # where unit candidate[j] sits now
        for key, axis in self.linear[name]:
            ref = self._blocks_of(self.reference, key, axis)
            now = self._blocks_of(self.permuted, key, axis)
            base = self.inner[key]
            gain = float((ref[:, rows] * (now[:, source] - now[:, rows])).sum())
            before, after = before + base, after + base + gain
        for key in {key for key, _ in self.quadratic[name]}:
            before += self.inner[key]
            moved = self._repermute(self.permuted[key], key, name, candidate)
            after += float((self.reference[key] * moved).sum())
        return before, after

    def accept(self, name: str, perm: torch.Tensor) -> None:
        for key in {key for key, _ in self.spec.perm_to_axes[name]}:
            self.permuted[key] = self._repermute(self.permuted[key], key, name, perm)
            self.permuted32[key] = self._repermute(self.permuted32[key], key, name, perm)
            self.inner[key] = float((self.reference[key] * self.permuted[key]).sum())
        self.perms[name] = perm
        self.version[name] += 1


def matching_objective(
    spec: PermutationSpec,
    reference: Mapping[str, torch.Tensor],
    other: Mapping[str, torch.Tensor],
    perms: Mapping[str, torch.Tensor],
) -> float:
    """The exact weight-matching objective ``sum_key <reference, apply(perms, other)>``."""
    return sum(
        float((reference[k].double() * permute_tensor(other[k].double(), spec.axes[k], perms)).sum())
        for k in spec.axes
        if reference[k].is_floating_point()
    )


def _solve(matrix: torch.Tensor) -> torch.Tensor:
    rows, cols = linear_sum_assignment(matrix.numpy(), maximize=True)
    perm = np.empty_like(cols)
    perm[rows] = cols
    return torch.from_numpy(perm).long()


def greedy_init(
    spec: PermutationSpec, reference: Mapping[str, torch.Tensor], other: Mapping[str, torch.Tensor]
) -> Perms:
    """Permutations solved one by one in the spec's (input-to-output) order.

    Each uses only the tensors whose other axes are already solved, so the first layer is matched
    on its raw input weights and every later one on weights whose inputs are already aligned; the
    recurrent ``weight_hh`` (same permutation on both axes) waits for coordinate descent.
    """
    perms = identity_perms(spec)
    known: set[str] = set()
    for name in spec.sizes:
        matrix = assignment_matrix(spec, name, reference, other, perms, known)
        if bool(matrix.abs().sum() > 0):
            perms[name] = _solve(matrix)
        known.add(name)
    return perms


def weight_matching(
    spec: PermutationSpec,
    reference: Mapping[str, torch.Tensor],
    other: Mapping[str, torch.Tensor],
    *,
    init_perms: Mapping[str, torch.Tensor] | None = None,
    max_iter: int = 100,
    seed: int = 0,
    tol: float = 1e-9,
    history: list[float] | None = None,
    permuted: Mapping[str, torch.Tensor] | None = None,
) -> Perms:
    """Permutations ``perms`` such that ``apply_permutation(spec, perms, other)`` is aligned to ``reference``.

    Args:
        spec: the models' permutation spec.
        reference, other: state dicts of the same architecture (CPU tensors).
        init_perms: where coordinate descent starts; by default :func:`greedy_init`.
        max_iter: sweeps over all permutations at most.
        seed: order in which permutations are visited in each sweep.
        tol: a new permutation is kept only if it raises the exact objective by more than
            ``tol * (1 + |objective|)``.
        history: if given, the exact objective at the start and after every kept step is appended.
        permuted: ``apply_permutation(spec, init_perms, other)`` if the caller has it (saves a copy).
    """
    ref32 = {k: v.detach().cpu() for k, v in reference.items()}
    other32 = {k: v.detach().cpu() for k, v in other.items()}
    if init_perms is None:
        init_perms, permuted = greedy_init(spec, ref32, other32), None
    perms = {k: v.clone().cpu() for k, v in init_perms.items()}
    rng = np.random.default_rng(seed)
    names = list(spec.sizes)
    if history is not None:
        history.append(matching_objective(spec, ref32, other32, perms))
    if permuted is None:
        permuted = {k: permute_tensor(other32[k], spec.axes[k], perms) for k in spec.axes}
    matcher = _Matcher(spec, ref32, permuted, perms)
    for _ in range(max_iter):
        improved = False
        for index in rng.permutation(len(names)):
            name = names[index]
            if not matcher.stale(name):
                continue
            candidate = _solve(matcher.matrix(name))
            if torch.equal(candidate, perms[name]):
                continue
            before, after = matcher.objectives(name, candidate)
            if after > before + tol * (1.0 + abs(before)):
                matcher.accept(name, candidate)
                improved = True
                if history is not None:
                    history.append(matching_objective(spec, ref32, other32, perms))
        if not improved:
            break
    return perms
