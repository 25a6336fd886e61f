"""The pure recurrent module that fleets merge: encoder (MLP or PointNet) -> LSTM/GRU core -> action head."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from fleetmerge.policies.pointnet import PointNetEncoder
from fleetmerge.symmetry import PermutationSpec, spec_for

State = torch.Tensor | tuple[torch.Tensor, torch.Tensor]
"""GRU: ``h`` ``(layers, B, H)``; LSTM: ``(h, c)``, each ``(layers, B, H)``."""

ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "gelu": nn.GELU}


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture of a recurrent behaviour-cloning policy."""

    obs_dim: int
    """Size of the (flattened, concatenated) observation vector."""
    action_dim: int
    """Size of the action (or number of classes for a classification head)."""
    encoder: tuple[int, ...] = (64,)
    """Hidden sizes of the MLP observation encoder (empty: the core reads observations directly)."""
    core: Literal["lstm", "gru"] = "lstm"
    """Recurrent core type."""
    hidden: int = 64
    """Hidden units of every recurrent layer."""
    layers: int = 1
    """Recurrent layers."""
    head: tuple[int, ...] = ()
    """Hidden sizes of the MLP action head before its output layer."""
    activation: str = "relu"
    """Activation of the encoder and head MLPs (relu, tanh, elu, gelu)."""
    gaussian: bool = False
    """Gaussian head: a state-independent log-std per action dimension (for RL); else deterministic."""
    obs_keys: tuple[str, ...] = field(default=("state",))
    """Observation keys, concatenated in this order, that the policy reads."""
    encoder_type: Literal["mlp", "pointnet"] = "mlp"
    """``mlp``: an MLP of widths ``encoder`` reads the flat observation. ``pointnet``: the first
    ``points * point_channels`` observation features are a point cloud (row-major), the rest a
    context broadcast onto every point; a shared point MLP of widths ``encoder`` and a max over the
    points encode each step (:class:`fleetmerge.policies.pointnet.PointNetEncoder`)."""
    points: int = 0
    """Points per step of a ``pointnet`` observation (unused by ``mlp``)."""
    point_channels: int = 4
    """Features per point of a ``pointnet`` observation (xyz and a mask: 4)."""
    mixture: int = 0
    """Components of a Gaussian-mixture action head (robomimic's BC-RNN-GMM); 0: a deterministic
    head. The head then outputs, per step, ``mixture`` logits, ``mixture * action_dim`` means and
    as many pre-softplus scales (:func:`mixture_parts`); acting takes the mean of the most likely
    component (:func:`mixture_mode`), training minimises the negative log-likelihood."""

    def __post_init__(self) -> None:
        if self.obs_dim < 1 or self.action_dim < 1 or self.hidden < 1 or self.layers < 1:
            raise ValueError(f"obs_dim, action_dim, hidden and layers must be >= 1 in {self}")
        if self.mixture < 0 or (self.mixture and self.gaussian):
            raise ValueError(f"mixture must be >= 0, and 0 for a gaussian (RL) head; got {self}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if self.core not in ("lstm", "gru"):
            raise ValueError(f"core must be 'lstm' or 'gru', got {self.core!r}")
        if self.encoder_type not in ("mlp", "pointnet"):
            raise ValueError(f"encoder_type must be 'mlp' or 'pointnet', got {self.encoder_type!r}")
        if self.encoder_type == "pointnet":
            cloud = self.points * self.point_channels
            if self.points < 1 or self.point_channels < 1 or not self.encoder or self.obs_dim < cloud:
                raise ValueError(
                    "a pointnet encoder needs points >= 1, point_channels >= 1, at least one encoder "
                    f"width and obs_dim >= points * point_channels ({cloud}); got {self}"
                )

    @property
    def output_dim(self) -> int:
        """Width of the head's output: ``action_dim``, or the mixture's parameters."""
        return self.mixture * (1 + 2 * self.action_dim) if self.mixture else self.action_dim

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(data: dict[str, Any]) -> PolicyConfig:
        tuples = {k: tuple(v) for k, v in data.items() if k in ("encoder", "head", "obs_keys")}
        return PolicyConfig(**{**data, **tuples})


MIXTURE_MIN_STD = 0.01
"""Floor of every mixture component's standard deviation (in normalised action units): expert
demonstrations are near-deterministic, and an unbounded likelihood would shrink a component onto
single samples."""


def mixture_parts(out: torch.Tensor, components: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A mixture head's output ``(..., K (1 + 2A))`` -> logits ``(..., K)``, means and standard
    deviations ``(..., K, A)``."""
    k = components
    a = (out.shape[-1] // k - 1) // 2
    if out.shape[-1] != k * (1 + 2 * a):
        raise ValueError(f"a {k}-component mixture output has K (1 + 2A) features, got {out.shape[-1]}")
    logits = out[..., :k]
    means = out[..., k : k + k * a].unflatten(-1, (k, a))
    std = F.softplus(out[..., k + k * a :].unflatten(-1, (k, a))) + MIXTURE_MIN_STD
    return logits, means, std


def mixture_nll(out: torch.Tensor, target: torch.Tensor, components: int) -> torch.Tensor:
    """Negative log-likelihood ``(...)`` of ``target`` ``(..., A)`` under the mixture ``out``."""
    logits, means, std = mixture_parts(out, components)
    z = (target[..., None, :] - means) / std
    log_normal = -0.5 * z.square() - std.log() - 0.5 * math.log(2 * math.pi)
    return -torch.logsumexp(F.log_softmax(logits, dim=-1) + log_normal.sum(-1), dim=-1)


def mixture_mode(out: torch.Tensor, components: int) -> torch.Tensor:
    """The mean ``(..., A)`` of each step's most likely component (deterministic acting)."""
    logits, means, _ = mixture_parts(out, components)
    best = logits.argmax(dim=-1)
    return torch.gather(means, -2, best[..., None, None].expand(*best.shape, 1, means.shape[-1]))[..., 0, :]


@contextmanager
def plain_cpu_rnn() -> Iterator[None]:
    """Run RNNs without oneDNN: its CPU LSTM costs ~18 ms per call against ~0.15 ms natively for
    one-step acting (measured on this project's 2-core machines), and is no faster for training."""
    previous = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = False  # type: ignore[assignment]
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = previous


def _mlp(sizes: list[int], activation: str, final_activation: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if final_activation or i < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


class RecurrentCore(nn.Module):
    """``forward(obs (B, L, obs_dim), state) -> (out (B, L, action_dim), state)``.

    Inputs are already normalised; outputs are normalised actions (or class logits). With
    ``gaussian``, ``log_std`` ``(action_dim,)`` is the policy's state-independent log-std.
    """

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder: nn.Module
        if config.encoder_type == "pointnet":
            context = config.obs_dim - config.points * config.point_channels
            act = ACTIVATIONS[config.activation]
            self.encoder = PointNetEncoder(config.points, config.point_channels, context, config.encoder, act)
        else:
            self.encoder = _mlp([config.obs_dim, *config.encoder], config.activation, final_activation=True)
        rnn = nn.LSTM if config.core == "lstm" else nn.GRU
        width = config.encoder[-1] if config.encoder else config.obs_dim
        self.rnn = rnn(width, config.hidden, num_layers=config.layers, batch_first=True)
        self.head = _mlp([config.hidden, *config.head, config.output_dim], config.activation, False)
        if config.gaussian:
            self.log_std = nn.Parameter(torch.full((config.action_dim,), -0.5))

    def initial_state(self, batch_size: int, device: torch.device | str = "cpu") -> State:
        zeros = torch.zeros(self.config.layers, batch_size, self.config.hidden, device=device)
        return (zeros, zeros.clone()) if self.config.core == "lstm" else zeros

    def forward(self, obs: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State]:
        if state is None:
            state = self.initial_state(obs.shape[0], obs.device)
        with plain_cpu_rnn():
            features, next_state = self.rnn(self.encoder(obs), state)
        out: torch.Tensor = self.head(features)
        return out, next_state

    def action(self, out: torch.Tensor) -> torch.Tensor:
        """The deterministic normalised action of head outputs ``out``: ``out`` itself, or the
        mixture's mode."""
        return mixture_mode(out, self.config.mixture) if self.config.mixture else out

    def example_inputs(self) -> tuple[torch.Tensor]:
        return (torch.randn(2, 3, self.config.obs_dim, generator=torch.Generator().manual_seed(0)),)

    def permutation_spec(self) -> PermutationSpec:
        """The spec of this core, derived and checked numerically on example inputs."""
        fixed = ["log_std"] if self.config.gaussian else []
        return spec_for(self, fixed=fixed, example_inputs=self.example_inputs())
