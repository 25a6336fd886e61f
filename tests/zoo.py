"""Small models of every supported kind, for the symmetry and merge tests."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

RNN_TYPES = {"lstm": nn.LSTM, "gru": nn.GRU, "rnn": nn.RNN}


class RecurrentNet(nn.Module):
    """MLP encoder -> LSTM/GRU/RNN core -> linear head; returns (outputs, final hidden state)."""

    def __init__(self, kind: str, obs: int, enc: list[int], hidden: int, layers: int, act: int) -> None:
        super().__init__()
        dims = [obs, *enc]
        blocks: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            blocks += [nn.Linear(a, b), nn.LayerNorm(b), nn.Tanh()]
        self.encoder = nn.Sequential(*blocks)
        self.core = RNN_TYPES[kind](dims[-1], hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, act)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, object]:
        features, state = self.core(self.encoder(x))
        return self.head(features), state


class MLP(nn.Module):
    def __init__(self, dims: list[int]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            layers.append(nn.Linear(a, b))
            if i < len(dims) - 2:
                layers.append(nn.ReLU())
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(x)
        return out


class PointNet(nn.Module):
    """Shared point MLP (1x1 Conv1d + BatchNorm) -> channel max-pool -> MLP head."""

    def __init__(self, channels: list[int], head: int, out: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for a, b in zip(channels[:-1], channels[1:], strict=True):
            layers += [nn.Conv1d(a, b, 1), nn.BatchNorm1d(b), nn.ReLU()]
        self.points = nn.Sequential(*layers)
        self.pool = nn.AdaptiveMaxPool1d(1)
        self.head = nn.Sequential(nn.Linear(channels[-1], head), nn.ReLU(), nn.Linear(head, out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, C, N points)
        pooled = self.pool(self.points(x)).squeeze(-1)
        out: torch.Tensor = self.head(pooled)
        return out


@dataclass(frozen=True)
class Case:
    model: nn.Module
    inputs: torch.Tensor


def make_case(kind: str, sizes: list[int], layers: int, seed: int) -> Case:
    """A randomly initialised model of ``kind`` and an input batch for it."""
    torch.manual_seed(seed)
    if kind in RNN_TYPES:
        model: nn.Module = RecurrentNet(kind, 3, sizes[:1], sizes[1], layers, 2)
        inputs = torch.randn(4, 5, 3)
    elif kind == "mlp":
        model = MLP([3, *sizes[:layers], 2])
        inputs = torch.randn(6, 3)
    else:
        model = PointNet([3, *sizes[:layers]], sizes[-1], 2)
        inputs = torch.randn(4, 3, 16)
    if kind == "pointnet":  # give BatchNorm non-trivial running statistics, then evaluate
        model.train()
        with torch.no_grad():
            model(torch.randn(8, 3, 16) * 2 + 1)
    model.eval()
    return Case(model, inputs)
