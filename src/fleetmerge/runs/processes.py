"""Seeds in parallel: a pool of spawned processes, one seed each, their progress relayed.

``fleetmerge run --jobs N`` trains N seeds at once and ``fleetmerge evaluate --jobs N`` scores them;
each seed process writes only its own ``state/seed_<s>`` (docs/fleet.md, "Seeds in parallel").
"""

from __future__ import annotations

import ctypes
import logging
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch

from fleetmerge.fleet.benchmark import Benchmark
from fleetmerge.fleet.config import FleetConfig

log = logging.getLogger(__name__)

T = TypeVar("T")


class SeedProcessError(RuntimeError):
    """A seed's worker process died (``jobs > 1``); the run directory keeps every finished step."""


def bound_cpu_heap(threshold: int | None = None) -> bool:
    """Opt-in: have glibc serve every allocation above ``threshold`` bytes by ``mmap``, returned to
    the system when freed; ``True`` where that was set (Linux with glibc).

    ``threshold`` defaults to ``$FLEETMERGE_MMAP_THRESHOLD``, and without it to 0: glibc's own
    adaptive threshold, nothing set. The bound was the default while the training loop fragmented
    the heap (every step kept its loss in a new tensor among the step's freed activations): joint
    training on the tools ``large`` preset grew a process from 1.0 to 7.7 GB in under four minutes.
    ``train`` now writes its losses into one preallocated buffer, and the same phase stays at
    0.87-0.96 GB without the bound (``docs/fleet.md``, "Heap fragmentation"). The bound costs time:
    a tools training step takes 1.6-1.8x the CPU time (page faults of freshly mapped blocks;
    ``perf/heap_bound.py``). ``FLEETMERGE_MMAP_THRESHOLD=1048576`` turns it back on.
    """
    if threshold is None:
        threshold = int(os.environ.get("FLEETMERGE_MMAP_THRESHOLD", 0))
    if sys.platform != "linux" or threshold <= 0:
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(-3, threshold))  # M_MMAP_THRESHOLD


def run_seeds_in_processes(
    config: FleetConfig,
    benchmark: Benchmark,
    out: Path,
    cache_dir: Path,
    device: torch.device,
    jobs: int,
    progress: Callable[[str], None],
    work: Callable[..., T],
) -> dict[int, T]:
    """``work(config, benchmark, seed, out, cache_dir, device)`` for every seed (a seed's run:
    :func:`_seed_in_process`), in a pool of ``jobs`` spawned processes; their progress labels
    (:func:`seed_progress`) relayed to ``progress``. ``work`` must be picklable: a
    module-level function, or a ``functools.partial`` of one."""
    import multiprocessing as mp
    import pickle
    from concurrent.futures import ProcessPoolExecutor

    try:
        pickle.dumps(benchmark)
    except Exception as err:  # any pickling failure means the same thing here
        raise ValueError(
            f"jobs > 1 sends the benchmark to worker processes, but {type(benchmark).__name__} "
            f"cannot be pickled ({err}); run with jobs=1"
        ) from err
    for seed in config.seeds:  # the cache is filled here, one seed after another
        benchmark.prepare(cache_dir, seed)
    threads = torch.get_num_threads()
    context = mp.get_context("spawn")
    # a plain queue handed to each worker at its start, not a Manager: a manager's server process
    # would outlive a killed run, and keep the resource tracker alive with it
    events = context.Queue()
    pool = ProcessPoolExecutor(
        max_workers=min(jobs, len(config.seeds)), mp_context=context,
        initializer=_start_seed_process, initargs=(events, os.getpid(), threads),
    )  # fmt: skip
    with pool:
        futures = {
            pool.submit(work, config, benchmark, seed, out, cache_dir, str(device)): seed
            for seed in config.seeds
        }
        outcomes = _collect(pool, futures, events, progress, out)
    _drain(events, progress)  # the workers have exited, so every label they queued has arrived
    events.close()
    return outcomes


def _collect(
    pool: Any, futures: dict[Any, int], events: Any, progress: Callable[[str], None], out: Path
) -> dict[int, Any]:
    """Each seed's outcome as its future finishes, relaying progress labels meanwhile; a dead worker
    becomes a :class:`SeedProcessError`, an error or interrupt stops the seeds still running."""
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    outcomes: dict[int, Any] = {}
    pending = set(futures)
    try:
        while pending:
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            _drain(events, progress)
            for future in done:
                outcomes[futures[future]] = future.result()  # a worker's error surfaces here
    except BrokenProcessPool as err:
        raise SeedProcessError(
            f"a seed's process died ({err}); on Linux the kernel log (dmesg) says whether it "
            f"was killed for memory. Every finished step is kept in {out}: run the same "
            f"command again with fewer --jobs, and --resume for fleetmerge run (each seed's "
            f"process holds its own datasets)"
        ) from err
    except BaseException:
        # an error, or an interrupt of this process alone (Ctrl-C in a terminal reaches the
        # workers too): stop the running seeds now instead of waiting for them to finish
        for future in pending:
            future.cancel()
        for process in list(getattr(pool, "_processes", {}).values()):
            process.terminate()
        raise
    return outcomes


def _drain(events: Any, progress: Callable[[str], None]) -> None:
    """Relay every progress label the seed processes have queued so far."""
    while True:
        try:
            progress(events.get_nowait())
        except queue.Empty:
            return


_EVENTS: Any = None
"""In a seed process: the queue its progress labels go to (set by ``_start_seed_process``)."""


def _start_seed_process(events: Any, parent: int, threads: int) -> None:
    """Initialise a seed worker: progress queue, watch on the run's process, heap bound, threads."""
    global _EVENTS
    _EVENTS = events
    watch_parent(parent)
    bound_cpu_heap()
    torch.set_num_threads(threads)


def seed_progress(seed: int) -> Callable[[str], None]:
    """In a seed process of :func:`run_seeds_in_processes`: report a progress label of ``seed``."""
    from fleetmerge.fleet.seed import Note

    events = _EVENTS

    def put(label: str) -> None:  # a note (a score line names its seed already) keeps its type
        events.put(label if isinstance(label, Note) else f"seed {seed}: {label}")

    return put


ORPHANED_EXIT = 70
"""Exit status of a seed process that outlived the run that started it."""


def watch_parent(parent: int, interval: float = 1.0) -> threading.Thread:
    """End this process within ``interval`` seconds of process ``parent`` ending.

    A seed process whose run was killed (``kill``, a scheduler's SIGTERM, an out-of-memory kill of
    the main process) would otherwise train on as an orphan, holding a core and its memory, and
    write into a run directory no one is running. Each step it finished is already on disk
    (checkpoints are atomic), so ``--resume`` loses nothing.
    """

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                log.error("the run that started this seed process (pid %d) is gone; exiting", parent)
                os._exit(ORPHANED_EXIT)
            time.sleep(interval)

    thread = threading.Thread(target=watch, name="fleetmerge-watch-parent", daemon=True)
    thread.start()
    return thread
