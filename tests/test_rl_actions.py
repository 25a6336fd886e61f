"""Action heads against torch.distributions; the Gaussian actor-critic's symmetry; truncation bootstrap."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.distributions import Categorical as TorchCategorical
from torch.distributions import Normal, kl_divergence

from fleetmerge.fleet.rl.actions import Categorical, Gaussian
from fleetmerge.fleet.rl.agent import AgentConfig, RecurrentActorCritic
from fleetmerge.fleet.rl.envs import CartPoleVariant
from fleetmerge.fleet.rl.family import CartPoleFamily
from fleetmerge.fleet.rl.learner import distillation_loss
from fleetmerge.fleet.rl.registry import resolve_rl
from fleetmerge.fleet.rl.rollout import EnvRunner, collect
from fleetmerge.symmetry import apply_permutation, random_perms


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _gaussian_out(rows: int, dim: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.cat([torch.randn(rows, dim, generator=g), 0.5 * torch.randn(rows, dim, generator=g)], -1)


def test_gaussian_head_matches_torch_normal() -> None:
    head = Gaussian(3)
    out, other = _gaussian_out(5, 3, 0), _gaussian_out(5, 3, 1)
    mean, log_std = out[:, :3], out[:, 3:]
    reference = Normal(mean, log_std.exp())
    actions = head.sample(out, torch.Generator().manual_seed(2))
    torch.testing.assert_close(head.log_prob(out, actions), reference.log_prob(actions).sum(-1))
    torch.testing.assert_close(head.entropy(out), reference.entropy().sum(-1))
    torch.testing.assert_close(
        head.kl(out, other), kl_divergence(reference, Normal(other[:, :3], other[:, 3:].exp())).sum(-1)
    )
    torch.testing.assert_close(head.greedy(out), mean)
    big = torch.tensor([[-3.0, 0.5, 2.0]])
    np.testing.assert_array_equal(head.to_env(big), np.array([[-1.0, 0.5, 1.0]], dtype=np.float32))


def test_categorical_head_matches_torch_categorical() -> None:
    head = Categorical(4)
    logits, other = torch.randn(6, 4), torch.randn(6, 4)
    reference = TorchCategorical(logits=logits)
    actions = head.sample(logits, torch.Generator().manual_seed(0))
    assert actions.shape == (6,) and actions.dtype == torch.long
    torch.testing.assert_close(head.log_prob(logits, actions), reference.log_prob(actions))
    torch.testing.assert_close(head.entropy(logits), reference.entropy())
    torch.testing.assert_close(
        head.kl(logits, other), kl_divergence(reference, TorchCategorical(logits=other))
    )


def _gaussian_agent(seed: int) -> RecurrentActorCritic:
    torch.manual_seed(seed)
    config = AgentConfig(
        obs_dim=5, num_actions=3, gaussian=True, obs_scale=(1.0,) * 5, hidden=8, encoder=(8,)
    )
    return RecurrentActorCritic(config)


def test_gaussian_actor_critic_is_permutation_invariant_and_log_std_is_merged_unpermuted() -> None:
    agent = _gaussian_agent(0)
    spec = agent.permutation_spec()
    assert spec.axes["actor.log_std"] == (None,)
    with torch.no_grad():
        agent.actor.log_std.copy_(torch.tensor([-1.0, 0.0, 0.3]))
    obs = torch.randn(2, 6, 5)
    out, values, _ = agent(obs)
    assert out.shape == (2, 6, 6)
    torch.testing.assert_close(out[..., 3:], agent.actor.log_std.expand(2, 6, 3))
    permuted = _gaussian_agent(1)
    perms = random_perms(spec, torch.Generator().manual_seed(0))
    moved = apply_permutation(spec, perms, agent.state_dict())
    permuted.load_state_dict(moved)
    out2, values2, _ = permuted(obs)
    torch.testing.assert_close(out2, out)
    assert values is not None and values2 is not None
    torch.testing.assert_close(values2, values)
    loss = distillation_loss(agent, agent.state_dict(), obs, torch.ones(2, 6, dtype=torch.bool))
    assert float(loss(moved)) < 1e-8 < 1e-3 < float(loss(_gaussian_agent(2).state_dict()))


def test_truncated_episodes_bootstrap_gamma_times_the_final_value() -> None:
    """CartPole cut at 12 steps inside a 20-step rollout: with bootstrapping the last reward of each
    truncated episode gains γ·V(final obs), V read along the whole episode; nothing else changes."""
    torch.manual_seed(0)
    agent = RecurrentActorCritic(AgentConfig())
    variant = CartPoleVariant(1.0, 0.3)
    plain, boot = (EnvRunner((variant,) * 3, 12, seed=4) for _ in range(2))
    a = collect(agent, plain, 20, torch.Generator().manual_seed(1))
    b = collect(agent, boot, 20, torch.Generator().manual_seed(1), bootstrap_gamma=0.9)
    torch.testing.assert_close(a.actions, b.actions)
    changed = {(int(t), int(e)) for t, e in ((b.rewards - a.rewards).abs() > 1e-7).nonzero()}
    cut = {(11, e) for e in range(3) if bool(a.dones[11, e]) and not bool(a.dones[:11, e].any())}
    assert cut and changed == cut
    for t, e in cut:
        env = variant.make(12)  # the vector env seeds sub-env e with seed + e
        env.reset(seed=4 + e)
        final = [env.step(int(a.actions[s, e]))[0] for s in range(t + 1)][-1]
        episode = torch.cat([a.obs[: t + 1, e], torch.as_tensor(final)[None]])
        _, values, _ = agent(episode[None])
        assert values is not None
        torch.testing.assert_close(b.rewards[t, e] - a.rewards[t, e], 0.9 * values[0, -1], atol=1e-5, rtol=0)


def test_options_are_split_between_the_family_and_the_learner() -> None:
    family, rl = resolve_rl("cartpole", {"length_min": 0.4, "num_envs": 3})
    assert family == CartPoleFamily(length_min=0.4) and rl.num_envs == 3
    with pytest.raises(ValueError, match=r"no options \['bogus'\].*length_min.*num_envs"):
        resolve_rl("cartpole", {"bogus": 1})
    with pytest.raises(ValueError, match="reward_scale"):
        resolve_rl("cartpole", {"reward_scale": 0.0})
