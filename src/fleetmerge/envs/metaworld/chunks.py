"""The worker side of ``collect``: run the expert over a range of attempts of one task.

Nothing here touches the disk: the parent process owns the files and appends what workers return.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np

from fleetmerge.envs.metaworld.env import expert_policy, make_env
from fleetmerge.envs.metaworld.seeds import demo_seed

if TYPE_CHECKING:
    from fleetmerge.envs.metaworld.gym_env import MetaWorldEnv

__all__ = ["Chunk", "ChunkResult", "Demo", "run_chunk"]

_STATE_DIM = 39
_EXPERT_WARNING = r"Constant\(s\) may be too high"  # metaworld.policies.policy.move, harmless


@dataclass(frozen=True)
class Chunk:
    """Expert attempts ``[start, stop)`` of ``task``; attempt ``a`` resets with ``demo_seed(seed, a)``."""

    task: str
    start: int
    stop: int
    seed: int
    max_steps: int
    task_id_onehot: bool
    stop_on_success: bool


@dataclass(frozen=True)
class Demo:
    """One successful attempt: ``obs`` ``(T, D)`` float32 before each action, ``actions`` ``(T, 4)``
    float32 as applied (clipped), ``rewards`` ``(T,)`` float32 after each action."""

    attempt: int
    seed: int
    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray


@dataclass(frozen=True)
class ChunkResult:
    """What a worker sends back for one chunk."""

    chunk: Chunk
    demos: list[Demo]
    """Successful attempts, in attempt order."""
    steps: int
    """Environment steps of every attempt, failed ones included."""
    seconds: float
    """Wall time of the chunk in the worker."""
    cpu_seconds: float
    """CPU time of the chunk in the worker (insensitive to other load on the machine)."""


def run_chunk(chunk: Chunk) -> ChunkResult:
    """Run the expert for every attempt of ``chunk`` and keep the successful episodes."""
    wall, cpu = time.perf_counter(), time.process_time()
    env = _worker_env(chunk.task, chunk.task_id_onehot, chunk.max_steps)
    expert = expert_policy(chunk.task)
    demos, steps = [], 0
    for attempt in range(chunk.start, chunk.stop):
        demo, success = _rollout(env, expert, attempt, demo_seed(chunk.seed, attempt), chunk.stop_on_success)
        steps += demo.actions.shape[0]
        if success:
            demos.append(demo)
    return ChunkResult(chunk, demos, steps, time.perf_counter() - wall, time.process_time() - cpu)


@lru_cache(maxsize=2)
def _worker_env(task: str, task_id_onehot: bool, max_steps: int) -> MetaWorldEnv:
    """One environment per task and process, reused across chunks (building one costs ~0.25 s).

    Reuse is exact: ``reset(seed=s)`` restores the whole simulator state, so an episode does not
    depend on what the environment ran before.
    """
    return make_env(task, seed=0, task_id_onehot=task_id_onehot, max_steps=max_steps)


def _rollout(
    env: MetaWorldEnv, expert: Any, attempt: int, seed: int, stop_on_success: bool
) -> tuple[Demo, bool]:
    """One expert episode from ``reset(seed=seed)``; returns it and whether it succeeded."""
    obs, _ = env.reset(seed=seed)
    rows_obs, rows_act, rows_rew = [], [], []
    success = False
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_EXPERT_WARNING)
        for _ in range(env.max_steps):
            action = np.clip(np.asarray(expert.get_action(obs[:_STATE_DIM]), dtype=np.float32), -1.0, 1.0)
            rows_obs.append(obs)
            rows_act.append(action)
            obs, reward, terminated, truncated, info = env.step(action)
            rows_rew.append(float(reward))
            success = success or bool(info["success"])
            if terminated or truncated or (stop_on_success and success):
                break
    rewards = np.asarray(rows_rew, dtype=np.float32)
    return Demo(attempt, seed, np.stack(rows_obs), np.stack(rows_act), rewards), success
