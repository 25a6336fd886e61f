# mypy: disable-error-code="arg-type, call-overload, operator, return-value, misc"
# (pydrake's generated stubs type arrays as ndarray[float64, ...], which numpy rejects)
"""What every FLEET-TOOLS task provides: its mechanism, randomisation, success rule and keyframes.

A task owns a *base frame* B welded to the world through a ``FixedOffsetFrame`` whose pose is a
context parameter, so :meth:`Task.randomize` can move the whole mechanism on every reset without
rebuilding the plant. Coordinates below are in B unless a name ends in ``_W`` (world).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import cast

import numpy as np
from pydrake.geometry import CollisionFilterDeclaration, GeometryId, GeometrySet, SceneGraph
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import FixedOffsetFrame, ModelInstanceIndex, RigidBody
from pydrake.systems.framework import Context

from .geometry import add_rigid_body
from .toolgen import Piece, ToolSpec

OBJECT_RGBA = (0.85, 0.45, 0.2, 1.0)
BASE_RGBA = (0.55, 0.55, 0.6, 1.0)


@dataclass(frozen=True)
class Waypoint:
    """An expert keyframe: the tool head at ``p_W`` with tool orientation ``R_WT``.

    ``duration`` is the time (s) to reach it from the previous waypoint; ``label`` names the
    phase (``approach``, ``strike``, ``turn``...).
    """

    p_W: np.ndarray
    R_WT: RotationMatrix
    duration: float
    label: str


def tool_down(yaw: float) -> RotationMatrix:
    """Tool orientation with ``z_T`` pointing down and ``x_T`` horizontal at ``yaw`` (rad)."""
    return RotationMatrix.MakeZRotation(yaw) @ RotationMatrix.MakeXRotation(np.pi)


def wrap_angle(angle: float) -> float:
    """Angle wrapped to [-π, π)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


@dataclass(frozen=True)
class BaseRandomization:
    """Ranges of the base frame pose on the table (metres, radians about the radial yaw)."""

    x: tuple[float, float] = (0.52, 0.60)
    y: tuple[float, float] = (-0.08, 0.08)
    yaw: tuple[float, float] = (-0.35, 0.35)


