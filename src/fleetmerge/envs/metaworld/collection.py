"""Success-filtered demonstrations from Meta-World's scripted experts, one HDF5 file per task.

The work is split into *chunks*: a chunk is a range of expert attempts ``[start, stop)`` of one
task, attempt ``a`` starting from ``reset(seed=demo_seed(seed, a))``. Worker processes run
chunks; the parent appends each chunk's successful episodes to ``out_dir/<task>.hdf5`` in
attempt order, atomically (``fleetmerge.data.write_episodes``), keeping the first ``episodes``
successes. The file is therefore always the successful episodes among attempts ``0 .. a`` for
some ``a``, whatever interrupted the run, and the next run resumes at attempt ``a + 1``; the
result equals an uninterrupted collection's, episode for episode.

Each stored episode's attrs record ``attempt``, so the expert's success rate is
``episodes / (last attempt + 1)``: the last stored attempt is a success, and every attempt
before it was either stored or failed.

Workers run ``chunks.run_chunk``. ``fleetmerge.data`` (which imports torch) is imported inside the
parent-side functions only, so that a spawned worker starts in about a second.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm.auto import tqdm

from fleetmerge.envs.metaworld.chunks import Chunk, ChunkResult, Demo, run_chunk
from fleetmerge.envs.metaworld.env import expert_policy, obs_dim
from fleetmerge.envs.metaworld.seeds import MAX_BASE_SEED
from fleetmerge.envs.metaworld.tasks import METAWORLD_VERSION, resolve_tasks, task_index

if TYPE_CHECKING:
    from fleetmerge.data import Episode

__all__ = ["OBS_KEY", "CollectStats", "collect", "demo_path"]

logger = logging.getLogger(__name__)

OBS_KEY = "state"
"""The observation key of the stored episodes."""


@dataclass(frozen=True)
class CollectStats:
    """What one task's dataset holds after ``collect``, and what this call did for it."""

    task: str
    path: Path
    episodes: int
    """Episodes in the file now."""
    new_episodes: int
    """Episodes this call added."""
    attempts: int
    """Expert episodes tried to obtain the stored ones (over every call)."""
    new_steps: int
    """Environment steps this call simulated for the task, failed attempts included."""
    worker_seconds: float
    """Wall time the workers spent on the task in this call (summed over workers)."""
    worker_cpu_seconds: float
    """CPU time the workers spent on the task in this call (summed over workers)."""
    complete: bool
    """Whether the file holds the requested number of episodes."""

    @property
    def expert_success_rate(self) -> float:
        """Stored episodes per attempt (NaN before any attempt)."""
        return self.episodes / self.attempts if self.attempts else float("nan")

    @property
    def steps_per_second(self) -> float:
        """Environment steps per wall-clock second per worker in this call (NaN if none)."""
        return self.new_steps / self.worker_seconds if self.worker_seconds > 0 else float("nan")

    @property
    def steps_per_cpu_second(self) -> float:
        """Environment steps per CPU second (per core, whatever else loads the machine)."""
        return self.new_steps / self.worker_cpu_seconds if self.worker_cpu_seconds > 0 else float("nan")


@dataclass
class _TaskPlan:
    """Mutable bookkeeping of one task during a collection (parent process only)."""

    task: str
    path: Path
    env_meta: dict[str, Any]
    target: int
    max_attempts: int
    stored: int
    written_to: int
    """Attempts ``[0, written_to)`` are settled: stored, or failed."""
    next_attempt: int
    first_stored: int = 0
    in_flight: int = 0
    """Attempts submitted and not yet returned."""
    pending: dict[int, ChunkResult] = field(default_factory=dict)
    """Returned chunks by start attempt, waiting for the chunks before them."""
    new_steps: int = 0
    worker_seconds: float = 0.0
    worker_cpu_seconds: float = 0.0

    @property
    def done(self) -> bool:
        return self.stored >= self.target or self.written_to >= self.max_attempts

    def wants_chunk(self) -> bool:
        """More attempts are needed even if every attempt in flight succeeds."""
        expected = self.stored + self.in_flight + sum(len(r.demos) for r in self.pending.values())
        return not self.done and expected < self.target and self.next_attempt < self.max_attempts

    def stats(self) -> CollectStats:
        return CollectStats(
            task=self.task,
            path=self.path,
            episodes=self.stored,
            new_episodes=self.stored - self.first_stored,
            attempts=self.written_to,
            new_steps=self.new_steps,
            worker_seconds=self.worker_seconds,
            worker_cpu_seconds=self.worker_cpu_seconds,
            complete=self.stored >= self.target,
        )


def demo_path(out_dir: str | Path, task: str) -> Path:
    """Where ``collect`` stores ``task``'s demonstrations: ``out_dir/<task>.hdf5``."""
    return Path(out_dir) / f"{task}.hdf5"


