"""Log-domain Sinkhorn normalisation with a backward pass by implicit differentiation.

``sinkhorn(logits)`` maps free logits ``X`` of shape ``(n, n)`` to a doubly stochastic matrix
``P = exp((X - f 1ᵀ - 1 gᵀ) / τ)``. Its gradient is taken at the fixed point (Peña et al. 2023;
Eisenberger et al. 2022) instead of through the unrolled iterations: differentiating the row and
column constraints gives, for an upstream gradient ``G`` and ``M = G ∘ P``,

    [I  P ] [a]   [M 1 ]
    [Pᵀ I ] [b] = [Mᵀ1],        dL/dX = (M - P ∘ (a 1ᵀ + 1 bᵀ)) / τ,

solved through the ``n × n`` Schur complement ``(I - PᵀP) b = Mᵀ1 - Pᵀ M 1`` (its one-dimensional
null space, the gauge ``a + t, b - t``, is removed by adding ``11ᵀ/n``) by conjugate gradients.
The forward runs without autograd, so memory does not grow with the number of iterations.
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
    f: torch.Tensor | None = None
    """The row potential of the last call (with ``g``, the stabilised kernel of the next call)."""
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
    n = logits.shape[0]
    warm_f = warm.f if warm is not None and warm.f is not None and warm.f.shape[0] == n else None
    warm_g = warm.g if warm is not None and warm.g is not None and warm.g.shape[0] == n else None
    if warm_f is not None and warm_g is not None:
        # every pair, the first included, through the kernel stabilised at the last call's potentials
        f, g, done = _stabilised_iterations(scaled, warm_f, warm_g, iters, tol, first=True)
    else:
        g = warm_g if warm_g is not None else scaled.new_zeros(n)
        f = torch.logsumexp(scaled - g[None, :], dim=1)
        g = torch.logsumexp(scaled - f[:, None], dim=0)
        done = 1
        if iters > 1:
            f, g, more = _stabilised_iterations(scaled, f, g, iters - 1, tol)
            done += more
    if warm is not None:
        warm.g = g.detach()
        warm.f = f.detach()
        warm.iterations.append(done)
    return scaled - f[:, None] - g[None, :]


def _stabilised_iterations(
    scaled: torch.Tensor, f: torch.Tensor, g: torch.Tensor, iters: int, tol: float, first: bool = False
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Up to ``iters`` more log-domain pairs ``f = lse_j(s - g)``, ``g = lse_i(s - f)``, computed with
    the kernel stabilised at the current potentials: with ``K = exp(s - f₀ 1ᵀ - 1 g₀ᵀ)`` (entries
    at most 1: its columns are normalised), ``lse_j(s_ij - g_j) = f₀_i + log (K exp(g₀ - g))_i``
    exactly, and likewise for ``g``. Each pair is then two matrix-vector products instead of two
    passes of exp over the matrix. Should a product leave the safe range (potentials that moved
    far, e.g. a cold start of sharp logits), the plain log-sum-exp pairs take over from there.

    ``first``: the potentials come from an earlier call (no convergence test on the first pair).
    """
    f0, g0 = f, g
    kernel = torch.exp(scaled - f0[:, None] - g0[None, :])
    tiny = torch.finfo(scaled.dtype).tiny * 1e6
    for it in range(iters):
        row = kernel @ torch.exp(g0 - g)
        if not bool(torch.isfinite(row).all() & (row > tiny).all()):
            return _plain_iterations(scaled, f, g, iters - it, tol, it)
        f_new = f0 + torch.log(row)
        col = kernel.T @ torch.exp(f0 - f_new)
        if not bool(torch.isfinite(col).all() & (col > tiny).all()):
            return _plain_iterations(scaled, f, g, iters - it, tol, it)
        g = g0 + torch.log(col)
        converged = tol > 0 and not (first and it == 0) and float((f_new - f).abs().max()) < tol
        f = f_new
        if converged:
            return f, g, it + 1
    return f, g, iters


def _plain_iterations(
    scaled: torch.Tensor, f: torch.Tensor, g: torch.Tensor, iters: int, tol: float, done: int
) -> tuple[torch.Tensor, torch.Tensor, int]:
    for it in range(iters):
        f_new = torch.logsumexp(scaled - g[None, :], dim=1)
        g = torch.logsumexp(scaled - f_new[:, None], dim=0)
        converged = tol > 0 and float((f_new - f).abs().max()) < tol
        f = f_new
        if converged:
            return f, g, done + it + 1
    return f, g, done + iters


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
    """``dL/dX`` at the Sinkhorn fixed point ``p`` for upstream gradient ``grad`` (both ``(n, n)``).

    The Schur system is solved by conjugate gradients with products by ``p`` (it is symmetric
    positive definite, its spectrum ``1 - σ_k(p)²`` plus the gauge's 1, so a soft ``p`` needs a
    handful of iterations and no ``n × n`` matrix is formed), in float64 to a relative residual
    of 1e-12 for float64 input, else in float32 to 1e-6 (the gradient comes back in float32, from
    an upstream gradient of bfloat16 products at best: 3e-7 relative error against float64 on
    LSTM(256) alignments); a sharp ``p`` whose system is ill-conditioned, where the iteration
    does not converge in 60 steps, falls back to a direct float64 solve."""
    work = torch.float64 if grad.dtype == torch.float64 or p.dtype == torch.float64 else torch.float32
    pw, gw = p.to(work), grad.to(work)
    m = gw * pw
    row, col = m.sum(dim=1), m.sum(dim=0)
    b = _schur_solve(pw, col - pw.T @ row, rtol=1e-12 if work == torch.float64 else 1e-6)
    a = row - pw @ b
    return (m - pw * (a[:, None] + b[None, :])) / tau


def _schur_solve(p: torch.Tensor, rhs: torch.Tensor, rtol: float = 1e-12, max_iter: int = 60) -> torch.Tensor:
    """``(I - pᵀp + 11ᵀ/n) x = rhs`` in ``p``'s dtype; the direct fallback runs in float64."""
    n = p.shape[0]
    x = torch.zeros_like(rhs)
    r = rhs.clone()
    d = r.clone()
    rr = float(r @ r)
    stop = rtol * rtol * rr
    for _ in range(max_iter):
        if rr <= stop:
            return x
        q = d - p.T @ (p @ d) + d.mean()
        alpha = rr / float(d @ q)
        x = x + alpha * d
        r = r - alpha * q
        rr_new = float(r @ r)
        d = r + (rr_new / rr) * d
        rr = rr_new
    if rr <= stop:
        return x
    p64 = p.double()
    eye = torch.eye(n, dtype=torch.float64, device=p.device)
    return torch.linalg.solve(eye - p64.T @ p64 + 1.0 / n, rhs.double()).to(rhs.dtype)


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
