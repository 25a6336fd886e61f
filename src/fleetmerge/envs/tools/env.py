# mypy: disable-error-code="arg-type, call-overload, operator, return-value, misc"
# (pydrake's generated stubs type arrays as ndarray[float64, ...], which numpy rejects)
"""Gymnasium environment of a FLEET-TOOLS task: a Panda holding a tool, one task mechanism.

**Action** ``(6,)`` float32, a change of the *commanded* end-effector (``panda_hand``) pose,
expressed in the commanded hand frame: ``[dx, dy, dz]`` in metres and ``[rx, ry, rz]`` a
rotation vector in radians, applied as ``X_cmd ← X_cmd · X(Δ)`` once per control step
(``CONTROL_DT`` = 0.05 s). Each component is clipped to ``±ACTION_LIMITS`` (2 cm, 0.12 rad per
step). A damped-least-squares IK turns the commanded pose into joint targets that Drake's
implicit joint PD controllers track; the commanded pose is kept within ``MAX_LEAD`` metres of
the measured hand.

**Observation** ``dict``:

- ``point_cloud`` ``(num_points, 4)`` float32: tool and object points in the hand frame with a
  mask channel (0 tool, 1 object), see :mod:`.pointcloud`; ``point_cloud="sampled"`` (default,
  fast) samples the geometry, ``"rendered"`` unprojects two depth cameras.
- ``proprio`` ``(23,)`` float32: joint positions (7, rad), joint velocities (7, rad/s), hand
  position in the robot base/world frame (3, m) and the first two columns of the hand rotation
  matrix (6).

**Reward** the increase of the task's progress in [0, 1]; ``terminated`` on success or when the
simulation diverges (``info["diverged"]``); truncation comes from the registered time limit.
``info`` carries ``success``, ``progress``, the task's metrics and the sim time.
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.analysis import Simulator

from .panda import ARM_JOINTS, HOME_Q
from .pointcloud import RenderedCloud, SampledCloud, body_labels
from .scene import DEFAULT_CAMERAS, Scene, SceneConfig, build_scene, sample_grasp

CONTROL_DT = 0.05
ACTION_LIMITS = np.array([0.02, 0.02, 0.02, 0.12, 0.12, 0.12])
MAX_LEAD = 0.06
MAX_SPEED = 20.0  # rad/s or m/s: any generalized velocity above this counts as divergence
PROPRIO_DIM = 23
PROPRIO_BOUND = 100.0  # loose bound of the proprio Box (joint velocities are below MAX_SPEED)
INITIAL_Q_NOISE = 0.05  # rad


def rotvec_to_rotation(rotvec: np.ndarray) -> RotationMatrix:
    """Rotation matrix of a rotation vector (axis × angle, radians)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return RotationMatrix()
    return RotationMatrix(AngleAxis(angle, np.asarray(rotvec) / angle))


def rotation_to_rotvec(R: RotationMatrix) -> np.ndarray:
    """Rotation vector (axis × angle) of a rotation matrix."""
    aa = R.ToAngleAxis()
    return aa.axis() * aa.angle()


def pose_delta(X_from: RigidTransform, X_to: RigidTransform) -> np.ndarray:
    """The action ``[dp, rotvec]`` that takes ``X_from`` to ``X_to`` (in ``X_from``'s frame)."""
    X = X_from.inverse() @ X_to
    return np.concatenate([X.translation(), rotation_to_rotvec(X.rotation())])


