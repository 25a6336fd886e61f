"""What a demonstration collection of one (task, tool instance) is called and numbered: the reset
seeds of its attempts and of evaluation episodes (disjoint ranges), its files, its progress bar.

    demonstrations  s = seed * 1_000_000 + attempt                  in [0, 1e9)
    evaluation      s = 1_000_000_000 + seed * 1_000_000 + episode  in [1e9, 2e9)
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from .tasks import TASKS, make_task
from .toolgen import NUM_INSTANCES

__all__ = [
    "EVAL_SEED_OFFSET",
    "FORMAT",
    "MAX_BASE_SEED",
    "SEEDS_PER_RUN",
    "check_seed",
    "check_task_tool",
    "collection_progress",
    "demo_path",
    "demo_seed",
    "discard_path",
    "eval_seed",
]

SEEDS_PER_RUN = 1_000_000
MAX_BASE_SEED = 1000
EVAL_SEED_OFFSET = SEEDS_PER_RUN * MAX_BASE_SEED
FORMAT = "fleetmerge-tools-demos/1"


def demo_seed(seed: int, attempt: int) -> int:
    """Reset seed of the ``attempt``-th expert attempt of a collection with base ``seed``."""
    check_seed(seed, attempt)
    return seed * SEEDS_PER_RUN + attempt


def eval_seed(seed: int, episode: int) -> int:
    """Reset seed of the ``episode``-th evaluation episode with base ``seed`` (never a demo's)."""
    check_seed(seed, episode)
    return EVAL_SEED_OFFSET + seed * SEEDS_PER_RUN + episode


def check_seed(seed: int, index: int) -> None:
    if not 0 <= seed < MAX_BASE_SEED or not 0 <= index < SEEDS_PER_RUN:
        raise ValueError(f"seed must be in [0, {MAX_BASE_SEED}) and index in [0, {SEEDS_PER_RUN})")


def check_task_tool(task: str, tool_instance: int) -> None:
    """Raise ``ValueError`` naming the valid tasks / tool instances unless both exist."""
    if task not in TASKS:
        raise ValueError(f"unknown FLEET-TOOLS task {task!r}; valid tasks: {', '.join(TASKS)}")
    if not 0 <= tool_instance < NUM_INSTANCES:
        raise ValueError(
            f"tool instance {tool_instance} does not exist for {task} ({make_task(task).tool_class}); "
            f"valid tool instances: {', '.join(map(str, range(NUM_INSTANCES)))}"
        )


def demo_path(out_dir: str | Path, task: str, tool_instance: int) -> Path:
    """``out_dir/<task>-tool<k>.hdf5``: where :func:`collect_demos` stores the episodes."""
    return Path(out_dir) / f"{task}-tool{tool_instance}.hdf5"


@contextmanager
def collection_progress(path: Path, episodes: int, desc: str) -> Iterator[Callable[[bool, str], None]]:
    """A progress bar over the successes still missing from ``path``; yields the ``on_attempt``
    callback of :func:`collect_demos`, which also shows the discards and the latest reason.
    The bar stays hidden when the file already holds ``episodes``."""
    from tqdm.auto import tqdm

    from fleetmerge.data import dataset_info

    have = min(dataset_info(path).num_episodes, episodes) if path.exists() else 0
    bar = tqdm(
        total=episodes, initial=have, desc=desc, unit="demo", disable=have >= episodes, dynamic_ncols=True
    )
    discarded = 0

    def tick(ok: bool, reason: str) -> None:
        nonlocal discarded
        discarded += not ok
        bar.set_postfix_str(f"discarded {discarded}" + (f" ({reason[:40]})" if reason else ""), refresh=False)
        bar.update(int(ok))

    with bar:
        yield tick


def discard_path(path: Path) -> Path:
    """The JSON record of discarded attempts next to a demonstration file."""
    return path.with_suffix(".discarded.json")
