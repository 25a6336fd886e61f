"""Settings of the online-RL fleet's learners, read from ``FleetConfig.options`` (validated, never mutated).

The environment's own settings (CartPole's variant ranges, Meta-World's tasks) belong to its
family (:mod:`fleetmerge.fleet.rl.family`); :func:`fleetmerge.fleet.rl.registry.resolve_rl` splits the
options between the two.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

from fleetmerge.fleet.rl.agent import AgentConfig


@dataclass(frozen=True)
class RLConfig:
    """One robot's on-policy learner and its evaluation budget; one *update* is one
    rollout plus its gradient steps, so ``FleetConfig.local_steps`` is K updates between merges."""

    algo: Literal["ppo", "reinforce"] = "ppo"
    """Recurrent PPO (actor and critic merged) or REINFORCE (the paper's; actor only)."""
    num_envs: int = 8
    """Parallel envs per robot (all of the robot's own variant)."""
    rollout_steps: int = 64
    """PPO: steps per env per update (the hidden state carries across rollouts)."""
    epochs: int = 4
    """PPO: passes over each rollout."""
    minibatches: int = 2
    """PPO: minibatches per epoch (groups of sequence segments)."""
    lr: float = 3e-3
    """Adam learning rate (the robot's Adam state persists across rounds, permuted with its alignment)."""
    gamma: float = 0.99
    """Discount."""
    gae_lambda: float = 0.95
    """PPO: GAE λ."""
    clip: float = 0.2
    """PPO: ratio clip."""
    ent_coef: float = 0.01
    """Entropy bonus."""
    vf_coef: float = 0.5
    """PPO: value-loss weight."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip, per network (actor and critic separately)."""
    core: Literal["lstm", "gru"] = "gru"
    """Recurrent core of both networks."""
    hidden: int = 32
    """Recurrent units."""
    max_episode_steps: int = 500
    """Episode length limit, in training and evaluation (CartPole's score is the return divided by it)."""
    reward_scale: float = 1.0
    """Multiplies the rewards the learner trains on (a fleet-wide constant: nothing to merge);
    reported returns are unscaled."""
    bootstrap_truncation: bool = False
    """PPO: at the time limit add ``γ·V(final observation)`` to the last reward instead of treating
    the cut as a terminal state (for envs whose episodes only end at the time limit)."""
    eval_episodes: int = 8
    """Evaluation episodes per variant (greedy actions, seeds disjoint from training)."""
    align_episodes: int = 8
    """FLEET-MERGE on a robot: its most recent episodes used by the distillation objective."""
    align_window: int = 128
    """... each cut to its first this many steps (from the episode start, so from a zero state)."""
    align_guard: bool = False
    """FLEET-MERGE on a robot: keep the hard permutation only if it lowers the distillation loss along
    the path from the anchor (mean over λ = 0.25, 0.5, 0.75) compared with the identity."""

    def __post_init__(self) -> None:
        if self.algo not in ("ppo", "reinforce"):
            raise ValueError(f"algo must be 'ppo' or 'reinforce', got {self.algo!r}")
        counts = (self.num_envs, self.rollout_steps, self.epochs, self.minibatches, self.eval_episodes)
        if min(counts) < 1 or self.max_episode_steps < 1 or self.align_episodes < 1:
            raise ValueError(f"counts in {self} must be >= 1")
        if self.reward_scale <= 0:
            raise ValueError(f"reward_scale must be positive, got {self.reward_scale}")

    def agent_config(self) -> AgentConfig:
        return AgentConfig(core=self.core, hidden=self.hidden, critic=self.algo == "ppo")

    @staticmethod
    def from_options(options: Mapping[str, Any]) -> RLConfig:
        """The settings in ``options``; an unknown key raises, listing the valid ones."""
        known = {f.name for f in fields(RLConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"the RL learner has no options {unknown}; it knows {sorted(known)}")
        return RLConfig(**dict(options))

    def to_json(self) -> dict[str, Any]:
        return asdict(self)
