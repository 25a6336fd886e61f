"""The benchmarks of the RL fleet: what a robot's environment is, how a policy is scored, which agent.

An :class:`EnvFamily` is everything benchmark-specific the fleet loop needs — the robots' env
variants per seed, the agent's observation and action spaces, and the evaluation that gives a
variant's score in [0, 1] and mean return. The one mapping from benchmark name to family
is :mod:`fleetmerge.fleet.rl.registry` (it sits above the families, which import this module).

- ``cartpole`` (:class:`CartPoleFamily`): masked CartPole, one pole length and mass per robot,
  discrete actions, score = greedy return / ``max_episode_steps``.
- ``metaworld-rl`` (:class:`fleetmerge.fleet.rl.metaworld.MetaWorldFamily`): one Meta-World task per
  robot, continuous actions (Gaussian head), dense rewards, score = success rate.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, Protocol

from fleetmerge.fleet.rl.agent import AgentConfig, RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.envs import draw_variants
from fleetmerge.fleet.rl.learner import greedy_episodes
from fleetmerge.fleet.rl.robot_env import RobotEnv


@dataclass(frozen=True)
class EvalScore:
    """A policy's evaluation on one robot's variant."""

    score: float
    """In [0, 1]: what the summary reports (``per_task``, ``score_mean``)."""
    mean_return: float
    """Mean undiscounted, unscaled return of the evaluation episodes."""


class EnvFamily(Protocol):
    """What the RL fleet loop needs of a benchmark (see the module docstring)."""

    name: str
    score_name: str
    """What the score is, for ``summary.json`` (e.g. ``success rate``)."""

    def variants(self, robots: int, seed: int) -> list[RobotEnv]:
        """One env variant per robot for this run seed."""
        ...

    def task_keys(self, variants: list[RobotEnv]) -> list[str]:
        """The ``per_task`` key of each robot's variant (unique)."""
        ...

    def agent_config(self, rl: RLConfig) -> AgentConfig:
        """The recurrent actor-critic for these observations and actions."""
        ...

    def evaluate(self, agent: RecurrentActorCritic, variant: RobotEnv, rl: RLConfig, seed: int) -> EvalScore:
        """``rl.eval_episodes`` greedy episodes on ``variant`` from seeds derived from ``seed``, disjoint
        from the training episodes'."""
        ...

    def step_bytes(self) -> int:
        """Bytes one env step would cost to pool (observation, reward, action)."""
        ...

    def close(self) -> None:
        """Release what evaluation holds (environments)."""
        ...

    def to_json(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class CartPoleFamily:
    """Masked CartPole (velocities hidden); each robot's pole length and mass drawn per seed."""

    length_min: float = 0.3
    """Pole half-length range of the robots' variants (CartPole-v1: 0.5)."""
    length_max: float = 1.2
    mass_min: float = 0.05
    """Pole mass range of the robots' variants (CartPole-v1: 0.1)."""
    mass_max: float = 0.5
    name: str = "cartpole"

    def __post_init__(self) -> None:
        if not (0 < self.length_min <= self.length_max and 0 < self.mass_min <= self.mass_max):
            raise ValueError("variant ranges must be positive with min <= max")

    @property
    def score_name(self) -> str:
        return "greedy return / max_episode_steps"

    def variants(self, robots: int, seed: int) -> list[RobotEnv]:
        from fleetmerge.fleet.robot import derive_seed

        lengths, masses = (self.length_min, self.length_max), (self.mass_min, self.mass_max)
        return list(draw_variants(robots, derive_seed(seed, "variants") % 2**31, lengths, masses))

    def task_keys(self, variants: list[RobotEnv]) -> list[str]:
        """``robot_i``: the physics differ by seed (``summary["variants"]``)."""
        return [f"robot_{i}" for i in range(len(variants))]

    def agent_config(self, rl: RLConfig) -> AgentConfig:
        return rl.agent_config()

    def evaluate(self, agent: RecurrentActorCritic, variant: RobotEnv, rl: RLConfig, seed: int) -> EvalScore:
        mean = float(greedy_episodes(agent, variant, rl.eval_episodes, rl.max_episode_steps, seed).mean())
        return EvalScore(mean / rl.max_episode_steps, mean)

    def step_bytes(self) -> int:
        return 4 * 2 + 4 + 1  # float32 (x, θ), float32 reward, one action byte

    def close(self) -> None:
        pass

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def with_spaces(config: AgentConfig, obs_dim: int, actions: int, gaussian: bool) -> AgentConfig:
    """``config`` for ``obs_dim`` observations (unit scale) and ``actions`` actions."""
    return replace(
        config, obs_dim=obs_dim, num_actions=actions, gaussian=gaussian, obs_scale=(1.0,) * obs_dim
    )
