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

from typing import Any

import torch


def _sinkhorn_log(logits: torch.Tensor, tau: float, iters: int) -> torch.Tensor:
    log_p = logits / tau
    for _ in range(iters):
        log_p = log_p - torch.logsumexp(log_p, dim=1, keepdim=True)
        log_p = log_p - torch.logsumexp(log_p, dim=0, keepdim=True)
    return log_p


def sinkhorn_unrolled(logits: torch.Tensor, tau: float = 1.0, iters: int = 20) -> torch.Tensor:
    """Sinkhorn with gradients by plain autograd through every iteration (for tests and ablations)."""
    return _sinkhorn_log(logits, tau, iters).exp()


class _ImplicitSinkhorn(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, logits: torch.Tensor, tau: float, iters: int) -> torch.Tensor:
        with torch.no_grad():
            p = _sinkhorn_log(logits, tau, iters).exp()
        ctx.save_for_backward(p)
        ctx.tau = tau
        return p

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        (p,) = ctx.saved_tensors
        return implicit_grad(p, grad, ctx.tau).to(grad.dtype), None, None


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


def sinkhorn(logits: torch.Tensor, tau: float = 1.0, iters: int = 20) -> torch.Tensor:
    """The doubly stochastic matrix of ``logits`` ``(n, n)``, differentiable by implicit differentiation.

    Args:
        logits: free parameters, shape ``(n, n)``.
        tau: temperature; smaller is closer to a hard permutation.
        iters: row/column normalisation pairs (20 as in Peña et al.).
    """
    if logits.dim() != 2 or logits.shape[0] != logits.shape[1]:
        raise ValueError(f"sinkhorn needs a square (n, n) matrix, got shape {tuple(logits.shape)}")
    if tau <= 0:
        raise ValueError(f"tau must be positive, got {tau}")
    out: torch.Tensor = _ImplicitSinkhorn.apply(logits, tau, iters)
    return out
