"""A robot's on-policy learner (agent, Adam, envs) and FLEET-MERGE alignment on its own trajectories.

The learner is the RL counterpart of the behaviour-cloning :class:`fleetmerge.fleet.robot.Robot`:
the server sends weights, the learner runs K updates on its own env variant and sends back an
:class:`fleetmerge.fleet.robot.Update`. Its Adam moments stay on the robot across rounds; when the
robot's weights are permuted by its alignment, the moments are permuted with them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.func import functional_call

from fleetmerge.fleet.methods import aligns_on_robot
from fleetmerge.fleet.rl.agent import RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.ppo import ppo_update
from fleetmerge.fleet.rl.reinforce import reinforce_update
from fleetmerge.fleet.rl.robot_env import RobotEnv, make_vector_env
from fleetmerge.fleet.rl.rollout import EnvRunner, pad_episodes
from fleetmerge.fleet.robot import Update, derive_seed
from fleetmerge.merge import AlignConfig, LossFn, interpolate, soft_align
from fleetmerge.symmetry import PermutationSpec, apply_permutation, identity_perms, moved_fraction
from fleetmerge.symmetry.spec import Params, Perms

MOMENTS = ("exp_avg", "exp_avg_sq")


@dataclass
class Learner:
    """One robot's learning state. ``updates`` counts the updates it has run (it seeds each one)."""

    robot: int
    agent: RecurrentActorCritic
    optimiser: torch.optim.Adam
    runner: EnvRunner
    config: RLConfig
    seed: int
    updates: int = 0

    def params(self) -> Params:
        return {k: v.detach().clone() for k, v in self.agent.state_dict().items()}

    def load(self, params: Mapping[str, torch.Tensor]) -> None:
        self.agent.load_state_dict(dict(params))

    def update(self) -> dict[str, float]:
        """One on-policy update (a rollout and its gradient steps)."""
        seed = derive_seed(self.seed, "update", self.updates)
        generator = torch.Generator().manual_seed(seed)
        if self.config.algo == "ppo":
            metrics = ppo_update(self.agent, self.optimiser, self.runner, self.config, generator)
        else:
            metrics = reinforce_update(
                self.agent, self.optimiser, self.runner, self.config, generator, seed % 2**31
            )
        self.updates += 1
        return metrics

    def train(self, updates: int) -> dict[str, float]:
        """``updates`` updates; ``train/episode_return`` is the mean return of the episodes finished."""
        rows = [self.update() for _ in range(updates)]
        finished, successes = self.runner.pop_returns(), self.runner.pop_successes()
        metrics = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} if rows else {}
        if self.config.algo == "ppo" and finished:
            metrics["train/episode_return"] = float(np.mean(finished))
        if successes and self.runner.reports_success:
            metrics["train/success"] = float(np.mean(successes))
        metrics["train/env_steps"] = float(updates * self.env_steps_per_update)
        return metrics

    @property
    def env_steps_per_update(self) -> int:
        return self.config.num_envs * (self.config.rollout_steps if self.config.algo == "ppo" else 1)

    def moments(self) -> dict[str, torch.Tensor]:
        """Adam's moments and step counts as named tensors (``adam.exp_avg.<key>`` ...)."""
        out = {}
        for name, param in self.agent.named_parameters():
            for k, v in self.optimiser.state.get(param, {}).items():
                out[f"adam.{k}.{name}"] = v.detach().clone()
        return out

    def load_moments(self, tensors: Mapping[str, torch.Tensor]) -> None:
        self.optimiser.state.clear()
        for name, param in self.agent.named_parameters():
            if f"adam.step.{name}" in tensors:
                self.optimiser.state[param] = {
                    k: tensors[f"adam.{k}.{name}"].clone() for k in ("step", *MOMENTS)
                }

    def permute_moments(self, spec: PermutationSpec, perms: Perms) -> None:
        """Permute Adam's moments like the weights (``apply_permutation`` on each moment)."""
        for k in MOMENTS:
            named = {
                n: self.optimiser.state[p][k]
                for n, p in self.agent.named_parameters()
                if p in self.optimiser.state
            }
            moved = apply_permutation(spec, perms, named)
            for n, p in self.agent.named_parameters():
                if n in moved:
                    self.optimiser.state[p][k] = moved[n]

    def snapshot(self) -> dict[str, Any]:
        return {"updates": self.updates, "runner": self.runner.snapshot()}

    def restore(self, snapshot: Mapping[str, Any], tensors: Mapping[str, torch.Tensor]) -> None:
        self.updates = int(snapshot["updates"])
        runner = {k.removeprefix("runner."): v for k, v in tensors.items() if k.startswith("runner.")}
        self.runner.restore(snapshot["runner"], runner)
        self.load({k.removeprefix("params."): v for k, v in tensors.items() if k.startswith("params.")})
        self.load_moments(tensors)

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Weights, Adam moments and the runner's arrays (``params.*``, ``adam.*``, ``runner.*``)."""
        runner = {f"runner.{k}": v for k, v in self.runner.tensors().items()}
        return {**{f"params.{k}": v for k, v in self.params().items()}, **self.moments(), **runner}


def make_learner(
    robot: int,
    agent: RecurrentActorCritic,
    variants: tuple[RobotEnv, ...],
    config: RLConfig,
    seed: int,
) -> Learner:
    """A learner on ``variants`` (one per env); its envs are reset with a seed derived from ``seed``."""
    runner = EnvRunner(
        variants,
        config.max_episode_steps,
        derive_seed(seed, "envs") % 2**31,
        config.align_episodes,
        recent_window=config.align_window,
        reward_scale=config.reward_scale,
    )
    optimiser = torch.optim.Adam(agent.parameters(), lr=config.lr, eps=1e-5)
    return Learner(robot, agent, optimiser, runner, config, seed)


