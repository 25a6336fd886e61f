"""Meta-World for the RL fleet: one task per robot, continuous actions, dense rewards, success rate.

- A robot's variant is a task (:class:`MetaWorldTask`); its envs are ``fleetmerge.envs.metaworld``'s
  Gymnasium env (39-D state, goal observable, actions clipped to [-1, 1], dense reward,
  ``info["success"]``) inside :class:`ReplayEnv`.
- :class:`ReplayEnv` gives every training episode its own reset seed, derived from the env's seed and
  the episode's index and kept below ``EVAL_SEED_OFFSET``, so no training episode ever starts from an
  evaluation layout. It records the episode's actions; ``snapshot()`` is the seed, the index and the
  actions, and ``restore()`` resets to that seed and replays them (MuJoCo is deterministic), which is
  how a resumed run continues the very same episodes without pickling a simulator.
- The score of a variant is the success rate (any-step ``info["success"]``) of greedy actions (the
  Gaussian's mean, clipped) over ``eval_episodes`` episodes of the full horizon, on the evaluation
  seeds of ``fleetmerge.envs.metaworld.seeds``, run by its :class:`Evaluator`; the mean return
  over the same episodes is reported beside it.
"""

from __future__ import annotations

import base64
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from fleetmerge.envs.metaworld import obs_dim, require_metaworld, resolve_tasks
from fleetmerge.envs.metaworld.seeds import EVAL_SEED_OFFSET, MAX_BASE_SEED
from fleetmerge.fleet.rl.agent import AgentConfig, RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.family import EvalScore, with_spaces
from fleetmerge.fleet.rl.robot_env import RobotEnv
from fleetmerge.fleet.robot import derive_seed

ACTION_DIM = 4
"""End-effector displacement xyz and gripper effort, each in [-1, 1]."""


def training_seed(base: int, episode: int) -> int:
    """Reset seed of training episode ``episode`` of an env seeded ``base``: in ``[0, EVAL_SEED_OFFSET)``,
    so disjoint from every evaluation seed."""
    return derive_seed(int(base), "episode", int(episode)) % EVAL_SEED_OFFSET


class ReplayEnv(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """Seeds every episode of a Meta-World env and snapshots it as (seed, actions); see the module doc."""

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray]) -> None:
        super().__init__(env)
        self.base_seed = 0
        self.episode = -1
        self.actions: list[np.ndarray] = []

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """``reset(seed=s)`` starts episode 0 of base ``s``; ``reset()`` the next episode."""
        if seed is not None:
            self.base_seed, self.episode = int(seed), 0
        else:
            self.episode += 1
        self.actions = []
        return self.env.reset(seed=training_seed(self.base_seed, self.episode), options=options)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        act = np.array(action, dtype=np.float32)
        self.actions.append(act)
        return self.env.step(act)

    def snapshot(self) -> dict[str, Any]:
        actions = np.stack(self.actions) if self.actions else np.zeros((0, ACTION_DIM), np.float32)
        return {
            "base_seed": self.base_seed,
            "episode": self.episode,
            "actions": base64.b64encode(actions.astype(np.float32).tobytes()).decode("ascii"),
        }

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Reset to the snapshot's episode and replay its actions."""
        raw = base64.b64decode(snapshot["actions"])
        actions = np.frombuffer(raw, dtype=np.float32).reshape(-1, ACTION_DIM)
        self.base_seed, self.episode = int(snapshot["base_seed"]), int(snapshot["episode"])
        self.env.reset(seed=training_seed(self.base_seed, self.episode))
        self.actions = []
        for action in actions:
            self.step(action)


@dataclass(frozen=True)
class MetaWorldTask:
    """A robot's variant: one Meta-World v3 task."""

    task: str
    onehot: bool = False

    @property
    def name(self) -> str:
        return self.task

    def make(self, max_episode_steps: int) -> ReplayEnv:
        from fleetmerge.envs.metaworld import make_env

        return ReplayEnv(make_env(self.task, seed=0, task_id_onehot=self.onehot, max_steps=max_episode_steps))

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class GreedyActor:
    """The agent's actor behind the ``fleetmerge.envs.actor.Actor`` protocol: mean actions, clipped."""

    def __init__(self, agent: RecurrentActorCritic) -> None:
        self.agent = agent

    def initial_state(self, batch_size: int) -> Any:
        return self.agent.actor.initial_state(batch_size)

    @torch.no_grad()
    def act(self, obs: np.ndarray, state: Any) -> tuple[np.ndarray, Any]:
        out, state = self.agent.actor_out(torch.as_tensor(obs, dtype=torch.float32)[:, None], state)
        return self.agent.head.to_env(self.agent.head.greedy(out[:, 0])), state


@dataclass(frozen=True)
class MetaWorldFamily:
    """One robot per Meta-World task (tasks dealt round-robin when there are more robots)."""

    tasks: str = "reach,button-press,drawer-close,window-open"
    """Task names (``-v3`` optional), ``mt10`` or ``mt50``."""
    onehot: bool = False
    """Append the 50-way one-hot task id to the observation (off: the policy infers the task)."""
    name: str = "metaworld-rl"
    _evaluators: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        require_metaworld()
        resolve_tasks(self.tasks)

    @property
    def score_name(self) -> str:
        return "success rate (greedy actions, any-step info['success'], full horizon)"

    def variants(self, robots: int, seed: int) -> list[RobotEnv]:
        names = resolve_tasks(self.tasks)
        return [MetaWorldTask(names[i % len(names)], bool(self.onehot)) for i in range(robots)]

    def task_keys(self, variants: list[RobotEnv]) -> list[str]:
        """The task name (``robot_i:task`` when several robots hold one task)."""
        names = [v.name for v in variants]
        unique = len(set(names)) == len(names)
        return names if unique else [f"robot_{i}:{n}" for i, n in enumerate(names)]

    def agent_config(self, rl: RLConfig) -> AgentConfig:
        base = with_spaces(rl.agent_config(), obs_dim(task_id_onehot=bool(self.onehot)), ACTION_DIM, True)
        return replace(base, encoder=(rl.hidden,))

    def evaluate(self, agent: RecurrentActorCritic, variant: RobotEnv, rl: RLConfig, seed: int) -> EvalScore:
        """Episodes ``k < eval_episodes`` start from ``eval_seed(seed mod 1000, k)``."""
        result = self._evaluator(variant.name, rl).run(
            GreedyActor(agent), episodes_per_task=rl.eval_episodes, seed=seed % MAX_BASE_SEED
        )
        score = result.per_task[variant.name]
        return EvalScore(score.success_rate, score.mean_return)

    def _evaluator(self, task: str, rl: RLConfig) -> Any:
        from fleetmerge.envs.metaworld import Evaluator

        key = f"{task}/{rl.max_episode_steps}/{rl.eval_episodes}"
        if key not in self._evaluators:
            self._evaluators[key] = Evaluator(
                [task],
                task_id_onehot=bool(self.onehot),
                max_steps=rl.max_episode_steps,
                num_envs=rl.eval_episodes,
                stop_on_success=False,
            )
        return self._evaluators[key]

    def step_bytes(self) -> int:
        return 4 * obs_dim(task_id_onehot=bool(self.onehot)) + 4 + 4 * ACTION_DIM

    def close(self) -> None:
        for evaluator in self._evaluators.values():
            evaluator.close()
        self._evaluators.clear()

    def to_json(self) -> dict[str, Any]:
        return {"tasks": resolve_tasks(self.tasks), "onehot": bool(self.onehot)}
