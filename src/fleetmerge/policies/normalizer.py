"""Observation and action normalisation whose statistics merge as pooled moments."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Normalizer:
    """Per-feature mean and variance of ``count`` samples; ``normalize(x) = (x - mean) / std``.

    Attributes:
        mean: ``(D,)`` float32.
        var: ``(D,)`` float32, population variance.
        count: number of samples the moments were computed from.
        eps: floor on the standard deviation (constant features stay finite).
    """

    mean: torch.Tensor
    var: torch.Tensor
    count: int
    eps: float = 1e-6

    @property
    def std(self) -> torch.Tensor:
        return self.var.clamp_min(0).sqrt().clamp_min(self.eps)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - mean) / std`` over the last axis of ``x`` ``(..., D)``."""
        return (x - self.mean.to(x.device)) / self.std.to(x.device)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`normalize`."""
        return x * self.std.to(x.device) + self.mean.to(x.device)

    @staticmethod
    def identity(dim: int) -> Normalizer:
        return Normalizer(torch.zeros(dim), torch.ones(dim), 0)

    @staticmethod
    def fit(samples: np.ndarray | torch.Tensor) -> Normalizer:
        """Moments of ``samples`` ``(N, D)``."""
        x = torch.as_tensor(np.asarray(samples), dtype=torch.float64)
        if x.dim() != 2 or x.shape[0] == 0:
            raise ValueError(f"Normalizer.fit needs a non-empty (N, D) array, got shape {tuple(x.shape)}")
        return Normalizer(x.mean(0).float(), x.var(0, unbiased=False).float(), int(x.shape[0]))

    def state(self, prefix: str) -> dict[str, torch.Tensor]:
        """Tensors for a safetensors file."""
        return {
            f"{prefix}.mean": self.mean,
            f"{prefix}.var": self.var,
            f"{prefix}.count": torch.tensor([self.count], dtype=torch.int64),
        }

    @staticmethod
    def from_state(state: dict[str, torch.Tensor], prefix: str) -> Normalizer:
        return Normalizer(state[f"{prefix}.mean"], state[f"{prefix}.var"], int(state[f"{prefix}.count"][0]))


def pool_normalizers(parts: Sequence[Normalizer]) -> Normalizer:
    """The moments of the union of the parts' samples (count-weighted pooled mean and variance).

    ``var = sum_i n_i (var_i + mean_i²) / n - mean²`` with ``mean = sum_i n_i mean_i / n``; this is
    what pooling the raw data would give, so robots only share ``(count, mean, var)``.
    """
    total = sum(p.count for p in parts)
    if not parts or total <= 0:
        raise ValueError("pool_normalizers needs at least one normalizer with samples")
    means = torch.stack([p.mean.double() for p in parts])
    second = torch.stack([p.var.double() + p.mean.double() ** 2 for p in parts])
    weights = torch.tensor([p.count / total for p in parts], dtype=torch.float64)[:, None]
    mean = (weights * means).sum(0)
    var = ((weights * second).sum(0) - mean**2).clamp_min(0)
    return Normalizer(mean.float(), var.float(), total, parts[0].eps)


OUTLIER_RATIO = 1e3
"""How many times the others' scale a part's root-mean-square may be before it is left out of the
pooled moments (:func:`pool_screened`)."""


def feature_scale(moments: Normalizer) -> torch.Tensor:
    """Each feature's root-mean-square ``sqrt(var + mean²)`` (float64), floored at the median
    feature's (and ``eps``): the scale a robot's moments (:func:`outlying_parts`) and an episode's
    values (:func:`out_of_scale`) are measured against, so that a feature the data never uses, such
    as another robot's one-hot task flag, is measured against the data's typical scale, not 0."""
    rms = (moments.var.double().clamp_min(0) + moments.mean.double() ** 2).sqrt()
    return rms.clamp_min(max(float(rms.median()), moments.eps))


def outlying_parts(parts: Sequence[Normalizer], ratio: float = OUTLIER_RATIO) -> list[int]:
    """Indices of the parts whose moments the others' cannot explain (empty below three parts).

    Part ``i`` is outlying when, on some feature, its root-mean-square ``sqrt(var_i + mean_i²)``
    exceeds ``ratio`` times the other parts' pooled root-mean-square on that feature, floored at
    the median of the others' per-feature root-mean-squares (so a feature the others never use,
    such as a one-hot task flag, is measured against the data's typical scale, not against 0).
    With fewer than three parts there is no majority to compare against, so none is outlying.
    """
    if len(parts) < 3:
        return []
    odd = []
    for i, part in enumerate(parts):
        others = pool_normalizers([p for j, p in enumerate(parts) if j != i])
        rms = (part.var.double() + part.mean.double() ** 2).sqrt()
        if not bool(torch.isfinite(rms).all()) or bool((rms > ratio * feature_scale(others)).any()):
            odd.append(i)
    return odd


def pool_screened(parts: Sequence[Normalizer], ratio: float = OUTLIER_RATIO) -> tuple[Normalizer, list[int]]:
    """The pooled moments of the parts that are not outlying, and the indices left out.

    One robot's outliers (an observation of 1e30 in one file) would otherwise set every robot's
    normalisation; the caller records which parts were left out. When more than half the parts
    would be left out, nothing is: the data has no majority scale, and every part is pooled.
    """
    odd = outlying_parts(parts, ratio)
    if not odd or 2 * len(odd) > len(parts):
        return pool_normalizers(parts), []
    return pool_normalizers([p for i, p in enumerate(parts) if i not in odd]), odd


def out_of_scale(x: np.ndarray, pooled: Normalizer, ratio: float = OUTLIER_RATIO) -> tuple[int, int] | None:
    """The first ``(row, feature)`` of ``x`` ``(N, D)`` whose magnitude is over ``ratio`` times the
    pooled moments' :func:`feature_scale`, or ``None``: a value no honest sample of the fleet's data
    comes near (a robot's episode holding one is left out of its training,
    ``fleetmerge.fleet.robot.read_normalised``)."""
    over = np.abs(np.asarray(x, dtype=np.float64)) > ratio * feature_scale(pooled).numpy()
    if not over.any():
        return None
    row, feature = np.argwhere(over)[0]
    return int(row), int(feature)


def pool_fleet_moments(
    what: str, parts: Sequence[Normalizer], labels: Sequence[str], *, screen: bool = True
) -> tuple[Normalizer, list[str]]:
    """A fleet's pooled moments of ``what`` (``observation``, ``action``), and a note per robot left
    out, each also logged; ``labels[i]`` names part ``i``'s robot (and its file where known).

    The in-process fleet and the Flower server pool through here alike. ``screen`` False (the
    fleet's ``--no-screen``) pools every part, to measure what the screen defends against.
    """
    pooled, odd = pool_screened(parts) if screen else (pool_normalizers(parts), [])
    notes = [
        f"{labels[i]}: its {what}s are out of scale with the other robots' (root-mean-square over "
        f"{OUTLIER_RATIO:g}x theirs on some feature, or not finite), so the fleet's {what} "
        "normalisation is pooled without them"
        for i in odd
    ]
    for note in notes:
        log.warning(note)
    return pooled, notes