@dataclass
class Task(ABC):
    """Base class of the four tasks; subclasses add their mechanism in :meth:`add_mechanism`."""

    name: str = ""
    tool_class: str = ""
    max_steps: int = 200
    randomization: BaseRandomization = field(default_factory=BaseRandomization)
    object_bodies: dict[str, tuple[Piece, ...]] = field(default_factory=dict)

    def add(self, plant: MultibodyPlant) -> None:
        """Add the base frame and the task's bodies and joints (before ``Finalize``)."""
        self.mechanism = plant.AddModelInstance(f"{self.name}_mechanism")
        self.free_objects = plant.AddModelInstance(f"{self.name}_objects")
        frame = FixedOffsetFrame(f"{self.name}_base", plant.world_frame(), RigidTransform())
        self.base_frame = cast(FixedOffsetFrame, plant.AddFrame(frame))
        self.add_mechanism(plant)
        plant.set_gravity_enabled(self.mechanism, False)

    def add_body(
        self,
        plant: MultibodyPlant,
        name: str,
        pieces: tuple[Piece, ...],
        mass: float,
        model: ModelInstanceIndex | None = None,
        rgba: tuple[float, ...] = OBJECT_RGBA,
        static: bool = False,
    ) -> RigidBody:
        """Add an object body; it is part of the task's point cloud (mask channel = object).

        ``static`` bodies (welded to the base) get rigid hydroelastic contact.
        """
        self.object_bodies[name] = pieces
        model = self.mechanism if model is None else model
        return add_rigid_body(plant, model, name, pieces, mass, rgba, compliant=not static)

    def weld_to_base(self, plant: MultibodyPlant, body: RigidBody) -> None:
        """Weld ``body``'s frame to the base frame B."""
        plant.WeldFrames(self.base_frame, body.body_frame())

    def sample_base_pose(self, rng: np.random.Generator) -> RigidTransform:
        """A random base pose on the table: position and yaw about the radial direction."""
        r = self.randomization
        x, y = rng.uniform(*r.x), rng.uniform(*r.y)
        yaw = np.arctan2(y, x) + rng.uniform(*r.yaw)
        return RigidTransform(RollPitchYaw(0, 0, yaw), [x, y, 0.0])

    def randomize(self, plant: MultibodyPlant, context: Context, rng: np.random.Generator) -> None:
        """Move the mechanism to a random pose and reset its joints."""
        self.base_frame.SetPoseInParentFrame(context, self.sample_base_pose(rng))
        self.reset_mechanism(plant, context, rng)

    def X_WB(self, plant: MultibodyPlant, context: Context) -> RigidTransform:
        """Pose of the base frame in the world."""
        return self.base_frame.CalcPoseInWorld(context)

    def base_yaw(self, plant: MultibodyPlant, context: Context) -> float:
        """Yaw of the base frame (rad)."""
        return float(RollPitchYaw(self.X_WB(plant, context).rotation()).yaw_angle())

    def exclude_collisions(
        self, plant: MultibodyPlant, scene_graph: SceneGraph, a: list[RigidBody], b: list[RigidBody]
    ) -> None:
        """Filter contact between every body of ``a`` and every body of ``b``."""
        geometries = [g for body in a for g in plant.GetCollisionGeometriesForBody(body)]
        self.exclude_geometries(plant, scene_graph, geometries, b)

    def exclude_geometries(
        self, plant: MultibodyPlant, scene_graph: SceneGraph, geometries: list[GeometryId], b: list[RigidBody]
    ) -> None:
        """Filter contact between the ``geometries`` and every body of ``b``."""
        set_b = GeometrySet([g for body in b for g in plant.GetCollisionGeometriesForBody(body)])
        declaration = CollisionFilterDeclaration().ExcludeBetween(GeometrySet(geometries), set_b)
        scene_graph.collision_filter_manager().Apply(declaration)

    def after_step(self, plant: MultibodyPlant, context: Context) -> None:  # noqa: B027
        """Hook run after every control step (the knife breaks its object here)."""

    @abstractmethod
    def add_mechanism(self, plant: MultibodyPlant) -> None:
        """Add bodies and joints relative to ``self.base_frame``."""

    @abstractmethod
    def filter_collisions(
        self, plant: MultibodyPlant, scene_graph: SceneGraph, tool_body: RigidBody, handle: list[GeometryId]
    ) -> None:
        """Declare the task's collision filters (after ``Finalize``); ``handle`` are the collision
        geometries of the tool's handle, for tasks where only the working head may act."""

    @abstractmethod
    def reset_mechanism(self, plant: MultibodyPlant, context: Context, rng: np.random.Generator) -> None:
        """Set the mechanism's joints to their initial state."""

    @abstractmethod
    def metrics(self, plant: MultibodyPlant, context: Context) -> dict[str, float]:
        """Task quantities; always includes ``progress`` in [0, 1] (1 = success)."""

    @abstractmethod
    def keyframes(self, plant: MultibodyPlant, context: Context, tool: ToolSpec) -> list[Waypoint]:
        """The expert's tool-head keyframes for the current (reset) state."""

    def is_success(self, metrics: dict[str, float]) -> bool:
        """The task's success rule: progress reached 1."""
        return metrics["progress"] >= 1.0


# Small helpers the task definitions (tasks.py) build their scenes and waypoints with


def box(size: tuple[float, float, float], xyz: tuple[float, float, float]) -> Piece:
    """A box piece of ``size`` centred at ``xyz`` in its body's frame."""
    return Piece("box", size, xyz)


def at(X_WB: RigidTransform, xyz: tuple[float, float, float]) -> np.ndarray:
    """The point ``xyz`` of body frame ``B`` in the world."""
    return X_WB.multiply(np.asarray(xyz, float))


def up(p_W: np.ndarray, dz: float) -> np.ndarray:
    """``p_W`` raised by ``dz`` metres."""
    return p_W + np.array([0.0, 0.0, dz])


def radial_choice(candidates: list[float], p_W: np.ndarray, offset: float = 0.0) -> float:
    """The candidate yaw closest to ``offset`` plus the direction away from the robot base."""
    radial = np.arctan2(p_W[1], p_W[0]) + offset
    return min(candidates, key=lambda a: abs(wrap_angle(a - radial)))


def line_waypoints(
    a: np.ndarray, b: np.ndarray, n: int, R: RotationMatrix, duration: float, label: str
) -> list[Waypoint]:
    """``n`` evenly spaced waypoints from ``a`` (excluded) to ``b`` (included)."""
    return [Waypoint(a + (b - a) * (i / n), R, duration / n, label) for i in range(1, n + 1)]
