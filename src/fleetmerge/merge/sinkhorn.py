"""Log-domain Sinkhorn normalisation with a backward pass by implicit differentiation.

``sinkhorn(logits)`` maps free logits ``X`` of shape ``(n, n)`` to a doubly stochastic matrix
``P = exp((X - f 1ᵀ - 1 gᵀ) / τ)``. Its gradient is taken at the fixed point (Peña et al. 2023;
Eisenberger et al. 2022) instead of through the unrolled iterations: differentiating the row and
column constraints gives, for an upstream gradient ``G`` and ``M = G ∘ P``,

    [I  P ] [a]   [M 1 ]
    [Pᵀ I ] [b] = [Mᵀ1],        dL/dX = (M - P ∘ (a 1ᵀ + 1 bᵀ)) / τ,

solved through the ``n × n`` Schur complement ``(I - PᵀP) b = Mᵀ1 - Pᵀ M 1`` (its one-dimensional
null space, the gauge ``a + t, b - t``, is removed by adding ``11ᵀ/n``). The forward runs without
autograd, so memory does not grow with the number of iterations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch


@dataclass
class SinkhornWarmStart:
    """The column potential of the last call, to start the next one from (logits that change a
    little between optimiser steps converge in a few iterations instead of ``iters``)."""

    g: torch.Tensor | None = None
    iterations: list[int] = field(default_factory=list)
    """Iterations each call took (diagnostics)."""


def _sinkhorn_log(
    logits: torch.Tensor,
    tau: float,
    iters: int,
    warm: SinkhornWarmStart | None = None,
    tol: float = 0.0,
) -> torch.Tensor:
    """``log P = X/τ - f 1ᵀ - 1 gᵀ`` after ``iters`` row/column normalisation pairs (fewer when the
    row potential ``f`` moves by less than ``tol`` in one pair), in the dual (potential) form."""
    scaled = logits / tau
    g = warm.g if warm is not None and warm.g is not None and warm.g.shape[0] == logits.shape[0] else None
    if g is None:
        g = torch.zeros(logits.shape[1], dtype=logits.dtype, device=logits.device)
    f: torch.Tensor | None = None
    done = iters
    for it in range(iters):
        f_new = torch.logsumexp(scaled - g[None, :], dim=1)
        g = torch.logsumexp(scaled - f_new[:, None], dim=0)
        converged = f is not None and tol > 0 and float((f_new - f).abs().max()) < tol
        f = f_new
        if converged:
            done = it + 1
            break
    if warm is not None:
        warm.g = g.detach()
        warm.iterations.append(done)
    assert f is not None
    return scaled - f[:, None] - g[None, :]


def sinkhorn_unrolled(logits: torch.Tensor, tau: float = 1.0, iters: int = 20) -> torch.Tensor:
    """Sinkhorn with gradients by plain autograd through every iteration (for tests and ablations)."""
    return _sinkhorn_log(logits, tau, iters).exp()


class _ImplicitSinkhorn(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, logits: torch.Tensor, tau: float, iters: int, warm: SinkhornWarmStart | None, tol: float
    ) -> torch.Tensor:
        with torch.no_grad():
            p = _sinkhorn_log(logits, tau, iters, warm, tol).exp()
        ctx.save_for_backward(p)
        ctx.tau = tau
        return p

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None, None, None]:
        (p,) = ctx.saved_tensors
        return implicit_grad(p, grad, ctx.tau).to(grad.dtype), None, None, None, None


def implicit_grad(p: torch.Tensor, grad: torch.Tensor, tau: float) -> torch.Tensor:
    """``dL/dX`` at the Sinkhorn fixed point ``p`` for upstream gradient ``grad`` (both ``(n, n)``)."""
    p64, g64 = p.double(), grad.double()
    n = p64.shape[0]
    m = g64 * p64
    row, col = m.sum(dim=1), m.sum(dim=0)
    eye = torch.eye(n, dtype=torch.float64, device=p.device)
    schur = eye - p64.T @ p64 + torch.full_like(eye, 1.0 / n)
    b = torch.linalg.solve(schur, col - p64.T @ row)
    a = row - p64 @ b
    return (m - p64 * (a[:, None] + b[None, :])) / tau


def sinkhorn(
    logits: torch.Tensor,
    tau: float = 1.0,
    iters: int = 20,
    *,
    warm: SinkhornWarmStart | None = None,
    tol: float = 0.0,
) -> torch.Tensor:
    """The doubly stochastic matrix of ``logits`` ``(n, n)``, differentiable by implicit differentiation.

    Args:
        logits: free parameters, shape ``(n, n)``.
        tau: temperature; smaller is closer to a hard permutation.
        iters: row/column normalisation pairs at most (20 as in Peña et al.).
        warm: start from (and update) the potential of a previous call on similar logits.
        tol: stop early once the row potential moves by less than this in one pair (0: always
            ``iters``); columns are exactly normalised, rows to within about ``tol``.
    """
    if logits.dim() != 2 or logits.shape[0] != logits.shape[1]:
        raise ValueError(f"sinkhorn needs a square (n, n) matrix, got shape {tuple(logits.shape)}")
    if tau <= 0:
        raise ValueError(f"tau must be positive, got {tau}")
    if iters < 1 or tol < 0:
        raise ValueError(f"iters must be >= 1 and tol >= 0, got iters={iters}, tol={tol}")
    out: torch.Tensor = _ImplicitSinkhorn.apply(logits, tau, iters, warm, tol)
    return out
