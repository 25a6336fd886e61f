"""LeRobot datasets on disk, read and written without the ``lerobot`` package (``pyarrow`` only).

The layout is LeRobot's v3.0 (and v2.x, whose data files differ only in how they are split):

```
meta/info.json                         codebase_version, fps, features {name: {dtype, shape, names}},
                                       data_path template, total_episodes, total_frames, ...
meta/episodes/chunk-000/file-000.parquet   one row per episode (v3.0): episode_index, length,
                                       dataset_from_index, dataset_to_index, data/chunk_index, ...
meta/tasks.parquet                     task_index, task
meta/stats.json                        per feature: mean, std, min, max, count
data/chunk-000/file-000.parquet        one row per frame: the features, timestamp, frame_index,
                                       episode_index, index, task_index
```

:func:`read_lerobot` reads every ``data/**/*.parquet``, groups the frames by ``episode_index`` in
``frame_index`` order, and returns one :class:`~fleetmerge.data.episodes.Episode` per episode: the
low-dimensional ``observation.*`` features as observation keys (images and videos are left out,
and named when asked for), ``action`` as the actions. :func:`write_lerobot` writes episodes in the
v3.0 layout, so a fleetmerge (or robomimic) HDF5 file converts to a LeRobot dataset and back
(:func:`hdf5_to_lerobot`, :func:`lerobot_to_hdf5`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fleetmerge.data.episodes import DatasetError, Episode
from fleetmerge.data.hdf5 import read_episodes, write_episodes

__all__ = [
    "hdf5_to_lerobot",
    "is_lerobot",
    "lerobot_episodes",
    "lerobot_features",
    "lerobot_to_hdf5",
    "read_lerobot",
    "write_lerobot",
]

BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
"""Per-frame columns that are not features."""


def _pyarrow() -> Any:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise DatasetError(
            "reading or writing a LeRobot dataset needs pyarrow: pip install pyarrow "
            "(or pip install -e '.[lerobot]')"
        ) from None
    return pa, pq


def is_lerobot(path: str | Path) -> bool:
    """Whether ``path`` is a LeRobot dataset directory (it holds ``meta/info.json``)."""
    return (Path(path) / "meta" / "info.json").is_file()


def lerobot_features(root: str | Path) -> dict[str, dict[str, Any]]:
    """``meta/info.json``'s features: name -> ``{"dtype", "shape", "names"}``."""
    root = Path(root)
    try:
        info = json.loads((root / "meta" / "info.json").read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(f"{root}/meta/info.json is not readable ({err}): not a LeRobot dataset") from err
    version = str(info.get("codebase_version", ""))
    if not version.startswith(("v2", "v3")):
        raise DatasetError(f"{root}: LeRobot codebase_version {version!r}; fleetmerge reads v2.x and v3.x")
    features = info.get("features")
    if not isinstance(features, dict) or "action" not in features:
        raise DatasetError(f"{root}/meta/info.json has no features with an 'action': not a LeRobot dataset")
    return features


def _low_dim(name: str, feature: dict[str, Any]) -> bool:
    return feature.get("dtype") not in ("image", "video", "string") and len(feature.get("shape", [])) <= 1


def _data_files(root: Path) -> list[Path]:
    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise DatasetError(f"{root}/data holds no parquet files")
    return files


def lerobot_episodes(root: str | Path) -> list[int]:
    """The ``episode_index`` values of the dataset at ``root``, sorted (read from that column alone)."""
    _, pq = _pyarrow()
    root = Path(root)
    lerobot_features(root)
    seen: set[int] = set()
    for path in _data_files(root):
        try:
            seen.update(int(i) for i in pq.read_table(path, columns=["episode_index"]).column(0).to_pylist())
        except Exception as err:  # pyarrow raises its own error types
            raise DatasetError(
                f"{path} is not readable as parquet with an episode_index column ({err})"
            ) from err
    return sorted(seen)


def read_lerobot(root: str | Path, *, obs_keys: Sequence[str] | None = None) -> list[Episode]:
    """Every episode of the LeRobot dataset at ``root``, in ``episode_index`` order (see the module).
    ``obs_keys``: the observation features to read (default: every low-dimensional ``observation.*``)."""
    _, pq = _pyarrow()
    root = Path(root)
    features = lerobot_features(root)
    default = [k for k, f in features.items() if k.startswith("observation.") and _low_dim(k, f)]
    keys = list(obs_keys) if obs_keys is not None else default
    for key in keys:
        if key not in features:
            raise DatasetError(f"{root} has no feature {key!r}; it has {sorted(features)}")
        if not _low_dim(key, features[key]):
            raise DatasetError(
                f"{root}: feature {key!r} is {features[key].get('dtype')} of shape "
                f"{features[key].get('shape')}; fleetmerge's policies read low-dimensional state: "
                "choose other keys"
            )
    if not keys:
        raise DatasetError(f"{root} has no low-dimensional observation.* feature to read")
    files = _data_files(root)
    columns = [*keys, "action", "episode_index", "frame_index"]
    frames: dict[str, list[np.ndarray]] = {c: [] for c in columns}
    for path in files:
        try:
            table = pq.read_table(path, columns=columns)
        except Exception as err:  # pyarrow raises its own error types
            raise DatasetError(f"{path} is not readable as parquet with columns {columns} ({err})") from err
        for c in columns:
            frames[c].append(_column(table.column(c)))
    data = {c: np.concatenate(v) for c, v in frames.items()}
    episodes = []
    for index in np.unique(data["episode_index"]):
        rows = np.flatnonzero(data["episode_index"] == index)
        rows = rows[np.argsort(data["frame_index"][rows], kind="stable")]
        obs = {k: data[k][rows].astype(np.float32).reshape(len(rows), -1) for k in keys}
        actions = data["action"][rows].astype(np.float32).reshape(len(rows), -1)
        episodes.append(Episode(obs=obs, actions=actions, attrs={"episode_index": int(index)}))
    return episodes


def _column(column: Any) -> np.ndarray:
    """A parquet column as ``(frames,)`` or ``(frames, width)``."""
    values = column.to_pylist()
    return np.asarray(values, dtype=np.float64 if values and isinstance(values[0], list | float) else None)


def write_lerobot(root: str | Path, episodes: Sequence[Episode], *, fps: int = 10, task: str = "") -> Path:
    """Write ``episodes`` as a LeRobot v3.0 dataset at ``root`` (a new directory): every observation
    key becomes ``observation.<key>`` (``observation.state`` kept as it is), the actions ``action``."""
    pa, pq = _pyarrow()
    root = Path(root)
    if root.exists() and any(root.iterdir()):
        raise DatasetError(f"{root} exists and is not empty: write a LeRobot dataset into a new directory")
    if not episodes:
        raise DatasetError("no episodes to write")
    names = {k: (k if k.startswith("observation.") else f"observation.{k}") for k in episodes[0].obs}
    columns, meta_rows, start = _frames(episodes, names, fps, task)
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(columns), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table(meta_rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": [task]}), root / "meta" / "tasks.parquet")
    features: dict[str, Any] = {}
    stats: dict[str, Any] = {}
    for name in [*names.values(), "action"]:
        values = np.asarray(columns[name], dtype=np.float64)
        features[name] = {"dtype": "float32", "shape": [values.shape[1]], "names": None}
        stats[name] = {
            "mean": values.mean(0).tolist(),
            "std": values.std(0).tolist(),
            "min": values.min(0).tolist(),
            "max": values.max(0).tolist(),
            "count": [len(values)],
        }
    for name, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                        ("index", "int64"), ("task_index", "int64")):  # fmt: skip
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    info = {
        "codebase_version": "v3.0",
        "robot_type": None,
        "total_episodes": len(episodes),
        "total_frames": start,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    return root


def _frames(
    episodes: Sequence[Episode], names: dict[str, str], fps: int, task: str
) -> tuple[dict[str, list[Any]], dict[str, list[Any]], int]:
    """The per-frame columns, the per-episode meta rows and the frame count of ``episodes``."""
    columns: dict[str, list[Any]] = {n: [] for n in [*names.values(), "action", *BOOKKEEPING]}
    meta_columns = ("episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
                    "data/file_index", "tasks")  # fmt: skip
    meta_rows: dict[str, list[Any]] = {c: [] for c in meta_columns}
    start = 0
    for e, ep in enumerate(episodes):
        steps = ep.num_samples
        for key, name in names.items():
            columns[name] += ep.obs[key].reshape(steps, -1).astype(np.float32).tolist()
        columns["action"] += ep.actions.astype(np.float32).tolist()
        columns["timestamp"] += [t / fps for t in range(steps)]
        columns["frame_index"] += list(range(steps))
        columns["episode_index"] += [e] * steps
        columns["index"] += list(range(start, start + steps))
        columns["task_index"] += [0] * steps
        for c, v in (("episode_index", e), ("length", steps), ("dataset_from_index", start),
                     ("dataset_to_index", start + steps), ("data/chunk_index", 0), ("data/file_index", 0),
                     ("tasks", [task])):  # fmt: skip
            meta_rows[c].append(v)
        start += steps
    return columns, meta_rows, start


def hdf5_to_lerobot(source: str | Path, root: str | Path, *, fps: int = 10) -> Path:
    """A robomimic-layout HDF5 file as a LeRobot v3.0 dataset at ``root``."""
    return write_lerobot(root, read_episodes(source), fps=fps, task=Path(source).stem)


def lerobot_to_hdf5(root: str | Path, target: str | Path, *, obs_keys: Sequence[str] | None = None) -> Path:
    """A LeRobot dataset as a robomimic-layout HDF5 file (written atomically)."""
    episodes = read_lerobot(root, obs_keys=obs_keys)
    write_episodes(
        Path(target), episodes, env_meta={"source": "lerobot", "dataset": str(Path(root).resolve())}
    )
    return Path(target)
