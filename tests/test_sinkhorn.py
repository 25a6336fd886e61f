"""Sinkhorn: doubly stochastic output; implicit gradients agree with unrolled autograd."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmerge.merge import SinkhornWarmStart, sinkhorn, sinkhorn_unrolled


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 30), st.floats(0.5, 3.0), st.integers(0, 1000))
def test_output_is_doubly_stochastic(n: int, tau: float, seed: int) -> None:
    # Sinkhorn contracts at rate tanh(spread / 4) (Birkhoff): well-conditioned logits converge fast
    logits = torch.randn(n, n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    p = sinkhorn(logits, tau=tau, iters=200)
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
