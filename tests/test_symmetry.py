"""Every symmetry claim of SPEC §1 as a test: permuting a model leaves its outputs unchanged."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn
from torch.func import functional_call

from fleetmerge.symmetry import (
    AxisPerm,
    PermutationSpec,
    SpecError,
    apply_permutation,
    apply_soft_permutation,
    compose_perms,
    identity_perms,
    inverse_perms,
    is_identity,
    perm_to_matrix,
    random_perms,
    spec_for,
    validate_spec,
)
from fleetmerge.symmetry.soft import SoftDistance

from zoo import MLP, RecurrentNet, make_case

KINDS = ["lstm", "gru", "rnn", "mlp", "pointnet"]
cases = st.builds(
    lambda kind, sizes, layers, seed: (kind, sizes, layers, seed),
    st.sampled_from(KINDS),
    st.lists(st.integers(2, 9), min_size=3, max_size=3),
    st.integers(1, 3),
    st.integers(0, 10_000),
)


def _outputs(model: nn.Module, params: dict[str, torch.Tensor], x: torch.Tensor) -> object:
    with torch.no_grad():
        return functional_call(model, params, (x,))


@settings(max_examples=60, deadline=None)
@given(cases)
def test_permuted_model_computes_the_same_outputs(case: tuple[str, list[int], int, int]) -> None:
    # Prepare
    kind, sizes, layers, seed = case
    c = make_case(kind, sizes, layers, seed)
    spec = spec_for(c.model)
    params = c.model.state_dict()
    perms = random_perms(spec, torch.Generator().manual_seed(seed))
    # Execute
    permuted = apply_permutation(spec, perms, params)
    before, after = _outputs(c.model, params, c.inputs), _outputs(c.model, permuted, c.inputs)
    # Assert
    if kind in ("mlp", "pointnet"):
        torch.testing.assert_close(after, before, atol=1e-5, rtol=1e-5)
        return
    torch.testing.assert_close(after[0], before[0], atol=1e-5, rtol=1e-5)
    _assert_state_permuted(before[1], after[1], perms, layers, kind)


def _assert_state_permuted(before: object, after: object, perms: dict, layers: int, kind: str) -> None:
    """The hidden (and cell) state of layer l is permuted by that layer's permutation."""
    states_b = before if isinstance(before, tuple) else (before,)
    states_a = after if isinstance(after, tuple) else (after,)
    for sb, sa in zip(states_b, states_a, strict=True):  # h (and c): (layers, B, H)
        for layer in range(layers):
            p = perms[f"core.l{layer}"]
            torch.testing.assert_close(sa[layer], sb[layer][..., p], atol=1e-5, rtol=1e-5)


@settings(max_examples=30, deadline=None)
@given(cases)
def test_spec_is_valid_and_covers_every_key(case: tuple[str, list[int], int, int]) -> None:
    kind, sizes, layers, seed = case
    c = make_case(kind, sizes, layers, seed)
    spec = spec_for(c.model)
    validate_spec(spec, c.model.state_dict())
    assert set(spec.axes) == set(c.model.state_dict())


def test_lstm_spec_has_gate_blocks_and_shared_hidden_perm() -> None:
    model = RecurrentNet("lstm", 3, [4], 6, 2, 2)
    spec = spec_for(model)
    assert spec.axes["core.weight_ih_l0"] == (AxisPerm("core.l0", 4), AxisPerm("encoder.0"))
    assert spec.axes["core.weight_hh_l1"] == (AxisPerm("core.l1", 4), AxisPerm("core.l1"))
    assert spec.axes["core.weight_ih_l1"] == (AxisPerm("core.l1", 4), AxisPerm("core.l0"))
    assert spec.axes["head.weight"] == (None, AxisPerm("core.l1"))
    assert spec.axes["head.bias"] == (None,)
    assert spec.axes["encoder.0.weight"][1] is None  # observations are never permuted


def test_gru_has_three_blocks() -> None:
    spec = spec_for(RecurrentNet("gru", 3, [4], 5, 1, 2))
    assert spec.axes["core.bias_hh_l0"] == (AxisPerm("core.l0", 3),)


def test_example_inputs_check_passes_for_a_chain() -> None:
    c = make_case("lstm", [4, 5, 3], 2, 0)
    spec_for(c.model, example_inputs=(c.inputs,))


