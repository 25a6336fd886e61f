"""Loss and score barriers along the linear path between two models."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from fleetmerge.merge.average import interpolate
from fleetmerge.symmetry.spec import Params


@dataclass(frozen=True)
class BarrierCurve:
    """Values of ``evaluate`` at ``lams`` along ``(1 - λ) a + λ b``, and the barrier height.

    ``barrier`` is the largest gap between the curve and the straight line joining its ends: for a
    loss, ``max_λ f(λ) - ((1 - λ) f(0) + λ f(1))``; for a score, the same with the sign flipped, so
    a positive barrier is always bad.
    """

    lams: tuple[float, ...]
    values: tuple[float, ...]
    barrier: float
    kind: str


def barrier(
    evaluate: Callable[[Params], float],
    a: Mapping[str, torch.Tensor],
    b: Mapping[str, torch.Tensor],
    *,
    points: int = 11,
    kind: Literal["loss", "score"] = "loss",
) -> BarrierCurve:
    """Evaluate the linear path between ``a`` and ``b`` at ``points`` evenly spaced λ in [0, 1]."""
    if points < 2:
        raise ValueError(f"points must be >= 2, got {points}")
    lams = np.linspace(0.0, 1.0, points)
    values = np.array([float(evaluate(interpolate(a, b, float(lam)))) for lam in lams])
    line = (1 - lams) * values[0] + lams * values[-1]
    gap = values - line if kind == "loss" else line - values
    return BarrierCurve(
        tuple(float(x) for x in lams), tuple(float(v) for v in values), float(gap.max()), kind
    )
