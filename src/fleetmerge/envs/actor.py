"""The one interface through which every benchmark evaluates a policy.

An actor is anything with ``initial_state`` and ``act``: numpy in, numpy out, batched over E
episodes that run in lockstep. The recurrent state is passed explicitly and never stored on the
actor, so one actor object can run any number of independent batches.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Actor"]


@runtime_checkable
class Actor(Protocol):
    """A policy evaluated step by step on a batch of E episodes.

    The state is opaque to the benchmark (a Kalman estimate, an LSTM's ``(h, c)``, ``None`` for a
    memoryless policy); the benchmark only hands back what ``act`` returned.
    """

    def initial_state(self, batch_size: int) -> Any:
        """Return the recurrent state at the start of ``batch_size`` episodes."""
        ...

    def act(self, obs: np.ndarray, state: Any) -> tuple[np.ndarray, Any]:
        """Map one observation per episode to one action per episode.

        Args:
            obs: ``(E, obs_dim)`` float32, the observations at the current step.
            state: the state returned by ``initial_state(E)`` or by the previous ``act`` call.

        Returns:
            ``(action, next_state)``: ``action`` is ``(E, act_dim)`` float (float32 or float64).
        """
        ...
