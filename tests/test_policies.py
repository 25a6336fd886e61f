"""Policies: spec, acting, save/load, and normalisers that merge as pooled moments."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmerge.policies import (
    Normalizer,
    PolicyConfig,
    RecurrentCore,
    RecurrentPolicy,
    load_policy,
    pool_normalizers,
    save_policy,
)
from fleetmerge.symmetry import apply_permutation, random_perms


def _policy(**kw: object) -> RecurrentPolicy:
    torch.manual_seed(0)
    core = RecurrentCore(PolicyConfig(5, 3, **kw))  # type: ignore[arg-type]
    obs = Normalizer(torch.randn(5), torch.rand(5) + 0.5, 10)
    act = Normalizer(torch.randn(3), torch.rand(3) + 0.5, 10)
    return RecurrentPolicy(core, obs, act)


@pytest.mark.parametrize(
    "kw", [{}, {"core": "gru", "layers": 2}, {"gaussian": True, "head": (16,)}, {"encoder": ()}]
)
def test_core_spec_is_derived_and_permutation_invariant(kw: dict) -> None:
    policy = _policy(**kw)
    spec = policy.core.permutation_spec()
    params = policy.core.state_dict()
    permuted = apply_permutation(spec, random_perms(spec, torch.Generator().manual_seed(1)), params)
    x = torch.randn(2, 6, 5)
    out_a, _ = torch.func.functional_call(policy.core, params, (x,))
    out_b, _ = torch.func.functional_call(policy.core, permuted, (x,))
    torch.testing.assert_close(out_a, out_b, atol=1e-5, rtol=1e-5)


def test_act_step_by_step_equals_sequence_forward() -> None:
    policy = _policy(layers=2)
    obs = torch.randn(3, 7, 5)
    out, _ = policy.forward(obs)
    state = policy.initial_state(3)
    steps = []
    for t in range(7):
        action, state = policy.act(obs[:, t], state)
        steps.append(action)
    assert policy.act_norm is not None
    torch.testing.assert_close(torch.stack(steps, 1), policy.act_norm.denormalize(out), atol=1e-5, rtol=1e-5)


def test_numpy_actor_protocol() -> None:
    actor = _policy().actor()
    state = actor.initial_state(4)
    action, state = actor.act(np.zeros((4, 5), dtype=np.float32), state)
    assert action.shape == (4, 3)
    assert action.dtype == np.float32


def test_save_load_gives_identical_outputs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    policy = _policy(gaussian=True)
    save_policy(policy, tmp_path / "p", metadata={"method": "fleet_merge"})
    loaded = load_policy(tmp_path / "p")
    x = torch.randn(2, 4, 5)
    torch.testing.assert_close(loaded.forward(x)[0], policy.forward(x)[0], rtol=0, atol=0)
    assert loaded.config == policy.config


def test_load_policy_rejects_a_corrupt_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    save_policy(_policy(), tmp_path / "p")
    (tmp_path / "p" / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="not a readable fleetmerge policy"):
        load_policy(tmp_path / "p")


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(1, 30), min_size=1, max_size=5), st.integers(0, 10_000))
def test_pooled_moments_equal_the_moments_of_pooled_data(sizes: list[int], seed: int) -> None:
    rng = np.random.default_rng(seed)
    parts = [rng.normal(rng.normal(), rng.uniform(0.1, 3), size=(n, 3)) for n in sizes]
    pooled = pool_normalizers([Normalizer.fit(p) for p in parts])
    direct = Normalizer.fit(np.concatenate(parts))
    assert pooled.count == direct.count
    torch.testing.assert_close(pooled.mean, direct.mean, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pooled.var, direct.var, atol=1e-4, rtol=1e-4)


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="activation"):
        PolicyConfig(3, 2, activation="swish")
    with pytest.raises(ValueError, match="core"):
        PolicyConfig(3, 2, core="transformer")  # type: ignore[arg-type]
