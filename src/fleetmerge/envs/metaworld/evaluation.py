"""Evaluate an ``Actor`` on Meta-World tasks: batched environments, fixed evaluation seeds.

Episodes run in *waves* of up to ``num_envs`` environments stepped in lockstep: one
``actor.act`` call per step for the whole wave, then one ``env.step`` per still-running
environment. A wave's episodes all start from ``actor.initial_state(n)`` (the protocol's state
is opaque, so one slot cannot be reset alone); finished slots are not stepped again and their
actions are ignored. Episode ``k`` of every task starts from ``reset(seed=eval_seed(seed, k))``,
so the results do not depend on ``num_envs``.

Why this loop and not Gymnasium's vector envs: it skips finished slots instead of auto-resetting
them, pins every episode to its evaluation seed, and batches the actor over the wave. Measured on
the shared 2-core machine (``perf/metaworld_throughput.py``, ``docs/notes/metaworld.md``)
it matches ``SyncVectorEnv`` and beats ``AsyncVectorEnv``, whose per-step pipe round trips cost
more than they gain when the second core is busy. ``workers > 1`` moves part of each wave into
worker processes (``remote``) for machines with idle cores; results are identical either way.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np

from fleetmerge.envs.actor import Actor
from fleetmerge.envs.metaworld.remote import EnvSlots, RemoteSlots, StepBatch
from fleetmerge.envs.metaworld.seeds import eval_seed
from fleetmerge.envs.metaworld.tasks import resolve_tasks

__all__ = ["EvalResult", "Evaluator", "TaskScore", "evaluate"]

logger = logging.getLogger(__name__)

_ACTION_DIM = 4


@dataclass(frozen=True)
class TaskScore:
    """One task's evaluation episodes, in episode order."""

    task: str
    successes: tuple[bool, ...]
    """Whether ``info["success"]`` was set on any step of each episode."""
    returns: tuple[float, ...]
    """Sum of rewards of each episode (up to and including its first success with
    ``stop_on_success``)."""
    lengths: tuple[int, ...]
    """Steps of each episode."""

    @property
    def success_rate(self) -> float:
        """Fraction of episodes with any-step success."""
        return float(np.mean(self.successes))

    @property
    def mean_return(self) -> float:
        """Mean episode return."""
        return float(np.mean(self.returns))


@dataclass(frozen=True)
class EvalResult:
    """Scores per task plus what the evaluation cost."""

    per_task: dict[str, TaskScore]
    env_steps: int
    """Environment steps over all episodes."""
    seconds: float
    """Wall time of the evaluation, resets and actor calls included (not building the envs)."""

    @property
    def success_rate(self) -> float:
        """Mean over tasks of the per-task success rate."""
        return float(np.mean([s.success_rate for s in self.per_task.values()]))

    @property
    def mean_return(self) -> float:
        """Mean over tasks of the per-task mean return."""
        return float(np.mean([s.mean_return for s in self.per_task.values()]))

    @property
    def steps_per_second(self) -> float:
        """Environment steps per wall-clock second, with the actor in the loop."""
        return self.env_steps / self.seconds if self.seconds > 0 else float("nan")

    def metrics(self, prefix: str = "eval") -> dict[str, float]:
        """Flat, namespaced metrics: ``eval/success``, ``eval/return``, ``eval/success/<task>``, ..."""
        out = {f"{prefix}/success": self.success_rate, f"{prefix}/return": self.mean_return}
        for task, score in self.per_task.items():
            out[f"{prefix}/success/{task}"] = score.success_rate
            out[f"{prefix}/return/{task}"] = score.mean_return
        return out


