"""Expert demonstration datasets of one (task, tool instance), collected in parallel and resumable.

Attempt ``a`` of a collection with base ``seed`` runs :func:`~.collect.collect_episode` from
``reset(seed=demo_seed(seed, a))``. Worker processes (spawned: Drake objects cannot be pickled,
so every worker builds its own environment) run attempts; the parent settles them in attempt
order and appends the successful ones to ``<task>-tool<k>.hdf5`` atomically
(``fleetmerge.data.write_episodes``). Discarded attempts (infeasible IK, a diverging simulation,
the goal not reached) are recorded with their reason in ``<task>-tool<k>.discarded.json`` next to
it, written after the HDF5 file. An episode is identified by its seed (``attrs["seed"]``,
``attrs["attempt"]``); a later call runs only the attempts that are in neither file, in order, so
an interrupted collection resumes without duplicating or losing episodes and ends with the same
episodes as an uninterrupted one.

The seed ranges of demonstrations and evaluation episodes are disjoint::

    demonstrations  s = seed * 1_000_000 + attempt                  in [0, 1e9)
    evaluation      s = 1_000_000_000 + seed * 1_000_000 + episode  in [1e9, 2e9)
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .collect import NOISE_CORR, collect_episode
from .demo_files import (
    EVAL_SEED_OFFSET,
    FORMAT,
    SEEDS_PER_RUN,
    check_seed,
    check_task_tool,
    collection_progress,
    demo_path,
    demo_seed,
    discard_path,
    eval_seed,
)
from .env import CONTROL_DT, ToolsEnv
from .tasks import RULES_VERSION

log = logging.getLogger(__name__)

__all__ = [  # the seeds and file names live in demo_files; importing them from here still works
    "EVAL_SEED_OFFSET",
    "CollectStats",
    "check_task_tool",
    "collect_demos",
    "collection_progress",
    "demo_path",
    "demo_seed",
    "discard_path",
    "eval_seed",
]

PointCloudMode = Literal["sampled", "rendered"]


@dataclass(frozen=True)
class CollectStats:
    """What one (task, tool) dataset holds after :func:`collect_demos`, and what this call did."""

    task: str
    tool_instance: int
    path: Path
    episodes: int
    """Successful episodes in the file now."""
    new_episodes: int
    """Episodes this call added."""
    attempts: int
    """Attempts settled over every call (stored + discarded)."""
    discarded: dict[str, int]
    """Discarded attempts over every call, by reason (the text before any detail)."""
    new_attempts: int
    new_sim_seconds: float
    """Simulated seconds of this call's attempts (failed ones included)."""
    worker_seconds: float
    """Wall seconds the workers spent on this call's attempts (summed over workers)."""
    complete: bool

    @property
    def expert_success_rate(self) -> float:
        return self.episodes / self.attempts if self.attempts else float("nan")


@dataclass(frozen=True)
class _Attempt:
    task: str
    tool_instance: int
    attempt: int
    seed: int
    point_cloud: PointCloudMode
    num_points: int
    action_noise: float = 0.0


@dataclass(frozen=True)
class _Result:
    job: _Attempt
    arrays: dict[str, np.ndarray]
    success: bool
    reason: str
    seconds: float


@dataclass
class _Plan:
    """Parent-side bookkeeping of one collection."""

    path: Path
    env_meta: dict[str, Any]
    target: int
    stored: int
    discarded: list[dict[str, Any]]
    todo: Iterator[int]
    """Attempts not yet settled, ascending (gaps below the last settled attempt first)."""
    order: list[int] = field(default_factory=list)
    """Attempts submitted, in submission (= settlement) order."""
    results: dict[int, _Result] = field(default_factory=dict)
    episodes: list[Any] = field(default_factory=list)
    """Settled successes not yet written."""
    new_discards: int = 0
    new_episodes: int = 0
    new_attempts: int = 0
    sim_seconds: float = 0.0
    worker_seconds: float = 0.0


