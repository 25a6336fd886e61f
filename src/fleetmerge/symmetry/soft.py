"""Soft (doubly stochastic) permutations acting on state dicts, for differentiable alignment.

A soft permutation of ``n`` units is a matrix ``S`` of shape ``(n, n)``; it acts on an axis as
``new[j] = sum_k S[j, k] * old[k]`` (block by block). The hard permutation ``p`` of
:mod:`fleetmerge.symmetry.spec` is the special case ``S[j, p[j]] = 1``, so both agree.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from fleetmerge.symmetry.spec import AxisEntry, Params, PermutationSpec


def soft_permute_axis(
    tensor: torch.Tensor, axis: int, soft: torch.Tensor, blocks: int, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """Apply ``soft`` ``(n, n)`` to ``blocks`` blocks of ``n`` entries along ``axis``.

    ``dtype``: compute the product in this dtype (e.g. bfloat16 where the CPU has matrix units)
    and return ``tensor``'s dtype.
    """
    n = soft.shape[0]
    out_dtype = tensor.dtype
    if dtype is not None and dtype != tensor.dtype:
        tensor, soft = tensor.to(dtype), soft.to(dtype)
    if axis == tensor.dim() - 1:  # no transposed copies: (..., blocks, n) @ Sᵀ
        lead = tensor.shape[:-1]
        mixed = tensor.reshape(*lead, blocks, n) @ soft.T
        return mixed.reshape(*lead, blocks * n).to(out_dtype)
    moved = tensor.movedim(axis, 0)
    rest = moved.shape[1:]
    # one plain (n, n) @ (n, rest) product when there is one block, else (n, n) @ (blocks, n, rest)
    grouped = moved.reshape(n, -1) if blocks == 1 else moved.reshape(blocks, n, -1)
    mixed = torch.matmul(soft, grouped)
    return mixed.reshape(blocks * n, *rest).movedim(0, axis).to(out_dtype)


def soft_permute_tensor(
    tensor: torch.Tensor,
    entries: tuple[AxisEntry, ...],
    soft: Mapping[str, torch.Tensor],
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Apply the soft permutations of one tensor's permuted axes."""
    out = tensor
    for axis, entry in enumerate(entries):
        if entry is not None:
            out = soft_permute_axis(out, axis, soft[entry.name], entry.blocks, dtype)
    return out


def apply_soft_permutation(
    spec: PermutationSpec,
    soft: Mapping[str, torch.Tensor],
    params: Mapping[str, torch.Tensor],
    dtype: torch.dtype | None = None,
) -> Params:
    """``params`` with every soft permutation applied; differentiable in ``soft``.

    ``dtype``: compute the products in this dtype (``params`` may already be in it); the permuted
    tensors come back in the soft matrices' dtype. Unpermuted tensors are returned as they are.
    """
    if dtype is None:
        return {key: soft_permute_tensor(value, spec.axes[key], soft) for key, value in params.items()}
    cast = {name: s.to(dtype) for name, s in soft.items()}
    out: Params = {}
    for key, value in params.items():
        entries = spec.axes[key]
        if all(e is None for e in entries):
            out[key] = value
            continue
        result_dtype = soft[next(e.name for e in entries if e is not None)].dtype
        out[key] = soft_permute_tensor(value.to(dtype), entries, cast).to(result_dtype)
    return out


def perm_to_matrix(perm: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The ``(n, n)`` 0/1 matrix ``S`` with ``S[j, perm[j]] = 1``."""
    n = perm.numel()
    out = torch.zeros(n, n, dtype=dtype, device=perm.device)
    out[torch.arange(n, device=perm.device), perm] = 1
    return out


def _soft_axis_grad(upstream: torch.Tensor, before: torch.Tensor, axis: int, blocks: int) -> torch.Tensor:
    """``d<upstream, S ×_axis before>/dS`` for ``S`` acting on ``blocks`` blocks along ``axis``."""
    n = before.shape[axis] // blocks
    if axis == before.dim() - 1:  # sum over every leading index and block: one (n, M) @ (M, n)
        return upstream.reshape(-1, n).T @ before.reshape(-1, n)
    up, bf = upstream.movedim(axis, 0), before.movedim(axis, 0)
    if blocks == 1:
        return up.reshape(n, -1) @ bf.reshape(n, -1).T
    return (up.reshape(blocks, n, -1) @ bf.reshape(blocks, n, -1).transpose(1, 2)).sum(dim=0)


class SoftDistance:
    """``Σ_k |S(params)_k - target_k|²`` over the permuted tensors, and its gradient in each soft matrix.

    The same value and gradient as autograd through :func:`apply_soft_permutation` (a test checks
    it), without building a graph: each tensor's chain of axis products is kept and walked back
    once, every product in ``dtype`` with no casts between the axes. Built once per alignment:
    ``params`` and ``target`` are cast to ``dtype`` and stored *unit-major* — a leading axis of
    ``blocks`` gate blocks of ``n`` units, ``(blocks·n, ...)``, is kept as ``(n, blocks, ...)``, the
    same entries in another order, which the distance does not see — so that every product is
    one plain matrix multiplication.
    """

    def __init__(
        self,
        spec: PermutationSpec,
        params: Mapping[str, torch.Tensor],
        target: Mapping[str, torch.Tensor],
        dtype: torch.dtype | None = None,
    ) -> None:
        self.dtype = dtype
        self.items: list[tuple[torch.Tensor, torch.Tensor, list[tuple[int, str, int]]]] = []
        for key, entries in spec.axes.items():
            if all(e is None for e in entries):
                continue
            value, goal = params[key], target[key]
            if dtype is not None:
                value, goal = value.to(dtype), goal.to(dtype)
            steps = [(axis, e.name, e.blocks) for axis, e in enumerate(entries) if e is not None]
            first = entries[0]
            if first is not None and first.blocks > 1:
                value, goal = self._unit_major(value, first.blocks), self._unit_major(goal, first.blocks)
                steps = [(0, first.name, 1)] + [(axis + 1, name, b) for axis, name, b in steps[1:]]
            self.items.append((value, goal, steps))

    @staticmethod
    def _unit_major(x: torch.Tensor, blocks: int) -> torch.Tensor:
        n = x.shape[0] // blocks
        return x.reshape(blocks, n, *x.shape[1:]).movedim(0, 1).contiguous()

    def __call__(
        self, soft: Mapping[str, torch.Tensor], value: bool = True
    ) -> tuple[float | None, dict[str, torch.Tensor]]:
        """The distance (``None`` unless ``value``) and its gradient in each of ``soft``'s matrices."""
        cast = {name: s.to(self.dtype) if self.dtype is not None else s for name, s in soft.items()}
        grads: dict[str, torch.Tensor] = {}
        total = 0.0
        for params, target, steps in self.items:
            chain = [params]
            for axis, name, blocks in steps:
                chain.append(soft_permute_axis(chain[-1], axis, cast[name], blocks))
            residual = chain[-1] - target
            if value:
                accumulate = torch.float64 if residual.dtype == torch.float64 else torch.float32
                total += float(torch.linalg.vector_norm(residual, dtype=accumulate)) ** 2
            upstream = residual
            for j in range(len(steps) - 1, -1, -1):
                axis, name, blocks = steps[j]
                grad = _soft_axis_grad(upstream, chain[j], axis, blocks).to(soft[name].dtype)
                grads[name] = grad if name not in grads else grads[name] + grad
                if j > 0:
                    upstream = soft_permute_axis(upstream, axis, cast[name].T, blocks)
        out = {name: 2.0 * grads[name] for name in soft}
        return (total if value else None), out
