"""The LQG expert, a memoryless baseline, and batched rollouts scored against the expert with
common random numbers."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fleetmerge.envs.actor import Actor
from fleetmerge.envs.linear.system import (
    LinearSystem,
    Rollout,
    kalman_gain,
    lqr_gain,
)


class FilterState(NamedTuple):
    """State of ``LQGExpert``: the a-priori estimate and its error covariance."""

    estimate: np.ndarray
    """(E, n) float64, x̂_{t|t-1} for each episode."""
    covariance: np.ndarray
    """(n, n) float64, P_{t|t-1} (the same for every episode)."""


class LQGExpert:
    """Kalman filter + LQR, an ``Actor`` on observations ``y_t``: the optimal causal policy.

    One step: ``L_t = P C'(C P C' + V)^{-1}``, ``x̂_{t|t} = x̂ + L_t (y_t - C x̂)``,
    ``u_t = -K x̂_{t|t}``, ``x̂_{t+1|t} = A x̂_{t|t} + B u_t``, ``P ← A (I - L_t C) P A' + W``.
    Started from the prior (x̂ = 0, P = x0_std² I) the filter is time-varying and, with the
    terminal cost ``x_T'S x_T`` of ``rollout``, the policy minimises the expected episode cost
    exactly. With ``steady_state=True`` it starts at the stationary covariance, so ``L_t`` is the
    constant ``kalman_gain``: the textbook steady-state LQG, whose first steps trust the zero prior
    too much (14 % higher expected cost on the default nominal system).
    Raises ``UnstabilisableSystemError`` if either Riccati equation has no stabilising solution.
    """

    def __init__(self, system: LinearSystem, *, steady_state: bool = False) -> None:
        self.system = system
        self.steady_state = steady_state
        self.lqr_gain, self.cost_to_go = lqr_gain(system)
        self.kalman_gain, self.error_covariance = kalman_gain(system)

    def initial_state(self, batch_size: int) -> FilterState:
        """Zero estimate (batch_size, n); prior or stationary covariance (n, n)."""
        n = self.system.state_dim
        prior = self.system.x0_std**2 * np.eye(n)
        covariance = self.error_covariance if self.steady_state else prior
        return FilterState(np.zeros((batch_size, n)), covariance)

    def act(self, obs: np.ndarray, state: FilterState) -> tuple[np.ndarray, FilterState]:
        """``obs`` (E, p) -> action (E, m) float64 and the next ``FilterState``."""
        a, c, p = self.system.A, self.system.C, state.covariance
        _check_batch("obs", obs, (state.estimate.shape[0], self.system.obs_dim))
        gain = np.linalg.solve(c @ p @ c.T + self.system.V, c @ p).T
        innovation = np.asarray(obs, dtype=np.float64) - state.estimate @ c.T
        filtered = state.estimate + innovation @ gain.T
        action = -filtered @ self.lqr_gain.T
        predicted = a @ (p - gain @ c @ p) @ a.T + self.system.W
        next_state = FilterState(filtered @ a.T + action @ self.system.B.T, (predicted + predicted.T) / 2)
        return action, next_state


class StaticFeedbackActor:
    """Memoryless affine output feedback ``u_t = G y_t + g``: the baseline that shows memory matters.

    ``gain`` (m, p), ``offset`` (m,). The state is ``None``.
    """

    def __init__(self, gain: np.ndarray, offset: np.ndarray) -> None:
        self.gain = np.asarray(gain, dtype=np.float64)
        self.offset = np.asarray(offset, dtype=np.float64)
        if self.gain.ndim != 2 or self.offset.shape != (self.gain.shape[0],):
            raise ValueError(f"gain (m, p) and offset (m,) expected, got {self.gain.shape}, "
                             f"{self.offset.shape}")  # fmt: skip

    def initial_state(self, batch_size: int) -> None:
        """No memory."""
        return None

    def act(self, obs: np.ndarray, state: None) -> tuple[np.ndarray, None]:
        """``obs`` (E, p) -> action (E, m) float64."""
        _check_batch("obs", obs, (obs.shape[0], self.gain.shape[1]))
        return np.asarray(obs, dtype=np.float64) @ self.gain.T + self.offset, None


def fit_static_feedback(demonstrations: Rollout) -> StaticFeedbackActor:
    """Least-squares fit of ``u_t ≈ G y_t + g`` on all (E·T) pairs of ``demonstrations``."""
    obs = demonstrations.obs.reshape(-1, demonstrations.obs.shape[-1]).astype(np.float64)
    actions = demonstrations.actions.reshape(-1, demonstrations.actions.shape[-1])
    design = np.hstack([obs, np.ones((obs.shape[0], 1))])
    coefficients, *_ = np.linalg.lstsq(design, actions.astype(np.float64), rcond=None)
    return StaticFeedbackActor(coefficients[:-1].T, coefficients[-1])


def _check_batch(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if np.shape(array) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {np.shape(array)}")


# --- rollouts and score -------------------------------------------------------------------------


def _psd_sqrt(covariance: np.ndarray) -> np.ndarray:
    """Symmetric square root of a positive semi-definite matrix (works for singular ones)."""
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    return np.asarray((eigenvectors * np.sqrt(np.clip(eigenvalues, 0.0, None))) @ eigenvectors.T)


def _draw_noise(system: LinearSystem, episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Initial states (E, n), process noise (T, E, n), measurement noise (T, E, p), all float64."""
    n, p, horizon = system.state_dim, system.obs_dim, system.horizon
    rng = np.random.default_rng(seed)
    x0 = system.x0_std * rng.standard_normal((episodes, n))
    process = rng.standard_normal((horizon, episodes, n)) @ _psd_sqrt(system.W)
    measurement = rng.standard_normal((horizon, episodes, p)) @ _psd_sqrt(system.V)
    return x0, process, measurement


