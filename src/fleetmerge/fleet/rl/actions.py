"""Action distributions of the recurrent actor: categorical (CartPole) or Gaussian (Meta-World).

The actor's forward pass returns one tensor ``out`` ``(..., width)`` that holds every parameter of
its action distribution, so the learner, PPO, REINFORCE and the distillation objective never need
to know which kind it is:

- :class:`Categorical`: ``out`` is the logits ``(..., n)``; actions are ``long`` ``(...)``.
- :class:`Gaussian`: ``out`` is ``[mean, log_std]`` ``(..., 2·dim)`` (the actor's state-independent
  ``log_std`` broadcast onto every step); actions are ``float32`` ``(..., dim)``. Sampled actions are
  unbounded — log-probabilities are those of the sample — and :meth:`Gaussian.to_env` clips them to
  the action space ``[low, high]`` before the environment sees them (the CleanRL convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

LOG_2PI = math.log(2 * math.pi)


@dataclass(frozen=True)
class Categorical:
    """``n`` discrete actions; greedy = the most likely one."""

    n: int

    @property
    def core_outputs(self) -> int:
        """Outputs of the actor's core: the logits."""
        return self.n

    def log_probs(self, out: torch.Tensor) -> torch.Tensor:
        return torch.log_softmax(out, dim=-1)

    def sample(self, out: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """One action per row of ``out`` ``(B, n)``, reproducible through ``generator``: ``(B,)``."""
        return torch.multinomial(torch.softmax(out, dim=-1), 1, generator=generator)[:, 0]

    def log_prob(self, out: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``log π(a)`` ``(...)`` of ``actions`` ``(...)`` under ``out`` ``(..., n)``."""
        return self.log_probs(out).gather(-1, actions[..., None])[..., 0]

    def entropy(self, out: torch.Tensor) -> torch.Tensor:
        log_p = self.log_probs(out)
        return -(log_p.exp() * log_p).sum(-1)

    def kl(self, target: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """``KL(π_target ‖ π_out)`` per row ``(...)``."""
        log_t, log_o = self.log_probs(target), self.log_probs(out)
        return (log_t.exp() * (log_t - log_o)).sum(-1)

    def greedy(self, out: torch.Tensor) -> torch.Tensor:
        return out.argmax(-1)

    def to_env(self, actions: torch.Tensor) -> np.ndarray:
        return actions.numpy()


@dataclass(frozen=True)
class Gaussian:
    """Diagonal Gaussian over ``dim`` continuous actions; greedy = the mean; env actions clipped."""

    dim: int
    low: float = -1.0
    high: float = 1.0

    @property
    def core_outputs(self) -> int:
        """Outputs of the actor's core: the mean (the log-std is a separate parameter)."""
        return self.dim

    def split(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log_std)``, each ``(..., dim)``."""
        return out[..., : self.dim], out[..., self.dim :]

    def sample(self, out: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        mean, log_std = self.split(out)
        return mean + log_std.exp() * torch.randn(mean.shape, generator=generator)

    def log_prob(self, out: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean, log_std = self.split(out)
        z = (actions - mean) / log_std.exp()
        return (-0.5 * z.square() - log_std - 0.5 * LOG_2PI).sum(-1)

    def entropy(self, out: torch.Tensor) -> torch.Tensor:
        _, log_std = self.split(out)
        return (log_std + 0.5 * (1.0 + LOG_2PI)).sum(-1)

    def kl(self, target: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """``KL(N_target ‖ N_out)`` per row, summed over the action dimensions."""
        mean_t, log_std_t = self.split(target)
        mean_o, log_std_o = self.split(out)
        var_ratio = (2 * (log_std_t - log_std_o)).exp()
        mahalanobis = ((mean_t - mean_o) / log_std_o.exp()).square()
        return 0.5 * (var_ratio + mahalanobis - 1.0 - 2 * (log_std_t - log_std_o)).sum(-1)

    def greedy(self, out: torch.Tensor) -> torch.Tensor:
        return self.split(out)[0]

    def to_env(self, actions: torch.Tensor) -> np.ndarray:
        return np.clip(actions.numpy(), self.low, self.high).astype(np.float32)


ActionHead = Categorical | Gaussian
