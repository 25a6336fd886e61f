"""The Gymnasium environment around one Meta-World v3 task.

Importing this module imports Meta-World and Gymnasium; use ``make_env`` from
``fleetmerge.envs.metaworld``, which checks the extra first and says how to install it.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from metaworld.env_dict import ALL_V3_ENVIRONMENTS

from fleetmerge.envs.metaworld.tasks import all_tasks, task_index

__all__ = ["ACTION_DIM", "STATE_DIM", "MetaWorldEnv"]

STATE_DIM = 39
"""Meta-World's state observation: hand xyz, gripper opening, two objects' xyz + quaternion (padded),
the same 18 values of the previous step, and the goal xyz."""
ACTION_DIM = 4
"""End-effector xyz displacement (scaled by 1/100 m inside Meta-World) and gripper effort, in [-1, 1]."""


class MetaWorldEnv(gym.Env[np.ndarray, np.ndarray]):
    """One Meta-World v3 task with the goal observable and a fresh, seeded layout at every reset.

    Observations are float32 ``(39,)``, or ``(39 + 50,)`` with ``task_id_onehot``: the one-hot
    runs over all 50 tasks in ``all_tasks()`` order, so a task's code is the same in MT10, MT50
    and any custom list. The observation space is unbounded and identical for every task, so
    environments of different tasks batch into one Gymnasium vector env. Actions are clipped to
    ``[-1, 1]``. ``terminated`` is always False (Meta-World has no terminal states);
    ``truncated`` is True after ``max_steps`` steps; ``info["success"]`` is 1.0 on a step where
    the task is solved.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(self, task: str, *, seed: int, task_id_onehot: bool, max_steps: int = 500) -> None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.task = task
        self.max_steps = int(max_steps)
        self.task_id_onehot = bool(task_id_onehot)
        self._raw: Any = ALL_V3_ENVIRONMENTS[task]()
        _configure(self._raw, self.max_steps)
        self._raw.seed(int(seed))
        self._onehot = np.zeros(len(all_tasks()) if task_id_onehot else 0, dtype=np.float32)
        if task_id_onehot:
            self._onehot[task_index(task)] = 1.0
        dim = STATE_DIM + self._onehot.size
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self.action_space.seed(int(seed))

    @property
    def raw(self) -> Any:
        """The underlying Meta-World ``SawyerXYZEnv`` (for inspection; do not reconfigure it)."""
        return self._raw

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``seed`` fixes its object and goal layout (see ``seeds``)."""
        super().reset(seed=seed)
        if seed is not None:
            self._raw.seed(int(seed))
        obs, info = self._raw.reset()
        return self._observe(obs), dict(info)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply one ``(4,)`` action (clipped to [-1, 1]); returns Gymnasium's 5-tuple."""
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"{self.task}: action must have shape ({ACTION_DIM},), got {action.shape}")
        obs, reward, terminated, truncated, info = self._raw.step(np.clip(action, -1.0, 1.0))
        return self._observe(obs), float(reward), bool(terminated), bool(truncated), info

    def step_into(self, action: np.ndarray, out: np.ndarray) -> tuple[float, bool, bool]:
        """``step`` for the evaluator's inner loop: the same numbers, less per-step work.

        ``action`` must already be a float32 ``(4,)`` array within [-1, 1] (the evaluator clips a
        whole wave's actions at once) and is not checked; the observation is written into ``out``,
        a float32 row of the observation's size. Returns ``(reward, done, success)``, ``done``
        being ``terminated or truncated``.
        """
        obs, reward, terminated, truncated, info = self._raw.step(action)
        out[:STATE_DIM] = obs  # the same float32 rounding as _observe's astype
        if self._onehot.size:
            out[STATE_DIM:] = self._onehot
        return float(reward), bool(terminated or truncated), bool(info["success"])

    def close(self) -> None:
        """Release the MuJoCo model and data."""
        self._raw.close()

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        state = obs.astype(np.float32)
        return np.concatenate([state, self._onehot]) if self._onehot.size else state


def _configure(raw: Any, max_steps: int) -> None:
    """Goal observable, a new layout drawn from the env's seeded generator at each reset, horizon.

    Meta-World 3.1.1 exposes these settings only as attributes; its own goal-observable classes
    (``ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE``) set the same ones, but then freeze one layout per
    environment instance. ``sawyer_observation_space`` is a cached property computed with the goal
    hidden: it must be recomputed, or every step would clip the goal to zeros.
    """
    raw._partially_observable = False
    raw.__dict__.pop("sawyer_observation_space", None)
    raw._freeze_rand_vec = False
    raw.seeded_rand_vec = True
    raw._set_task_called = True
    raw.max_path_length = max_steps