def collect_demos(
    task: str,
    tool_instance: int,
    *,
    episodes: int,
    out_dir: str | Path,
    seed: int = 0,
    point_cloud: PointCloudMode = "sampled",
    num_points: int = 512,
    workers: int = 1,
    action_noise: float = 0.0,
    max_attempts_factor: float = 2.0,
    flush_every: int = 10,
    on_attempt: Callable[[bool, str], None] | None = None,
) -> CollectStats:
    """Collect ``episodes`` successful expert demonstrations of ``task`` with tool ``tool_instance``.

    Args:
        episodes: successes wanted in the file; those already there count (a second call with
            the data there runs nothing).
        out_dir: directory of ``<task>-tool<k>.hdf5`` and ``<task>-tool<k>.discarded.json``.
        seed: base seed in ``[0, 1000)`` (see the module docstring).
        point_cloud, num_points: observation settings of :class:`~.env.ToolsEnv`.
        workers: worker processes (spawned); 1 runs the attempts in this process.
        action_noise: noise injected into the executed actions, as a fraction of the env's
            action limits, while the expert's actions are recorded (DART; see
            :func:`~.collect.collect_episode`). 0: clean demonstrations. It is part of the file's
            settings: a file of another noise level is refused.
        max_attempts_factor: stop after ``ceil(factor * episodes) + 10`` attempts in total, with
            ``complete=False`` (an expert that rarely succeeds is reported, not looped on).
        flush_every: successes gathered before they are appended to the file (an interruption
            loses at most this many finished attempts, which the next call runs again).
        on_attempt: called with ``(success, reason)`` as each attempt is settled (a progress bar).

    Raises:
        ValueError: an unknown task or tool instance (naming the valid ones), or bad arguments.
        fleetmerge.data.DatasetError: the file exists with other settings.
    """
    check_task_tool(task, tool_instance)
    if episodes < 0 or workers < 1 or flush_every < 1 or action_noise < 0:
        raise ValueError(
            "need episodes >= 0, workers >= 1, flush_every >= 1, action_noise >= 0; got "
            f"{episodes}, {workers}, {flush_every}, {action_noise}"
        )
    check_seed(seed, 0)
    path = demo_path(out_dir, task, tool_instance)
    env_meta = _env_meta(task, tool_instance, seed, point_cloud, num_points, action_noise)
    plan = _resume(path, env_meta, episodes, math.ceil(max_attempts_factor * episodes) + 10)
    first_stored = plan.stored
    if plan.stored < plan.target:
        try:
            job = _Attempt(task, tool_instance, 0, 0, point_cloud, num_points, float(action_noise))
            _run(plan, job, seed, workers, flush_every, on_attempt)
        finally:
            _flush(plan)
    if plan.stored < plan.target:
        log.warning("%s tool %d: only %d of %d successes", task, tool_instance, plan.stored, plan.target)
    reasons: dict[str, int] = {}
    for row in plan.discarded:
        key = str(row["reason"]).split(":")[0].split(" (")[0]
        reasons[key] = reasons.get(key, 0) + 1
    return CollectStats(
        task,
        tool_instance,
        path,
        episodes=plan.stored,
        new_episodes=plan.stored - first_stored,
        attempts=plan.stored + len(plan.discarded),
        discarded=reasons,
        new_attempts=plan.new_attempts,
        new_sim_seconds=plan.sim_seconds,
        worker_seconds=plan.worker_seconds,
        complete=plan.stored >= plan.target,
    )


def _env_meta(
    task: str, tool: int, seed: int, point_cloud: str, num_points: int, action_noise: float = 0.0
) -> dict[str, Any]:
    from importlib.metadata import version

    meta: dict[str, Any] = {
        "benchmark": "tools",
        "format": FORMAT,
        "task": task,
        "tool_instance": int(tool),
        "seed": int(seed),
        "seed_scheme": f"reset seed = seed * {SEEDS_PER_RUN} + attempt",
        "point_cloud": point_cloud,
        "num_points": int(num_points),
        "control_dt": CONTROL_DT,
        "success_rules": RULES_VERSION,
        "drake": version("drake"),
    }
    if action_noise > 0:  # only then, so that clean files collected before the option keep their settings
        meta["action_noise"] = float(action_noise)
        meta["noise_corr"] = NOISE_CORR
    return meta


def _resume(path: Path, env_meta: dict[str, Any], target: int, cap: int) -> _Plan:
    """What ``path`` and its discard record already hold; the attempts still to run."""
    from fleetmerge.data import DatasetError, dataset_info, read_episodes

    stored: list[int] = []
    if path.exists():
        info = dataset_info(path)
        if info.env_meta != env_meta:
            keys = sorted(set(info.env_meta) | set(env_meta))
            diff = {
                k: (info.env_meta.get(k), env_meta.get(k))
                for k in keys
                if info.env_meta.get(k) != env_meta.get(k)
            }
            raise DatasetError(
                f"{path} was collected with other settings (file vs now: {diff}); collect into another "
                "directory, or delete the file (and its .discarded.json) to collect again"
            )
        stored = [int(ep.attrs["attempt"]) for ep in read_episodes(path)]
    if len(set(stored)) != len(stored):
        raise DatasetError(f"{path} holds an attempt twice: delete it and collect again")
    discarded = _read_discards(discard_path(path), env_meta)
    settled = set(stored) | {int(row["attempt"]) for row in discarded}
    todo = (a for a in range(cap) if a not in settled)
    return _Plan(path, env_meta, target, len(stored), discarded, todo)


def _read_discards(path: Path, env_meta: dict[str, Any]) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    record = json.loads(path.read_text())
    if record.get("env_meta") != env_meta:
        raise ValueError(f"{path} belongs to a collection with other settings: delete it with its .hdf5")
    return list(record["discarded"])


