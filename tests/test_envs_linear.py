"""fleetmerge.envs.linear: systems, LQG expert, rollouts and the score.

Thresholds were measured on the default nominal system (seed 0) with the episodes and seeds used
below; each comment says what was measured.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmerge.envs.actor import Actor
from fleetmerge.envs.linear import (
    FilterState,
    LinearSystem,
    LQGExpert,
    Rollout,
    StaticFeedbackActor,
    UnstabilisableSystemError,
    expert_demonstrations,
    fit_static_feedback,
    is_controllable,
    is_observable,
    kalman_gain,
    lqr_gain,
    nominal_system,
    pbh_margins,
    rollout,
    sample_systems,
    score,
)


@pytest.fixture(scope="module")
def nominal() -> LinearSystem:
    return nominal_system()


@pytest.fixture(scope="module")
def robots(nominal: LinearSystem) -> list[LinearSystem]:
    return sample_systems(4, nominal=nominal, seed=0)


def scalar_system(a: float, b: float, c: float, **overrides: object) -> LinearSystem:
    """A 1-state, 1-input, 1-output system (q = r = 1, tiny noise unless overridden)."""
    fields: dict[str, object] = dict(
        A=[[a]], B=[[b]], C=[[c]], Q=[[1.0]], R=[[1.0]], W=[[0.0]], V=[[1e-12]], x0_std=1.0, horizon=5
    )
    fields.update(overrides)
    return LinearSystem(**fields)  # type: ignore[arg-type]


class ConstantActor:
    """Returns the same action in every episode; counts its calls and the batch sizes it saw."""

    def __init__(self, action: np.ndarray) -> None:
        self.action = np.asarray(action, dtype=np.float64)
        self.batch_sizes: list[int] = []

    def initial_state(self, batch_size: int) -> None:
        return None

    def act(self, obs: np.ndarray, state: None) -> tuple[np.ndarray, None]:
        self.batch_sizes.append(obs.shape[0])
        return np.broadcast_to(self.action, (obs.shape[0], self.action.size)).copy(), None


class NanInFirstHalf:
    """The LQG expert, except that the first half of the episodes gets nan actions."""

    def __init__(self, system: LinearSystem) -> None:
        self.expert = LQGExpert(system)

    def initial_state(self, batch_size: int) -> FilterState:
        return self.expert.initial_state(batch_size)

    def act(self, obs: np.ndarray, state: FilterState) -> tuple[np.ndarray, FilterState]:
        action, state = self.expert.act(obs, state)
        action[: len(action) // 2] = np.nan
        return action, state


# ----------------------------------------------------------------------------- systems


def test_system_rejects_wrong_shapes_and_bad_covariances(nominal: LinearSystem) -> None:
    # Prepare
    bad = {
        "C": (np.ones((2, 3)), "C must have shape (2, 4)"),
        "Q": (np.ones((4, 4, 1)), "Q must have shape (4, 4)"),
        "R": (-np.eye(2), "R must be positive definite"),
        "W": (np.diag([1.0, 1.0, 1.0, -1.0]), "W must be positive semi-definite"),
        "V": (np.array([[1.0, 0.5], [0.0, 1.0]]), "V must be symmetric"),
        "A": (np.full((4, 4), np.nan), "A must be finite"),
        "horizon": (0, "horizon must be a positive integer"),
        "x0_std": (-1.0, "x0_std must be finite and >= 0"),
    }
    for name, (value, message) in bad.items():
        # Execute / Assert
        with pytest.raises(ValueError, match=re.escape(message)):
            dataclasses.replace(nominal, **{name: value})


def test_system_is_frozen_and_read_only(nominal: LinearSystem) -> None:
    # Execute / Assert
    with pytest.raises(dataclasses.FrozenInstanceError):
        nominal.horizon = 10  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        nominal.A[0, 0] = 0.0
    assert (nominal.state_dim, nominal.act_dim, nominal.obs_dim, nominal.horizon) == (4, 2, 2, 50)


def test_nominal_system_is_fixed_by_seed_and_open_loop_unstable(nominal: LinearSystem) -> None:
    # Execute
    again, other = nominal_system(seed=0), nominal_system(seed=1)
    # Assert
    for name in ("A", "B", "C", "Q", "R", "W", "V"):
        assert np.array_equal(getattr(nominal, name), getattr(again, name))
    assert not np.allclose(nominal.A, other.A)
    assert np.max(np.abs(np.linalg.eigvals(nominal.A))) == pytest.approx(1.03)
    assert is_controllable(nominal) and is_observable(nominal)


@pytest.mark.parametrize("dims", [(2, 1, 1), (3, 1, 1), (4, 1, 1), (6, 3, 2)])
def test_nominal_system_supports_other_dimensions(dims: tuple[int, int, int]) -> None:
    # Execute
    system = nominal_system(*dims)
    # Assert
    assert (system.state_dim, system.act_dim, system.obs_dim) == dims
    assert min(pbh_margins(system)) > 0.05  # measured: 0.12 or more for these dimensions


def test_pbh_margins_vanish_exactly_for_a_hidden_or_unreachable_mode() -> None:
    # Prepare: mode 2 (eigenvalue 0.5) is neither driven by u nor seen in y
    system = LinearSystem(
        A=np.diag([1.2, 0.5]), B=[[1.0], [0.0]], C=[[1.0, 0.0]], Q=np.eye(2), R=[[1.0]],
        W=0.01 * np.eye(2), V=[[0.01]],
    )  # fmt: skip
    # Execute
    control, observe = pbh_margins(system)
    # Assert
    assert control == pytest.approx(0.0, abs=1e-12) and observe == pytest.approx(0.0, abs=1e-12)
    assert not is_controllable(system) and not is_observable(system)
    LQGExpert(system)  # the hidden mode is stable, so LQG still works (stabilisable, detectable)


def test_sample_systems_is_deterministic_per_robot(nominal: LinearSystem, robots: list[LinearSystem]) -> None:
    # Execute
    again = sample_systems(4, nominal=nominal, seed=0)
    more = sample_systems(6, nominal=nominal, seed=0)
    other = sample_systems(4, nominal=nominal, seed=1)
    # Assert
    for first, second, third, fourth in zip(robots, again, more, other, strict=False):
        assert np.array_equal(first.A, second.A) and np.array_equal(first.C, second.C)
        assert np.array_equal(first.B, third.B)  # robot i does not depend on num_robots
        assert not np.allclose(first.A, fourth.A)
    assert not np.allclose(robots[0].A, robots[1].A)
    assert all(is_controllable(s) and is_observable(s) for s in more)


def test_sample_systems_spread_sets_the_perturbation_size(nominal: LinearSystem) -> None:
    # Execute
    same = sample_systems(2, spread=0.0, nominal=nominal, seed=3)
    wide = sample_systems(3, spread=0.2, nominal=nominal, seed=3)
    # Assert
    assert all(np.array_equal(s.A, nominal.A) and np.array_equal(s.C, nominal.C) for s in same)
    for system in wide:
        change = np.linalg.norm(system.A - nominal.A, 2) / np.linalg.norm(nominal.A - np.eye(4), 2)
        assert change == pytest.approx(0.2)
        assert np.linalg.norm(system.B - nominal.B, 2) == pytest.approx(0.2 * np.linalg.norm(nominal.B, 2))
        assert np.linalg.norm(system.C - nominal.C, 2) == pytest.approx(0.2 * np.linalg.norm(nominal.C, 2))
        assert np.array_equal(system.Q, nominal.Q) and system.horizon == nominal.horizon


def test_sample_systems_errors_are_clear(nominal: LinearSystem) -> None:
    # Prepare: with B = 0 every draw stays uncontrollable, so the bounded re-draws must give up
    powerless = dataclasses.replace(nominal, B=np.zeros((4, 2)))
    # Execute / Assert
    with pytest.raises(ValueError, match="could not draw a valid robot.*not controllable"):
        sample_systems(1, nominal=powerless, seed=0)
    with pytest.raises(ValueError, match="num_robots"):
        sample_systems(0, seed=0)
    with pytest.raises(ValueError, match="spread"):
        sample_systems(2, spread=-0.1, nominal=nominal, seed=0)


# ----------------------------------------------------------------------------- gains


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_gains_solve_their_riccati_equations_and_stabilise(nominal: LinearSystem, seed: int) -> None:
    # Prepare
    system = sample_systems(1, nominal=nominal, seed=seed)[0]
    a, b, c, q, r, w, v = (system.A, system.B, system.C, system.Q, system.R, system.W, system.V)
    # Execute
    k, s = lqr_gain(system)
    gain, p = kalman_gain(system)
    # Assert
    lqr_residual = a.T @ s @ a - a.T @ s @ b @ np.linalg.solve(r + b.T @ s @ b, b.T @ s @ a) + q - s
    kalman_residual = a @ p @ a.T - a @ p @ c.T @ np.linalg.solve(c @ p @ c.T + v, c @ p @ a.T) + w - p
    assert np.max(np.abs(lqr_residual)) < 1e-8 * max(1.0, np.max(np.abs(s)))
    assert np.max(np.abs(kalman_residual)) < 1e-8 * max(1.0, np.max(np.abs(p)))
    assert np.allclose(k, np.linalg.solve(r + b.T @ s @ b, b.T @ s @ a))
    assert np.allclose(gain, p @ c.T @ np.linalg.inv(c @ p @ c.T + v))
    assert np.max(np.abs(np.linalg.eigvals(a - b @ k))) < 1.0
    assert np.max(np.abs(np.linalg.eigvals(a @ (np.eye(4) - gain @ c)))) < 1.0


def test_scalar_lqr_matches_the_hand_solved_riccati_equation() -> None:
    # Prepare: a = 2, b = c = q = r = 1 gives s = 4 s / (1 + s) + 1, i.e. s² - 4 s - 1 = 0
    system = scalar_system(2.0, 1.0, 1.0)
    expected_s = 2.0 + np.sqrt(5.0)
    # Execute
    k, s = lqr_gain(system)
    # Assert
    assert s[0, 0] == pytest.approx(expected_s)
    assert k[0, 0] == pytest.approx(2.0 * expected_s / (1.0 + expected_s))


def test_unstabilisable_and_undetectable_systems_raise_clearly() -> None:
    # Prepare: an unstable mode (a = 2) that u cannot move, then one that y cannot see
    no_input = scalar_system(2.0, 0.0, 1.0)
    no_output = scalar_system(2.0, 1.0, 0.0)
    # Execute / Assert
    with pytest.raises(UnstabilisableSystemError, match="LQR"):
        LQGExpert(no_input)
    with pytest.raises(UnstabilisableSystemError, match="Kalman"):
        LQGExpert(no_output)
    with pytest.raises(ValueError):  # the error is a ValueError for callers that catch those
        lqr_gain(no_input)


def test_time_varying_filter_converges_to_the_steady_state_one(nominal: LinearSystem) -> None:
    # Prepare
    expert = LQGExpert(nominal)
    demos = expert_demonstrations(nominal, episodes=1, seed=0)
    state = expert.initial_state(1)
    # Execute
    for t in range(nominal.horizon):
        _, state = expert.act(demos.obs[:, t], state)
    # Assert
    assert np.allclose(state.covariance, expert.error_covariance, atol=1e-8)
    assert not np.allclose(expert.initial_state(1).covariance, expert.error_covariance)


# ----------------------------------------------------------------------------- rollouts


def test_rollout_shapes_dtypes_and_batched_calls(nominal: LinearSystem) -> None:
    # Prepare
    actor = ConstantActor(np.zeros(2))
    # Execute
    result = rollout(nominal, actor, episodes=7, seed=0)
    # Assert
    assert isinstance(actor, Actor) and isinstance(LQGExpert(nominal), Actor)
    assert result.obs.shape == (7, 50, 2) and result.obs.dtype == np.float32
    assert result.actions.shape == (7, 50, 2) and result.actions.dtype == np.float32
    assert result.costs.shape == (7,) and np.all(np.isfinite(result.costs))
    assert actor.batch_sizes == [7] * 50  # one call per step for the whole batch, none per episode


def test_rollout_cost_matches_a_hand_computed_episode() -> None:
    # Prepare: x_{t+1} = 2 x_t + u_t with u_t = 1 and no process noise; y_t = x_t up to 1e-6
    system = scalar_system(2.0, 1.0, 1.0)
    s = 2.0 + np.sqrt(5.0)
    # Execute
    result = rollout(system, ConstantActor(np.ones(1)), episodes=3, seed=4)
    # Assert
    x = result.obs[:, 0, 0].astype(np.float64)
    expected = np.zeros(3)
    for _ in range(system.horizon):
        expected += x**2 + 1.0
        x = 2.0 * x + 1.0
    expected += s * x**2
    assert np.allclose(result.costs, expected, rtol=1e-5)


def test_same_seed_same_rollout_and_common_noise_across_actors(nominal: LinearSystem) -> None:
    # Execute
    first = expert_demonstrations(nominal, episodes=16, seed=5)
    again = expert_demonstrations(nominal, episodes=16, seed=5)
    other_seed = expert_demonstrations(nominal, episodes=16, seed=6)
    other_actor = rollout(nominal, ConstantActor(np.ones(2)), episodes=16, seed=5)
    # Assert
    assert np.array_equal(first.obs, again.obs) and np.array_equal(first.actions, again.actions)
    assert np.array_equal(first.costs, again.costs)
    assert not np.allclose(first.obs, other_seed.obs)
    assert np.array_equal(first.obs[:, 0], other_actor.obs[:, 0])  # same x_0 and v_0
    assert not np.allclose(first.obs[:, 1], other_actor.obs[:, 1])  # then the actions differ


def test_rollout_and_actors_reject_wrong_shapes(nominal: LinearSystem) -> None:
    # Prepare
    expert = LQGExpert(nominal)
    # Execute / Assert
    with pytest.raises(ValueError, match=r"action of ConstantActor must have shape \(3, 2\)"):
        rollout(nominal, ConstantActor(np.zeros(3)), episodes=3, seed=0)
    with pytest.raises(ValueError, match=r"obs must have shape \(3, 2\)"):
        expert.act(np.zeros((3, 4), dtype=np.float32), expert.initial_state(3))
    with pytest.raises(ValueError, match="episodes"):
        rollout(nominal, expert, episodes=0, seed=0)
    with pytest.raises(ValueError, match="gain"):
        StaticFeedbackActor(np.zeros((2, 2)), np.zeros(3))


# ----------------------------------------------------------------------------- score


def test_expert_scores_one_and_beats_the_steady_state_filter(nominal: LinearSystem) -> None:
    # Execute
    expert_score = score(nominal, LQGExpert(nominal), episodes=256, seed=1)
    steady = LQGExpert(nominal, steady_state=True)
    steady_score = score(nominal, steady, episodes=256, seed=1)
    optimal_cost = expert_demonstrations(nominal, episodes=1024, seed=2).costs.mean()
    steady_cost = rollout(nominal, steady, episodes=1024, seed=2).costs.mean()
    # Assert
    assert expert_score == 1.0
    assert 0.8 < steady_score < 0.97  # measured 0.89: the prior is far wider than the stationary P
    assert optimal_cost < 0.95 * steady_cost  # measured 18.6 vs 21.2


def test_control_matters_and_memory_matters(nominal: LinearSystem) -> None:
    # Prepare
    demos = expert_demonstrations(nominal, episodes=256, seed=0)
    memoryless = fit_static_feedback(demos)
    # Execute
    static_score = score(nominal, memoryless, episodes=256, seed=1)
    zero_score = score(nominal, ConstantActor(np.zeros(2)), episodes=256, seed=1)
    # Assert
    assert zero_score < 0.1  # measured 0.042
    assert static_score < 0.65  # measured 0.51 (0.53 when fitted on 2048 episodes)
    assert static_score > zero_score + 0.2  # the fit is a real baseline, not a broken one


def test_fit_static_feedback_recovers_a_planted_gain(nominal: LinearSystem) -> None:
    # Prepare: demonstrations whose actions are exactly G y + g
    gain, offset = np.array([[0.3, -0.2], [0.1, 0.4]]), np.array([0.05, -0.02])
    demos = rollout(nominal, StaticFeedbackActor(gain, offset), episodes=8, seed=0)
    # Execute
    fitted = fit_static_feedback(demos)
    # Assert
    assert np.allclose(fitted.gain, gain, atol=1e-5) and np.allclose(fitted.offset, offset, atol=1e-5)


def test_one_robots_expert_is_worse_on_another_robots_system(robots: list[LinearSystem]) -> None:
    # Execute
    experts = [LQGExpert(system) for system in robots]
    cross = np.array([[score(s, e, episodes=128, seed=1) for s in robots] for e in experts])
    # Assert
    off_diagonal = cross[~np.eye(len(robots), dtype=bool)]
    assert np.all(np.diag(cross) == 1.0)
    assert np.all(off_diagonal < 0.95)  # measured max 0.86 (4 robots, spread 0.2)
    assert off_diagonal.mean() < 0.75  # measured 0.58


def test_non_finite_actions_score_zero_per_episode(nominal: LinearSystem) -> None:
    # Execute
    nan_score = score(nominal, ConstantActor(np.full(2, np.nan)), episodes=8, seed=0)
    huge_score = score(nominal, ConstantActor(np.full(2, 1e200)), episodes=8, seed=0)
    half_score = score(nominal, NanInFirstHalf(nominal), episodes=8, seed=0)
    result = rollout(nominal, NanInFirstHalf(nominal), episodes=8, seed=0)
    # Assert
    assert nan_score == 0.0 and huge_score == 0.0
    assert half_score == 0.5  # the expert's own episodes score 1, the nan ones 0
    assert list(result.finite_actions) == [False] * 4 + [True] * 4


@settings(max_examples=15, deadline=None)
@given(entries=st.lists(st.floats(-3.0, 3.0), min_size=4, max_size=4))
def test_score_lies_in_the_unit_interval(nominal: LinearSystem, entries: list[float]) -> None:
    # Prepare
    actor = StaticFeedbackActor(np.reshape(entries, (2, 2)), np.zeros(2))
    # Execute
    value = score(nominal, actor, episodes=16, seed=0)
    # Assert
    assert 0.0 <= value <= 1.0


def test_rollout_is_a_frozen_record(nominal: LinearSystem) -> None:
    # Execute
    result: Rollout = expert_demonstrations(nominal, episodes=2, seed=0)
    # Assert
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.costs = np.zeros(2)  # type: ignore[misc]
