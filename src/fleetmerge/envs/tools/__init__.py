"""FLEET-TOOLS: tool-use tasks for a Franka Panda in Drake, with keypoint experts.

Needs the ``tools`` extra (Drake, pybullet's Panda description, Gymnasium)::

    pip install -e '.[tools]'

Nothing here is imported by ``import fleetmerge``; environments are registered by an explicit
call to :func:`register_envs`, after which ``gymnasium.make("fleetmerge/Tools-Wrench-v0",
tool_instance=2)`` works.
"""

from __future__ import annotations

try:
    import gymnasium  # noqa: F401
    import pybullet_data  # noqa: F401
    import pydrake  # noqa: F401
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "fleetmerge.envs.tools needs Drake, pybullet and gymnasium: pip install -e '.[tools]'"
    ) from err

from .collect import collect_episode
from .env import ACTION_LIMITS, CONTROL_DT, ToolsEnv
from .expert import ExpertConfig, ExpertPolicy, InfeasibleIKError
from .registration import ENV_IDS, env_id, register_envs
from .tasks import TASKS, make_task
from .toolgen import NUM_INSTANCES, TOOL_CLASSES, ToolSpec, UnknownToolError, make_tool

__all__ = [
    "ACTION_LIMITS",
    "CONTROL_DT",
    "ENV_IDS",
    "NUM_INSTANCES",
    "TASKS",
    "TOOL_CLASSES",
    "ExpertConfig",
    "ExpertPolicy",
    "InfeasibleIKError",
    "ToolSpec",
    "ToolsEnv",
    "UnknownToolError",
    "collect_episode",
    "env_id",
    "make_task",
    "make_tool",
    "register_envs",
]
