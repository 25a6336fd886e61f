"""Demonstrations on disk in robomimic's HDF5 layout.

Layout (one file per robot)::

    data                       attrs: total (int, samples), env_args (JSON of env_meta),
                                      fleetmerge_format_version (int)
    data/demo_{i}              attrs: num_samples (int), attrs_json (JSON of Episode.attrs),
                                      plus each str/int/float/bool episode attr as a plain attr
    data/demo_{i}/obs/<key>    (T, ...) observation arrays, dtype as written
    data/demo_{i}/actions      (T, action_dim) float
    data/demo_{i}/rewards      (T,)          only when the episode has rewards
    data/demo_{i}/dones        (T,) uint8    1 on the last step

Every write goes to a temporary file in the destination directory, is flushed and fsynced, and
then renamed over the destination with ``os.replace``, so an interrupted writer never leaves a
half-written file under the final name. Files written by robomimic itself (no format version
attribute) read as format 0.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np

from fleetmerge.data.episodes import (
    FORMAT_VERSION,
    DatasetError,
    DatasetInfo,
    Episode,
    attrs_json,
    raw_nbytes,
    validate_episodes,
)

__all__ = [
    "FORMAT_VERSION",
    "DatasetError",
    "DatasetInfo",
    "Episode",
    "dataset_info",
    "raw_nbytes",
    "read_episodes",
    "validate_episodes",
    "write_episodes",
]


_VERSION_ATTR = "fleetmerge_format_version"
_DEMO_NAME = re.compile(r"demo_(\d+)")
_RESERVED_ATTRS = frozenset({"num_samples", "attrs_json"})
_FIX = "regenerate it (re-run the collection that wrote it) or delete it"


def write_episodes(
    path: str | Path,
    episodes: Sequence[Episode],
    *,
    env_meta: Mapping[str, Any],
    append: bool = False,
    compression: Literal["gzip", "lzf"] | None = None,
) -> None:
    """Write ``episodes`` to ``path`` atomically (temp file, fsync, ``os.replace``).

    With ``append=True`` and an existing file, the episodes are added after the existing ones
    (demo numbering continues); ``env_meta``, obs keys, per-step obs shapes and ``action_dim``
    must match the file, otherwise ``DatasetError``. Appending to a missing file creates it.
    Invalid episodes raise ``ValueError`` before anything touches the disk.
    """
    path = Path(path)
    validate_episodes(episodes)
    env_args = attrs_json(env_meta, where="env_meta")
    appending = append and path.exists()
    if appending:
        _check_appendable(dataset_info(path), episodes, env_args)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _atomic_replace(path) as tmp:
        if appending:
            shutil.copyfile(path, tmp)
        with h5py.File(tmp, "r+" if appending else "w") as f:
            data = f.require_group("data")
            _write_root_attrs(data, env_args)
            first = 1 + max((i for i, _ in _demo_names(data)), default=-1)
            for offset, episode in enumerate(episodes):
                _write_demo(data, f"demo_{first + offset}", episode, compression)
            data.attrs["total"] = sum(int(g["actions"].shape[0]) for _, _, g in _demos(data))
            f.flush()


def _check_appendable(info: DatasetInfo, episodes: Sequence[Episode], env_args: str) -> None:
    ep = episodes[0]
    if json.loads(env_args) != info.env_meta:
        raise DatasetError(
            f"{info.path}: cannot append, env_meta {json.loads(env_args)} differs from the "
            f"file's {info.env_meta}; write these episodes to a separate file"
        )
    shapes = {k: tuple(v.shape[1:]) for k, v in ep.obs.items()}
    if shapes != info.obs_shapes or ep.actions.shape[1] != info.action_dim:
        raise DatasetError(
            f"{info.path}: cannot append, obs shapes {shapes} / action_dim {ep.actions.shape[1]} "
            f"differ from the file's {info.obs_shapes} / {info.action_dim}; "
            "write these episodes to a separate file"
        )


def _write_root_attrs(data: h5py.Group, env_args: str) -> None:
    data.attrs["env_args"] = env_args
    if _VERSION_ATTR not in data.attrs:
        data.attrs[_VERSION_ATTR] = FORMAT_VERSION


def _write_demo(data: h5py.Group, name: str, ep: Episode, compression: str | None) -> None:
    group = data.create_group(name)
    group.attrs["num_samples"] = ep.num_samples
    group.attrs["attrs_json"] = attrs_json(ep.attrs, where=f"{name} attrs")
    for key, value in ep.attrs.items():  # scalar copies for HDF5 viewers; attrs_json holds them all
        if _mirrorable(key, value):
            group.attrs[key] = value
    obs = group.create_group("obs")
    for key, value in ep.obs.items():
        obs.create_dataset(key, data=value, compression=compression)
    group.create_dataset("actions", data=ep.actions, compression=compression)
    if ep.rewards is not None:
        group.create_dataset("rewards", data=ep.rewards, compression=compression)
    dones = np.zeros(ep.num_samples, dtype=np.uint8)
    dones[-1] = 1
    group.create_dataset("dones", data=dones)


def _mirrorable(key: str, value: object) -> bool:
    """Whether an episode attribute can also be an HDF5 attribute of its demo group: not one of
    ours, a name HDF5 accepts (non-empty, no NUL) and a scalar it stores (a string without NUL);
    the others live in ``attrs_json`` only."""
    if key in _RESERVED_ATTRS or not key or "\x00" in key:
        return False
    if isinstance(value, str):
        return "\x00" not in value
    return isinstance(value, int | float | bool)


@contextmanager
def _atomic_replace(path: Path) -> Iterator[Path]:
    """Yield a fresh temp path beside ``path``; on success fsync it and rename it over ``path``."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))  # mode honours umask
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    with suppress(OSError):  # directory fsync is not possible everywhere
        _fsync(path.parent)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------- reading


