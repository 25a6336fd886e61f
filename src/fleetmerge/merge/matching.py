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

from fleetmerge.symmetry.spec import AxisPerm, Perms, PermutationSpec, identity_perms, permute_tensor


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


def local_objective(
    spec: PermutationSpec,
    name: str,
    reference: Mapping[str, torch.Tensor],
    other: Mapping[str, torch.Tensor],
    perms: Mapping[str, torch.Tensor],
) -> float:
    """The part of the exact objective that depends on permutation ``name``."""
    keys = {key for key, _ in spec.perm_to_axes[name]}
    return sum(
        float((reference[k].double() * permute_tensor(other[k].double(), spec.axes[k], perms)).sum())
        for k in keys
    )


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
        other: Mapping[str, torch.Tensor],
        perms: dict[str, torch.Tensor],
    ) -> None:
        self.spec, self.reference, self.other, self.perms = spec, reference, other, perms
        self.permuted = {k: permute_tensor(other[k], spec.axes[k], perms) for k in spec.axes}
        self.permuted32 = {k: v.float() for k, v in self.permuted.items()}
        self.reference32 = {k: reference[k].float() for k in spec.axes}
        self.linear: dict[str, list[tuple[str, int]]] = {}
        self.quadratic: dict[str, list[tuple[str, int]]] = {}
        for name, where in spec.perm_to_axes.items():
            twice = {key for key, _ in where if sum(key == k for k, _ in where) > 1}
            self.linear[name] = [(k, a) for k, a in where if k not in twice]
            self.quadratic[name] = [(k, a) for k, a in where if k in twice]

    def _blocks_of(self, tensors: Mapping[str, torch.Tensor], key: str, axis: int) -> torch.Tensor:
        entry = self.spec.axes[key][axis]
        assert entry is not None
        return _blocks(tensors[key], axis, entry.blocks)

    def matrix(self, name: str) -> torch.Tensor:
        """The float32 assignment matrix of ``name`` at the current permutations (columns = units of
        ``other``; the quadratic terms linearised at the current permutation)."""
        n = self.spec.sizes[name]
        total = torch.zeros(n, n)
        for key, axis in (*self.linear[name], *self.quadratic[name]):
            ref = self._blocks_of(self.reference32, key, axis)
            total += torch.einsum("bjr,bkr->jk", ref, self._blocks_of(self.permuted32, key, axis))
        return total[:, torch.argsort(self.perms[name])]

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
            base = float((self.reference[key] * self.permuted[key]).sum())
            gain = float((ref[:, rows] * (now[:, source] - now[:, rows])).sum())
            before, after = before + base, after + base + gain
        keys = {key for key, _ in self.quadratic[name]}
        trial = {**self.perms, name: candidate}
        for key in keys:
            before += float((self.reference[key] * self.permuted[key]).sum())
            moved = permute_tensor(self.other[key], self.spec.axes[key], trial)
            after += float((self.reference[key] * moved).sum())
        return before, after

    def accept(self, name: str, perm: torch.Tensor) -> None:
        self.perms[name] = perm
        for key in {key for key, _ in self.spec.perm_to_axes[name]}:
            self.permuted[key] = permute_tensor(self.other[key], self.spec.axes[key], self.perms)
            self.permuted32[key] = self.permuted[key].float()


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
    """
    cpu_ref = {
        k: v.detach().cpu().double() if v.is_floating_point() else v.cpu() for k, v in reference.items()
    }
    cpu_other = {k: v.detach().cpu().double() if v.is_floating_point() else v.cpu() for k, v in other.items()}
    if init_perms is None:
        init_perms = greedy_init(spec, cpu_ref, cpu_other)
    perms = {k: v.clone().cpu() for k, v in init_perms.items()}
    rng = np.random.default_rng(seed)
    names = list(spec.sizes)
    if history is not None:
        history.append(matching_objective(spec, cpu_ref, cpu_other, perms))
    matcher = _Matcher(spec, cpu_ref, cpu_other, perms)
    for _ in range(max_iter):
        improved = False
        for index in rng.permutation(len(names)):
            name = names[index]
            candidate = _solve(matcher.matrix(name))
            if torch.equal(candidate, perms[name]):
                continue
            before, after = matcher.objectives(name, candidate)
            if after > before + tol * (1.0 + abs(before)):
                matcher.accept(name, candidate)
                improved = True
                if history is not None:
                    history.append(matching_objective(spec, cpu_ref, cpu_other, perms))
        if not improved:
            break
    return perms
