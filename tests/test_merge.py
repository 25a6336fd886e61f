"""Merging: planted permutations are recovered, self-merges are exact, inputs are checked."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.func import functional_call

from fleetmerge.merge import (
    AlignConfig,
    MergeInputError,
    barrier,
    fedavg,
    fleet_merge,
    get_merger,
    git_rebasin,
    interpolate,
    matching_objective,
    soft_align,
    weight_matching,
)
from fleetmerge.merge.matching import _Matcher
from fleetmerge.symmetry import apply_permutation, identity_perms, random_perms, spec_for

from zoo import make_case

KINDS = ["lstm", "gru", "rnn", "mlp", "pointnet"]
cases = st.tuples(
    st.sampled_from(KINDS),
    st.lists(st.integers(3, 12), min_size=3, max_size=3),
    st.integers(1, 3),
    st.integers(0, 10_000),
)
FAST_ALIGN = AlignConfig(steps=40)


def _first_output(model: torch.nn.Module, params: dict, x: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        out = functional_call(model, params, (x,))
    return out[0] if isinstance(out, tuple) else out


def _planted(case: tuple[str, list[int], int, int]):  # type: ignore[no-untyped-def]
    kind, sizes, layers, seed = case
    c = make_case(kind, sizes, layers, seed)
    spec = spec_for(c.model)
    theta = c.model.state_dict()
    perms = random_perms(spec, torch.Generator().manual_seed(seed + 1))
    return c, spec, theta, perms, apply_permutation(spec, perms, theta)


@settings(max_examples=40, deadline=None)
@given(cases)
def test_weight_matching_recovers_a_planted_permutation(case: tuple[str, list[int], int, int]) -> None:
    # Prepare: other = P·θ
    c, spec, theta, _, other = _planted(case)
    # Execute
    found = weight_matching(spec, theta, other)
    # Assert: aligning other gives back θ exactly
    realigned = apply_permutation(spec, found, other)
    for key, value in theta.items():
        torch.testing.assert_close(realigned[key], value)


@settings(max_examples=25, deadline=None)
@given(cases, st.sampled_from(["git_rebasin", "fleet_merge", "fleet_merge_bf16"]))
def test_merging_a_model_with_its_permuted_copy_returns_the_model(
    case: tuple[str, list[int], int, int], method: str
) -> None:
    """(``fleet_merge_bf16``: soft-permutation products in bfloat16, as ``matmul="auto"`` picks on
    CPUs with matrix units; the merge itself must stay exact.)"""
    c, spec, theta, _, other = _planted(case)
    options = {"config": FAST_ALIGN} if method == "fleet_merge" else {}
    if method == "fleet_merge_bf16":
        method, options = "fleet_merge", {"config": replace(FAST_ALIGN, matmul="bfloat16")}
    merged = get_merger(method)(spec, [theta, other], **options).params
    torch.testing.assert_close(
        _first_output(c.model, merged, c.inputs),
        _first_output(c.model, theta, c.inputs),
        atol=1e-5,
        rtol=1e-4,
    )


def test_naive_averaging_of_a_permuted_copy_changes_the_function() -> None:
    c, spec, theta, _, other = _planted(("lstm", [6, 8, 4], 2, 3))
    merged = fedavg(spec, [theta, other]).params
    gap = (_first_output(c.model, merged, c.inputs) - _first_output(c.model, theta, c.inputs)).abs().max()
    assert gap > 1e-2


def test_fleet_merge_with_a_loss_callable_merges_a_permuted_copy_exactly() -> None:
    """The per-robot objective path: loss_i is called on the interpolation with the anchor, once per
    alignment step with gradients (the guard's judge calls run without)."""
    c, spec, theta, _, other = _planted(("gru", [5, 7, 4], 2, 11))
    target = _first_output(c.model, theta, c.inputs)
    steps: list[float] = []

    def loss(params: dict) -> torch.Tensor:  # each robot: imitate the same behaviour (its own data)
        value = (functional_call(c.model, params, (c.inputs,))[0] - target).square().mean()
        if value.requires_grad:
            steps.append(float(value.detach()))
        return value

    result = fleet_merge(
        spec, [theta, other], loss_fns=[loss, loss], anchor_mode="leave_one_out", config=AlignConfig(steps=60)
    )
    torch.testing.assert_close(_first_output(c.model, result.params, c.inputs), target, atol=1e-5, rtol=1e-4)
    assert result.info["objective"] == "data"
    # MergeMany's start matches one model to the other and leaves that other where it is: its
    # alignment is skipped (weight matching found the identity), the moved one takes its 60 steps
    skipped = sorted(str(a["skipped"]) for a in result.info["align"])
    assert skipped == ["None", "weight matching found the identity"]
    assert len(steps) == 60


def test_the_guard_refuses_a_permutation_that_moves_the_weights_away_from_the_anchor() -> None:
    """The loss pulls towards Q·θ, far from the anchor θ: alignment learns Q, the guard keeps the
    identity (its weight check fails although the loss prefers Q); without the guard Q is kept."""
    c, spec, theta, perms, far = _planted(("lstm", [5, 8, 4], 1, 3))

    def loss(params: dict) -> torch.Tensor:
        return sum((params[k] - far[k]).square().sum() for k in far if far[k].is_floating_point())  # type: ignore[return-value]

    def moved(alignment) -> int:  # type: ignore[no-untyped-def]
        return sum(int((p != torch.arange(len(p))).sum()) for p in alignment.perms.values())

    config = AlignConfig(steps=80, interpolate=False, init="identity")
    unguarded = soft_align(spec, theta, theta, loss_fn=loss, config=replace(config, guard=False))
    guarded = soft_align(spec, theta, theta, loss_fn=loss, config=config)
    assert moved(unguarded) > 0 and not unguarded.info["guard_rejected"]
    assert moved(guarded) == 0 and guarded.info["guard_rejected"]
    assert guarded.info["proposed_fraction"] == unguarded.info["proposed_fraction"] > 0
    # an alignment that proposes the identity is not a rejection (nothing was refused)
    still = soft_align(
        spec, theta, theta, loss_fn=lambda p: sum(v.sum() * 0 for v in p.values()), config=config
    )
    assert moved(still) == 0 and still.info["proposed_fraction"] == 0 and not still.info["guard_rejected"]


@settings(max_examples=30, deadline=None)
@given(cases, st.integers(0, 1000))
def test_the_matchers_incremental_objective_equals_the_exact_one(
    case: tuple[str, list[int], int, int], seed: int
) -> None:
    """The coordinate descent judges candidates from cached products and changed slices only: its
    before/after must equal the exact objective (float64) with the permutation changed."""
    kind, sizes, layers, s = case
    a, b = make_case(kind, sizes, layers, s), make_case(kind, sizes, layers, s + 7)
    spec = spec_for(a.model)
    ref, other = a.model.state_dict(), b.model.state_dict()
    generator = torch.Generator().manual_seed(seed)
    perms = random_perms(spec, generator)
    matcher = _Matcher(spec, ref, apply_permutation(spec, perms, other), dict(perms))
    for name, n in spec.sizes.items():
        candidate = torch.randperm(n, generator=generator)
        before, after = matcher.objectives(name, candidate)
        exact_before = matching_objective(spec, ref, other, perms)
        exact_after = matching_objective(spec, ref, other, {**perms, name: candidate})
        assert after - before == pytest.approx(exact_after - exact_before, rel=1e-9, abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(cases, st.integers(0, 1000))
def test_exact_matching_objective_never_decreases(case: tuple[str, list[int], int, int], seed: int) -> None:
    # Prepare: two independently initialised models
    kind, sizes, layers, s = case
    a, b = make_case(kind, sizes, layers, s), make_case(kind, sizes, layers, s + 7)
    spec = spec_for(a.model)
    init = random_perms(spec, torch.Generator().manual_seed(seed))
    history: list[float] = []
    # Execute
    perms = weight_matching(
        spec, a.model.state_dict(), b.model.state_dict(), init_perms=init, history=history
    )
    # Assert
    assert all(later > earlier for earlier, later in zip(history, history[1:], strict=False))
    final = matching_objective(spec, a.model.state_dict(), b.model.state_dict(), perms)
    assert math.isclose(final, history[-1], rel_tol=1e-9, abs_tol=1e-9)


def test_git_rebasin_reference_mode_and_merge_many_agree_for_two_models() -> None:
    c, spec, theta, _, other = _planted(("lstm", [4, 6, 3], 1, 5))
    a = git_rebasin(spec, [theta, other], mode="reference").params
    b = git_rebasin(spec, [theta, other], mode="merge_many").params
    torch.testing.assert_close(_first_output(c.model, a, c.inputs), _first_output(c.model, b, c.inputs))
    for key in theta:  # reference mode keeps the reference's orientation
        torch.testing.assert_close(a[key], theta[key])


def test_fedavg_is_the_weighted_average() -> None:
    c = make_case("mlp", [4, 4, 4], 2, 0)
    spec = spec_for(c.model)
    theta = c.model.state_dict()
    doubled = {k: 2 * v for k, v in theta.items()}
    merged = fedavg(spec, [theta, doubled], weights=[3, 1]).params
    for key, value in theta.items():
        torch.testing.assert_close(merged[key], 1.25 * value)  # (3*1 + 1*2) / 4


def test_fedavg_keeps_integer_buffers_from_the_first_model() -> None:
    c = make_case("pointnet", [4, 5, 3], 2, 0)
    spec = spec_for(c.model)
    theta = c.model.state_dict()
    other = {k: v.clone() for k, v in theta.items()}
    other["points.1.num_batches_tracked"] += 5
    merged = fedavg(spec, [theta, other]).params
    assert torch.equal(merged["points.1.num_batches_tracked"], theta["points.1.num_batches_tracked"])


@pytest.mark.parametrize("method", ["fedavg", "git_rebasin", "fleet_merge"])
def test_bad_models_are_rejected_with_the_model_index(method: str) -> None:
    _, spec, theta, _, other = _planted(("lstm", [4, 5, 3], 1, 0))
    merger = get_merger(method)
    nan = {**other, "head.weight": other["head.weight"].clone().fill_(float("nan"))}
    with pytest.raises(MergeInputError, match="model 1: 'head.weight' has .* non-finite") as info:
        merger(spec, [theta, nan])
    assert info.value.index == 1
    wrong_shape = {**other, "head.bias": torch.zeros(7)}
    with pytest.raises(MergeInputError, match="model 1: 'head.bias' has shape"):
        merger(spec, [theta, wrong_shape])
    missing = {k: v for k, v in other.items() if k != "head.bias"}
    with pytest.raises(MergeInputError, match="missing keys"):
        merger(spec, [theta, missing])
    with pytest.raises(MergeInputError, match="dtype"):
        merger(spec, [theta, {**other, "head.bias": other["head.bias"].double()}])
    with pytest.raises(MergeInputError, match="no models"):
        merger(spec, [])


def test_unknown_merger_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="fedavg"):
        get_merger("magic")


def test_barrier_is_zero_on_a_straight_line_and_positive_on_a_bump() -> None:
    a = {"w": torch.zeros(3)}
    b = {"w": torch.ones(3)}
    line = barrier(lambda p: float(p["w"].sum()), a, b, points=5)
    assert line.barrier == pytest.approx(0.0, abs=1e-9)
    bump = barrier(lambda p: float((p["w"] * (1 - p["w"])).sum()), a, b, points=5)
    assert bump.barrier == pytest.approx(0.75)  # 3 * 0.25 at λ = 0.5
    assert bump.values[0] == pytest.approx(0.0)
    score = barrier(lambda p: -float((p["w"] * (1 - p["w"])).sum()), a, b, points=5, kind="score")
    assert score.barrier == pytest.approx(0.75)


def test_interpolate_end_points() -> None:
    a, b = {"w": torch.zeros(2)}, {"w": torch.ones(2)}
    assert torch.equal(interpolate(a, b, 0.0)["w"], a["w"])
    assert torch.equal(interpolate(a, b, 1.0)["w"], b["w"])


def test_fleet_merge_is_deterministic_for_a_seed() -> None:
    a, b = make_case("lstm", [4, 6, 3], 1, 0), make_case("lstm", [4, 6, 3], 1, 1)
    spec = spec_for(a.model)
    models = [a.model.state_dict(), b.model.state_dict()]
    r1 = fleet_merge(spec, models, config=FAST_ALIGN, seed=3)
    r2 = fleet_merge(spec, models, config=FAST_ALIGN, seed=3)
    for key in r1.params:
        assert torch.equal(r1.params[key], r2.params[key])


def test_fleet_merge_leave_one_out_moves_away_from_identity() -> None:
    """SPEC §6: aligning to an average that contains the model itself sticks at the identity."""
    a, b = make_case("lstm", [6, 16, 3], 1, 0), make_case("lstm", [6, 16, 3], 1, 1)
    spec = spec_for(a.model)
    models = [a.model.state_dict(), b.model.state_dict()]
    loo = fleet_merge(spec, models, config=AlignConfig(steps=100))
    assert loo.info["anchor_mode"] == "leave_one_out"
    moved = [not torch.equal(p, identity_perms(spec)[n]) for perms in loo.perms for n, p in perms.items()]
    assert any(moved)


@pytest.mark.parametrize("kind", KINDS)
def test_fleet_merge_can_start_from_the_weight_matching_permutation(kind: str) -> None:
    """``AlignConfig.init="weight_matching"``: with no alignment step at all, the start alone undoes a
    planted permutation (the identity start leaves it), so the logits encode weight matching's
    permutation in the soft convention."""
    c, spec, theta, _, other = _planted((kind, [5, 7, 4], 2, 21))
    still = AlignConfig(steps=0, guard=False)
    started = fleet_merge(spec, [other], anchor=theta, config=replace(still, init="weight_matching"))
    plain = fleet_merge(spec, [other], anchor=theta, config=replace(still, init="identity"))
    target = _first_output(c.model, theta, c.inputs)
    for key, value in theta.items():
        torch.testing.assert_close(started.params[key], value)
    torch.testing.assert_close(_first_output(c.model, started.params, c.inputs), target)
    assert any(not torch.equal(plain.params[k], theta[k]) for k in theta)
    with pytest.raises(ValueError, match="init must be"):
        AlignConfig(init="greedy")  # type: ignore[arg-type]
