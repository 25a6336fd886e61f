"""Your own demonstrations as a fleet: one robomimic-layout HDF5 file per robot (``--benchmark hdf5``).

``fleetmerge run --benchmark hdf5 --data DIR_OR_FILES`` makes robot ``i`` the ``i``-th file (sorted
``*.hdf5`` of a directory, or the files in the order given). Each file is read once into the
dataset cache: the chosen low-dimensional observation keys concatenated, in order, into the
policy's input, the training demos (robomimic's filter key ``--filter-key``, or every demo but the
held-out ones) apart from the held-out demos (``valid_filter``, or the last ``valid_fraction`` of
the file's demos). An image key (more than one axis per step) is refused by name: this benchmark's
policies read low-dimensional state.

There is no simulator to score in, so a policy is scored offline on each robot's held-out demos:
the coefficient of determination of its actions, ``1 - MSE / Var`` over the normalised action
dimensions (1: every held-out action reproduced; 0: no better than the mean action; clipped at 0).
A task is a file (its stem), owned by its robot.

On Flower the robots can hold their files themselves (docs/flower.md, "Your own files on the
robots"): a fleet with no ``data`` and ``robots=N`` is *on the robots*. Each SuperNode names its own
file in its node config and reads it through :meth:`HDF5Fleet.for_node` with the run's options;
the server learns the policy's widths and the task names from the nodes' replies
(:meth:`HDF5Fleet.joined`), and the nodes score the global policy on their held-out demos.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import torch

from fleetmerge.benchmarks.files import data_files, source_stamp
from fleetmerge.data import (
    DatasetError,
    Episode,
    dataset_info,
    demo_names,
    filter_keys,
    read_episodes,
    write_episodes,
)
from fleetmerge.data.lerobot import is_lerobot, lerobot_episodes, lerobot_features, read_lerobot
from fleetmerge.fleet.benchmark import FleetData, LossKind, RobotDataset, dataset_key
from fleetmerge.policies import PolicyConfig, RecurrentPolicy

__all__ = ["ON_ROBOTS", "HDF5Fleet"]

ON_ROBOTS = (
    "this hdf5 fleet has no --data: its robots hold their files, which only a Flower run reads (each "
    "SuperNode names its own with --node-config 'dataset=\"FILE\" robot=I', docs/flower.md); to run "
    "it here, give the files with --data DIR or --data a.hdf5,b.hdf5"
)


@dataclass(frozen=True)
class _Source:
    """What a robot's source holds, from its metadata (an HDF5 file or a LeRobot dataset)."""

    path: Path
    shapes: dict[str, tuple[int, ...]]
    """Observation key -> its per-step shape."""
    defaults: list[str]
    """The keys read when none are chosen: every key of a file; a LeRobot dataset's low-dimensional
    ``observation.*`` features (its videos and images are left out)."""
    action_dim: int
    demos: list[str]
    """Its episodes, in read order."""
    masks: dict[str, list[str]]
    """robomimic filter keys (none in a LeRobot dataset)."""

    @property
    def lerobot(self) -> bool:
        return is_lerobot(self.path)

    def episodes(self, keys: Sequence[str]) -> list[Episode]:
        if self.lerobot:
            return read_lerobot(self.path, obs_keys=keys)
        return read_episodes(self.path, obs_keys=keys)


def _source(path: Path) -> _Source:
    if not is_lerobot(path):
        info = dataset_info(path)
        return _Source(path, dict(info.obs_shapes), list(info.obs_keys), info.action_dim, demo_names(path),
                       filter_keys(path))  # fmt: skip
    features = lerobot_features(path)
    shapes = {
        k: tuple(int(n) for n in f.get("shape", []))
        for k, f in features.items()
        if k.startswith("observation.")
    }
    low = [k for k, f in features.items() if k.startswith("observation.")
           and f.get("dtype") not in ("image", "video") and len(shapes[k]) <= 1]  # fmt: skip
    demos = [f"episode_{i}" for i in lerobot_episodes(path)]  # read_lerobot's order, from one column
    return _Source(path, shapes, low, int(features["action"]["shape"][0]), demos, {})


