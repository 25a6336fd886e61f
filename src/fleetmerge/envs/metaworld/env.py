"""Building environments and scripted experts; importing this module needs no simulator."""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from fleetmerge.envs.metaworld.tasks import all_tasks, require_metaworld, resolve_tasks, task_index

if TYPE_CHECKING:
    from fleetmerge.envs.metaworld.gym_env import MetaWorldEnv

__all__ = ["ExpertActor", "expert_policy", "make_env", "obs_dim"]

_STATE_DIM = 39  # gym_env.STATE_DIM, repeated so that this module imports without the simulator
_EXPERT_WARNING = r"Constant\(s\) may be too high"  # metaworld.policies.policy.move, harmless


def obs_dim(*, task_id_onehot: bool) -> int:
    """Observation size: 39, or 39 + 50 with the one-hot task id."""
    return _STATE_DIM + (len(all_tasks()) if task_id_onehot else 0)


def make_env(task: str, *, seed: int, task_id_onehot: bool, max_steps: int = 500) -> MetaWorldEnv:
    """A Gymnasium environment for one Meta-World v3 task (see ``MetaWorldEnv``).

    ``seed`` seeds the environment's generator, so ``reset()`` without a seed is reproducible
    too; ``reset(seed=s)`` reseeds it. Raises ``ValueError`` for an unknown task and
    ``ImportError`` (with the install command) without the metaworld extra.
    """
    (name,) = resolve_tasks([task])
    gym_env = importlib.import_module("fleetmerge.envs.metaworld.gym_env")
    env: MetaWorldEnv = gym_env.MetaWorldEnv(
        name, seed=seed, task_id_onehot=task_id_onehot, max_steps=max_steps
    )
    return env


def expert_policy(task: str) -> Any:
    """A fresh scripted expert of ``task`` from ``metaworld.policies.ENV_POLICY_MAP``.

    Its ``get_action(obs)`` maps one 39-D state observation to a ``(4,)`` float32 action.
    """
    (name,) = resolve_tasks([task])
    require_metaworld()
    policies = importlib.import_module("metaworld.policies")
    return policies.ENV_POLICY_MAP[name]()


class ExpertActor:
    """Meta-World's scripted experts behind the ``Actor`` protocol (memoryless: state is None).

    With one task every row of a batch is that task. With several, each row's task is read from
    its one-hot task id, so observations must carry one (``task_id_onehot=True``). Actions are
    clipped to [-1, 1], as the environment applies them.
    """

    def __init__(self, tasks: str | Sequence[str]) -> None:
        self.tasks = resolve_tasks(tasks)
        self._experts = {task_index(task): expert_policy(task) for task in self.tasks}

    def initial_state(self, batch_size: int) -> None:
        """No recurrent state."""
        return None

    def act(self, obs: np.ndarray, state: None) -> tuple[np.ndarray, None]:
        """``obs`` ``(E, 39)`` or ``(E, 89)`` → actions ``(E, 4)`` float32."""
        indices = self._row_tasks(np.asarray(obs))
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_EXPERT_WARNING)
            actions = [
                self._experts[i].get_action(row[:_STATE_DIM]) for i, row in zip(indices, obs, strict=True)
            ]
        return np.clip(np.asarray(actions, dtype=np.float32), -1.0, 1.0), None

    def _row_tasks(self, obs: np.ndarray) -> list[int]:
        if obs.ndim != 2 or obs.shape[1] not in (_STATE_DIM, obs_dim(task_id_onehot=True)):
            raise ValueError(f"ExpertActor: obs must be (E, 39) or (E, 89), got {obs.shape}")
        if len(self._experts) == 1:
            return [next(iter(self._experts))] * obs.shape[0]
        if obs.shape[1] == _STATE_DIM:
            raise ValueError(
                f"ExpertActor over {len(self.tasks)} tasks needs the one-hot task id in the "
                "observations to know each row's task: build the envs with task_id_onehot=True"
            )
        indices = [int(i) for i in np.argmax(obs[:, _STATE_DIM:], axis=1)]
        unknown = sorted({all_tasks()[i] for i in indices} - set(self.tasks))
        if unknown:
            raise ValueError(f"ExpertActor has no expert for {unknown}; it holds {self.tasks}")
        return indices