class ToolsEnv(gym.Env):
    """A FLEET-TOOLS task (``hammer``, ``spatula``, ``knife`` or ``wrench``) with one tool.

    Args:
        task: task name.
        tool_instance: which generated tool of the task's class (0..4); others raise.
        point_cloud: ``"sampled"`` (geometry) or ``"rendered"`` (depth cameras).
        num_points: points in the cloud (half tool, half object).
        time_step: physics step (s).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        task: str = "wrench",
        tool_instance: int = 0,
        point_cloud: Literal["sampled", "rendered"] = "sampled",
        num_points: int = 512,
        time_step: float = 2e-3,
    ) -> None:
        if point_cloud not in ("sampled", "rendered"):
            raise ValueError(f"point_cloud must be 'sampled' or 'rendered', not {point_cloud!r}")
        cameras = DEFAULT_CAMERAS if point_cloud == "rendered" else ()
        self.scene: Scene = build_scene(SceneConfig(task, tool_instance, time_step, cameras))
        self.task_name, self.tool_instance, self.point_cloud_mode = task, tool_instance, point_cloud
        self.num_points = num_points
        self.q_des: np.ndarray = HOME_Q.copy()
        self.X_cmd: RigidTransform = RigidTransform()
        self._cloud_sampled: SampledCloud | None = None
        self._cloud_rendered: RenderedCloud | None = None
        self._setup_contexts()
        self._setup_cloud()
        self.action_space = spaces.Box(
            -ACTION_LIMITS.astype(np.float32), ACTION_LIMITS.astype(np.float32), dtype=np.float32
        )
        low = np.tile(np.array([-5.0, -5.0, -5.0, 0.0], np.float32), (num_points, 1))
        self.observation_space = spaces.Dict(
            {
                "point_cloud": spaces.Box(low, -low + np.array([0, 0, 0, 1], np.float32)),
                "proprio": spaces.Box(-PROPRIO_BOUND, PROPRIO_BOUND, (PROPRIO_DIM,), np.float32),
            }
        )

    # ----------------------------------------------------------------------------- setup
    def _setup_contexts(self) -> None:
        s = self.scene
        self.context = s.diagram.CreateDefaultContext()
        self.plant_context = s.plant.GetMyMutableContextFromRoot(self.context)
        self.ik_context = s.plant.CreateDefaultContext()
        self.simulator = Simulator(s.diagram, self.context)
        joints = [s.plant.GetJointByName(n, s.robot) for n in ARM_JOINTS]
        self._v_idx = np.array([j.velocity_start() for j in joints])
        self._q_lo = np.array([j.position_lower_limits()[0] for j in joints]) + 0.02
        self._q_hi = np.array([j.position_upper_limits()[0] for j in joints]) - 0.02
        self._desired = s.plant.get_desired_state_input_port(s.robot)

    def _setup_cloud(self) -> None:
        s = self.scene
        objects = [(s.plant.GetBodyByName(n), p) for n, p in s.task.object_bodies.items()]
        if self.point_cloud_mode == "sampled":
            self._cloud_sampled = SampledCloud((s.tool_body, s.tool.pieces), objects, self.num_points)
            return
        inspector = s.scene_graph.model_inspector()
        self._cloud_rendered = RenderedCloud(
            s.cameras,
            s.camera_poses,
            body_labels(s.plant, inspector, [s.tool_body]),
            body_labels(s.plant, inspector, [b for b, _ in objects]),
            self.num_points,
        )

    # ----------------------------------------------------------------------------- state
    @property
    def X_HT(self) -> RigidTransform:
        """The current (randomised) tool-in-hand pose."""
        return self.scene.grasp_frame.GetPoseInParentFrame(self.plant_context)

    def hand_pose(self) -> RigidTransform:
        """Measured hand pose in the world."""
        return self.scene.hand_frame.CalcPoseInWorld(self.plant_context)

    def arm_positions(self) -> np.ndarray:
        """Measured arm joint positions (7,)."""
        return self.scene.plant.GetPositions(self.plant_context, self.scene.robot)

    def hand_pose_at(self, q: np.ndarray) -> RigidTransform:
        """Forward kinematics of the hand for arm positions ``q`` (7,)."""
        self.scene.plant.SetPositions(self.ik_context, self.scene.robot, q)
        return self.scene.hand_frame.CalcPoseInWorld(self.ik_context)

    def _observation(self) -> dict[str, np.ndarray]:
        X_WH = self.hand_pose()
        if self._cloud_sampled is not None:
            cloud = self._cloud_sampled(self.scene.plant, self.plant_context, X_WH, self.np_random)
        else:
            assert self._cloud_rendered is not None
            cloud = self._cloud_rendered(self.context, X_WH, self.np_random)
        plant, robot = self.scene.plant, self.scene.robot
        R = X_WH.rotation().matrix()
        proprio = np.concatenate(
            [
                plant.GetPositions(self.plant_context, robot),
                plant.GetVelocities(self.plant_context, robot),
                X_WH.translation(),
                R[:, 0],
                R[:, 1],
            ]
        )
        return {"point_cloud": cloud, "proprio": proprio.astype(np.float32)}

    # ----------------------------------------------------------------------------- control
    def _track(self, X_target: RigidTransform, q: np.ndarray, iterations: int = 3) -> np.ndarray:
        """Damped-least-squares IK from ``q`` towards the hand pose ``X_target``."""
        plant, hand = self.scene.plant, self.scene.hand_frame
        for _ in range(iterations):
            X = self.hand_pose_at(q)
            w = rotation_to_rotvec(X_target.rotation() @ X.rotation().inverse())
            error = np.concatenate([w, X_target.translation() - X.translation()])
            J = plant.CalcJacobianSpatialVelocity(
                self.ik_context,
                JacobianWrtVariable.kV,
                hand,
                np.zeros(3),
                plant.world_frame(),
                plant.world_frame(),
            )[:, self._v_idx]
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), error)
            null = np.eye(7) - np.linalg.pinv(J) @ J
            dq += null @ (0.05 * (HOME_Q - q))
            q = np.clip(q + np.clip(dq, -0.2, 0.2), self._q_lo, self._q_hi)
        return q

    def _command(self, action: np.ndarray) -> None:
        """Update the commanded pose and the joint targets from an action."""
        a = np.clip(np.asarray(action, float), -ACTION_LIMITS, ACTION_LIMITS)
        X = self.X_cmd @ RigidTransform(rotvec_to_rotation(a[3:]), a[:3])
        lead = X.translation() - self.hand_pose().translation()
        if np.linalg.norm(lead) > MAX_LEAD:
            p = self.hand_pose().translation() + lead * (MAX_LEAD / np.linalg.norm(lead))
            X = RigidTransform(X.rotation(), p)
        self.X_cmd = X
        q_new = self._track(X, self.q_des)
        v = (q_new - self.q_des) / CONTROL_DT
        self.q_des = q_new
        self._desired.FixValue(self.plant_context, np.concatenate([q_new, v]))

    def _diverged(self) -> str | None:
        """A reason string if the state is not finite or moves absurdly fast."""
        x = self.scene.plant.GetPositionsAndVelocities(self.plant_context)
        if not np.all(np.isfinite(x)):
            return "non-finite simulation state"
        if np.max(np.abs(self.scene.plant.GetVelocities(self.plant_context))) > MAX_SPEED:
            return "simulation diverged (velocity above limit)"
        return None

    # ----------------------------------------------------------------------------- API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draw a new grasp, robot start and mechanism pose; identical for identical seeds."""
        super().reset(seed=seed)
        s, rng = self.scene, self.np_random
        s.diagram.SetDefaultContext(self.context)
        self.context.SetTime(0.0)
        s.grasp_frame.SetPoseInParentFrame(self.plant_context, sample_grasp(rng))
        q0 = HOME_Q + rng.uniform(-INITIAL_Q_NOISE, INITIAL_Q_NOISE, 7)
        s.plant.SetPositions(self.plant_context, s.robot, q0)
        s.task.randomize(s.plant, self.plant_context, rng)
        self.q_des, self.X_cmd = q0, self.hand_pose_at(q0)
        self._desired.FixValue(self.plant_context, np.concatenate([q0, np.zeros(7)]))
        self.simulator.Initialize()
        self._metrics = s.task.metrics(s.plant, self.plant_context)
        return self._observation(), self._info(None)

    def _info(self, diverged: str | None) -> dict[str, Any]:
        return {
            "success": self.scene.task.is_success(self._metrics),
            "progress": self._metrics["progress"],
            "metrics": dict(self._metrics),
            "diverged": diverged is not None,
            "reason": diverged or "",
            "time": self.context.get_time(),
        }

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply one action for ``CONTROL_DT`` seconds of simulation."""
        s = self.scene
        self._command(action)
        diverged = None
        try:
            self.simulator.AdvanceTo(self.context.get_time() + CONTROL_DT)
        except RuntimeError as err:
            diverged = f"simulation failed: {err}"
        diverged = diverged or self._diverged()
        previous = self._metrics["progress"]
        if diverged is None:
            s.task.after_step(s.plant, self.plant_context)
            self._metrics = s.task.metrics(s.plant, self.plant_context)
        info = self._info(diverged)
        reward = float(self._metrics["progress"] - previous)
        obs = self._observation() if diverged is None else self._zero_observation()
        return obs, reward, bool(info["success"] or diverged), False, info

    def _zero_observation(self) -> dict[str, np.ndarray]:
        return {
            "point_cloud": np.zeros((self.num_points, 4), np.float32),
            "proprio": np.zeros(PROPRIO_DIM, np.float32),
        }
