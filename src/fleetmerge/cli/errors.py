"""The failures a user can fix from the message: which they are, and each as one line."""

from __future__ import annotations

import json
import sys

__all__ = ["EXPECTED", "describe_error", "expected_error"]

EXPECTED = (
    ("fleetmerge.data.episodes", "DatasetError"),
    ("fleetmerge.runs.rundir", "RunDirError"),
    ("fleetmerge.runs.processes", "SeedProcessError"),
    ("fleetmerge.merge.result", "MergeInputError"),
)
"""The project's errors that describe a bad input (module, class): one line, no traceback."""


def expected_error(err: BaseException) -> bool:
    """Whether ``err`` is a failure a user can fix from its message (bad data, run files, disk)."""
    if isinstance(err, OSError | UnicodeDecodeError | json.JSONDecodeError):
        return True
    kinds = [getattr(sys.modules[m], name) for m, name in EXPECTED if m in sys.modules]
    return isinstance(err, tuple(kinds))


def describe_error(err: BaseException) -> str:
    """``err`` as one line that says what is wrong and what to do."""
    import errno

    if not isinstance(err, OSError) or err.errno is None:
        return str(err)
    where = err.filename if err.filename is not None else "a file"
    if err.errno == errno.ENOSPC:
        return (
            f"no space left on the device while writing {where}: free some space or choose another "
            "--out or --cache (a run keeps every finished step: --resume continues it)"
        )
    if err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return (
            f"cannot write {where} ({err.strerror}): choose a writable --out or --cache, or fix the "
            "directory's permissions"
        )
    if err.errno in (errno.ENOTDIR, errno.EEXIST, errno.EISDIR):
        return (
            f"{where}: {err.strerror}: --out and --cache must be directories (or paths that do not exist yet)"
        )
    return f"{where}: {err.strerror}"
