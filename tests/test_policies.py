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


# ----------------------------------------------------------------------------- PointNet encoder

POINTS, CHANNELS, CONTEXT = 12, 4, 5


def _pointnet_config(**kw: object) -> PolicyConfig:
    base: dict[str, object] = {"encoder": (8, 6), "hidden": 7, "encoder_type": "pointnet", "points": POINTS}
    return PolicyConfig(POINTS * CHANNELS + CONTEXT, 3, **{**base, **kw})  # type: ignore[arg-type]


def _naive_pointnet(core: RecurrentCore, obs: torch.Tensor) -> torch.Tensor:
    """The encoder written the obvious way: context copied onto every point, then layer by layer."""
    pts = obs[..., : POINTS * CHANNELS].reshape(*obs.shape[:-1], POINTS, CHANNELS)
    context = obs[..., POINTS * CHANNELS :, None].transpose(-1, -2).expand(*obs.shape[:-1], POINTS, CONTEXT)
    x = torch.cat([pts, context], dim=-1)
    for layer in core.encoder.layers:
        x = layer(x)
    return x.max(dim=-2).values


@settings(max_examples=25, deadline=None)
@given(
    st.sampled_from(["lstm", "gru"]),
    st.integers(1, 2),
    st.lists(st.integers(2, 9), min_size=1, max_size=3),
    st.integers(0, 10_000),
)
def test_permuted_pointnet_core_computes_the_same_outputs(
    core_kind: str, layers: int, widths: list[int], seed: int
) -> None:
    # Prepare: the spec is derived (and numerically checked) by spec_for, nothing is hand-written
    torch.manual_seed(seed)
    core = RecurrentCore(_pointnet_config(core=core_kind, layers=layers, encoder=tuple(widths)))
    spec = core.permutation_spec()
    params = core.state_dict()
    perms = random_perms(spec, torch.Generator().manual_seed(seed))
    x = torch.randn(3, 4, core.config.obs_dim)
    # Execute
    permuted = apply_permutation(spec, perms, params)
    before, _ = torch.func.functional_call(core, params, (x,))
    after, _ = torch.func.functional_call(core, permuted, (x,))
    # Assert: the same function, with different weights wherever a hidden unit moved
    torch.testing.assert_close(after, before, atol=1e-5, rtol=1e-5)
    assert set(spec.sizes) == {f"encoder.layers.{2 * i}" for i in range(len(widths))} | {
        f"rnn.l{i}" for i in range(layers)
    }
    moved = [k for k in spec.sizes if not torch.equal(perms[k], torch.arange(spec.sizes[k]))]
    if moved:
        assert any(not torch.equal(permuted[k], params[k]) for k in params)


def test_pointnet_encoder_equals_the_naive_broadcast_and_ignores_point_order() -> None:
    torch.manual_seed(0)
    core = RecurrentCore(_pointnet_config())
    obs = torch.randn(2, 5, core.config.obs_dim)
    order = torch.randperm(POINTS)
    shuffled = torch.cat(
        [obs[..., : POINTS * CHANNELS].reshape(2, 5, POINTS, CHANNELS)[..., order, :].reshape(2, 5, -1),
         obs[..., POINTS * CHANNELS :]], dim=-1
    )  # fmt: skip
    with torch.no_grad():
        fast = core.encoder(obs)
        torch.testing.assert_close(fast, _naive_pointnet(core, obs), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(core.encoder(shuffled), fast, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(core(shuffled)[0], core(obs)[0], atol=1e-6, rtol=1e-6)
    # the context matters: changing it changes the features
    other = obs.clone()
    other[..., POINTS * CHANNELS :] += 1.0
    assert not torch.allclose(core.encoder(other), fast)


def test_pointnet_policy_save_load_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(0)
    config = _pointnet_config(obs_keys=("point_cloud", "proprio"))
    dim = config.obs_dim
    policy = RecurrentPolicy(
        RecurrentCore(config),
        Normalizer(torch.randn(dim), torch.rand(dim) + 0.5, 7),
        Normalizer.fit(np.eye(3)),
    )
    save_policy(policy, tmp_path / "p")
    loaded = load_policy(tmp_path / "p")
    x = torch.randn(2, 4, dim)
    assert loaded.config == config
    assert loaded.config.encoder_type == "pointnet" and loaded.config.points == POINTS
    torch.testing.assert_close(loaded.forward(x)[0], policy.forward(x)[0], rtol=0, atol=0)


def test_configs_saved_before_the_pointnet_fields_load_as_mlp() -> None:
    old = {"obs_dim": 5, "action_dim": 3, "encoder": [64], "core": "lstm", "hidden": 64, "layers": 1,
           "head": [], "activation": "relu", "gaussian": False, "obs_keys": ["state"]}  # fmt: skip
    config = PolicyConfig.from_json(old)
    assert config == PolicyConfig(5, 3)
    assert config.encoder_type == "mlp"
    assert PolicyConfig.from_json(config.to_json()) == config


def test_pointnet_config_rejects_inconsistent_sizes() -> None:
    with pytest.raises(ValueError, match="pointnet"):
        PolicyConfig(10, 3, encoder_type="pointnet", points=4)  # 4 points x 4 channels > 10
    with pytest.raises(ValueError, match="pointnet"):
        PolicyConfig(20, 3, encoder=(), encoder_type="pointnet", points=4)
    with pytest.raises(ValueError, match="encoder_type"):
        PolicyConfig(20, 3, encoder_type="transformer")  # type: ignore[arg-type]
