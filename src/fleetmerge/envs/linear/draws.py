"""The fleet's systems: the nominal one (the least fragile of a few draws on which memory matters)
and the robots' perturbations of it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import scipy.linalg

from fleetmerge.envs.linear.control import LQGExpert, expert_demonstrations, fit_static_feedback, score
from fleetmerge.envs.linear.system import (
    LinearSystem,
    UnstabilisableSystemError,
    is_controllable,
    is_observable,
    pbh_margins,
)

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
