"""A PointNet observation encoder that stays a chain of layers, so ``spec_for`` derives its spec."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class PointNetEncoder(nn.Module):
    """Per-step features of a point cloud plus context: a shared point MLP, then a max over points.

    ``forward(obs (..., points * channels + context)) -> (..., widths[-1])``. The first
    ``points * channels`` features of a step are its points, row-major ``(points, channels)``
    (xyz and a mask, say); the remaining ``context`` features (proprioception) are broadcast onto
    every point, so point ``i`` enters the shared MLP as ``[p_i, context]``, ``channels + context``
    inputs. After the last layer's activation a max over the points gives the step's features.

    The layers are ``nn.Linear`` applied to every point (a PointNet "shared MLP", the same as a
    kernel-1 ``Conv1d``; measured 4x faster on the CPU without oneDNN). The first layer is
    computed as ``W_p p_i + (W_c context + b)``: equal to the broadcast, with the context term once
    per step instead of once per point. Permuting hidden units commutes with the per-unit max, so
    the module is a chain ``Linear -> act -> ... -> Linear -> act`` for :func:`spec_for`.
    """

    def __init__(
        self, points: int, channels: int, context: int, widths: tuple[int, ...], act: type[nn.Module]
    ):
        super().__init__()
        if points < 1 or channels < 1 or context < 0 or not widths:
            raise ValueError(
                f"PointNetEncoder needs points >= 1, channels >= 1, context >= 0 and at least one width; "
                f"got points={points}, channels={channels}, context={context}, widths={widths}"
            )
        self.points, self.channels, self.context = points, channels, context
        sizes = [channels + context, *widths]
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            layers += [nn.Linear(a, b), act()]
        self.layers = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lead = obs.shape[:-1]
        split = self.points * self.channels
        if obs.shape[-1] != split + self.context:
            raise ValueError(
                f"PointNetEncoder expects {split} point features + {self.context} context features per "
                f"step, got {obs.shape[-1]}"
            )
        pts = obs[..., :split].reshape(*lead, self.points, self.channels)
        first = self.layers[0]
        assert isinstance(first, nn.Linear)
        weight = first.weight
        per_point = pts @ weight[:, : self.channels].T  # (..., points, width)
        per_step = F.linear(obs[..., split:], weight[:, self.channels :], first.bias)  # (..., width)
        features = self.layers[1:](per_point + per_step.unsqueeze(-2))
        out: torch.Tensor = features.amax(dim=-2)
        return out
