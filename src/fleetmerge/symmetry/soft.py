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
    grouped = moved.reshape(blocks, n, -1)
    mixed = torch.matmul(soft, grouped)  # (n, n) @ (blocks, n, rest)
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