def collect(
    tasks: str | Sequence[str],
    *,
    episodes: int,
    out_dir: str | Path,
    seed: int,
    task_id_onehot: bool,
    workers: int = 2,
    max_steps: int = 500,
    progress: bool = True,
    stop_on_success: bool = True,
    chunk_size: int = 10,
    max_chunks: int | None = None,
    max_attempts_factor: float = 4.0,
) -> dict[str, CollectStats]:
    """Collect ``episodes`` successful expert demonstrations per task into ``out_dir/<task>.hdf5``.

    Args:
        tasks: task names, ``"mt10"``, ``"mt50"`` or ``"a,b,c"``.
        episodes: successful episodes wanted per task; what the files already hold counts, so a
            second call with the data there collects nothing.
        out_dir: directory of the per-task files (created if missing).
        seed: base seed in ``[0, 1000)``; attempt ``a`` starts from ``demo_seed(seed, a)``.
        task_id_onehot: store observations with the 50-way one-hot task id (``(T, 89)``)
            instead of the 39-D state.
        workers: worker processes (spawned); 1 runs in this process.
        max_steps: episode horizon; an attempt without success by then is discarded.
        progress: show a tqdm bar over the episodes still to collect.
        stop_on_success: end each episode at its first successful step (the stored episode
            ends with the action that solved the task); False runs every episode ``max_steps``.
        chunk_size: attempts per chunk, the unit of work and of atomic appends.
        max_chunks: settle at most this many chunks in this call, then return (incomplete
            stats); None for no limit.
        max_attempts_factor: give a task up after ``ceil(factor * episodes) + 10`` attempts in
            total (an expert that rarely succeeds), with a warning and ``complete=False``.

    Returns:
        ``{task: CollectStats}`` in task order.

    Raises:
        fleetmerge.data.DatasetError: a file exists but was collected with other settings
            (horizon, seed, one-hot, ...) or is not a Meta-World demonstration file.
    """
    _check_collect_args(episodes, seed, workers, chunk_size, max_steps)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"seed": seed, "task_id_onehot": bool(task_id_onehot), "max_steps": int(max_steps)}
    settings["stop_on_success"] = bool(stop_on_success)
    plans = []
    for task in resolve_tasks(tasks):
        cap = math.ceil(max_attempts_factor * episodes) + 10
        plans.append(_plan(task, demo_path(out, task), _env_meta(task, settings), episodes, cap))
    chunk_args = (seed, int(max_steps), bool(task_id_onehot), bool(stop_on_success), chunk_size)
    if any(plan.wants_chunk() for plan in plans):
        _run(plans, chunk_args, workers, progress, max_chunks)
    for plan in plans:
        if plan.stored < plan.target and plan.written_to >= plan.max_attempts:
            logger.warning(
                "%s: the expert succeeded in only %d of %d attempts; stopped short of %d episodes",
                plan.task,
                plan.stored,
                plan.written_to,
                plan.target,
            )
    return {plan.task: plan.stats() for plan in plans}


def _check_collect_args(episodes: int, seed: int, workers: int, chunk_size: int, max_steps: int) -> None:
    if episodes < 0:
        raise ValueError(f"episodes must be >= 0, got {episodes}")
    if not 0 <= seed < MAX_BASE_SEED:
        raise ValueError(f"seed must be in [0, {MAX_BASE_SEED}), got {seed}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")


def _env_meta(task: str, settings: dict[str, Any]) -> dict[str, Any]:
    """The file's ``env_meta``: what must match for a later call to append to it."""
    return {
        "benchmark": "metaworld",
        "metaworld_version": METAWORLD_VERSION,
        "task": task,
        "task_index": task_index(task),
        "obs_key": OBS_KEY,
        "obs_dim": obs_dim(task_id_onehot=settings["task_id_onehot"]),
        "action_dim": 4,
        "expert": type(expert_policy(task)).__name__,
        "seed_scheme": "reset seed = seed * 1_000_000 + attempt",
        **settings,
    }


def _plan(task: str, path: Path, env_meta: dict[str, Any], target: int, cap: int) -> _TaskPlan:
    """Bookkeeping for ``task``, resuming from what ``path`` already holds."""
    attempts = _stored_attempts(path, env_meta)
    settled = max(attempts) + 1 if attempts else 0
    plan = _TaskPlan(
        task, path, env_meta, target, cap, stored=len(attempts), written_to=settled, next_attempt=settled
    )
    plan.first_stored = plan.stored
    return plan


