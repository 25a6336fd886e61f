"""What a fleet benchmark provides to the fleet loop: per-robot datasets on disk, a loss, a score."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import torch
import torch.nn.functional as F

from fleetmerge.policies import PolicyConfig, RecurrentPolicy
from fleetmerge.policies.core import mixture_nll

LossKind = Literal["mse", "gmm", "ce_last"]


@dataclass(frozen=True)
class RobotDataset:
    """One robot's local data: an HDF5 file in the project's format and what it is about."""

    robot: int
    path: Path
    tasks: tuple[str, ...]
    """Names of the tasks this robot's data covers (e.g. its system, tool or Meta-World task)."""


@dataclass(frozen=True)
class FleetData:
    """All robots' datasets plus how the benchmark scores and attributes tasks."""

    robots: tuple[RobotDataset, ...]
    task_owner: Mapping[str, int]
    """task -> the robot whose local policy is the 'local' reference on that task."""
    meta: Mapping[str, Any] = field(default_factory=dict)


class Benchmark(Protocol):
    """A fleet benchmark: data generation (cached), the policy it needs, the loss and the score."""

    name: str

    @property
    def window(self) -> int:
        """Training window length (steps)."""
        ...

    window_starts: Literal["all", "episode"]
    """Windows start at every step (robomimic BC-RNN) or only at episode starts."""
    loss_kind: LossKind

    def prepare(self, cache_dir: Path, seed: int) -> FleetData:
        """Generate (or reuse) every robot's dataset under ``cache_dir``; deterministic in ``seed``."""
        ...

    def policy_config(self) -> PolicyConfig:
        """The architecture every robot uses."""
        ...

    def evaluate(self, policy: RecurrentPolicy, tasks: Sequence[str], data: FleetData) -> dict[str, float]:
        """Score of ``policy`` on each of ``tasks`` (higher is better, in [0, 1])."""
        ...


def regression_loss(mixture: int) -> LossKind:
    """The loss of a regression benchmark's policy head: ``gmm`` with ``mixture`` components, else
    ``mse``; a negative count is refused."""
    if mixture < 0:
        raise ValueError(f"mixture is a number of components >= 0 (0: no mixture), got {mixture}")
    return "gmm" if mixture else "mse"


def bc_loss(outputs: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor, kind: LossKind) -> torch.Tensor:
    """Behaviour-cloning loss of core ``outputs`` ``(B, L, A)`` against normalised ``actions``.

    ``mse``: masked mean squared error over steps; ``gmm``: masked mean negative log-likelihood
    under a Gaussian-mixture head (``outputs`` ``(B, L, K (1 + 2A))``), per action dimension;
    ``ce_last``: cross-entropy of the class label in ``actions[..., 0]`` at the last unpadded step
    of every window (sequence classification).
    """
    if kind == "mse":
        weights = mask.to(outputs.dtype)[..., None]
        return ((outputs - actions).square() * weights).sum() / (weights.sum() * outputs.shape[-1])
    if kind == "gmm":
        dim = actions.shape[-1]
        components = outputs.shape[-1] // (1 + 2 * dim)
        weights = mask.to(outputs.dtype)
        nll = mixture_nll(outputs, actions, components)
        return (nll * weights).sum() / (weights.sum() * dim)
    last = mask.long().sum(dim=1) - 1
    rows = torch.arange(outputs.shape[0], device=outputs.device)
    return F.cross_entropy(outputs[rows, last], actions[rows, last, 0].long())


def dataset_key(name: str, params: Mapping[str, Any]) -> str:
    """A short stable hash naming a cached dataset generated with ``params``."""
    blob = json.dumps({"benchmark": name, **params}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]
