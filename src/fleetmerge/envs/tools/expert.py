# mypy: disable-error-code="arg-type, call-overload, operator, return-value, misc"
# (pydrake's generated stubs type arrays as ndarray[float64, ...], which numpy rejects)
"""The FLEET-TOOLS expert: keypoint goals, Drake IK, a smooth joint trajectory, env actions.

The expert is privileged: after ``env.reset`` it reads the tool-in-hand pose and the mechanism
state, asks the task for tool-head keyframes (:class:`~.task_base.Waypoint`: head keypoint on
the object keypoint, tool axes aligned), solves each keyframe with ``InverseKinematics`` on an
arm-only Panda (several initial guesses, the one closest to the previous keyframe wins), joins
the solutions with a shape-preserving cubic joint trajectory and, at every control step, emits
the env action that moves the commanded hand pose to the trajectory's next hand pose. Its
demonstrations are therefore ordinary ``(observation, action)`` pairs of the env.

Failures are never silent: an infeasible keyframe raises :class:`InfeasibleIKError` from the
planner, and :func:`collect_episode` turns it (and a diverging simulation, or an unsuccessful
episode) into ``success=False`` with a reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import Solve
from pydrake.trajectories import PiecewisePolynomial

from .env import ACTION_LIMITS, CONTROL_DT, ToolsEnv, pose_delta
from .panda import HAND_FRAME, HOME_Q, add_panda
from .task_base import Waypoint

JOINT_MARGIN = 0.05  # rad kept from the joint limits (the env's tracker keeps 0.02)


class InfeasibleIKError(RuntimeError):
    """A keyframe has no IK solution within tolerance from any initial guess."""


@dataclass(frozen=True)
class ExpertConfig:
    """Tolerances and effort of the keyframe IK."""

    num_seeds: int = 6
    """Initial guesses per keyframe (previous solution, home, then random perturbations)."""
    position_tol: float = 1e-3
    """Head keypoint position tolerance (m)."""
    angle_tol: float = 0.01
    """Tool orientation tolerance (rad)."""
    max_joint_speed: float = 2.0
    """Largest joint speed a keyframe segment may ask for (rad/s); faster means a branch jump."""
    settle_steps: int = 6
    """Zero actions after the trajectory ends before the episode stops."""


def _arm_plant() -> MultibodyPlant:
    plant = MultibodyPlant(0.0)
    add_panda(plant)
    plant.Finalize()
    return plant


class KeyframePlanner:
    """Solve keyframes with IK on an arm-only Panda and build the joint trajectory."""

    def __init__(self, config: ExpertConfig | None = None) -> None:
        self.config = config or ExpertConfig()
        self.plant = _arm_plant()
        self.hand = self.plant.GetFrameByName(HAND_FRAME)
        self.context = self.plant.CreateDefaultContext()
        self._lo = self.plant.GetPositionLowerLimits()
        self._hi = self.plant.GetPositionUpperLimits()

    def solve(
        self,
        waypoint: Waypoint,
        X_HT: RigidTransform,
        head_T: np.ndarray,
        q_prev: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """Arm positions putting the tool head at ``waypoint`` (closest to ``q_prev``)."""
        guesses = [q_prev, HOME_Q] + [
            q_prev + rng.normal(0, 0.3, 7) for _ in range(self.config.num_seeds - 2)
        ]
        best = None
        for guess in guesses:
            q = self._solve_from(waypoint, X_HT, head_T, q_prev, guess)
            if q is not None and (best is None or _dist(q, q_prev) < _dist(best, q_prev)):
                best = q
            if best is not None and _dist(best, q_prev) < 0.5:
                break
        if best is None:
            raise InfeasibleIKError(f"no IK solution for the {waypoint.label!r} keyframe")
        return best

    def _solve_from(
        self,
        wp: Waypoint,
        X_HT: RigidTransform,
        head_T: np.ndarray,
        q_prev: np.ndarray,
        guess: np.ndarray,
    ) -> np.ndarray | None:
        tol = self.config.position_tol
        ik = InverseKinematics(self.plant, self.context)
        world = self.plant.world_frame()
        ik.AddPositionConstraint(self.hand, X_HT.multiply(head_T), world, wp.p_W - tol, wp.p_W + tol)
        R_WH = wp.R_WT @ X_HT.rotation().inverse()
        ik.AddOrientationConstraint(
            world, R_WH, self.hand, RigidTransform().rotation(), self.config.angle_tol
        )
        q = ik.q()
        margin = JOINT_MARGIN
        ik.prog().AddBoundingBoxConstraint(self._lo + margin, self._hi - margin, q)
        ik.prog().AddQuadraticErrorCost(np.eye(7), q_prev, q)
        ik.prog().SetInitialGuess(q, guess)
        result = Solve(ik.prog())
        return result.GetSolution(q) if result.is_success() else None

    def plan(
        self,
        waypoints: list[Waypoint],
        X_HT: RigidTransform,
        head_T: np.ndarray,
        q0: np.ndarray,
        rng: np.random.Generator,
    ) -> PiecewisePolynomial:
        """A C¹ joint trajectory from ``q0`` through every keyframe, starting at t = 0."""
        times, qs = [0.0], [np.asarray(q0, float)]
        for wp in waypoints:
            q = self.solve(wp, X_HT, head_T, qs[-1], rng)
            speed = np.max(np.abs(q - qs[-1])) / wp.duration
            if speed > self.config.max_joint_speed:
                raise InfeasibleIKError(f"keyframe {wp.label!r} needs {speed:.1f} rad/s (an IK branch jump)")
            times.append(times[-1] + wp.duration)
            qs.append(q)
        return PiecewisePolynomial.CubicShapePreserving(times, np.array(qs).T, True)

    def hand_pose(self, q: np.ndarray) -> RigidTransform:
        """Forward kinematics of the hand."""
        self.plant.SetPositions(self.context, q)
        return self.hand.CalcPoseInWorld(self.context)


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b))


class ExpertPolicy:
    """The expert as a policy over the env's 6-D actions; call :meth:`reset` after each
    ``env.reset``. Raises :class:`InfeasibleIKError` from :meth:`reset` if planning fails."""

    def __init__(self, env: ToolsEnv, config: ExpertConfig | None = None) -> None:
        self.env = env
        self.planner = KeyframePlanner(config)
        self.trajectory: PiecewisePolynomial | None = None
        self.step_count = 0

    def reset(self, seed: int = 0) -> None:
        """Plan the episode from the env's current (just reset) state."""
        env, task = self.env, self.env.scene.task
        waypoints = task.keyframes(env.scene.plant, env.plant_context, env.scene.tool)
        head = env.scene.tool.keypoints["head"]
        rng = np.random.default_rng(seed)
        self.trajectory = self.planner.plan(waypoints, env.X_HT, head, env.q_des, rng)
        self.step_count = 0

    @property
    def done(self) -> bool:
        """True once the trajectory and the settling steps are over."""
        assert self.trajectory is not None, "call reset() first"
        end = self.trajectory.end_time() + self.planner.config.settle_steps * CONTROL_DT
        return self.step_count * CONTROL_DT >= end

    def __call__(self, observation: Any = None) -> np.ndarray:
        """The next action (float32, within the env's limits)."""
        assert self.trajectory is not None, "call reset() first"
        self.step_count += 1
        t = min(self.step_count * CONTROL_DT, self.trajectory.end_time())
        X_ref = self.planner.hand_pose(self.trajectory.value(t).ravel())
        action = pose_delta(self.env.X_cmd, X_ref)
        return np.clip(action, -ACTION_LIMITS, ACTION_LIMITS).astype(np.float32)
