"""A run directory's identity: its ``config.json`` (written first), the versions it records, and the
checks that a resumed, extended or combined run has the configuration it claims."""

from __future__ import annotations

import contextlib
import json
import os
import platform
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

import fleetmerge
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.policies import unfinished_writes, write_json_atomic


class RunDirError(ValueError):
    """The output directory cannot be used as asked (exists without --resume, or another config)."""


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when it is available, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "--device cuda was asked for but torch sees no CUDA device; use --device cpu or auto"
        )
    return torch.device(name)


def versions() -> dict[str, str]:
    import scipy

    return {
        "fleetmerge": fleetmerge.__version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "torch_threads": str(torch.get_num_threads()),
    }


def read_run_config(out: Path) -> FleetConfig:
    """The configuration a run directory was started with (its ``config.json``).

    Read through ``FleetConfig``, so a run started before a setting existed reads with its default;
    a setting this version does not know (a newer or an older fleetmerge's) is refused.
    """
    config_path = Path(out) / "config.json"
    if not config_path.exists():
        raise FileNotFoundError(f"{config_path} does not exist: {out} is not a fleetmerge run directory")
    try:
        return FleetConfig.from_json(json.loads(config_path.read_text())["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise RunDirError(
            f"{config_path} is not a configuration this fleetmerge can read ({err}); use the fleetmerge "
            "version that started it (config.json 'versions')"
        ) from None


def config_differences(a: FleetConfig, b: FleetConfig, ignore: tuple[str, ...] = ()) -> list[str]:
    """The top-level ``config.json`` settings in which ``a`` and ``b`` differ (sorted), less ``ignore``."""
    x, y = json.loads(json.dumps(a.to_json())), json.loads(json.dumps(b.to_json()))
    return sorted(k for k in x.keys() | y.keys() if x.get(k) != y.get(k) and k not in ignore)


def prepare_run_dir(out: Path, config: FleetConfig, resume: bool) -> None:
    """Create ``out`` with ``config.json``, or check that a resumed run has the same configuration.

    ``resume`` on a directory that does not exist (or is empty) is refused: a mistyped ``--out``
    would otherwise start the whole run afresh. A directory that holds state but no ``config.json``
    (state copied in to assemble a run from others) is started there and its steps reused. What a
    start killed before its ``config.json`` was in place leaves (the lock and the half-written file
    beside it) is removed: the directory holds no run, and a new start may begin there."""
    config_path = out / "config.json"
    _refuse_a_file(out)
    if resume and not config_path.exists() and not _holds_anything(out):
        raise RunDirError(
            f"--resume: {out} {'holds no run' if out.is_dir() else 'does not exist'}, so there is no run "
            "to continue; check the path, or drop --resume to start a run there"
        )
    if config_path.exists():
        if not resume:
            raise RunDirError(
                f"{out} already holds a run; pass --resume to continue it or choose another --out"
            )
        try:
            saved = read_run_config(out)
        except RunDirError as err:
            raise RunDirError(f"{err}, or choose another --out") from None
        diff = config_differences(saved, config)
        if diff:
            raise RunDirError(f"{out} was started with a different configuration (differs in {diff})")
        return
    if _holds_anything(out) and not (resume and (out / "state").is_dir()):
        hint = (
            " (it holds a state/ folder: --resume starts a run there from it)"
            if (out / "state").is_dir()
            else ""
        )
        raise RunDirError(f"{out} exists and is not a fleetmerge run directory{hint}; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    for leftover in unfinished_writes(config_path):  # the directory holds nothing else: no run
        leftover.unlink()
    write_json_atomic({"config": config.to_json(), "versions": versions()}, config_path)


LOCK = ".lock"
"""The file in a run directory that the process running it holds locked (:func:`run_dir_lock`)."""


def _refuse_a_file(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise RunDirError(f"{out} is a file, not a run directory: choose another --out")


def _holds_anything(out: Path) -> bool:
    """Whether ``out`` is a directory with anything in it but its lock file and an interrupted
    start's half-written configuration."""
    leftovers = set(unfinished_writes(out / "config.json"))
    return out.is_dir() and any(p.name != LOCK and p not in leftovers for p in out.iterdir())


@contextlib.contextmanager
def run_dir_lock(out: Path, *, create: bool) -> Iterator[None]:
    """Hold ``out``'s lock while the body runs, so that two processes never run in one directory.

    ``create`` makes ``out`` first (a new run); without it a directory that does not exist is not
    locked (there is nothing to run in, and the run's own checks refuse it). The lock is the
    operating system's (``flock``): it ends with the process however that ends, so a killed run
    never leaves its directory locked. Where ``flock`` does not exist (Windows) nothing is locked.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    out = Path(out)
    _refuse_a_file(out)
    if create:
        out.mkdir(parents=True, exist_ok=True)
    elif not out.is_dir():
        yield
        return
    with open(out / LOCK, "a+") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise RunDirError(
                f"{out} is in use by {holder}: two runs cannot share one directory; wait for it to "
                "end (then --resume continues it) or choose another --out"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"fleetmerge process {os.getpid()}\n")
        handle.flush()
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


PROCESSES = "processes.json"
"""Every process that worked on a run, with its wall seconds (a resumed run counts them all)."""


def run_finished(out: Path) -> bool:
    """Whether ``out`` holds a finished run (its ``summary.json``, written last)."""
    return (Path(out) / "summary.json").exists()


def earlier_processes_s(out: Path) -> float | None:
    """Wall seconds of the processes that worked on ``out`` before this one; ``None`` for a run
    started before processes were recorded."""
    path = Path(out) / PROCESSES
    if not path.exists():
        return None
    return float(sum(p["wall_s"] for p in json.loads(path.read_text())))


def record_process(out: Path, wall_s: float, finished: bool) -> None:
    """Add this process's wall seconds to ``out/processes.json`` (also when it was interrupted)."""
    path = Path(out) / PROCESSES
    done = json.loads(path.read_text()) if path.exists() else []
    done.append({"wall_s": wall_s, "finished": finished})
    write_json_atomic(done, path)