class _Residual(nn.Module):
    """Not a chain: the input skips the hidden layer, and the widths match by coincidence."""

    def __init__(self) -> None:
        super().__init__()
        self.a, self.b = nn.Linear(4, 4), nn.Linear(4, 4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.b(self.a(x) + x)
        return out


def test_example_inputs_catch_a_model_that_is_not_a_chain() -> None:
    with pytest.raises(SpecError, match="not a chain"):
        spec_for(_Residual(), example_inputs=(torch.randn(3, 4),))


@pytest.mark.parametrize(
    ("model", "message"),
    [
        (nn.LSTM(3, 4, bidirectional=True), "bidirectional"),
        (nn.LSTM(3, 4, proj_size=2), "proj_size"),
        (nn.Sequential(nn.Linear(3, 4), nn.Embedding(4, 4)), "'1'.*Embedding"),
        (nn.Sequential(nn.Linear(3, 4), nn.Softmax(dim=-1), nn.Linear(4, 2)), "Softmax"),
        (nn.Sequential(nn.Linear(3, 4), nn.Linear(5, 2)), "consumes 5 features"),
        (nn.Sequential(nn.Conv1d(4, 4, 1, groups=2)), "grouped"),
    ],
)
def test_unsupported_models_get_an_error_naming_the_module(model: nn.Module, message: str) -> None:
    with pytest.raises(SpecError, match=message):
        spec_for(model)


class _WithLogStd(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.mlp = MLP([3, 5, 2])
        self.log_std = nn.Parameter(torch.zeros(2))


def test_stray_parameter_needs_fixed() -> None:
    with pytest.raises(SpecError, match="log_std"):
        spec_for(_WithLogStd())
    spec = spec_for(_WithLogStd(), fixed=["log_std"])
    assert spec.axes["log_std"] == (None,)


def test_validate_spec_names_the_bad_key() -> None:
    model = MLP([3, 5, 2])
    spec = spec_for(model)
    state = model.state_dict()
    with pytest.raises(SpecError, match="only in the parameters"):
        validate_spec(spec, {**state, "extra": torch.zeros(1)})
    with pytest.raises(SpecError, match="net.0.weight"):
        validate_spec(spec, {**state, "net.0.weight": torch.zeros(6, 3)})


def test_spec_rejects_unknown_permutation_names() -> None:
    with pytest.raises(SpecError, match="unknown permutation"):
        PermutationSpec({}, {"w": (AxisPerm("p"),)})


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 40), st.integers(0, 1000))
def test_inverse_and_compose(n: int, seed: int) -> None:
    spec = PermutationSpec({"p": n}, {"w": (AxisPerm("p", 2), None)})
    g = torch.Generator().manual_seed(seed)
    p, q = random_perms(spec, g), random_perms(spec, g)
    w = {"w": torch.randn(2 * n, 3, generator=g)}
    assert is_identity(compose_perms(p, inverse_perms(p)))
    torch.testing.assert_close(apply_permutation(spec, inverse_perms(p), apply_permutation(spec, p, w)), w)
    twice = apply_permutation(spec, q, apply_permutation(spec, p, w))
    torch.testing.assert_close(apply_permutation(spec, compose_perms(p, q), w), twice)
    assert is_identity(identity_perms(spec))


@settings(max_examples=20, deadline=None)
@given(cases)
def test_soft_permutation_of_a_hard_matrix_equals_the_hard_permutation(
    case: tuple[str, list[int], int, int],
) -> None:
    kind, sizes, layers, seed = case
    c = make_case(kind, sizes, layers, seed)
    spec = spec_for(c.model)
    params = c.model.state_dict()
    perms = random_perms(spec, torch.Generator().manual_seed(seed))
    soft = {n: perm_to_matrix(p) for n, p in perms.items()}
    hard_result = apply_permutation(spec, perms, params)
    soft_result = apply_soft_permutation(spec, soft, params)
    for key, value in hard_result.items():
        if value.is_floating_point():
            torch.testing.assert_close(soft_result[key], value)


@settings(max_examples=25, deadline=None)
@given(cases)
def test_soft_distance_value_and_gradient_equal_autograd(case: tuple[str, list[int], int, int]) -> None:
    kind, sizes, layers, seed = case
    c = make_case(kind, sizes, layers, seed)
    spec = spec_for(c.model)
    gen = torch.Generator().manual_seed(seed)
    params = {k: v.double() for k, v in c.model.state_dict().items()}
    target = {k: torch.randn(v.shape, generator=gen, dtype=v.dtype) for k, v in params.items()}
    soft = {
        n: torch.rand(size, size, generator=gen, dtype=torch.float64).requires_grad_(True)
        for n, size in spec.sizes.items()
    }
    permuted = apply_soft_permutation(spec, soft, params)
    keys = [k for k, entries in spec.axes.items() if any(e is not None for e in entries)]
    expected = sum((permuted[k] - target[k]).square().sum() for k in keys)
    grads = torch.autograd.grad(expected, list(soft.values()))
    value, ours = SoftDistance(spec, params, target)({n: s.detach() for n, s in soft.items()})
    assert value == pytest.approx(float(expected.detach()), rel=1e-10)
    for (name, _), grad in zip(soft.items(), grads, strict=True):
        torch.testing.assert_close(ours[name], grad, rtol=1e-9, atol=1e-9)
    skipped, again = SoftDistance(spec, params, target)({n: s.detach() for n, s in soft.items()}, value=False)
    assert skipped is None
    for name in soft:
        torch.testing.assert_close(again[name], ours[name], rtol=0, atol=0)
