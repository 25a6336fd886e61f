"""Recurrent actor-critic: symmetry, hidden-state carry across rollouts, and learning sanity."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fleetmerge.fleet.rl.agent import RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.envs import CartPoleVariant
from fleetmerge.fleet.rl.learner import align_learner, distillation_loss, evaluate, make_learner
from fleetmerge.fleet.rl.rollout import EnvRunner, collect, segment_forward, segments
from fleetmerge.merge import AlignConfig
from fleetmerge.symmetry import apply_permutation, random_perms


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _agent(core: str = "gru", critic: bool = True, seed: int = 0) -> RecurrentActorCritic:
    torch.manual_seed(seed)
    return RecurrentActorCritic(RLConfig(core=core, algo="ppo" if critic else "reinforce").agent_config())  # type: ignore[arg-type]


def _runner(seed: int = 0, envs: int = 3) -> EnvRunner:
    return EnvRunner((CartPoleVariant(),) * envs, max_episode_steps=30, seed=seed)


@pytest.mark.parametrize("core", ["gru", "lstm"])
def test_permuting_actor_and_critic_leaves_outputs_unchanged(core: str) -> None:
    agent = _agent(core)
    spec = agent.permutation_spec()
    assert any(k.startswith("critic.") for k in spec.axes) and any(n.startswith("actor.") for n in spec.sizes)
    obs = torch.randn(4, 7, 2)
    logits, values, _ = agent(obs)
    permuted = _agent(core, seed=1)
    perms = random_perms(spec, torch.Generator().manual_seed(0))
    permuted.load_state_dict(apply_permutation(spec, perms, agent.state_dict()))
    logits2, values2, _ = permuted(obs)
    torch.testing.assert_close(logits2, logits)
    assert values is not None and values2 is not None
    torch.testing.assert_close(values2, values)


@pytest.mark.parametrize("core", ["gru", "lstm"])
def test_hidden_state_carries_across_rollout_boundaries(core: str) -> None:
    """Two rollouts of 25 steps act exactly like one of 50 (episodes of 30 steps cross the boundary)."""
    agent = _agent(core)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    split_runner, whole_runner = _runner(), _runner()
    halves = [collect(agent, split_runner, 25, g1) for _ in range(2)]
    whole = collect(agent, whole_runner, 50, g2)
    assert bool(whole.starts[25:].any()) and not bool(halves[1].starts[0].all())
    torch.testing.assert_close(torch.cat([h.actions for h in halves]), whole.actions)
    torch.testing.assert_close(torch.cat([h.logprobs for h in halves]), whole.logprobs, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.cat([h.values for h in halves]), whole.values, atol=1e-4, rtol=0)


def test_segments_replay_the_rollout_exactly() -> None:
    """Training re-runs a rollout as segments from stored states: the same log-probs as when acting."""
    agent = _agent()
    runner = _runner(envs=4)
    collect(agent, runner, 17, torch.Generator().manual_seed(0))  # start mid-episode
    rollout = collect(agent, runner, 40, torch.Generator().manual_seed(1))
    seg = segments(rollout.starts)
    assert len(seg.owner) > 4 and int(seg.valid.sum()) == rollout.actions.numel()
    logits, values = segment_forward(agent, rollout, seg)
    t, e = seg.time[seg.valid], seg.env[seg.valid]
    logp = torch.log_softmax(logits[seg.valid], -1).gather(1, rollout.actions[t, e][:, None])[:, 0]
    torch.testing.assert_close(logp, rollout.logprobs[t, e], atol=1e-5, rtol=0)
    assert values is not None
    torch.testing.assert_close(values[seg.valid], rollout.values[t, e], atol=1e-4, rtol=0)


def test_distillation_loss_is_zero_for_the_local_policy_and_its_permutations() -> None:
    agent = _agent()
    spec = agent.permutation_spec()
    local = agent.state_dict()
    obs, mask = torch.randn(3, 9, 2), torch.ones(3, 9, dtype=torch.bool)
    loss = distillation_loss(agent, local, obs, mask)
    permuted = apply_permutation(spec, random_perms(spec, torch.Generator().manual_seed(1)), local)
    assert float(loss(local)) < 1e-8 and float(loss(permuted)) < 1e-8
    assert float(loss(_agent(seed=5).state_dict())) > 1e-3


def _learn(algo: str, updates: int, seed: int, lr: float = 3e-3) -> float:
    config = RLConfig(algo=algo, num_envs=8, rollout_steps=64, lr=lr)  # type: ignore[arg-type]
    torch.manual_seed(seed)
    agent = RecurrentActorCritic(config.agent_config())
    learner = make_learner(0, agent, (CartPoleVariant(),) * config.num_envs, config, seed)
    before = evaluate(agent, CartPoleVariant(), config, 1000 + seed)
    learner.train(updates)
    after = evaluate(agent, CartPoleVariant(), config, 1000 + seed)
    assert np.isfinite(before)
    return after


def test_ppo_learns_masked_cartpole() -> None:
    """Measured (seeds 0, 1, 2; 12 updates = 6144 steps): greedy returns 155, 213, 243; untrained 9-10."""
    assert _learn("ppo", 12, seed=0) >= 100


def test_reinforce_learns_masked_cartpole() -> None:
    """Measured (seeds 0, 1, 2; 40 updates of 8 episodes, lr 1e-2): greedy returns 500, 190, 176;
    untrained 9-10 (at lr 3e-3, 20 updates only reach 26-27)."""
    assert _learn("reinforce", 40, seed=0, lr=1e-2) >= 100


def test_guarded_alignment_keeps_the_identity_when_nothing_is_gained() -> None:
    """A robot whose weights equal the anchor: the guard refuses any permutation (no lower path loss)."""
    config = RLConfig(num_envs=2, rollout_steps=16, align_guard=True, align_window=16)
    agent = _agent()
    learner = make_learner(0, agent, (CartPoleVariant(),) * 2, config, seed=0)
    learner.train(1)
    spec = agent.permutation_spec()
    aligned, perms, metrics = align_learner(learner, spec, learner.params(), AlignConfig(steps=3), 16)
    assert perms is not None and metrics["align/kept"] == 0.0 and metrics["align/moved_fraction"] == 0.0
    assert all(torch.equal(aligned[k], v) for k, v in learner.params().items())