class Evaluator:
    """Holds the environments (and worker processes) of an evaluation, reused across ``run`` calls.

    Building a Meta-World environment costs ~0.2–0.3 s and ~25 MB; an evaluator keeps at most
    ``max_envs`` of them when it runs waves task by task (see :meth:`jobs`), else about
    ``max(len(tasks), num_envs)``. With ``workers > 1`` the slots of a wave are split
    between this process and ``workers - 1`` spawned workers (~1.5 s to start, each); this process
    keeps the smallest share because it also runs the actor. Use it as a context manager, or call
    ``close``.
    """

    def __init__(
        self,
        tasks: str | Sequence[str],
        *,
        task_id_onehot: bool,
        max_steps: int = 500,
        num_envs: int = 10,
        stop_on_success: bool = True,
        workers: int = 1,
        max_envs: int = 128,
    ) -> None:
        for name, value in (
            ("num_envs", num_envs),
            ("max_steps", max_steps),
            ("workers", workers),
            ("max_envs", max_envs),
        ):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        self.tasks = resolve_tasks(tasks)
        self.task_id_onehot = task_id_onehot
        self.max_steps = max_steps
        self.num_envs = num_envs
        self.stop_on_success = stop_on_success
        self.max_envs = max_envs
        self._groups: list[EnvSlots | RemoteSlots] = [
            EnvSlots(task_id_onehot=task_id_onehot, max_steps=max_steps)
        ]
        self._groups += [
            RemoteSlots(task_id_onehot=task_id_onehot, max_steps=max_steps) for _ in range(workers - 1)
        ]

    def run(self, actor: Actor, *, episodes_per_task: int, seed: int, first_episode: int = 0) -> EvalResult:
        """Run ``episodes_per_task`` episodes of every task with ``actor``; see the module doc.
        ``first_episode``: episode ``k`` starts from ``eval_seed(seed, first_episode + k)`` (0: the
        reported episodes; a far offset gives validation episodes that no report uses)."""
        if episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
        if first_episode < 0:
            raise ValueError(f"first_episode must be >= 0, got {first_episode}")
        jobs = self.jobs(episodes_per_task)
        waves = [jobs[first : first + self.num_envs] for first in range(0, len(jobs), self.num_envs)]
        for wave in waves:  # build every environment before the clock starts
            for group, part in zip(self._groups, self._split(wave), strict=True):
                group.prepare([task for task, _ in part])
        outcomes: dict[tuple[str, int], tuple[bool, float, int]] = {}
        start = time.perf_counter()
        for wave in waves:
            outcomes.update(zip(wave, self._run_wave(actor, wave, seed, first_episode), strict=True))
        seconds = time.perf_counter() - start
        result = _result(self.tasks, episodes_per_task, outcomes, seconds)
        logger.info("Meta-World evaluation: success %.3f over %d tasks", result.success_rate, len(self.tasks))
        return result

    def jobs(self, episodes_per_task: int) -> list[tuple[str, int]]:
        """The ``(task, episode)`` pairs in the order waves take them.

        Task by task where the environments that needs (``tasks x min(episodes, num_envs)``) stay
        within ``max_envs``: a wave then steps copies of one or a few tasks, which loses less to
        cache misses than stepping ten different ones (MT10, 10 episodes per task: 0.80 of the raw
        step rate against 0.71 in one paired run, docs/notes/metaworld.md). Otherwise episode
        by episode, one environment per task. Episode seeds are pinned, so the results are the
        same either way.
        """
        if len(self.tasks) * min(episodes_per_task, self.num_envs) <= self.max_envs:
            return [(task, k) for task in self.tasks for k in range(episodes_per_task)]
        return [(task, k) for k in range(episodes_per_task) for task in self.tasks]

    def close(self) -> None:
        """Close every environment and stop the workers."""
        for group in self._groups:
            group.close()
        self._groups = self._groups[:1]

    def __enter__(self) -> Evaluator:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _split(self, wave: list[tuple[str, int]]) -> list[list[tuple[str, int]]]:
        """Contiguous shares of the wave, one per group; this process (group 0) gets the smallest."""
        base, extra = divmod(len(wave), len(self._groups))
        sizes = [base] + [base + (g < extra) for g in range(len(self._groups) - 1)]
        bounds = np.cumsum([0, *sizes])
        return [wave[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]

    def _run_wave(
        self, actor: Actor, wave: list[tuple[str, int]], seed: int, first_episode: int = 0
    ) -> list[tuple[bool, float, int]]:
        groups = [(group, part) for group, part in zip(self._groups, self._split(wave), strict=True) if part]
        obs = np.concatenate(
            [
                group.reset([t for t, _ in part], [eval_seed(seed, first_episode + k) for _, k in part])
                for group, part in groups
            ]
        )
        bounds = np.cumsum([0, *(len(part) for _, part in groups)])
        n = len(wave)
        state = actor.initial_state(n)
        active, success = np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
        returns, lengths = np.zeros(n), np.zeros(n, dtype=np.int64)
        while active.any():
            action, state = actor.act(obs, state)
            action = _checked_actions(action, n)
            for (group, _), lo, hi in zip(groups, bounds[:-1], bounds[1:], strict=True):
                group.step_async(action[lo:hi], active[lo:hi])
            step_obs, rewards, done, step_success = _concat([group.step_wait() for group, _ in groups])
            obs[active] = step_obs[active]
            returns[active] += rewards[active]
            lengths[active] += 1
            success |= step_success & active
            active &= ~(done | success) if self.stop_on_success else ~done
        return [(bool(s), float(r), int(t)) for s, r, t in zip(success, returns, lengths, strict=True)]


def _concat(batches: list[StepBatch]) -> StepBatch:
    obs, rewards, done, success = zip(*batches, strict=True)
    return np.concatenate(obs), np.concatenate(rewards), np.concatenate(done), np.concatenate(success)


def evaluate(
    actor: Actor,
    tasks: str | Sequence[str],
    *,
    episodes_per_task: int,
    seed: int,
    task_id_onehot: bool,
    max_steps: int = 500,
    num_envs: int = 10,
    stop_on_success: bool = True,
    workers: int = 1,
) -> EvalResult:
    """Evaluate ``actor`` on ``tasks`` (names, ``"mt10"``, ``"mt50"``) and close the envs after.

    Success is any-step ``info["success"]``. With ``stop_on_success`` (the default, as in
    Meta-World's own evaluation) an episode ends at its first success, so returns count the
    steps up to it; set it False for returns over the full ``max_steps``. Build an ``Evaluator``
    instead to evaluate repeatedly without rebuilding environments.
    """
    with Evaluator(
        tasks,
        task_id_onehot=task_id_onehot,
        max_steps=max_steps,
        num_envs=num_envs,
        stop_on_success=stop_on_success,
        workers=workers,
    ) as evaluator:
        return evaluator.run(actor, episodes_per_task=episodes_per_task, seed=seed)


def _checked_actions(action: Any, n: int) -> np.ndarray:
    array = np.asarray(action, dtype=np.float32)
    if array.shape != (n, _ACTION_DIM):
        raise ValueError(f"actor.act returned actions of shape {array.shape}; expected ({n}, {_ACTION_DIM})")
    if not np.isfinite(array).all():
        raise ValueError("actor.act returned NaN or inf actions")
    return array


def _result(
    tasks: list[str], episodes: int, outcomes: dict[tuple[str, int], tuple[bool, float, int]], seconds: float
) -> EvalResult:
    per_task = {}
    for task in tasks:
        rows = [outcomes[(task, k)] for k in range(episodes)]
        per_task[task] = TaskScore(
            task=task,
            successes=tuple(r[0] for r in rows),
            returns=tuple(r[1] for r in rows),
            lengths=tuple(r[2] for r in rows),
        )
    steps = sum(sum(score.lengths) for score in per_task.values())
    return EvalResult(per_task=per_task, env_steps=steps, seconds=seconds)
