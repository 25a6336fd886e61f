"""CartPole variants for the online-RL fleet: velocities hidden (memory is needed), per-robot physics.

:class:`MaskedCartPoleEnv` subclasses Gymnasium's ``CartPoleEnv``: the observation is the cart
position and the pole angle only, ``(x, theta)``; the velocities must be inferred over time. Each
robot gets its own pole half-length and pole mass (:class:`CartPoleVariant`). The env truncates at
``max_episode_steps`` itself (rather than through a ``TimeLimit`` wrapper) so that its whole state is
one object: :meth:`MaskedCartPoleEnv.snapshot` / :meth:`MaskedCartPoleEnv.restore` make a resumed
fleet run continue the very same episodes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from fleetmerge.fleet.rl.robot_env import make_vector_env, sub_envs

__all__ = [
    "ENV_ID",
    "OBSERVED",
    "CartPoleVariant",
    "MaskedCartPoleEnv",
    "draw_variants",
    "make_vector_env",
    "register_envs",
    "sub_envs",
    "variant_json",
]

ENV_ID = "fleetmerge/MaskedCartPole-v0"
"""Versioned Gymnasium id; registered by :func:`register_envs` (never at import time)."""

OBSERVED = (0, 2)
"""Indices of CartPole's state ``(x, x_dot, theta, theta_dot)`` that the robot observes."""


@dataclass(frozen=True)
class CartPoleVariant:
    """One robot's physics."""

    pole_half_length: float = 0.5
    """Half the pole's length in metres (CartPole's ``length``; 0.5 in CartPole-v1)."""
    pole_mass: float = 0.1
    """Pole mass in kg (0.1 in CartPole-v1)."""

    def __post_init__(self) -> None:
        if self.pole_half_length <= 0 or self.pole_mass <= 0:
            raise ValueError(f"pole length and mass must be positive, got {self}")

    @property
    def name(self) -> str:
        return f"len{self.pole_half_length:.2f}_mass{self.pole_mass:.2f}"

    def make(self, max_episode_steps: int) -> MaskedCartPoleEnv:
        """This variant's env (a :class:`fleetmerge.fleet.rl.robot_env.RobotEnv` factory)."""
        return MaskedCartPoleEnv(self.pole_half_length, self.pole_mass, max_episode_steps)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class MaskedCartPoleEnv(CartPoleEnv):
    """CartPole-v1 dynamics and reward with observation ``(x, theta)`` ``float32`` and own physics.

    Reward 1 per step; terminated when the pole falls or the cart leaves the track; truncated after
    ``max_episode_steps``. The return is therefore in ``[1, max_episode_steps]``.
    """

    def __init__(
        self,
        pole_half_length: float = 0.5,
        pole_mass: float = 0.1,
        max_episode_steps: int = 500,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(render_mode=render_mode)
        variant = CartPoleVariant(pole_half_length, pole_mass)
        self.length = variant.pole_half_length
        self.masspole = variant.pole_mass
        self.total_mass = self.masspole + self.masscart
        self.polemass_length = self.masspole * self.length
        self.max_episode_steps = int(max_episode_steps)
        self.elapsed_steps = 0
        high = np.array([self.x_threshold * 2, self.theta_threshold_radians * 2], dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)

    def _observe(self) -> np.ndarray:
        assert self.state is not None
        return np.asarray(self.state, dtype=np.float32)[list(OBSERVED)]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed, options=options)
        self.elapsed_steps = 0
        return self._observe(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        _, reward, terminated, _, info = super().step(action)
        self.elapsed_steps += 1
        truncated = self.elapsed_steps >= self.max_episode_steps and not terminated
        return self._observe(), float(reward), bool(terminated), truncated, info

    def snapshot(self) -> dict[str, Any]:
        """Everything the next steps and resets depend on, as JSON-serialisable data."""
        return {
            "state": None if self.state is None else [float(v) for v in self.state],
            "elapsed_steps": self.elapsed_steps,
            "steps_beyond_terminated": self.steps_beyond_terminated,
            "rng": self.np_random.bit_generator.state,
        }

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Return to a :meth:`snapshot` (the env must have been created with the same variant)."""
        state = snapshot["state"]
        self.state = None if state is None else np.array(state, dtype=np.float64)
        self.elapsed_steps = int(snapshot["elapsed_steps"])
        self.steps_beyond_terminated = snapshot["steps_beyond_terminated"]
        self.np_random.bit_generator.state = snapshot["rng"]


def register_envs() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent; call it before ``gym.make``)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=f"{__name__}:MaskedCartPoleEnv", reward_threshold=475.0)


def draw_variants(
    robots: int,
    seed: int,
    length_range: tuple[float, float] = (0.3, 1.2),
    mass_range: tuple[float, float] = (0.05, 0.5),
) -> list[CartPoleVariant]:
    """One variant per robot, uniform in the given ranges, reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    lengths = rng.uniform(*length_range, size=robots)
    masses = rng.uniform(*mass_range, size=robots)
    return [
        CartPoleVariant(round(float(a), 3), round(float(m), 3)) for a, m in zip(lengths, masses, strict=True)
    ]


def variant_json(variants: Sequence[CartPoleVariant]) -> list[dict[str, float]]:
    return [asdict(v) for v in variants]
