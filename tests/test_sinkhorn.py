"""Sinkhorn: doubly stochastic output; implicit gradients agree with unrolled autograd."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmerge.merge import SinkhornWarmStart, sinkhorn, sinkhorn_unrolled
from fleetmerge.merge.sinkhorn import _schur_solve


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 30), st.floats(0.5, 3.0), st.integers(0, 1000))
def test_output_is_doubly_stochastic(n: int, tau: float, seed: int) -> None:
    # Sinkhorn contracts at rate tanh(spread / 4) (Birkhoff): a 2x2 matrix of spread 9 (tau 0.5,
    # seed 0) still has row error 5e-6 after 200 pairs; 1000 pairs leave at most 3e-12 over
    # n <= 30, tau >= 0.5 and seeds 0, 7, ..., 1000 (measured)
    logits = torch.randn(n, n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    p = sinkhorn(logits, tau=tau, iters=1000)
    assert bool((p >= 0).all())
    torch.testing.assert_close(p.sum(0), torch.ones(n, dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(p.sum(1), torch.ones(n, dtype=torch.float64), atol=1e-6, rtol=0)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 30), st.integers(1, 20), st.integers(0, 1000))
def test_columns_are_normalised_after_any_number_of_iterations(n: int, iters: int, seed: int) -> None:
    logits = torch.randn(n, n, generator=torch.Generator().manual_seed(seed)) * 10
    p = sinkhorn(logits, iters=iters)
    torch.testing.assert_close(p.sum(0), torch.ones(n), atol=1e-5, rtol=0)


def test_implicit_backward_passes_gradcheck() -> None:
    logits = torch.randn(5, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: sinkhorn(x, 0.8, 300), (logits,))


@pytest.mark.parametrize("n", [2, 7, 20])
def test_implicit_gradient_matches_unrolled_autograd(n: int) -> None:
    g = torch.Generator().manual_seed(n)
    logits = torch.randn(n, n, generator=g, dtype=torch.float64, requires_grad=True)
    upstream = torch.randn(n, n, generator=g, dtype=torch.float64)
    implicit = torch.autograd.grad((sinkhorn(logits, 1.0, 500) * upstream).sum(), logits)[0]
    unrolled = torch.autograd.grad((sinkhorn_unrolled(logits, 1.0, 500) * upstream).sum(), logits)[0]
    torch.testing.assert_close(implicit, unrolled, atol=1e-8, rtol=1e-6)


def test_bad_input_is_rejected() -> None:
    with pytest.raises(ValueError, match="square"):
        sinkhorn(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="tau"):
        sinkhorn(torch.zeros(2, 2), tau=0)


def test_a_warm_start_converges_in_fewer_iterations_to_the_same_matrix() -> None:
    logits = torch.randn(40, 40, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 2
    cold = sinkhorn(logits, iters=500)
    warm = SinkhornWarmStart()
    first = sinkhorn(logits, iters=500, warm=warm, tol=1e-10)
    nudged = logits + 1e-3 * torch.randn(
        40, 40, generator=torch.Generator().manual_seed(4), dtype=torch.float64
    )
    second = sinkhorn(nudged, iters=500, warm=warm, tol=1e-10)
    torch.testing.assert_close(first, cold, atol=1e-9, rtol=0)
    torch.testing.assert_close(second, sinkhorn(nudged, iters=500), atol=1e-9, rtol=0)
    assert warm.iterations[1] < warm.iterations[0]  # the nudged logits start near their fixed point


def test_bad_iteration_settings_are_rejected() -> None:
    with pytest.raises(ValueError, match="iters"):
        sinkhorn(torch.zeros(3, 3), iters=0)
    with pytest.raises(ValueError, match="tol"):
        sinkhorn(torch.zeros(3, 3), tol=-1.0)


def _log_domain_reference(logits: torch.Tensor, tau: float, iters: int) -> torch.Tensor:
    """Plain log-sum-exp row/column pairs from zero potentials (the textbook log-domain Sinkhorn)."""
    scaled = logits / tau
    g = torch.zeros(logits.shape[1], dtype=logits.dtype)
    for _ in range(iters):
        f = torch.logsumexp(scaled - g[None, :], dim=1)
        g = torch.logsumexp(scaled - f[:, None], dim=0)
    return (scaled - f[:, None] - g[None, :]).exp()


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 40), st.sampled_from([1.0, 0.1, 0.01]), st.integers(1, 40), st.integers(0, 1000))
def test_the_stabilised_iterations_equal_plain_log_domain_ones(
    n: int, tau: float, iters: int, seed: int
) -> None:
    # tau = 0.01 makes the kernel underflow on a cold start: the plain pairs take over there
    logits = torch.randn(n, n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 3
    torch.testing.assert_close(
        sinkhorn(logits, tau=tau, iters=iters), _log_domain_reference(logits, tau, iters), atol=1e-9, rtol=0
    )


def test_a_sharp_matrix_gets_the_exact_gradient() -> None:
    # close to a permutation (second singular value 0.988) the Schur system is ill-conditioned
    g = torch.Generator().manual_seed(0)
    logits = torch.eye(12, dtype=torch.float64) * 4 + torch.randn(12, 12, generator=g, dtype=torch.float64)
    logits.requires_grad_(True)
    upstream = torch.randn(12, 12, generator=g, dtype=torch.float64)
    implicit = torch.autograd.grad((sinkhorn(logits, 0.5, 2000) * upstream).sum(), logits)[0]
    unrolled = torch.autograd.grad((sinkhorn_unrolled(logits, 0.5, 2000) * upstream).sum(), logits)[0]
    torch.testing.assert_close(implicit, unrolled, atol=1e-8, rtol=1e-6)


def test_conjugate_gradients_that_stop_short_fall_back_to_the_direct_solve() -> None:
    g = torch.Generator().manual_seed(2)
    p = sinkhorn(
        torch.eye(30, dtype=torch.float64) * 4 + torch.randn(30, 30, generator=g, dtype=torch.float64)
    )
    rhs = torch.randn(30, generator=g, dtype=torch.float64)
    system = torch.eye(30, dtype=torch.float64) - p.T @ p + 1.0 / 30
    exact = torch.linalg.solve(system, rhs)
    torch.testing.assert_close(_schur_solve(p, rhs, max_iter=2), exact, atol=1e-10, rtol=0)
    torch.testing.assert_close(_schur_solve(p, rhs), exact, atol=1e-9, rtol=0)
