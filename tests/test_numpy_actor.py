"""The pure-numpy actor against ``RecurrentPolicy.act``: every cell, layer count, activation and head."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from fleetmerge.policies import (
    Normalizer,
    NumpyActor,
    NumpyPolicyActor,
    PolicyConfig,
    RecurrentCore,
    RecurrentPolicy,
    UnsupportedPolicy,
    try_numpy_actor,
)

OBS, ACT, STEPS, E = 7, 3, 20, 4


def _policy(act_norm: bool = True, seed: int = 0, **kw: Any) -> RecurrentPolicy:
    torch.manual_seed(seed)
    config = PolicyConfig(kw.pop("obs_dim", OBS), ACT, **kw)
    core = RecurrentCore(config)
    with torch.no_grad():  # non-zero biases everywhere, so that every bias term is exercised
        for p in core.parameters():
            p.add_(0.1 * torch.randn_like(p))
    obs = Normalizer(torch.randn(config.obs_dim), torch.rand(config.obs_dim) + 0.5, 10)
    act = Normalizer(torch.randn(ACT), torch.rand(ACT) + 0.5, 10) if act_norm else None
    return RecurrentPolicy(core, obs, act)


def _with_rnn(policy: RecurrentPolicy, nonlinearity: str) -> RecurrentPolicy:
    """``nn.RNN`` in place of a GRU core's cell, as many layers (``PolicyConfig`` only builds LSTM and
    GRU cores; a GRU's state is one tensor, as an RNN's)."""
    rnn = policy.core.rnn
    policy.core.rnn = nn.RNN(
        rnn.input_size, rnn.hidden_size, rnn.num_layers, nonlinearity=nonlinearity, batch_first=True
    )
    with torch.no_grad():
        for p in policy.core.rnn.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return policy


def _torch_state(state: Any) -> Any:
    return tuple(_torch_state(s) for s in state) if isinstance(state, tuple) else torch.from_numpy(state)


def _assert_matches(policy: RecurrentPolicy, actor: NumpyPolicyActor) -> None:
    """``STEPS`` steps from zero state, fed the same observations: actions and states agree."""
    obs = (
        torch.randn(STEPS, E, policy.config.obs_dim, generator=torch.Generator().manual_seed(3)) * 2
    ).numpy()
    ref_state = policy.initial_state(E)
    state = actor.initial_state(E)
    for t in range(STEPS):
        ref_action, ref_state = policy.act(torch.from_numpy(obs[t]), ref_state)
        given = state
        action, state = actor.act(obs[t], state)
        assert action.dtype == np.float32 and action.shape == (E, ACT)
        np.testing.assert_allclose(action, ref_action.numpy(), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(_torch_state(state), ref_state, rtol=1e-5, atol=1e-5)
        assert state is not given  # a fresh state every step: the given one is never overwritten


@pytest.mark.parametrize("core", ["lstm", "gru"])
@pytest.mark.parametrize("layers", [1, 2])
def test_matches_policy_act_over_a_sequence(core: str, layers: int) -> None:
    policy = _policy(core=core, layers=layers, hidden=16, encoder=(12,), head=(10,))
    _assert_matches(policy, NumpyPolicyActor(policy))


@pytest.mark.parametrize("nonlinearity", ["tanh", "relu"])
@pytest.mark.parametrize("layers", [1, 2])
def test_matches_an_elman_rnn_core(nonlinearity: str, layers: int) -> None:
    policy = _with_rnn(_policy(core="gru", layers=layers, hidden=16, encoder=(12,)), nonlinearity)
    actor = NumpyPolicyActor(policy)
    assert actor.kind == "rnn" and actor.layers == layers
    _assert_matches(policy, actor)


@pytest.mark.parametrize("act_norm", [True, False])
def test_matches_a_mixture_head(act_norm: bool) -> None:
    policy = _policy(act_norm=act_norm, hidden=16, encoder=(12,), head=(10,), mixture=4)
    _assert_matches(policy, NumpyPolicyActor(policy))


@pytest.mark.parametrize("activation", ["relu", "tanh", "elu", "gelu"])
def test_matches_every_activation(activation: str) -> None:
    policy = _policy(core="gru", hidden=8, encoder=(12, 6), head=(5,), activation=activation)
    _assert_matches(policy, NumpyPolicyActor(policy))


@pytest.mark.parametrize(
    "kw",
    [
        {"encoder": ()},  # the core reads the normalised observation directly
        {"gaussian": True, "act_norm": False},  # the mean action; classification-style logits
        {
            "encoder_type": "pointnet",
            "points": 3,
            "point_channels": 4,
            "obs_dim": 3 * 4 + 2,
            "encoder": (8, 6),
        },
        {
            "encoder_type": "pointnet",
            "points": 2,
            "point_channels": 3,
            "obs_dim": 6,
            "encoder": (5,),
            "core": "gru",
        },
    ],
)
def test_matches_other_encoders_and_heads(kw: dict[str, Any]) -> None:
    policy = _policy(hidden=8, **kw)
    _assert_matches(policy, NumpyPolicyActor(policy))


def test_accepts_torch_and_missing_states_and_leaves_them_alone() -> None:
    policy = _policy(layers=2, hidden=8)
    actor = NumpyPolicyActor(policy)
    obs = np.random.default_rng(0).normal(size=(E, OBS)).astype(np.float32)
    first, state = actor.act(obs, None)
    from_torch, _ = actor.act(obs, policy.initial_state(E))
    np.testing.assert_array_equal(first, from_torch)
    h, c = state
    before = (h.copy(), c.copy())
    actor.act(obs, state)
    np.testing.assert_array_equal(h, before[0])
    np.testing.assert_array_equal(c, before[1])
    # a caller may reset finished episodes by row, as with the torch state's (layers, E, H) layout
    h, c = h.copy(), c.copy()
    h[:, 1], c[:, 1] = 0, 0
    reset, _ = actor.act(obs, (h, c))
    np.testing.assert_allclose(reset[1], first[1], rtol=1e-6, atol=1e-6)
    assert not np.allclose(reset[0], first[0])


def test_float64_inputs_and_shape_checks() -> None:
    actor = NumpyPolicyActor(_policy(core="gru"))
    obs = np.random.default_rng(0).normal(size=(2, OBS))
    action, state = actor.act(obs, actor.initial_state(2).astype(np.float64))
    assert action.dtype == np.float32 and state.dtype == np.float32
    with pytest.raises(ValueError, match="obs must be"):
        actor.act(obs[:, :-1], actor.initial_state(2))
    with pytest.raises(ValueError, match="state is h of shape"):  # not broadcast silently
        actor.act(obs, actor.initial_state(1))
    lstm = NumpyPolicyActor(_policy(layers=2))
    with pytest.raises(ValueError, match=r"state is \(h, c\)"):
        lstm.act(obs, lstm.initial_state(2)[0])


def test_head_ending_in_an_activation_denormalises_after_it() -> None:
    policy = _policy(hidden=8, head=(6,))
    policy.core.head.append(nn.Tanh())  # the action denormalisation cannot fold into the last Linear
    _assert_matches(policy, NumpyPolicyActor(policy))


def test_actor_is_the_numpy_one_on_cpu_with_fallbacks() -> None:
    policy = _policy()
    assert isinstance(policy.actor(), NumpyPolicyActor)
    assert isinstance(policy.actor("numpy"), NumpyPolicyActor)
    assert isinstance(policy.actor("torch"), NumpyActor)
    with pytest.raises(ValueError, match="backend"):
        policy.actor("jax")  # type: ignore[arg-type]
    policy.core.head.append(nn.LayerNorm(ACT))  # a module the numpy path does not know
    assert try_numpy_actor(policy) is None
    assert isinstance(policy.actor(), NumpyActor)
    with pytest.raises(UnsupportedPolicy):
        policy.actor("numpy")
    double = _policy()
    double.core.double()
    assert isinstance(double.actor(), NumpyActor)
    bidirectional = _policy()
    bidirectional.core.rnn = nn.LSTM(64, 64, batch_first=True, bidirectional=True)
    assert try_numpy_actor(bidirectional) is None


def test_actor_is_a_snapshot_of_the_weights() -> None:
    policy = _policy(core="gru")
    actor = policy.actor()
    obs = np.ones((1, OBS), dtype=np.float32)
    before, _ = actor.act(obs, None)
    with torch.no_grad():
        for p in policy.core.parameters():
            p.mul_(2)
    np.testing.assert_array_equal(actor.act(obs, None)[0], before)
    assert not np.allclose(policy.actor().act(obs, None)[0], before)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_actor_keeps_torch_on_cuda() -> None:
    policy = _policy()
    policy.core.cuda()
    assert isinstance(policy.actor(), NumpyActor)