def rollout(system: LinearSystem, actor: Actor, *, episodes: int, seed: int) -> Rollout:
    """Run ``actor`` on E = ``episodes`` episodes of ``system``, vectorised over episodes.

    The noise depends only on ``(system, episodes, seed)``, never on the actor. The cost is
    ``sum_{t<T} x_t'Q x_t + u_t'R u_t + x_T'S x_T`` with ``S`` the LQR Riccati solution. Actions
    are not clipped; an actor whose actions are non-finite or whose state diverges gets a nan or
    inf cost for that episode (no warning). Raises ``ValueError`` on a wrong action shape.
    """
    return _run(system, actor, episodes, seed, terminal=lqr_gain(system)[1])


def _run(system: LinearSystem, actor: Actor, episodes: int, seed: int, terminal: np.ndarray) -> Rollout:
    """``rollout`` with the terminal cost matrix (n, n) given."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    x, process, measurement = _draw_noise(system, episodes, seed)
    obs_log = np.empty((episodes, system.horizon, system.obs_dim), dtype=np.float32)
    action_log = np.empty((episodes, system.horizon, system.act_dim), dtype=np.float32)
    costs = np.zeros(episodes)
    state = actor.initial_state(episodes)
    with np.errstate(over="ignore", invalid="ignore"):
        for t in range(system.horizon):
            obs_log[:, t] = x @ system.C.T + measurement[t]
            action, state = actor.act(obs_log[:, t].copy(), state)
            _check_batch(f"action of {type(actor).__name__}", action, action_log[:, t].shape)
            u = np.asarray(action, dtype=np.float64)
            action_log[:, t] = u
            costs += _quadratic(x, system.Q) + _quadratic(u, system.R)
            x = x @ system.A.T + u @ system.B.T + process[t]
        costs += _quadratic(x, terminal)
    finite = np.all(np.isfinite(action_log), axis=(1, 2))
    return Rollout(obs=obs_log, actions=action_log, costs=costs, finite_actions=finite)


def _quadratic(vectors: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Row-wise ``v' M v`` for ``vectors`` (E, d): returns (E,)."""
    return np.einsum("ei,ij,ej->e", vectors, matrix, vectors)


def expert_demonstrations(system: LinearSystem, *, episodes: int, seed: int) -> Rollout:
    """``episodes`` LQG-expert rollouts of ``system``: the behaviour-cloning data (y_t -> u_t)."""
    expert = LQGExpert(system)
    return _run(system, expert, episodes, seed, terminal=expert.cost_to_go)


def score(system: LinearSystem, actor: Actor, *, episodes: int, seed: int) -> float:
    """Mean over episodes of (LQG expert cost / actor cost), each ratio clipped to [0, 1].

    Expert and actor run on the same initial states and noise (common random numbers), so the
    expert scores exactly 1. An episode in which the actor returned a non-finite action, or whose
    cost is not finite, scores 0.
    """
    expert = LQGExpert(system)
    reference = _run(system, expert, episodes, seed, terminal=expert.cost_to_go).costs
    achieved = _run(system, actor, episodes, seed, terminal=expert.cost_to_go)
    valid = achieved.finite_actions & np.isfinite(achieved.costs)
    ratios = np.where(valid, 1.0, 0.0)
    worse = valid & (achieved.costs > reference)
    ratios[worse] = reference[worse] / achieved.costs[worse]
    return float(np.mean(ratios))
