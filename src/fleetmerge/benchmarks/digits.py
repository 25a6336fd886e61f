"""Digits fleet: sklearn digits as 8-step row sequences, label-skewed (Dirichlet) shares per robot."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import torch

from fleetmerge.data import Episode, dataset_info, partition_dirichlet, partition_iid, write_episodes
from fleetmerge.envs.digits import DigitsData, load_digits_sequences
from fleetmerge.fleet.benchmark import FleetData, LossKind, RobotDataset, dataset_key
from fleetmerge.policies import PolicyConfig, RecurrentPolicy

CLASSES = 10


@dataclass
class DigitsFleet:
    """Each robot holds a non-iid share of the digits; score = per-class test accuracy."""

    score_name: ClassVar[str] = "test accuracy on each digit class (the task), from the held-out split"
    """What the score is, in the words of the run's table (``fleetmerge.eval.reading``)."""

    robots: int = 5
    """Number of robots."""
    alpha: float | None = 1.0
    """Dirichlet concentration of the label skew; ``None`` = iid shares."""
    hidden: int = 64
    """LSTM hidden units."""
    name: str = "digits"
    window: int = 8
    window_starts: Literal["all", "episode"] = "episode"
    loss_kind: LossKind = "ce_last"

    def policy_config(self) -> PolicyConfig:
        return PolicyConfig(8, CLASSES, encoder=(64,), hidden=self.hidden, activation="relu")

    def split(self, seed: int) -> DigitsData:
        return load_digits_sequences(seed=seed)

    def prepare(self, cache_dir: Path, seed: int) -> FleetData:
        params = {"robots": self.robots, "alpha": self.alpha, "seed": seed}
        root = Path(cache_dir) / self.name / dataset_key(self.name, params)
        data = self.split(seed)
        rng = np.random.default_rng(seed)
        if self.alpha is None:
            shares = partition_iid(len(data.y_train), self.robots, rng)
        else:
            shares = partition_dirichlet(data.y_train, self.robots, self.alpha, rng, min_size=8)
        datasets = []
        for i, share in enumerate(shares):
            path = root / f"robot_{i}.hdf5"
            if not path.exists():
                _write_share(path, data, share, i)
            dataset_info(path)
            datasets.append(
                RobotDataset(i, path, tuple(f"digit_{c}" for c in np.unique(data.y_train[share])))
            )
        counts = np.stack([np.bincount(data.y_train[s], minlength=CLASSES) for s in shares])
        owner = {f"digit_{c}": int(counts[:, c].argmax()) for c in range(CLASSES)}
        return FleetData(tuple(datasets), owner, {**params, "label_counts": counts.tolist()})

    def evaluate(self, policy: RecurrentPolicy, tasks: Sequence[str], data: FleetData) -> dict[str, float]:
        split = self.split(int(data.meta["seed"]))
        x = torch.as_tensor(split.x_test, device=policy.device)
        with torch.no_grad():
            logits, _ = policy.forward(x)
        predicted = logits[:, -1].argmax(-1).cpu().numpy()
        out = {}
        for task in tasks:
            c = int(task.split("_")[1])
            out[task] = float(np.mean(predicted[split.y_test == c] == c))
        return out


def _write_share(path: Path, data: DigitsData, share: np.ndarray, robot: int) -> None:
    eps = [
        Episode(
            obs={"state": data.x_train[j]},
            actions=np.full((8, 1), float(data.y_train[j]), dtype=np.float32),
            attrs={"robot": robot, "index": int(j), "label": int(data.y_train[j])},
        )
        for j in share
    ]
    write_episodes(path, eps, env_meta={"benchmark": "digits", "robot": robot})
