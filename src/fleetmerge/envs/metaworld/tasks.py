"""Meta-World v3 task names, read from the installed package, and task-list resolution.

Nothing here imports Meta-World at module import time: the lists are read on first use, and a
missing extra raises ``ImportError`` naming the install command.
"""

from __future__ import annotations

import difflib
import importlib
import logging
from collections.abc import Sequence
from functools import cache
from importlib import metadata
from types import ModuleType

__all__ = [
    "INSTALL_HINT",
    "METAWORLD_VERSION",
    "all_tasks",
    "mt10_tasks",
    "mt50_tasks",
    "require_metaworld",
    "resolve_tasks",
    "task_index",
]

logger = logging.getLogger(__name__)

METAWORLD_VERSION = "3.1.1"
"""The Meta-World release this wrapper is written and measured against."""

INSTALL_HINT = "pip install -e '.[metaworld]'"
"""The command that installs the simulator extra (metaworld==3.1.1, gymnasium[mujoco]==1.4.0)."""

_SUFFIX = "-v3"


@cache
def require_metaworld() -> ModuleType:
    """Import and return ``metaworld.env_dict``, or raise ``ImportError`` saying how to install it.

    A version other than ``METAWORLD_VERSION`` is logged once as a warning, not refused.
    """
    try:
        env_dict = importlib.import_module("metaworld.env_dict")
        importlib.import_module("gymnasium")
    except ImportError as err:
        raise ImportError(
            f"the Meta-World benchmark needs the metaworld extra, which is not installed ({err}): "
            f"run {INSTALL_HINT}"
        ) from err
    version = metadata.version("metaworld")
    if version != METAWORLD_VERSION:
        logger.warning("metaworld %s is installed; fleetmerge is measured on %s", version, METAWORLD_VERSION)
    return env_dict


@cache
def all_tasks() -> tuple[str, ...]:
    """The 50 Meta-World v3 task names, in the package's order (which is also MT50's order)."""
    return tuple(require_metaworld().ALL_V3_ENVIRONMENTS)


@cache
def mt10_tasks() -> tuple[str, ...]:
    """The 10 tasks of the MT10 benchmark, in the package's order."""
    return tuple(require_metaworld().MT10_V3)


@cache
def mt50_tasks() -> tuple[str, ...]:
    """The 50 tasks of the MT50 benchmark, in the package's order."""
    return tuple(require_metaworld().MT50_V3)


def task_index(task: str) -> int:
    """Position of ``task`` in ``all_tasks()``: the hot entry of its one-hot task id."""
    return all_tasks().index(_check_name(task))


def resolve_tasks(spec: str | Sequence[str]) -> list[str]:
    """Turn ``"mt10"``, ``"mt50"``, ``"a,b,c"`` or a list of names into a list of task names.

    Benchmark names are case-insensitive; a task name may omit its ``-v3`` suffix. Unknown names,
    duplicates and an empty list raise ``ValueError`` that lists the valid names (and close
    matches for a misspelt one).
    """
    if isinstance(spec, str):
        key = spec.strip().lower()
        if key == "mt10":
            return list(mt10_tasks())
        if key == "mt50":
            return list(mt50_tasks())
        spec = [part for part in spec.split(",") if part.strip()]
    names = [_check_name(name.strip()) for name in spec]
    if not names:
        raise ValueError(f"no Meta-World task given: pass 'mt10', 'mt50' or names such as {all_tasks()[0]!r}")
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise ValueError(f"Meta-World tasks listed more than once: {duplicates}; list each task once")
    return names


def _check_name(name: str) -> str:
    """``name`` (with ``-v3`` appended when that makes it valid), or ``ValueError``."""
    valid = all_tasks()
    if name in valid:
        return name
    if name + _SUFFIX in valid:
        return name + _SUFFIX
    close = difflib.get_close_matches(name, valid, n=3, cutoff=0.6)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    raise ValueError(
        f"unknown Meta-World task {name!r}.{hint} Valid tasks ('mt10' and 'mt50' select the "
        f"benchmarks): {', '.join(valid)}"
    )
