"""A partially observed linear-Gaussian system, its checks (PBH controllability and
observability) and its optimal gains (LQR, Kalman)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

_RANK_TOL = 1e-6  # relative PBH threshold of the controllability / observability tests
_STABILITY_MARGIN = 1e-6  # closed-loop spectral radii must stay below 1 - margin


class UnstabilisableSystemError(ValueError):
    """LQG cannot stabilise the system (a Riccati equation has no stabilising solution)."""


def _frozen_array(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    array = np.array(value, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"LinearSystem.{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"LinearSystem.{name} must be finite")
    array.setflags(write=False)
    return array


def _dimensions(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[int, int, int]:
    """(n, m, p) read from A (n, n), B (n, m) and C (p, n); ``ValueError`` if any is not 2-D."""
    for name, value in (("A", a), ("B", b), ("C", c)):
        if np.ndim(value) != 2 or min(np.shape(value)) < 1:
            raise ValueError(f"LinearSystem.{name} must be a non-empty 2-D array, got {np.shape(value)}")
    return int(np.shape(a)[0]), int(np.shape(b)[1]), int(np.shape(c)[0])


def _check_covariance(name: str, matrix: np.ndarray, *, definite: bool) -> None:
    if not np.allclose(matrix, matrix.T, atol=1e-10):
        raise ValueError(f"LinearSystem.{name} must be symmetric")
    smallest = float(np.linalg.eigvalsh(matrix).min())
    bad = smallest <= 0.0 if definite else smallest < -1e-10
    if bad:
        kind = "positive definite" if definite else "positive semi-definite"
        raise ValueError(f"LinearSystem.{name} must be {kind}, smallest eigenvalue {smallest:.3g}")


@dataclass(frozen=True, eq=False)
class LinearSystem:
    """One partially observed linear-Gaussian system with a quadratic cost.

    Arrays are stored as read-only float64 copies; shapes are checked on construction.
    """

    A: np.ndarray
    """(n, n) state transition."""
    B: np.ndarray
    """(n, m) input matrix."""
    C: np.ndarray
    """(p, n) observation matrix."""
    Q: np.ndarray
    """(n, n) state cost, symmetric positive semi-definite."""
    R: np.ndarray
    """(m, m) action cost, symmetric positive definite."""
    W: np.ndarray
    """(n, n) process-noise covariance, symmetric positive semi-definite."""
    V: np.ndarray
    """(p, p) measurement-noise covariance, symmetric positive definite."""
    x0_std: float = 1.0
    """Standard deviation of each initial-state coordinate (x_0 ~ N(0, x0_std² I))."""
    horizon: int = 50
    """Number of control steps T per episode."""

    def __post_init__(self) -> None:
        n, m, p = _dimensions(self.A, self.B, self.C)
        shapes = {"A": (n, n), "B": (n, m), "C": (p, n), "Q": (n, n), "R": (m, m)}
        shapes |= {"W": (n, n), "V": (p, p)}
        for name, shape in shapes.items():
            object.__setattr__(self, name, _frozen_array(name, getattr(self, name), shape))
        for name in ("Q", "W"):
            _check_covariance(name, getattr(self, name), definite=False)
        for name in ("R", "V"):
            _check_covariance(name, getattr(self, name), definite=True)
        if not (np.isfinite(self.x0_std) and self.x0_std >= 0.0):
            raise ValueError(f"LinearSystem.x0_std must be finite and >= 0, got {self.x0_std}")
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ValueError(f"LinearSystem.horizon must be a positive integer, got {self.horizon}")
        object.__setattr__(self, "x0_std", float(self.x0_std))
        object.__setattr__(self, "horizon", int(self.horizon))

    @property
    def state_dim(self) -> int:
        """n, the dimension of x."""
        return int(self.A.shape[0])

    @property
    def act_dim(self) -> int:
        """m, the dimension of u."""
        return int(self.B.shape[1])

    @property
    def obs_dim(self) -> int:
        """p, the dimension of y."""
        return int(self.C.shape[0])


@dataclass(frozen=True, eq=False)
class Rollout:
    """E episodes of T steps on one system."""

    obs: np.ndarray
    """(E, T, p) float32 observations y_t, t = 0..T-1."""
    actions: np.ndarray
    """(E, T, m) float32 actions u_t taken after seeing y_t."""
    costs: np.ndarray
    """(E,) float64 episode cost; nan or inf where the actor diverged or returned non-finite."""
    finite_actions: np.ndarray
    """(E,) bool, True where every action of the episode was finite."""


# --- construction -------------------------------------------------------------------------------


def pbh_margins(system: LinearSystem) -> tuple[float, float]:
    """Popov-Belevitch-Hautus distances to uncontrollability and unobservability.

    Returns ``(min_λ σ_min([A - λI, B]), min_λ σ_min([A - λI; C]))`` over the eigenvalues λ of A:
    zero exactly when some mode cannot be moved by u (resp. seen in y), small when it barely can.
    """
    eye = np.eye(system.state_dim)
    shifted = [system.A - lam * eye for lam in np.linalg.eigvals(system.A)]
    control = min(np.linalg.svd(np.hstack([s, system.B]), compute_uv=False)[-1] for s in shifted)
    observe = min(np.linalg.svd(np.vstack([s, system.C]), compute_uv=False)[-1] for s in shifted)
    return float(control), float(observe)


def is_controllable(system: LinearSystem) -> bool:
    """PBH test: every mode moved by u, up to a relative tolerance of 1e-6."""
    scale = np.linalg.norm(np.hstack([system.A, system.B]), 2)
    return bool(pbh_margins(system)[0] > _RANK_TOL * scale)


def is_observable(system: LinearSystem) -> bool:
    """PBH test: every mode seen in y, up to a relative tolerance of 1e-6."""
    scale = np.linalg.norm(np.vstack([system.A, system.C]), 2)
    return bool(pbh_margins(system)[1] > _RANK_TOL * scale)


def _spectral_radius(matrix: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(matrix))))


def _solve_dare(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, what: str) -> np.ndarray:
    try:
        solution = scipy.linalg.solve_discrete_are(a, b, q, r)
    except (np.linalg.LinAlgError, ValueError) as error:
        raise UnstabilisableSystemError(f"{what} Riccati equation has no solution: {error}") from None
    if not np.all(np.isfinite(solution)):
        raise UnstabilisableSystemError(f"{what} Riccati solution is not finite")
    return np.asarray(solution)


def lqr_gain(system: LinearSystem) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state LQR: ``u = -K x`` minimising ``sum x'Qx + u'Ru``.

    Returns ``(K, S)``: ``K`` (m, n) and ``S`` (n, n), the solution of
    ``S = A'SA - A'SB (R + B'SB)^{-1} B'SA + Q``, with ``K = (R + B'SB)^{-1} B'SA``.
    Raises ``UnstabilisableSystemError`` if no solution exists or ``A - BK`` is not stable.
    """
    a, b = system.A, system.B
    s = _solve_dare(a, b, system.Q, system.R, "LQR")
    k = np.linalg.solve(system.R + b.T @ s @ b, b.T @ s @ a)
    radius = _spectral_radius(a - b @ k)
    if radius >= 1.0 - _STABILITY_MARGIN:
        raise UnstabilisableSystemError(f"LQR closed loop A - BK has spectral radius {radius:.4f}")
    return k, s


def kalman_gain(system: LinearSystem) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state Kalman filter in measurement-update form.

    Returns ``(L, P)``: ``P`` (n, n) the a-priori error covariance, solution of
    ``P = APA' - APC' (CPC' + V)^{-1} CPA' + W``, and ``L = PC' (CPC' + V)^{-1}`` (n, p), so that
    ``x̂_{t|t} = x̂_{t|t-1} + L (y_t - C x̂_{t|t-1})``. Raises ``UnstabilisableSystemError`` if no
    solution exists or the predictor error dynamics ``A (I - LC)`` are not stable.
    """
    a, c = system.A, system.C
    p = _solve_dare(a.T, c.T, system.W, system.V, "Kalman")
    gain = np.linalg.solve(c @ p @ c.T + system.V, c @ p).T
    radius = _spectral_radius(a @ (np.eye(system.state_dim) - gain @ c))
    if radius >= 1.0 - _STABILITY_MARGIN:
        raise UnstabilisableSystemError(f"Kalman error dynamics have spectral radius {radius:.4f}")
    return gain, p


# --- actors -------------------------------------------------------------------------------------
