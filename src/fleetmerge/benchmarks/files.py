"""The files of ``--benchmark hdf5``'s robots (torch-free: the command line counts them before
anything is built)."""

from __future__ import annotations

import glob
from pathlib import Path

__all__ = ["data_files", "source_stamp"]


def _lerobot(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def data_files(data: str) -> list[Path]:
    """The robots' sources: the sorted ``*.hdf5`` / ``*.h5`` files and LeRobot dataset folders of a
    directory, or comma-separated files, folders and globs in the order given."""
    if not data:
        raise ValueError(
            "the hdf5 benchmark needs its data: --data DIR or --data a.hdf5,b.hdf5 (on Flower, where each "
            "robot's SuperNode holds its own file, --robots N and no --data: docs/flower.md)"
        )
    root = Path(data)
    if root.is_dir() and not _lerobot(root):
        files = sorted(
            [*root.glob("*.hdf5"), *root.glob("*.h5"), *(d for d in root.iterdir() if _lerobot(d))]
        )
        if not files:
            raise ValueError(
                f"{root} holds no *.hdf5 or *.h5 files and no LeRobot datasets: one file or dataset per robot"
            )
        return files
    files = []
    for part in (p.strip() for p in data.split(",") if p.strip()):
        matched = sorted(glob.glob(part)) if any(c in part for c in "*?[") else [part]
        if not matched:
            raise ValueError(f"--data {part!r} matches no file")
        files += [Path(m) for m in matched]
    for f in files:
        if not (f.is_file() or _lerobot(f)):
            raise ValueError(
                f"--data names {f}, which is neither a file nor a LeRobot dataset (meta/info.json)"
            )
    if len({f.stem for f in files}) != len(files):
        raise ValueError(
            f"--data names files with the same name {[f.name for f in files]}: tasks are named by file"
        )
    return files


def source_stamp(path: Path) -> dict[str, object]:
    """What names a source's prepared copy: its path, and the size and time of every file in it (a
    file, or a LeRobot dataset folder); a source that changed on disk is read again."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    stats = [(f.name if f == path else str(f.relative_to(path)), f.stat().st_size, f.stat().st_mtime_ns)
             for f in files]  # fmt: skip
    return {"source": str(path.resolve()), "files": stats}