@dataclass
class HDF5Fleet:
    """Robot ``i`` holds the demos of the ``i``-th file; scored offline on its held-out demos."""

    score_name: ClassVar[str] = (
        "the held-out demos' action R² (1 - MSE / variance of the normalised actions, at least 0) "
        "on each robot's file"
    )
    """What the score is, in the words of the run's table."""

    robots: int = 0
    """Robots: one per file (0, or the file count)."""
    data: str = ""
    """A directory of ``*.hdf5`` files, or comma-separated files (globs allowed)."""
    obs_keys: str = ""
    """Comma-separated observation keys, concatenated in this order (default: every key, sorted)."""
    filter_key: str = ""
    """robomimic's ``mask/<key>`` of the training demos (default: every demo not held out)."""
    valid_filter: str = ""
    """``mask/<key>`` of the held-out demos (default: the last ``valid_fraction`` of the file's demos)."""
    valid_fraction: float = 0.1
    """Held out when there is no ``valid_filter``: this fraction of each file's demos, at least one."""
    hidden: int = 64
    """LSTM hidden units."""
    seq_length: int = 10
    """Training window length (robomimic BC-RNN's 10)."""
    name: str = "hdf5"
    window_starts: Literal["all", "episode"] = "all"
    loss_kind: LossKind = "mse"
    _widths: tuple[int, int] | None = field(default=None, repr=False)
    _sources: list[_Source] = field(default_factory=list, repr=False)
    _first: int = field(default=0, repr=False)
    """The robot index of the first source (a SuperNode's one file is robot ``_first``)."""
    _names: tuple[str, ...] = field(default=(), repr=False)
    """A fleet on the robots: its tasks, as the nodes reported them (:meth:`joined`)."""

    def __post_init__(self) -> None:
        if not self.data and self.robots >= 1:  # on the robots: their files are not here
            return
        files = data_files(self.data)
        if self.robots not in (0, len(files)):
            raise ValueError(f"--robots {self.robots}, but --data holds {len(files)} sources (one per robot)")
        self.robots = len(files)
        if not 0.0 < self.valid_fraction < 1.0:
            raise ValueError(f"valid_fraction must lie in (0, 1), got {self.valid_fraction}")
        if self.seq_length < 1 or self.hidden < 1:
            raise ValueError(f"seq_length and hidden must be >= 1, got {self.seq_length}, {self.hidden}")
        self._sources = [_source(path) for path in files]
        widths = set()
        for source in self._sources:  # refused before anything is written: keys, filters, one width
            keys = self.keys(source)
            self._split(source)
            widths.add((sum(int(np.prod(source.shapes[k] or (1,))) for k in keys), source.action_dim))
        if len(widths) > 1:
            raise DatasetError(
                f"the sources' (observation, action) widths differ, {sorted(widths)}: one policy reads "
                "them all; choose the same --obs-keys in every file"
            )
        self._widths = widths.pop()

    @property
    def window(self) -> int:
        return self.seq_length

    @property
    def on_robots(self) -> bool:
        """Whether the robots hold the files (no ``data`` here: a Flower run's server)."""
        return not self.data

    def for_node(self, path: Path | str, robot: int) -> HDF5Fleet:
        """The fleet of one SuperNode: its own file ``path`` as robot ``robot``, read with this
        fleet's options (keys, filters, held-out demos, widths from the file)."""
        if robot < 0:
            raise ValueError(f"a node's robot index must be >= 0, got {robot}")
        return replace(self, robots=0, data=str(path), _first=robot, _widths=None, _names=())

    def joined(self, widths: tuple[int, int], tasks: Sequence[str]) -> HDF5Fleet:
        """This fleet on the robots, with the widths and the task of each robot (in robot order)
        that their nodes reported."""
        if not self.on_robots:
            raise ValueError("only a fleet on the robots (no --data) takes its widths from the nodes")
        if len(tasks) != self.robots or len(set(tasks)) != len(tasks):
            raise DatasetError(
                f"the {self.robots} robots report the tasks {list(tasks)}: one file per robot, each "
                "with its own name (tasks are named by file), so rename the files that share a name"
            )
        return replace(self, _widths=(int(widths[0]), int(widths[1])), _names=tuple(tasks))

    @property
    def tasks(self) -> list[str]:
        """One task per source, named by the source (a file's or a dataset folder's stem)."""
        if self.on_robots:
            if not self._names:
                raise ValueError(ON_ROBOTS)
            return list(self._names)
        return [source.path.stem for source in self._sources]

    def keys(self, source: _Source) -> list[str]:
        """The observation keys read from ``source``, every one low-dimensional."""
        keys = [k.strip() for k in self.obs_keys.split(",") if k.strip()] or source.defaults
        missing = [k for k in keys if k not in source.shapes]
        if missing:
            raise DatasetError(
                f"{source.path} has no observation keys {missing}; it holds {sorted(source.shapes)}"
            )
        images = {k: source.shapes[k] for k in keys if len(source.shapes[k]) > 1}
        if images:
            raise DatasetError(
                f"{source.path}: observation keys {images} have more than one axis per step (images?); the "
                "hdf5 benchmark reads low-dimensional state: choose keys with --obs-keys"
            )
        return keys

    def policy_config(self) -> PolicyConfig:
        if self._widths is None:
            raise ValueError(ON_ROBOTS)
        obs_dim, action_dim = self._widths
        return PolicyConfig(obs_dim, action_dim, encoder=(self.hidden,), hidden=self.hidden)

    def _split(self, source: _Source) -> tuple[list[int], list[int]]:
        """Indices (in read order) of the training demos and the held-out ones."""
        names, masks = source.demos, source.masks
        for key in (self.filter_key, self.valid_filter):
            if key and key not in masks:
                raise DatasetError(
                    f"{source.path} has no filter key mask/{key}; it has {sorted(masks) or 'none'}"
                )
        index = {n: i for i, n in enumerate(names)}
        if self.valid_filter:
            held = sorted(index[n] for n in masks[self.valid_filter])
        else:
            held = list(range(len(names)))[-max(1, round(self.valid_fraction * len(names))) :]
        train = (
            sorted(index[n] for n in masks[self.filter_key]) if self.filter_key else list(range(len(names)))
        )
        train = [i for i in train if i not in set(held)]
        if not train or not held:
            raise DatasetError(
                f"{source.path}: {len(train)} training and {len(held)} held-out demos; each robot needs both "
                "(more demos, or other --filter-key / valid_filter)"
            )
        return train, held

    def _flat(self, source: _Source, episodes: Sequence[Episode]) -> list[Episode]:
        keys = self.keys(source)
        out = []
        for ep in episodes:
            state = np.concatenate([ep.obs[k].reshape(ep.num_samples, -1) for k in keys], axis=1)
            out.append(
                Episode(obs={"state": state.astype(np.float32)}, actions=ep.actions.astype(np.float32))
            )
        return out

    def prepare(self, cache_dir: Path, seed: int) -> FleetData:
        if self.on_robots:
            raise ValueError(ON_ROBOTS)
        stamps = [source_stamp(source.path) for source in self._sources]
        params: dict[str, object] = {"sources": stamps, "obs_keys": self.obs_keys,
                  "filter_key": self.filter_key, "valid_filter": self.valid_filter,
                  "valid_fraction": self.valid_fraction}  # fmt: skip
        if self._first:  # a node's one file, read as robot _first (the files record it)
            params["first"] = self._first
        root = Path(cache_dir) / self.name / dataset_key(self.name, params)
        robots = []
        for i, source in enumerate(self._sources, start=self._first):
            train_path, held_path = root / f"robot_{i}.hdf5", root / f"robot_{i}_held_out.hdf5"
            if not (train_path.exists() and held_path.exists()):
                keys = self.keys(source)
                episodes = self._flat(source, source.episodes(keys))
                train, held = self._split(source)
                meta = {"benchmark": self.name, "source": str(source.path), "robot": i, "keys": keys}
                write_episodes(held_path, [episodes[j] for j in held], env_meta={**meta, "split": "held_out"})
                write_episodes(train_path, [episodes[j] for j in train], env_meta={**meta, "split": "train"})
            dataset_info(train_path)
            robots.append(RobotDataset(i, train_path, (source.path.stem,)))
        owner = {d.tasks[0]: d.robot for d in robots}
        return FleetData(tuple(robots), owner, {"seed": seed, "root": str(root), **params})

    def evaluate(self, policy: RecurrentPolicy, tasks: Sequence[str], data: FleetData) -> dict[str, float]:
        root = Path(str(data.meta["root"]))
        out = {}
        for task in tasks:
            robot = data.task_owner[task]
            episodes = read_episodes(root / f"robot_{robot}_held_out.hdf5")
            errors, spread = [], []
            for ep in episodes:
                obs = torch.as_tensor(ep.obs["state"], device=policy.device)[None]
                with torch.no_grad():
                    predicted = policy.core.action(policy.forward(obs)[0])[0].cpu()
                target = torch.as_tensor(ep.actions)
                if policy.act_norm is not None:
                    target = policy.act_norm.normalize(target)
                errors.append((predicted - target).square())
                spread.append(target)
            every = torch.cat(spread)
            variance = float(((every - every.mean(0)) ** 2).mean())
            mse = float(torch.cat(errors).mean())
            out[task] = max(0.0, 1.0 - mse / variance) if variance > 0 else float(mse == 0)
        return out
