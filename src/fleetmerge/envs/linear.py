"""Linear control benchmark: partially observed linear systems with an LQG expert.

Each robot holds one discrete-time system drawn around a nominal one::

    x_{t+1} = A x_t + B u_t + w_t,   w_t ~ N(0, W),   x_0 ~ N(0, x0_std² I)
    y_t     = C x_t + v_t,           v_t ~ N(0, V)

and is scored on the quadratic cost ``sum_{t<T} x_t'Q x_t + u_t'R u_t + x_T'S x_T``, where ``S`` is
the LQR Riccati solution (so the terminal term is the optimal infinite-horizon cost-to-go). The
expert is LQG: a Kalman filter feeding the LQR gain, which with this terminal cost is the exactly
optimal causal policy. A policy sees only ``y_t``; the unobserved part of the state must be
inferred from the history, so memory matters.

Everything is vectorised over E episodes; only time is a Python loop. Noise and initial states are
drawn from the seed before any actor runs, so two actors evaluated with the same seed face the same
noise (common random numbers). Units: state, observation and action are dimensionless; costs are
sums over the horizon of T steps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import scipy.linalg

from fleetmerge.envs.actor import Actor

__all__ = [
    "FilterState",
    "LQGExpert",
    "LinearSystem",
    "Rollout",
    "StaticFeedbackActor",
    "UnstabilisableSystemError",
    "expert_demonstrations",
    "fit_static_feedback",
    "is_controllable",
    "is_observable",
    "kalman_gain",
    "lqr_gain",
    "nominal_system",
    "pbh_margins",
    "rollout",
    "sample_systems",
    "score",
]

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

_NOMINAL_CANDIDATES = 16  # the nominal system is the least fragile valid one of this many draws
_NOMINAL_MAX_STATIC_SCORE = 0.75  # a memoryless policy must score at most this on the nominal


def _modal_dynamics(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Modal-form transition (n, n) and the (k, n) selector of one coordinate per mode.

    ``n // 2`` scaled 2x2 rotations (moduli from 1.03, unstable, down to 0.98; angles uniform in
    [0.25, 0.9] rad/step, periods of 7-25 steps), plus one real mode if ``n`` is odd.
    """
    k = (n + 1) // 2
    moduli, angles = np.linspace(1.03, 0.98, k), rng.uniform(0.25, 0.9, size=k)
    blocks = [r * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
              for r, a in zip(moduli[: n // 2], angles, strict=False)]  # fmt: skip
    if n % 2:
        blocks.append(moduli[-1:].reshape(1, 1))
    selector = np.zeros((k, n))
    selector[np.arange(k), np.arange(0, n, 2)] = 1.0
    return np.asarray(scipy.linalg.block_diag(*blocks)), selector


def _draw_nominal(n: int, m: int, p: int, rng: np.random.Generator) -> LinearSystem:
    """One candidate: modal dynamics in a random orthonormal basis, half of each mode observed."""
    modal, selector = _modal_dynamics(n, rng)
    basis, _ = np.linalg.qr(rng.normal(size=(n, n)))
    sensors = rng.normal(size=(p, selector.shape[0])) / np.sqrt(selector.shape[0])
    return LinearSystem(
        A=basis @ modal @ basis.T,
        B=rng.normal(size=(n, m)) / np.sqrt(n),
        C=sensors @ selector @ basis.T,
        Q=np.eye(n), R=0.1 * np.eye(m), W=0.01 * np.eye(n), V=0.01 * np.eye(p),
        x0_std=1.0, horizon=50,
    )  # fmt: skip


def nominal_system(state_dim: int = 4, act_dim: int = 2, obs_dim: int = 2, seed: int = 0) -> LinearSystem:
    """The nominal system of the benchmark for the given dimensions, fixed by ``seed``.

    ``A`` is a set of oscillating modes (modulus 1.03 for the slowest, unstable one, down to 0.98)
    in a random orthonormal basis; each sensor sees a mix of one coordinate of each mode (a
    "position", never its "velocity"); ``B`` is Gaussian with entry variance 1/n. ``Q = I``, ``R = 0.1 I``,
    ``W = 0.01 I``, ``V = 0.01 I``, ``x0_std = 1``, ``T = 50``. Of 16 candidates drawn from the
    seed, the one with the largest PBH margin (the least fragile LQG expert) that is a valid robot
    and where memory matters (the least-squares memoryless policy fitted on 128 expert episodes
    scores at most 0.75) is returned; ``ValueError`` if none qualifies.
    """
    if min(state_dim, act_dim, obs_dim) < 1:
        raise ValueError(f"dimensions must be >= 1, got {(state_dim, act_dim, obs_dim)}")
    rng = np.random.default_rng(seed)
    candidates = [_draw_nominal(state_dim, act_dim, obs_dim, rng) for _ in range(_NOMINAL_CANDIDATES)]
    candidates.sort(key=lambda system: -min(pbh_margins(system)))
    defects = []
    for system in candidates:
        defect = _nominal_defect(system)
        if defect is None:
            return system
        defects.append(defect)
    raise ValueError(
        f"no valid nominal system among {_NOMINAL_CANDIDATES} candidates for dimensions "
        f"{(state_dim, act_dim, obs_dim)}, seed {seed} (defects: {sorted(set(defects))})"
    )


def sample_systems(
    num_robots: int, *, spread: float = 0.2, nominal: LinearSystem | None = None, seed: int
) -> list[LinearSystem]:
    """Draw one system per robot around ``nominal`` (default ``nominal_system()``).

    ``A``, ``B`` and ``C`` each get a random Gaussian direction scaled to spectral norm exactly
    ``spread`` times that of ``A - I`` (the per-step change of the state), ``B`` and ``C``; costs,
    noise, ``x0_std`` and horizon are the nominal ones. Robot ``i``'s system depends only on
    ``(seed, i)``, not on ``num_robots``. A draw that is not controllable, observable and
    LQG-stabilisable is redrawn, at most 100 times, then ``ValueError``.
    """
    if num_robots < 1:
        raise ValueError(f"num_robots must be >= 1, got {num_robots}")
    if not (np.isfinite(spread) and spread >= 0.0):
        raise ValueError(f"spread must be finite and >= 0, got {spread}")
    base = nominal_system() if nominal is None else nominal
    children = np.random.SeedSequence(seed).spawn(num_robots)
    return [_draw_robot(base, spread, np.random.default_rng(child)) for child in children]


def _perturbation(reference: np.ndarray, spread: float, rng: np.random.Generator) -> np.ndarray:
    """A Gaussian direction shaped like ``reference``, scaled to spectral norm spread·‖reference‖₂."""
    direction = rng.standard_normal(reference.shape)
    return spread * np.linalg.norm(reference, 2) * direction / np.linalg.norm(direction, 2)


def _draw_robot(base: LinearSystem, spread: float, rng: np.random.Generator) -> LinearSystem:
    increment = base.A - np.eye(base.state_dim)

    def draw() -> LinearSystem:
        return replace(
            base,
            A=base.A + _perturbation(increment, spread, rng),
            B=base.B + _perturbation(base.B, spread, rng),
            C=base.C + _perturbation(base.C, spread, rng),
        )

    return _draw_until_valid(draw, f"robot (spread={spread})")


def _draw_until_valid(draw: Callable[[], LinearSystem], what: str, max_tries: int = 100) -> LinearSystem:
    """Call ``draw`` until a valid robot comes out; raise ``ValueError`` after ``max_tries``."""
    reason = "no draw"
    for _ in range(max_tries):
        system = draw()
        found = _robot_defect(system)
        if found is None:
            return system
        reason = found
    raise ValueError(
        f"could not draw a valid {what} system in {max_tries} tries (last defect: {reason}); "
        "use a smaller spread or a different nominal system"
    )


# --- checks and gains ---------------------------------------------------------------------------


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


def _robot_defect(system: LinearSystem) -> str | None:
    """Why ``system`` is no valid robot (None if valid): uncontrollable, unobservable, unstabilisable."""
    if not is_controllable(system):
        return "not controllable"
    if not is_observable(system):
        return "not observable"
    try:
        LQGExpert(system)
    except UnstabilisableSystemError as error:
        return str(error)
    return None


def _nominal_defect(system: LinearSystem) -> str | None:
    """A robot's defects, or a memoryless policy doing too well (None if neither)."""
    defect = _robot_defect(system)
    if defect is not None:
        return defect
    memoryless = fit_static_feedback(expert_demonstrations(system, episodes=128, seed=0))
    if score(system, memoryless, episodes=128, seed=1) > _NOMINAL_MAX_STATIC_SCORE:
        return f"a memoryless policy scores above {_NOMINAL_MAX_STATIC_SCORE}"
    return None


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