def _run(
    plan: _Plan,
    template: _Attempt,
    seed: int,
    workers: int,
    flush_every: int,
    on_attempt: Callable[[bool, str], None] | None,
) -> None:
    """Submit attempts, settle them in submission order, flush successes every ``flush_every``."""

    def job(a: int) -> _Attempt:
        return replace(template, attempt=a, seed=demo_seed(seed, a))

    def more() -> bool:  # more attempts are needed even if every one in flight succeeds
        return plan.stored + len(plan.episodes) + len(plan.order) < plan.target

    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(workers, mp_context=context) if workers > 1 else None
    futures: dict[int, Future[_Result]] = {}
    try:
        while True:
            while more() and len(futures) < max(1, 2 * workers) and pool is not None:
                attempt = next(plan.todo, None)
                if attempt is None:
                    break
                plan.order.append(attempt)
                futures[attempt] = pool.submit(run_attempt, job(attempt))
            if pool is None:  # inline: one attempt at a time
                attempt = next(plan.todo, None) if more() else None
                if attempt is None:
                    break
                plan.order.append(attempt)
                plan.results[attempt] = run_attempt(job(attempt))
            elif not futures:
                break
            else:
                done, _ = wait(futures.values(), return_when=FIRST_COMPLETED)
                for a in [a for a, f in futures.items() if f in done]:
                    plan.results[a] = futures.pop(a).result()
            _settle(plan, on_attempt, flush_every)
            if plan.stored + len(plan.episodes) >= plan.target:
                break
    finally:
        for future in futures.values():
            future.cancel()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def _settle(plan: _Plan, on_attempt: Callable[[bool, str], None] | None, flush_every: int) -> None:
    from fleetmerge.data import Episode

    while plan.order and plan.order[0] in plan.results and plan.stored + len(plan.episodes) < plan.target:
        result = plan.results.pop(plan.order.pop(0))
        plan.new_attempts += 1
        plan.sim_seconds += len(result.arrays["action"]) * CONTROL_DT
        plan.worker_seconds += result.seconds
        a = result.arrays
        if result.success:
            job = result.job
            attrs = {
                "task": job.task,
                "tool_instance": job.tool_instance,
                "seed": job.seed,
                "attempt": job.attempt,
                "success": True,
                "final_progress": float(a["progress"][-1]),
            }
            obs = {"point_cloud": a["point_cloud"], "proprio": a["proprio"]}
            plan.episodes.append(Episode(obs=obs, actions=a["action"], rewards=a["reward"], attrs=attrs))
        else:
            plan.discarded.append(
                {"attempt": result.job.attempt, "seed": result.job.seed, "reason": result.reason}
            )
            plan.new_discards += 1
            log.info("attempt %d (seed %d) discarded: %s", result.job.attempt, result.job.seed, result.reason)
        if on_attempt is not None:
            on_attempt(result.success, result.reason)
        if len(plan.episodes) >= flush_every:
            _flush(plan)
    if plan.stored + len(plan.episodes) >= plan.target:
        plan.order.clear()  # attempts still in flight are not needed: left unsettled, as if never run


def _flush(plan: _Plan) -> None:
    """Append the settled successes, then rewrite the discard record (both atomically)."""
    from fleetmerge.data import write_episodes
    from fleetmerge.policies import write_json_atomic

    if plan.episodes:
        write_episodes(plan.path, plan.episodes, env_meta=plan.env_meta, append=True)
        plan.stored += len(plan.episodes)
        plan.new_episodes += len(plan.episodes)
        plan.episodes = []
    if plan.new_discards or (plan.discarded and not discard_path(plan.path).exists()):
        record = {"env_meta": plan.env_meta, "discarded": sorted(plan.discarded, key=lambda r: r["attempt"])}
        write_json_atomic(record, discard_path(plan.path))
        plan.new_discards = 0


def run_attempt(job: _Attempt) -> _Result:
    """One expert attempt (in a worker process, or inline)."""
    start = time.perf_counter()
    env = _worker_env(job.task, job.tool_instance, job.point_cloud, job.num_points)
    arrays, success, reason = collect_episode(
        job.task, job.tool_instance, job.seed, env=env, action_noise=job.action_noise
    )
    return _Result(job, arrays, success, reason, time.perf_counter() - start)


@lru_cache(maxsize=2)
def _worker_env(task: str, tool: int, point_cloud: PointCloudMode, num_points: int) -> ToolsEnv:
    """One environment per (task, tool) and process, reused across attempts (0.05-0.3 s to build).

    Reuse is exact: ``reset(seed=s)`` sets the whole state (grasp, robot, mechanism, RNG).
    """
    return ToolsEnv(task, tool, point_cloud=point_cloud, num_points=num_points)
