"""Environments stepped in a worker process, so that evaluation can use a second core.

``EnvSlots`` is the in-process set of environments of an evaluation wave; ``RemoteSlots`` holds the
same in a spawned worker and talks to it over a pipe. Both answer the same calls (``prepare``,
``reset``, ``step_async`` then ``step_wait``, ``close``): the caller starts every group's step,
then waits on them in order, so this process steps its own share while the workers step theirs.
A step's results are bitwise those of the same environments in-process, so evaluation results do
not depend on where an environment runs.
"""

from __future__ import annotations

import multiprocessing
import traceback
from collections import Counter
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any

import numpy as np

from fleetmerge.envs.metaworld.env import make_env, obs_dim

if TYPE_CHECKING:
    from fleetmerge.envs.metaworld.gym_env import MetaWorldEnv

__all__ = ["EnvSlots", "RemoteSlots", "StepBatch"]

StepBatch = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""``(obs (n, D) float32, rewards (n,), done (n,) bool, success (n,) bool)`` for n slots."""


class EnvSlots:
    """One environment per slot of a wave; environments are built once per task and reused."""

    def __init__(self, *, task_id_onehot: bool, max_steps: int) -> None:
        self.task_id_onehot = task_id_onehot
        self.max_steps = max_steps
        self._dim = obs_dim(task_id_onehot=task_id_onehot)
        self._pool: dict[str, list[MetaWorldEnv]] = {}
        self._slots: list[MetaWorldEnv] = []
        self._pending: tuple[np.ndarray, np.ndarray] | None = None

    def prepare(self, tasks: list[str]) -> None:
        """Build (if needed) enough environments for a wave whose slots run ``tasks``."""
        for task, count in Counter(tasks).items():
            pool = self._pool.setdefault(task, [])
            while len(pool) < count:
                pool.append(
                    make_env(task, seed=0, task_id_onehot=self.task_id_onehot, max_steps=self.max_steps)
                )

    def reset(self, tasks: list[str], seeds: list[int]) -> np.ndarray:
        """Assign one environment per slot and reset slot i with ``seeds[i]``; returns ``(n, D)`` obs."""
        self.prepare(tasks)
        used: Counter[str] = Counter()
        self._slots = []
        for task in tasks:
            self._slots.append(self._pool[task][used[task]])
            used[task] += 1
        return np.stack([env.reset(seed=seed)[0] for env, seed in zip(self._slots, seeds, strict=True)])

    def step_async(self, actions: np.ndarray, active: np.ndarray) -> None:
        """Remember the step; ``step_wait`` runs it (in this process there is nothing to overlap)."""
        self._pending = (actions, active)

    def step_wait(self) -> StepBatch:
        """Run the step given to ``step_async``."""
        if self._pending is None:
            raise RuntimeError("step_wait called without step_async")
        (actions, active), self._pending = self._pending, None
        return self.step(actions, active)

    def step(self, actions: np.ndarray, active: np.ndarray) -> StepBatch:
        """Step the active slots; inactive ones report zero obs and reward, done, not successful."""
        n = len(self._slots)
        obs = np.zeros((n, self._dim), dtype=np.float32)
        rewards, done, success = np.zeros(n), np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
        actions = np.clip(np.asarray(actions, dtype=np.float32), -1.0, 1.0)  # once per wave, as step would
        for i in np.flatnonzero(active):
            rewards[i], done[i], success[i] = self._slots[i].step_into(actions[i], obs[i])
        return obs, rewards, done, success

    def close(self) -> None:
        """Close every environment."""
        for pool in self._pool.values():
            for env in pool:
                env.close()
        self._pool.clear()
        self._slots = []


class RemoteSlots:
    """``EnvSlots`` living in a spawned worker process (which imports the simulator, not torch)."""

    def __init__(self, *, task_id_onehot: bool, max_steps: int) -> None:
        context = multiprocessing.get_context("spawn")
        self._conn, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(child, task_id_onehot, max_steps), daemon=True)
        self._process.start()
        child.close()

    def prepare(self, tasks: list[str]) -> None:
        """As ``EnvSlots.prepare``, in the worker."""
        self._call("prepare", tasks)

    def reset(self, tasks: list[str], seeds: list[int]) -> np.ndarray:
        """As ``EnvSlots.reset``, in the worker."""
        obs: np.ndarray = self._call("reset", tasks, seeds)
        return obs

    def step_async(self, actions: np.ndarray, active: np.ndarray) -> None:
        """Start ``EnvSlots.step`` in the worker; collect it with ``step_wait``."""
        self._conn.send(("step", (actions, active)))

    def step_wait(self) -> StepBatch:
        """The results of the last ``step_async``."""
        result: StepBatch = self._receive()
        return result

    def close(self) -> None:
        """Stop the worker (its environments are closed there)."""
        if self._process.is_alive():
            try:
                self._conn.send(("close", ()))
                self._process.join(timeout=10)
            except (BrokenPipeError, OSError):
                pass
        if self._process.is_alive():
            self._process.terminate()
        self._conn.close()

    def _call(self, command: str, *args: Any) -> Any:
        self._conn.send((command, args))
        return self._receive()

    def _receive(self) -> Any:
        try:
            status, payload = self._conn.recv()
        except EOFError as err:
            raise RuntimeError(
                f"the evaluation worker process died (exit code {self._process.exitcode})"
            ) from err
        if status == "error":
            raise RuntimeError(f"the evaluation worker failed:\n{payload}")
        return payload


def _serve(conn: Connection, task_id_onehot: bool, max_steps: int) -> None:
    """Worker loop: run ``EnvSlots`` commands until ``close``; errors are sent back as text."""
    slots = EnvSlots(task_id_onehot=task_id_onehot, max_steps=max_steps)
    calls: dict[str, Callable[..., Any]] = {
        "prepare": slots.prepare,
        "reset": slots.reset,
        "step": slots.step,
    }
    try:
        while True:
            command, args = conn.recv()
            if command == "close":
                return
            try:
                conn.send(("ok", calls[command](*args)))
            except Exception:
                conn.send(("error", traceback.format_exc()))
    except (EOFError, KeyboardInterrupt):
        return
    finally:
        slots.close()
