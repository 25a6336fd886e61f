"""Recurrent PPO (clipped objective, GAE), actor and critic both recurrent, trained on segments.

One update: collect a rollout (hidden state burnt in from the current episodes), compute GAE
advantages, then ``epochs`` passes over random minibatches of sequence segments, each segment
re-run from its stored initial state. Truncation at the time limit is treated as termination (as in
CleanRL's PPO) unless ``RLConfig.bootstrap_truncation`` is set: then the critic's value of the final
observation, read from its carried state, is added to the last reward (Meta-World, whose episodes
only ever end at the time limit). The action distribution is the agent's ``head`` (categorical or
Gaussian, :mod:`fleetmerge.fleet.rl.actions`).
"""

from __future__ import annotations

import torch

from fleetmerge.fleet.rl.agent import RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.rollout import EnvRunner, Rollout, Segments, collect, segment_forward, segments


def gae(rollout: Rollout, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns ``(T, E)`` by generalised advantage estimation."""
    steps = rollout.rewards.shape[0]
    advantages = torch.zeros_like(rollout.rewards)
    running = torch.zeros_like(rollout.last_value)
    for t in reversed(range(steps)):
        following = rollout.last_value if t == steps - 1 else rollout.values[t + 1]
        alive = (~rollout.dones[t]).to(torch.float32)
        delta = rollout.rewards[t] + gamma * following * alive - rollout.values[t]
        running = delta + gamma * lam * alive * running
        advantages[t] = running
    return advantages, advantages + rollout.values


def clip_per_network(agent: RecurrentActorCritic, max_norm: float) -> None:
    """Clip the gradient norm of the actor and of the critic separately."""
    for core in agent.cores():
        if core is not None and max_norm > 0:
            torch.nn.utils.clip_grad_norm_(core.parameters(), max_norm)


def ppo_loss(
    agent: RecurrentActorCritic,
    rollout: Rollout,
    seg: Segments,
    seg_rows: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    config: RLConfig,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The clipped PPO loss on the segments ``seg_rows`` of ``rollout``."""
    out, values = segment_forward(agent, rollout, seg, seg_rows)
    valid = seg.valid[seg_rows]
    t, e = seg.time[seg_rows][valid], seg.env[seg_rows][valid]
    new_logp = agent.head.log_prob(out[valid], rollout.actions[t, e])
    adv = advantages[t, e]
    adv = (adv - adv.mean()) / (adv.std() + 1e-8) if adv.numel() > 1 else adv
    ratio = torch.exp(new_logp - rollout.logprobs[t, e])
    policy = -torch.min(ratio * adv, ratio.clamp(1 - config.clip, 1 + config.clip) * adv).mean()
    assert values is not None, "PPO needs the critic"
    value = 0.5 * (values[valid] - returns[t, e]).square().mean()
    entropy = agent.head.entropy(out[valid]).mean()
    loss = policy + config.vf_coef * value - config.ent_coef * entropy
    return loss, {"policy": policy.detach(), "value": value.detach(), "entropy": entropy.detach()}


def ppo_update(
    agent: RecurrentActorCritic,
    optimiser: torch.optim.Optimizer,
    runner: EnvRunner,
    config: RLConfig,
    generator: torch.Generator,
) -> dict[str, float]:
    """Collect one rollout and run the PPO epochs on it; returns ``train/*`` metrics."""
    gamma = config.gamma if config.bootstrap_truncation else None
    rollout = collect(agent, runner, config.rollout_steps, generator, bootstrap_gamma=gamma)
    advantages, returns = gae(rollout, config.gamma, config.gae_lambda)
    seg = segments(rollout.starts)
    count = len(seg.owner)
    stats: list[dict[str, torch.Tensor]] = []
    for _ in range(config.epochs):
        order = torch.randperm(count, generator=generator)
        for rows in order.chunk(min(config.minibatches, count)):
            loss, parts = ppo_loss(agent, rollout, seg, rows, advantages, returns, config)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            clip_per_network(agent, config.max_grad_norm)
            optimiser.step()
            stats.append(parts)
    return {f"train/{k}": float(torch.stack([s[k] for s in stats]).mean()) for k in stats[0]}
