"""What the RL fleet needs of a robot's environment: a factory of Gymnasium envs that can be snapshot.

A :class:`RobotEnv` is one robot's environment *variant* (CartPole physics, a Meta-World task). Its
``make`` builds one Gymnasium env — the robot's vector env holds ``num_envs`` of them — and that env
must be a :class:`SnapshotEnv`: ``snapshot()`` returns JSON-serialisable data from which
``restore()`` continues the very same episodes (CartPole stores its physics state and RNG; Meta-World
replays the episode's actions from its reset seed, :mod:`fleetmerge.fleet.rl.metaworld`). That is
what makes a resumed fleet run reproduce an uninterrupted one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
from gymnasium.vector import AutoresetMode, SyncVectorEnv


@runtime_checkable
class SnapshotEnv(Protocol):
    """A Gymnasium env whose state can be saved and restored (JSON-serialisable)."""

    def snapshot(self) -> dict[str, Any]: ...

    def restore(self, snapshot: dict[str, Any]) -> None: ...


@runtime_checkable
class RobotEnv(Protocol):
    """One robot's environment variant."""

    @property
    def name(self) -> str:
        """Short, stable label (``len0.50_mass0.10``, ``reach-v3``)."""
        ...

    def make(self, max_episode_steps: int) -> gym.Env[Any, Any]:
        """A fresh env (a :class:`SnapshotEnv`) that truncates after ``max_episode_steps`` steps."""
        ...

    def to_json(self) -> dict[str, Any]:
        """The variant's settings, for ``summary.json``."""
        ...


def make_vector_env(variants: Sequence[RobotEnv], max_episode_steps: int = 500) -> SyncVectorEnv:
    """One sub-env per entry of ``variants`` (repeat a variant for several copies); not yet reset.

    Same-step autoreset: when a sub-env's episode ends, ``step`` already returns the next episode's
    first observation (the learner resets that env's hidden state before acting on it) and the last
    observation of the finished episode in ``info["final_obs"]``.
    """
    fns = [lambda v=v: v.make(max_episode_steps) for v in variants]
    return SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)


def sub_envs(envs: SyncVectorEnv) -> list[SnapshotEnv]:
    """The sub-envs of a vector env made by :func:`make_vector_env`."""
    out: list[SnapshotEnv] = []
    for env in envs.envs:
        assert isinstance(env, SnapshotEnv), f"{type(env).__name__} has no snapshot()/restore()"
        out.append(env)
    return out
