"""Policies: spec, acting, save/load, and normalisers that merge as pooled moments."""

from __future__ import annotations

from pathlib import Path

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
    "kw",
    [{}, {"core": "gru", "layers": 2}, {"gaussian": True, "head": (16,)}, {"encoder": ()}, {"mixture": 3}],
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


# ----------------------------------------------------------------------------- mixture heads


def test_mixture_likelihood_equals_torch_distributions() -> None:
    from torch import distributions as D

    from fleetmerge.policies.core import mixture_nll, mixture_parts

    k, a = 4, 3
    out = torch.randn(5, 7, k * (1 + 2 * a), dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    target = torch.randn(5, 7, a, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    logits, means, std = mixture_parts(out, k)
    assert logits.shape == (5, 7, k) and means.shape == std.shape == (5, 7, k, a) and bool((std > 0).all())
    reference = D.MixtureSameFamily(D.Categorical(logits=logits), D.Independent(D.Normal(means, std), 1))
    torch.testing.assert_close(mixture_nll(out, target, k), -reference.log_prob(target))
    with pytest.raises(ValueError, match="K \\(1 \\+ 2A\\)"):
        mixture_parts(out[..., :-1], k)


def test_mixture_mode_is_the_mean_of_the_most_likely_component() -> None:
    from fleetmerge.policies.core import mixture_mode, mixture_parts

    out = torch.randn(6, 2 * (1 + 2 * 3), generator=torch.Generator().manual_seed(2))
    logits, means, _ = mixture_parts(out, 2)
    mode = mixture_mode(out, 2)
    for i in range(6):
        torch.testing.assert_close(mode[i], means[i, int(logits[i].argmax())])


def test_a_mixture_head_keeps_both_modes_where_squared_error_averages_them() -> None:
    """One observation, two equally likely expert actions (+1 and -1, as at the wrench's face
    choice): MSE learns their mean (0); the mixture's mode is one of the two."""
    from fleetmerge.fleet.benchmark import bc_loss

    gen = torch.Generator().manual_seed(0)
    obs = torch.zeros(64, 1, 2)
    actions = torch.where(torch.rand(64, 1, 1, generator=gen) < 0.5, 1.0, -1.0)
    mask = torch.ones(64, 1, dtype=torch.bool)
    acted = {}
    for kind, mixture in (("mse", 0), ("gmm", 2)):
        torch.manual_seed(0)
        core = RecurrentCore(PolicyConfig(2, 1, hidden=8, encoder=(8,), mixture=mixture))
        opt = torch.optim.Adam(core.parameters(), lr=0.02)
        for _ in range(300):
            opt.zero_grad()
            bc_loss(core(obs)[0], actions, mask, kind).backward()  # type: ignore[arg-type]
            opt.step()
        with torch.no_grad():
            acted[kind] = float(core.action(core(obs[:1])[0])[0, 0, 0])
    assert abs(acted["mse"]) < 0.1
    assert abs(abs(acted["gmm"]) - 1.0) < 0.1


def test_mixture_policy_acts_with_its_mode_and_round_trips(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from fleetmerge.policies.core import mixture_mode

    policy = _policy(mixture=3, head=(16,))
    assert policy.config.output_dim == 3 * (1 + 2 * 3)
    obs = torch.randn(4, 5)
    action, _ = policy.act(obs, policy.initial_state(4))
    out, _ = policy.forward(obs[:, None])
    assert policy.act_norm is not None
    torch.testing.assert_close(action, policy.act_norm.denormalize(mixture_mode(out[:, 0], 3)))
    save_policy(policy, tmp_path / "p")
    loaded = load_policy(tmp_path / "p")
    assert loaded.config == policy.config
    torch.testing.assert_close(loaded.act(obs, loaded.initial_state(4))[0], action, rtol=0, atol=0)


def test_mixture_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="mixture"):
        PolicyConfig(5, 3, mixture=-1)
    with pytest.raises(ValueError, match="mixture"):
        PolicyConfig(5, 3, mixture=2, gaussian=True)


def test_atomic_writes_give_files_the_mode_of_a_plain_open(tmp_path: Path) -> None:
    """A run's files are readable by the group and others under the usual umask (0o644), as a plain
    ``open`` makes them, not the ``0o600`` of a temporary file."""
    import os
    import stat

    from fleetmerge.policies.policy import save_tensors_atomic, write_json_atomic

    old = os.umask(0o022)
    try:
        write_json_atomic({"a": 1}, tmp_path / "a.json")
        save_tensors_atomic({"w": torch.zeros(2)}, tmp_path / "w.safetensors")
        os.umask(0o077)
        write_json_atomic({"a": 1}, tmp_path / "private.json")
    finally:
        os.umask(old)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()}
    assert modes == {"a.json": 0o644, "w.safetensors": 0o644, "private.json": 0o600}
