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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import torch

from fleetmerge.benchmarks.files import data_files
from fleetmerge.data import (
    DatasetError,
    Episode,
    dataset_info,
    demo_names,
    filter_keys,
    read_episodes,
    write_episodes,
)
from fleetmerge.fleet.benchmark import FleetData, LossKind, RobotDataset, dataset_key
from fleetmerge.policies import PolicyConfig, RecurrentPolicy

__all__ = ["HDF5Fleet"]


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

    def __post_init__(self) -> None:
        files = data_files(self.data)
        if self.robots not in (0, len(files)):
            raise ValueError(f"--robots {self.robots}, but --data holds {len(files)} files (one per robot)")
        self.robots = len(files)
        if not 0.0 < self.valid_fraction < 1.0:
            raise ValueError(f"valid_fraction must lie in (0, 1), got {self.valid_fraction}")
        if self.seq_length < 1 or self.hidden < 1:
            raise ValueError(f"seq_length and hidden must be >= 1, got {self.seq_length}, {self.hidden}")
        widths = set()
        for path in files:  # refused before anything is written: keys, filters, one width (metadata only)
            info = dataset_info(path)
            keys = self.keys(path)
            self._split(path)
            widths.add((sum(int(np.prod(info.obs_shapes[k] or (1,))) for k in keys), info.action_dim))
        if len(widths) > 1:
            raise DatasetError(
                f"the files' (observation, action) widths differ, {sorted(widths)}: one policy reads "
                "them all; choose the same --obs-keys in every file"
            )

    @property
    def window(self) -> int:
        return self.seq_length

    @property
    def files(self) -> list[Path]:
        return data_files(self.data)

    def keys(self, path: Path) -> list[str]:
        """The observation keys read from ``path``, every one low-dimensional."""
        info = dataset_info(path)
        keys = [k.strip() for k in self.obs_keys.split(",") if k.strip()] or list(info.obs_keys)
        missing = [k for k in keys if k not in info.obs_shapes]
        if missing:
            raise DatasetError(f"{path} has no observation keys {missing}; it holds {list(info.obs_keys)}")
        images = {k: info.obs_shapes[k] for k in keys if len(info.obs_shapes[k]) > 1}
        if images:
            raise DatasetError(
                f"{path}: observation keys {images} have more than one axis per step (images?); the hdf5 "
                "benchmark reads low-dimensional state: choose keys with --obs-keys"
            )
        return keys

    def policy_config(self) -> PolicyConfig:
        if self._widths is None:
            first = self.files[0]
            info = dataset_info(first)
            width = sum(int(np.prod(info.obs_shapes[k] or (1,))) for k in self.keys(first))
            self._widths = (width, info.action_dim)
        obs_dim, action_dim = self._widths
        return PolicyConfig(obs_dim, action_dim, encoder=(self.hidden,), hidden=self.hidden)

    def _split(self, path: Path) -> tuple[list[int], list[int]]:
        """Indices (in read order) of the training demos and the held-out ones."""
        names = demo_names(path)
        masks = filter_keys(path)
        for key in (self.filter_key, self.valid_filter):
            if key and key not in masks:
                raise DatasetError(f"{path} has no filter key mask/{key}; it has {sorted(masks) or 'none'}")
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
                f"{path}: {len(train)} training and {len(held)} held-out demos; each robot needs both "
                "(more demos, or other --filter-key / valid_filter)"
            )
        return train, held

    def _flat(self, path: Path, episodes: Sequence[Episode]) -> list[Episode]:
        keys = self.keys(path)
        out = []
        for ep in episodes:
            state = np.concatenate([ep.obs[k].reshape(ep.num_samples, -1) for k in keys], axis=1)
            out.append(
                Episode(obs={"state": state.astype(np.float32)}, actions=ep.actions.astype(np.float32))
            )
        return out

    def prepare(self, cache_dir: Path, seed: int) -> FleetData:
        sources = [{"file": str(f.resolve()), "bytes": f.stat().st_size, "mtime": f.stat().st_mtime_ns}
                   for f in self.files]  # fmt: skip
        params = {"sources": sources, "obs_keys": self.obs_keys, "filter_key": self.filter_key,
                  "valid_filter": self.valid_filter, "valid_fraction": self.valid_fraction}  # fmt: skip
        root = Path(cache_dir) / self.name / dataset_key(self.name, params)
        robots = []
        for i, source in enumerate(self.files):
            train_path, held_path = root / f"robot_{i}.hdf5", root / f"robot_{i}_held_out.hdf5"
            if not (train_path.exists() and held_path.exists()):
                episodes = self._flat(source, read_episodes(source, obs_keys=self.keys(source)))
                train, held = self._split(source)
                meta = {"benchmark": self.name, "source": str(source), "robot": i, "keys": self.keys(source)}
                write_episodes(held_path, [episodes[j] for j in held], env_meta={**meta, "split": "held_out"})
                write_episodes(train_path, [episodes[j] for j in train], env_meta={**meta, "split": "train"})
            dataset_info(train_path)
            robots.append(RobotDataset(i, train_path, (source.stem,)))
        owner = {f.stem: i for i, f in enumerate(self.files)}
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
