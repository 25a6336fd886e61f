"""REINFORCE (Williams 1992), the paper's online-RL learner: whole episodes, Monte-Carlo returns.

One update: every env of the robot plays one episode from a seeded reset; the discounted
return-to-go of each step, normalised over the batch (a constant baseline), weights the log-probability
of the action taken. The actor is the only network.
"""

from __future__ import annotations

import torch

from fleetmerge.fleet.rl.agent import RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.ppo import clip_per_network
from fleetmerge.fleet.rl.rollout import EnvRunner, EpisodeBatch, collect_episodes


def returns_to_go(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """``G[:, t] = sum_k gamma^k rewards[:, t + k]`` for ``rewards`` ``(E, L)`` (padding is zero)."""
    out = torch.zeros_like(rewards)
    running = torch.zeros(rewards.shape[0])
    for t in reversed(range(rewards.shape[1])):
        running = rewards[:, t] + gamma * running
        out[:, t] = running
    return out


def reinforce_loss(
    agent: RecurrentActorCritic, batch: EpisodeBatch, config: RLConfig
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Policy-gradient loss of ``batch`` (re-run from the zero state at every episode start)."""
    out, _, _ = agent(batch.obs)
    taken = agent.head.log_prob(out, batch.actions)
    g = returns_to_go(batch.rewards, config.gamma)[batch.mask]
    adv = (g - g.mean()) / (g.std() + 1e-8) if g.numel() > 1 else g
    policy = -(taken[batch.mask] * adv).mean()
    entropy = agent.head.entropy(out)[batch.mask].mean()
    loss = policy - config.ent_coef * entropy
    return loss, {"policy": policy.detach(), "entropy": entropy.detach()}


def reinforce_update(
    agent: RecurrentActorCritic,
    optimiser: torch.optim.Optimizer,
    runner: EnvRunner,
    config: RLConfig,
    generator: torch.Generator,
    seed: int,
) -> dict[str, float]:
    """One batch of episodes and one gradient step; returns ``train/*`` metrics."""
    batch = collect_episodes(agent, runner, seed, generator)
    loss, parts = reinforce_loss(agent, batch, config)
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    clip_per_network(agent, config.max_grad_norm)
    optimiser.step()
    metrics = {f"train/{k}": float(v) for k, v in parts.items()}
    metrics["train/episode_return"] = float(batch.rewards.sum(1).mean()) / runner.reward_scale
    return metrics