def _stored_attempts(path: Path, env_meta: dict[str, Any]) -> list[int]:
    """Attempt indices of the episodes in ``path`` (empty if missing), checked against ``env_meta``."""
    from fleetmerge.data import DatasetError, dataset_info, read_episodes

    if not path.exists():
        return []
    info = dataset_info(path)
    if info.env_meta != env_meta:
        diff = {k: (info.env_meta.get(k), v) for k, v in env_meta.items() if info.env_meta.get(k) != v}
        raise DatasetError(
            f"{path} was collected with other settings (file vs now: {diff}); collect into "
            "another out_dir, or delete the file to collect again"
        )
    attempts = [int(ep.attrs["attempt"]) for ep in read_episodes(path)]
    if len(set(attempts)) != len(attempts) or attempts != sorted(attempts):
        raise DatasetError(f"{path} has repeated or unordered attempts: delete it and collect again")
    return attempts


def _run(
    plans: list[_TaskPlan],
    chunk_args: tuple[int, int, bool, bool, int],
    workers: int,
    progress: bool,
    max_chunks: int | None,
) -> None:
    """Schedule chunks on the workers and settle their results in attempt order."""
    total = sum(max(0, p.target - p.stored) for p in plans if not p.done)
    bar = tqdm(total=total, desc="Meta-World demos", unit="demo", disable=not progress, dynamic_ncols=True)
    by_task = {plan.task: plan for plan in plans}
    settled, submitted = 0, 0
    futures: dict[Future[ChunkResult], int] = {}  # -> submission order, to settle deterministically
    with bar, _executor(workers) as pool:
        try:
            while max_chunks is None or settled < max_chunks:
                while len(futures) < 2 * workers and (chunk := _next_chunk(plans, chunk_args)) is not None:
                    futures[pool.submit(run_chunk, chunk)] = submitted
                    submitted += 1
                if not futures:
                    break
                finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                for future in sorted(finished, key=futures.__getitem__):
                    del futures[future]
                    settled += _receive(by_task, future.result(), bar, _chunk_budget(max_chunks, settled))
        finally:
            for future in futures:
                future.cancel()


def _receive(by_task: dict[str, _TaskPlan], result: ChunkResult, bar: Any, budget: int | None) -> int:
    """Account for a returned chunk and settle what it unblocks; returns the chunks settled."""
    plan = by_task[result.chunk.task]
    plan.in_flight -= result.chunk.stop - result.chunk.start
    plan.new_steps += result.steps
    plan.worker_seconds += result.seconds
    plan.worker_cpu_seconds += result.cpu_seconds
    if plan.done:
        return 0
    plan.pending[result.chunk.start] = result
    return _settle(plan, bar, budget)


def _chunk_budget(max_chunks: int | None, settled: int) -> int | None:
    return None if max_chunks is None else max(0, max_chunks - settled)


def _next_chunk(plans: list[_TaskPlan], chunk_args: tuple[int, int, bool, bool, int]) -> Chunk | None:
    """The next chunk of the first task (in order) that needs one, or None."""
    seed, max_steps, onehot, stop_on_success, size = chunk_args
    for plan in plans:
        if plan.wants_chunk():
            start, stop = plan.next_attempt, min(plan.next_attempt + size, plan.max_attempts)
            plan.next_attempt, plan.in_flight = stop, plan.in_flight + stop - start
            return Chunk(plan.task, start, stop, seed, max_steps, onehot, stop_on_success)
    return None


def _settle(plan: _TaskPlan, bar: Any, budget: int | None) -> int:
    """Append the returned chunks that continue the file, in order; returns how many were settled."""
    from fleetmerge.data import write_episodes

    settled = 0
    while plan.written_to in plan.pending and not plan.done and (budget is None or settled < budget):
        result = plan.pending.pop(plan.written_to)
        keep = result.demos[: plan.target - plan.stored]
        if keep:
            write_episodes(plan.path, list(_episodes(plan, keep)), env_meta=plan.env_meta, append=True)
        plan.stored += len(keep)
        # once the target is reached the file ends at its last success, exactly as a resumed run sees it
        plan.written_to = keep[-1].attempt + 1 if plan.stored >= plan.target else result.chunk.stop
        settled += 1
        bar.update(len(keep))
    return settled


def _episodes(plan: _TaskPlan, demos: list[Demo]) -> Iterator[Episode]:
    from fleetmerge.data import Episode

    expert = plan.env_meta["expert"]
    for demo in demos:
        attrs = {
            "task": plan.task,
            "seed": demo.seed,
            "attempt": demo.attempt,
            "success": True,
            "expert": expert,
        }
        yield Episode(obs={OBS_KEY: demo.obs}, actions=demo.actions, rewards=demo.rewards, attrs=attrs)


class _InlineExecutor(Executor):
    """Runs each submitted call at once in this process (``workers=1``)."""

    def submit(self, fn: Any, /, *args: Any, **kwargs: Any) -> Future[Any]:
        future: Future[Any] = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as err:
            future.set_exception(err)
        return future


def _executor(workers: int) -> Executor:
    if workers == 1:
        return _InlineExecutor()
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