def read_episodes(path: str | Path, *, obs_keys: Sequence[str] | None = None) -> list[Episode]:
    """Read every episode of ``path`` in demo order; ``obs_keys`` selects a subset of keys.

    Raises ``DatasetError`` when the file is missing, not HDF5, truncated, lacks the layout, or
    lacks a requested obs key, and when an episode is not one :func:`validate_episodes` accepts
    (non-finite values, no steps, non-float actions, a width other than the first demo's): the
    message names the file, the demo and the key.
    """
    path = Path(path)
    with _open(path) as f:
        data = _data_group(path, f)
        try:
            named = [(name, _read_demo(path, name, group, obs_keys)) for _, name, group in _demos(data)]
        except (OSError, KeyError) as err:
            raise DatasetError(f"{path} is corrupt ({err}): {_FIX}") from err
    episodes = [episode for _, episode in named]
    try:  # what a writer checks, checked again on read: values, lengths, dtypes, one signature
        validate_episodes(episodes, names=[f"{path}: data/{name}" for name, _ in named])
    except ValueError as err:
        raise DatasetError(f"{err}; or replace the file: {_FIX}") from None
    return episodes


def demo_names(path: str | Path) -> list[str]:
    """The ``demo_<i>`` groups of ``path`` in the order :func:`read_episodes` reads them."""
    path = Path(path)
    with _open(path) as f:
        return [name for _, name, _ in _demos(_data_group(path, f))]


def filter_keys(path: str | Path) -> dict[str, list[str]]:
    """robomimic's filter keys of ``path``: ``mask/<key>`` -> the demo names it lists (``{}`` when
    the file has none). A name the file does not hold is a ``DatasetError``."""
    path = Path(path)
    with _open(path) as f:
        names = {name for _, name, _ in _demos(_data_group(path, f))}
        mask = f.get("mask")
        if not isinstance(mask, h5py.Group):
            return {}
        out = {}
        for key, listed in mask.items():
            demos = [n.decode() if isinstance(n, bytes) else str(n) for n in listed[()]]
            missing = sorted(set(demos) - names)
            if missing:
                raise DatasetError(f"{path}: mask/{key} lists {missing[:3]}, which the file does not hold")
            out[key] = demos
        return out


def dataset_info(path: str | Path) -> DatasetInfo:
    """Describe ``path`` from its attributes and dataset shapes, without reading the arrays."""
    path = Path(path)
    with _open(path) as f:
        data = _data_group(path, f)
        try:
            return _info(path, data)
        except (OSError, KeyError, IndexError) as err:
            raise DatasetError(f"{path} is corrupt ({err}): {_FIX}") from err


def _info(path: Path, data: h5py.Group) -> DatasetInfo:
    demos = list(_demos(data))
    _, first_name, first = demos[0]
    obs = _require(path, first_name, first, "obs", h5py.Group)
    actions = _require(path, first_name, first, "actions", h5py.Dataset)
    return DatasetInfo(
        path=path,
        num_episodes=len(demos),
        num_samples=sum(int(g["actions"].shape[0]) for _, _, g in demos),
        obs_keys=tuple(sorted(obs)),
        obs_shapes={k: tuple(int(n) for n in obs[k].shape[1:]) for k in sorted(obs)},
        action_dim=int(actions.shape[1]),
        env_meta=_env_meta(path, data),
        nbytes=path.stat().st_size,
        raw_nbytes=sum(_demo_raw_nbytes(g) for _, _, g in demos),
        format_version=int(data.attrs.get(_VERSION_ATTR, 0)),
    )