def distillation_loss(
    agent: RecurrentActorCritic,
    local: Mapping[str, torch.Tensor],
    obs: torch.Tensor,
    mask: torch.Tensor,
) -> LossFn:
    """A robot's alignment objective on its own trajectories ``obs`` ``(B, L, D)`` (``mask`` ``(B, L)``).

    ``loss(candidate) = KL(π_local || π_candidate)`` averaged over the real steps (categorical or
    Gaussian, ``agent.head.kl``), plus, with a critic, the squared value error to the local critic
    divided by the local values' variance.
    """
    with torch.no_grad():
        target_out, target_values, _ = functional_call(agent, dict(local), (obs,))
        target = target_out[mask]
        value_target = None if target_values is None else target_values[mask]
        value_scale = 1.0 if value_target is None else float(value_target.var().clamp_min(1e-6))

    def loss(candidate: Params) -> torch.Tensor:
        out, values, _ = functional_call(agent, candidate, (obs,))
        kl = agent.head.kl(target, out[mask]).mean()
        if values is None or value_target is None:
            return kl
        return kl + (values[mask] - value_target).square().mean() / value_scale

    return loss


def align_learner(
    learner: Learner,
    spec: PermutationSpec,
    anchor: Mapping[str, torch.Tensor],
    config: AlignConfig,
    window: int,
) -> tuple[Params, Perms | None, dict[str, float]]:
    """FLEET-MERGE on the robot: align its weights to ``anchor`` with the distillation objective on
    its most recent episodes; ``perms`` is ``None`` when it has no finished episode yet."""
    episodes = [*learner.runner.recent, *(h for h in learner.runner.histories() if len(h))]
    params = learner.params()
    if not episodes:
        return params, None, {}
    obs, mask = pad_episodes(episodes, window)
    generator = torch.Generator().manual_seed(derive_seed(learner.seed, "align", learner.updates))
    loss_fn = distillation_loss(learner.agent, params, obs, mask)
    alignment = soft_align(spec, anchor, params, loss_fn=loss_fn, config=config, generator=generator)
    perms, aligned = alignment.perms, apply_permutation(spec, alignment.perms, params)
    metrics = {
        "align/seconds": float(alignment.info["seconds"]),
        "align/skipped": float(alignment.info["skipped"] is not None),
    }
    if learner.config.align_guard:
        kept = path_loss(loss_fn, anchor, aligned) < path_loss(loss_fn, anchor, params)
        metrics["align/kept"] = float(kept)
        if not kept:
            perms, aligned = identity_perms(spec), params
    metrics["align/moved_fraction"] = moved_fraction(perms)
    if alignment.info["loss_last"] is not None and math.isfinite(alignment.info["loss_last"]):
        metrics["align/loss"] = float(alignment.info["loss_last"])
    return aligned, perms, metrics


@torch.no_grad()
def path_loss(
    loss_fn: LossFn, anchor: Mapping[str, torch.Tensor], params: Mapping[str, torch.Tensor]
) -> float:
    """Mean of ``loss_fn`` at ``(1-λ)·anchor + λ·params`` for λ in (0.25, 0.5, 0.75)."""
    return float(np.mean([float(loss_fn(interpolate(anchor, params, lam))) for lam in (0.25, 0.5, 0.75)]))


def learner_step(
    learner: Learner,
    spec: PermutationSpec,
    global_params: Mapping[str, torch.Tensor],
    *,
    method: str,
    updates: int,
    align: AlignConfig,
    align_on_robot: bool,
) -> Update:
    """One round on a robot: load the global weights, run ``updates`` updates, align if asked."""
    start = time.perf_counter()
    learner.load(global_params)
    metrics = learner.train(updates)
    params = learner.params()
    if aligns_on_robot(method, align_on_robot):
        params, perms, align_metrics = align_learner(
            learner, spec, global_params, align, learner.config.align_window
        )
        if perms is not None:
            learner.permute_moments(spec, perms)
        metrics.update(align_metrics)
    metrics["robot/seconds"] = time.perf_counter() - start
    return Update(learner.robot, params, learner.config.num_envs * updates, metrics)


@torch.no_grad()
def greedy_episodes(
    agent: RecurrentActorCritic, variant: RobotEnv, episodes: int, max_episode_steps: int, seed: int
) -> np.ndarray:
    """Returns ``(episodes,)`` of greedy (argmax / mean) episodes on ``variant``, one per env, seeded."""
    envs = make_vector_env([variant] * episodes, max_episode_steps)
    obs, _ = envs.reset(seed=seed)
    state = agent.actor.initial_state(episodes)
    alive = np.ones(episodes, dtype=bool)
    total = np.zeros(episodes)
    while alive.any():
        out, state = agent.actor_out(torch.as_tensor(obs, dtype=torch.float32)[:, None], state)
        obs, reward, terminated, truncated, _ = envs.step(agent.head.to_env(agent.head.greedy(out[:, 0])))
        total += reward * alive
        alive &= ~np.logical_or(terminated, truncated)
    envs.close()
    return total


def evaluate(agent: RecurrentActorCritic, variant: RobotEnv, config: RLConfig, seed: int) -> float:
    """Mean return of ``config.eval_episodes`` greedy episodes on ``variant`` (one per env, seeded)."""
    return float(greedy_episodes(agent, variant, config.eval_episodes, config.max_episode_steps, seed).mean())
