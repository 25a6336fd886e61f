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

from fleetmerge.envs.linear.control import (
    FilterState,
    LQGExpert,
    StaticFeedbackActor,
    expert_demonstrations,
    fit_static_feedback,
    rollout,
    score,
)
from fleetmerge.envs.linear.draws import nominal_system, sample_systems
from fleetmerge.envs.linear.system import (
    LinearSystem,
    Rollout,
    UnstabilisableSystemError,
    is_controllable,
    is_observable,
    kalman_gain,
    lqr_gain,
    pbh_margins,
)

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