@contextmanager
def _open(path: Path) -> Iterator[h5py.File]:
    if not path.is_file():
        raise DatasetError(f"{path} does not exist (or is not a file): check the path or create it")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        problem = "is truncated or corrupt" if h5py.is_hdf5(path) else "is not an HDF5 file"
        raise DatasetError(f"{path} {problem}, not readable as HDF5 ({err}): {_FIX}") from err
    with f:
        yield f


def _data_group(path: Path, f: h5py.File) -> h5py.Group:
    data = f.get("data")
    if not isinstance(data, h5py.Group):
        raise DatasetError(
            f"{path} has no 'data' group, so it is not a robomimic-layout dataset: "
            "write it with fleetmerge.data.write_episodes"
        )
    version = int(data.attrs.get(_VERSION_ATTR, 0))
    if version > FORMAT_VERSION:
        raise DatasetError(
            f"{path} has format version {version}, newer than {FORMAT_VERSION} which this "
            "fleetmerge reads: upgrade fleetmerge"
        )
    if not any(True for _ in _demo_names(data)):
        raise DatasetError(f"{path} has no episodes (no data/demo_<i> groups): {_FIX}")
    return data


def _demo_names(data: h5py.Group) -> Iterator[tuple[int, str]]:
    for name in data:
        match = _DEMO_NAME.fullmatch(name)
        if match is not None:
            yield int(match.group(1)), name


def _demos(data: h5py.Group) -> Iterator[tuple[int, str, h5py.Group]]:
    """``(index, name, group)`` of every ``demo_<i>`` in numeric (not lexical) order."""
    for index, name in sorted(_demo_names(data)):
        yield index, name, data[name]


def _require(path: Path, demo: str, group: h5py.Group, key: str, kind: type) -> Any:
    item = group.get(key)
    if not isinstance(item, kind):
        raise DatasetError(f"{path}: data/{demo} has no '{key}' {kind.__name__.lower()}: {_FIX}")
    return item


def _read_demo(path: Path, name: str, group: h5py.Group, obs_keys: Sequence[str] | None) -> Episode:
    obs_group = _require(path, name, group, "obs", h5py.Group)
    keys = sorted(obs_group) if obs_keys is None else list(obs_keys)
    missing = [k for k in keys if k not in obs_group]
    if missing:
        raise DatasetError(f"{path}: data/{name}/obs lacks keys {missing}; available: {sorted(obs_group)}")
    episode = Episode(
        obs={k: obs_group[k][()] for k in keys},
        actions=_require(path, name, group, "actions", h5py.Dataset)[()],
        rewards=group["rewards"][()] if "rewards" in group else None,
        attrs=_read_attrs(group),
    )
    _check_read_lengths(path, name, episode)
    return episode


def _check_read_lengths(path: Path, name: str, ep: Episode) -> None:
    arrays = {f"obs/{k}": v for k, v in ep.obs.items()}
    if ep.rewards is not None:
        arrays["rewards"] = ep.rewards
    for key, value in arrays.items():
        if value.ndim < 1 or value.shape[0] != ep.num_samples:
            raise DatasetError(
                f"{path}: data/{name}/{key} has shape {value.shape} but actions have "
                f"{ep.num_samples} steps, so the file is inconsistent: {_FIX}"
            )


def _read_attrs(group: h5py.Group) -> dict[str, Any]:
    if "attrs_json" in group.attrs:
        return dict(json.loads(group.attrs["attrs_json"]))
    return {k: _plain(v) for k, v in group.attrs.items() if k not in _RESERVED_ATTRS}


def _plain(value: Any) -> Any:
    """numpy scalars and arrays (as h5py returns attrs) to plain Python values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode()
    return value


def _env_meta(path: Path, data: h5py.Group) -> dict[str, Any]:
    if "env_args" not in data.attrs:
        return {}
    try:
        return dict(json.loads(data.attrs["env_args"]))
    except (TypeError, ValueError) as err:
        raise DatasetError(f"{path}: data.attrs['env_args'] is not JSON ({err}): {_FIX}") from err


def _demo_raw_nbytes(group: h5py.Group) -> int:
    total = sum(int(d.nbytes) for d in group["obs"].values()) + int(group["actions"].nbytes)
    return total + (int(group["rewards"].nbytes) if "rewards" in group else 0)
