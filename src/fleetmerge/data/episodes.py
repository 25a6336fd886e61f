"""Episodes of demonstrations in memory: :class:`Episode`, what a dataset file holds
(:class:`DatasetInfo`), and their validation (every episode of a file shares one signature)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 1
"""Version of the on-disk layout written here; readers refuse newer versions."""


class DatasetError(Exception):
    """A dataset file is missing, unreadable or not in the expected layout.

    The message names the file, says what is wrong and what to do about it.
    """


@dataclass(frozen=True)
class Episode:
    """One demonstration of ``T`` steps.

    Equality is exact: same keys, and arrays with equal dtype, shape and values.
    """

    obs: dict[str, np.ndarray]
    """Observation arrays by key, each ``(T, ...)``; the same ``T`` for every key, ``T >= 1``."""
    actions: np.ndarray
    """``(T, action_dim)`` floating point."""
    rewards: np.ndarray | None = None
    """``(T,)`` or ``None`` when the source has no rewards."""
    attrs: dict[str, Any] = field(default_factory=dict)
    """JSON-serialisable metadata: task, seed, success, ... (tuples read back as lists)."""

    @property
    def num_samples(self) -> int:
        """Number of steps ``T``."""
        return int(self.actions.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Episode):
            return NotImplemented
        return (
            self.obs.keys() == other.obs.keys()
            and all(_same_array(self.obs[k], other.obs[k]) for k in self.obs)
            and _same_array(self.actions, other.actions)
            and _same_optional(self.rewards, other.rewards)
            and self.attrs == other.attrs
        )


@dataclass(frozen=True)
class DatasetInfo:
    """What a dataset file holds, read from metadata and shapes only (no array data)."""

    path: Path
    num_episodes: int
    num_samples: int
    """Transitions over all episodes."""
    obs_keys: tuple[str, ...]
    """Sorted observation keys."""
    obs_shapes: dict[str, tuple[int, ...]]
    """Per-step shape of each observation key (without the leading ``T``)."""
    action_dim: int
    env_meta: dict[str, Any]
    nbytes: int
    """Size of the file on disk."""
    raw_nbytes: int = 0
    """Bytes of the uncompressed obs, actions and rewards arrays (as ``raw_nbytes``)."""
    format_version: int = FORMAT_VERSION
    """Layout version; 0 for files written by robomimic itself."""


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))


def _same_optional(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return _same_array(a, b)


# ----------------------------------------------------------------------------- validation


def validate_episodes(episodes: Sequence[Episode], *, names: Sequence[str] | None = None) -> None:
    """Raise ``ValueError`` naming the episode and key unless every episode is well formed.

    Well formed: ``T >= 1`` steps shared by every obs key, actions and rewards; finite values;
    numeric arrays; float actions ``(T, action_dim)``; JSON-serialisable attrs; and the same obs
    keys, per-step obs shapes and ``action_dim`` in every episode. ``names`` says where each
    episode lives in the messages (a file's reader passes ``"<file>: data/demo_3"``); by default
    ``"episode <i>"``.
    """
    if len(episodes) == 0:
        raise ValueError("no episodes given: pass at least one Episode")
    where = list(names) if names is not None else [f"episode {i}" for i in range(len(episodes))]
    if len(where) != len(episodes):
        raise ValueError(f"{len(where)} names for {len(episodes)} episodes: give one name per episode")
    for name, episode in zip(where, episodes, strict=True):
        _validate_episode(name, episode)
        _check_same_signature(name, episode, where[0], episodes[0])


def _validate_episode(where: str, ep: Episode) -> None:
    actions = _check_array(where, "actions", ep.actions, kinds="f")
    if actions.ndim != 2 or actions.shape[0] < 1:
        raise ValueError(f"{where}: actions must be (T, action_dim) with T >= 1, got {actions.shape}")
    steps = actions.shape[0]
    if not ep.obs:
        raise ValueError(f"{where}: obs is empty; give at least one observation key")
    for key, value in ep.obs.items():
        if not isinstance(key, str) or not key or "/" in key or key == ".":
            raise ValueError(f"{where}: obs key {key!r} must be a non-empty str without '/'")
        _check_steps(where, f"obs[{key!r}]", _check_array(where, f"obs[{key!r}]", value, "biuf"), steps)
    if ep.rewards is not None:
        rewards = _check_array(where, "rewards", ep.rewards, kinds="biuf")
        if rewards.ndim != 1:
            raise ValueError(f"{where}: rewards must be (T,), got {rewards.shape}")
        _check_steps(where, "rewards", rewards, steps)
    attrs_json(ep.attrs, where=f"{where}: attrs")


def _check_array(where: str, name: str, value: object, kinds: str) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{where}: {name} is {type(value).__name__}; pass an np.ndarray")
    if value.dtype.kind not in kinds:
        wanted = "floating point" if kinds == "f" else "numeric (bool, int or float)"
        raise ValueError(
            f"{where}: {name} has dtype {value.dtype} but must be {wanted}; convert it (for example "
            "with .astype(np.float32)) before writing"
        )
    if value.dtype.kind == "f" and not np.isfinite(value).all():
        raise ValueError(f"{where}: {name} contains NaN or inf; clean or drop this episode")
    return value


def _check_steps(where: str, name: str, value: np.ndarray, steps: int) -> None:
    if value.ndim < 1 or value.shape[0] != steps:
        raise ValueError(
            f"{where}: {name} has shape {value.shape} but actions have T={steps} steps; "
            "every array of an episode must have the same leading length T"
        )


def _check_same_signature(where: str, ep: Episode, ref_where: str, ref: Episode) -> None:
    if ep.obs.keys() != ref.obs.keys():
        raise ValueError(
            f"{where}: obs keys {sorted(ep.obs)} differ from {ref_where}'s {sorted(ref.obs)}; "
            "every episode of a dataset must have the same obs keys"
        )
    for key, value in ep.obs.items():
        if value.shape[1:] != ref.obs[key].shape[1:]:
            raise ValueError(
                f"{where}: obs[{key!r}] has per-step shape {value.shape[1:]} but {ref_where} "
                f"has {ref.obs[key].shape[1:]}; per-step shapes must match across episodes"
            )
    if ep.actions.shape[1] != ref.actions.shape[1]:
        raise ValueError(
            f"{where}: action_dim {ep.actions.shape[1]} differs from {ref_where}'s {ref.actions.shape[1]}"
        )


def attrs_json(value: Mapping[str, Any], *, where: str) -> str:
    """Strict JSON (no NaN) with sorted keys, or ``ValueError`` saying where."""
    try:
        return json.dumps(dict(value), sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"{where} is not JSON-serialisable ({err}); use str keys and str/int/float/bool/"
            "None/list/dict values (convert numpy scalars with .item(), arrays with .tolist())"
        ) from err


def raw_nbytes(episodes: Sequence[Episode]) -> int:
    """Bytes of the raw obs, actions and rewards arrays: what pooling the data would send."""
    total = 0
    for ep in episodes:
        total += sum(int(v.nbytes) for v in ep.obs.values()) + int(ep.actions.nbytes)
        total += 0 if ep.rewards is None else int(ep.rewards.nbytes)
    return total


# ----------------------------------------------------------------------------- writing
