"""Explicit Gymnasium registration of the FLEET-TOOLS environments (no import side effects)."""

from __future__ import annotations

import gymnasium as gym

from .tasks import TASKS

VERSION = 0


def env_id(task: str) -> str:
    """Versioned id of a task, e.g. ``fleetmerge/Tools-Wrench-v0``."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose from {tuple(TASKS)}")
    return f"fleetmerge/Tools-{task.capitalize()}-v{VERSION}"


ENV_IDS: dict[str, str] = {task: env_id(task) for task in TASKS}


def register_envs() -> list[str]:
    """Register one env id per task (idempotent); returns the ids.

    Keyword arguments of :class:`~.env.ToolsEnv` (``tool_instance``, ``point_cloud``,
    ``num_points``, ``time_step``) pass through ``gymnasium.make``.
    """
    for task, name in ENV_IDS.items():
        if name in gym.registry:
            continue
        gym.register(
            id=name,
            entry_point="fleetmerge.envs.tools.env:ToolsEnv",
            kwargs={"task": task},
            max_episode_steps=TASKS[task]().max_steps,
        )
    return list(ENV_IDS.values())
