# mypy: disable-error-code="arg-type, call-overload, operator, return-value, misc"
# (pydrake's generated stubs type arrays as ndarray[float64, ...], which numpy rejects)
"""The four FLEET-TOOLS tasks and their mechanisms.

- **hammer**: a pin on a damped prismatic joint sticks out of a block; success when it is
  driven ``PIN_GOAL`` metres down. Only the hammer's head drives it: the handle passes through
  the pin (a hand that only moved straight down pushed the pin with the handle and scored 1.00).
- **spatula**: a flat object rests on two rails (a gap below it); success when the object is
  lifted ``LIFT_GOAL`` metres above its start.
- **knife**: an object of two halves; the material at the cut line is a thin slab on a damped
  prismatic joint that the blade pushes down (the tool passes through the halves, it cuts).
  When the cut reaches ``CUT_GOAL`` of the height the bond breaks: half B's prismatic joint,
  locked until then, is unlocked and a spring pushes the halves apart. Success when broken and
  the halves are ``SPLIT_GOAL`` apart. Only the blade cuts: the handle passes through the slab as
  the tool passes through the halves (pushing the slab with the handle scored 0.90 straight down).
- **wrench**: a square nut on a ``ScrewJoint`` around a bolt; success when it is turned
  ``TURN_GOAL`` radians clockwise seen from above (tightened), at least ``TOOL_TURN_GOAL`` of it
  *with the wrench*: while the tool turned clockwise about the vertical too. (The screw couples
  rotation to height, so pressing down on the nut turns it as well: a hand that only moved
  straight down scored 0.16 under the nut-only rule.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import numpy as np
from pydrake.geometry import GeometryId, SceneGraph
from pydrake.math import RigidTransform
from pydrake.multibody.math import SpatialVelocity
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    PrismaticJoint,
    PrismaticSpring,
    RigidBody,
    ScrewJoint,
)
from pydrake.systems.framework import Context

from .task_base import (
    BASE_RGBA,
    BaseRandomization,
    Task,
    Waypoint,
    at,
    box,
    line_waypoints,
    radial_choice,
    tool_down,
    up,
    wrap_angle,
)
from .toolgen import NUT_SIZE, Piece, ToolSpec

PIN_GOAL = 0.025
LIFT_GOAL = 0.04
CUT_GOAL = 0.6
SPLIT_GOAL = 0.01
TURN_GOAL = np.pi / 3
TOOL_TURN_GOAL = np.pi / 6
WIDE = BaseRandomization(x=(0.45, 0.65), y=(-0.15, 0.15))
"""Where the hammer's block and the knife's object are placed (rules 4): the base range of the other
tasks let the mean demonstration action, replayed blind, succeed 40 % (hammer) and 80 % (knife)."""
RULES_VERSION = 4
"""Version of the success rules and placements above (2: the wrench must turn too; 3: only the
hammer's head and the knife's blade act on the pin and the cut; 4: hammer and knife placed over
``WIDE``). Stored with every demonstration
file; cached demonstrations are kept per version, since they were filtered by the rule."""


@dataclass
class HammerTask(Task):
    """Drive a pin down with the hammer's face (strike keyframes)."""

    name: str = "hammer"
    tool_class: str = "hammer"
    randomization: BaseRandomization = WIDE
    block_top: float = 0.05
    pin_top: float = 0.048  # pin top above the block top at joint position 0
    damping: float = 250.0  # N·s/m

    def add_mechanism(self, plant: MultibodyPlant) -> None:
        """A block welded to B and a pin on a vertical prismatic joint."""
        block = self.add_body(
            plant,
            "hammer_block",
            (box((0.06, 0.06, 0.05), (0, 0, 0.025)),),
            1.0,
            rgba=BASE_RGBA,
            static=True,
        )
        self.weld_to_base(plant, block)
        pin = self.add_body(
            plant,
            "pin",
            (
                Piece("cylinder", (0.007, 0.05), (0, 0, 0.015)),
                Piece("cylinder", (0.016, 0.008), (0, 0, 0.044)),
            ),
            0.05,
        )
        top = plant.AddFrame(
            FixedOffsetFrame("pin_socket", block.body_frame(), RigidTransform([0, 0, self.block_top]))
        )
        self.joint = cast(
            PrismaticJoint,
            plant.AddJoint(
                PrismaticJoint("pin_slide", top, pin.body_frame(), [0, 0, 1], -0.035, 0.0, self.damping)
            ),
        )
        self.block, self.pin = block, pin

    def filter_collisions(
        self, plant: MultibodyPlant, scene_graph: SceneGraph, tool_body: RigidBody, handle: list[GeometryId]
    ) -> None:
        """The pin slides inside the block; the handle passes through the pin (only the face drives it)."""
        self.exclude_collisions(plant, scene_graph, [self.pin], [self.block])
        self.exclude_geometries(plant, scene_graph, handle, [self.pin])

    def reset_mechanism(self, plant: MultibodyPlant, context: Context, rng: np.random.Generator) -> None:
        """Pin fully out."""
        self.joint.set_translation(context, 0.0)
        self.joint.set_translation_rate(context, 0.0)

    def metrics(self, plant: MultibodyPlant, context: Context) -> dict[str, float]:
        """``depth``: how far the pin was driven (m)."""
        depth = -self.joint.get_translation(context)
        return {"depth": depth, "progress": min(1.0, depth / PIN_GOAL)}

    def keyframes(self, plant: MultibodyPlant, context: Context, tool: ToolSpec) -> list[Waypoint]:
        """Approach above the pin, then four strikes aimed ever deeper."""
        X_WB = self.X_WB(plant, context)
        top = self.block_top + self.pin_top
        R = tool_down(
            radial_choice(
                [self.base_yaw(plant, context) + k * np.pi / 2 for k in range(4)], X_WB.translation()
            )
        )
        above = at(X_WB, (0, 0, top + 0.07))
        frames = [Waypoint(up(above, 0.03), R, 2.0, "approach"), Waypoint(above, R, 0.8, "approach")]
        for k in range(4):
            low = at(X_WB, (0, 0, top - 0.012 * (k + 1) - 0.015))
            frames += [
                Waypoint(low, R, 0.3, "strike"),
                Waypoint(low, R, 0.25, "press"),
                Waypoint(above, R, 0.7, "raise"),
            ]
        return frames


@dataclass
class SpatulaTask(Task):
    """Slide the blade under an object resting on two rails and lift it."""

    name: str = "spatula"
    tool_class: str = "spatula"
    randomization: BaseRandomization = field(default_factory=lambda: BaseRandomization(x=(0.58, 0.65)))
    slab_top: float = 0.03
    rail_h: float = 0.024
    rail_gap: float = 0.068
    object_size: tuple[float, float, float] = (0.07, 0.09, 0.015)

    def add_mechanism(self, plant: MultibodyPlant) -> None:
        """A slab with two rails along x_B (welded) and a free flat object on them."""
        y = 0.5 * self.rail_gap + 0.005
        z = self.slab_top + 0.5 * self.rail_h
        pieces = (
            box((0.16, 0.14, self.slab_top), (0, 0, 0.5 * self.slab_top)),
            box((0.10, 0.01, self.rail_h), (0, y, z)),
            box((0.10, 0.01, self.rail_h), (0, -y, z)),
        )
        self.stand = self.add_body(plant, "spatula_stand", pieces, 1.0, rgba=BASE_RGBA, static=True)
        self.weld_to_base(plant, self.stand)
        self.object = self.add_body(
            plant, "cookie", (box(self.object_size, (0, 0, 0)),), 0.08, model=self.free_objects
        )

    def filter_collisions(
        self, plant: MultibodyPlant, scene_graph: SceneGraph, tool_body: RigidBody, handle: list[GeometryId]
    ) -> None:
        """Nothing to filter."""

    def object_rest_z(self) -> float:
        """Height of the object's centre when it rests on the rails (m, in B)."""
        return self.slab_top + self.rail_h + 0.5 * self.object_size[2]

    def reset_mechanism(self, plant: MultibodyPlant, context: Context, rng: np.random.Generator) -> None:
        """Object resting on the rails, centred."""
        X_WB = self.X_WB(plant, context)
        X_BO = RigidTransform([0, 0, self.object_rest_z() + 0.0005])
        plant.SetFreeBodyPose(context, self.object, X_WB @ X_BO)
        plant.SetFreeBodySpatialVelocity(context, self.object, SpatialVelocity(np.zeros(6)))
        self._start_z = (X_WB @ X_BO).translation()[2]

    def metrics(self, plant: MultibodyPlant, context: Context) -> dict[str, float]:
        """``lift``: rise of the object's centre above its start (m)."""
        z = plant.EvalBodyPoseInWorld(context, self.object).translation()[2]
        lift = z - self._start_z
        return {"lift": lift, "progress": float(np.clip(lift / LIFT_GOAL, 0.0, 1.0))}

    def keyframes(self, plant: MultibodyPlant, context: Context, tool: ToolSpec) -> list[Waypoint]:
        """Lower the blade at the slot entry, slide it in along x_B, lift slowly."""
        X_WB = self.X_WB(plant, context)
        R = tool_down(self.base_yaw(plant, context))
        z = self.slab_top + 0.5 * self.rail_h
        reach = float(tool.keypoints["tip"][0] - tool.keypoints["head"][0])
        entry = at(X_WB, (-(0.5 * self.object_size[0] + reach + 0.012), 0, z))
        inside = at(X_WB, (0.0, 0, z))
        lifted = at(X_WB, (0.0, 0, z + 0.09))
        frames = [Waypoint(up(entry, 0.08), R, 2.0, "approach"), Waypoint(entry, R, 1.0, "approach")]
        frames += line_waypoints(entry, inside, 5, R, 2.0, "slide")
        frames += line_waypoints(inside, lifted, 4, R, 2.0, "lift")
        frames.append(Waypoint(lifted, R, 0.5, "hold"))
        return frames


@dataclass
class KnifeTask(Task):
    """Cut an object of two halves with the knife's edge."""

    name: str = "knife"
    tool_class: str = "knife"
    randomization: BaseRandomization = WIDE
    board: float = 0.02
    height: float = 0.03
    half_x: float = 0.035
    tab_x: float = 0.012
    length: float = 0.06

    def add_mechanism(self, plant: MultibodyPlant) -> None:
        """Board, half A (welded), the cut slab (prismatic z), half B (locked prismatic x)."""
        board = self.add_body(
            plant,
            "board",
            (box((0.14, 0.12, self.board), (0, 0, 0.5 * self.board)),),
            1.0,
            rgba=BASE_RGBA,
            static=True,
        )
        self.weld_to_base(plant, board)
        zc = self.board + 0.5 * self.height
        offset = 0.5 * (self.tab_x + self.half_x)
        half = (box((self.half_x, self.length, self.height), (0, 0, 0)),)
        self.half_a = self.add_body(plant, "half_a", half, 0.1, static=True)
        plant.WeldFrames(board.body_frame(), self.half_a.body_frame(), RigidTransform([-offset, 0, zc]))
        self.tab = self.add_body(
            plant, "cut_slab", (box((self.tab_x, self.length, self.height), (0, 0, 0)),), 0.02
        )
        tab_frame = plant.AddFrame(
            FixedOffsetFrame("cut_slab_rest", board.body_frame(), RigidTransform([0, 0, zc]))
        )
        self.cut = cast(
            PrismaticJoint,
            plant.AddJoint(
                PrismaticJoint(
                    "cut_depth", tab_frame, self.tab.body_frame(), [0, 0, 1], -self.height, 0.0, 120.0
                )
            ),
        )
        self.half_b = self.add_body(plant, "half_b", half, 0.1)
        b_frame = plant.AddFrame(
            FixedOffsetFrame("half_b_rest", board.body_frame(), RigidTransform([offset, 0, zc]))
        )
        self.split = cast(
            PrismaticJoint,
            plant.AddJoint(
                PrismaticJoint("split", b_frame, self.half_b.body_frame(), [1, 0, 0], 0.0, 0.04, 2.0)
            ),
        )
        plant.AddForceElement(PrismaticSpring(self.split, 0.03, 30.0))
        self.board_body = board

    def filter_collisions(
        self, plant: MultibodyPlant, scene_graph: SceneGraph, tool_body: RigidBody, handle: list[GeometryId]
    ) -> None:
        """The tool cuts through the halves; the slab and halves slide inside the object; the handle
        passes through the slab (only the blade cuts)."""
        parts = [self.half_a, self.half_b, self.board_body]
        self.exclude_collisions(plant, scene_graph, [tool_body], [self.half_a, self.half_b])
        self.exclude_geometries(plant, scene_graph, handle, [self.tab])
        self.exclude_collisions(plant, scene_graph, [self.tab], parts)
        self.exclude_collisions(plant, scene_graph, [self.half_b], [self.board_body, self.half_a])

    def reset_mechanism(self, plant: MultibodyPlant, context: Context, rng: np.random.Generator) -> None:
        """Intact object: slab at the top, half B locked against the slab."""
        self.cut.set_translation(context, 0.0)
        self.cut.set_translation_rate(context, 0.0)
        self.split.set_translation(context, 0.0)
        self.split.set_translation_rate(context, 0.0)
        self.split.Lock(context)

    def after_step(self, plant: MultibodyPlant, context: Context) -> None:
        """Break the bond once the cut is deep enough."""
        if self.split.is_locked(context) and -self.cut.get_translation(context) >= CUT_GOAL * self.height:
            self.split.Unlock(context)

    def metrics(self, plant: MultibodyPlant, context: Context) -> dict[str, float]:
        """``cut``: fraction of the height cut; ``separation`` of the halves (m)."""
        cut = -self.cut.get_translation(context) / self.height
        separation = self.split.get_translation(context)
        broken = 0.0 if self.split.is_locked(context) else 1.0
        progress = 0.5 * min(1.0, cut / CUT_GOAL) + 0.5 * broken * min(1.0, separation / SPLIT_GOAL)
        return {"cut": cut, "separation": separation, "broken": broken, "progress": progress}

    def keyframes(self, plant: MultibodyPlant, context: Context, tool: ToolSpec) -> list[Waypoint]:
        """Edge above the cut line (blade along y_B), press down through the object, lift."""
        X_WB = self.X_WB(plant, context)
        yaw = self.base_yaw(plant, context)
        R = tool_down(radial_choice([yaw + np.pi / 2, yaw - np.pi / 2], X_WB.translation()))
        top = self.board + self.height
        above = at(X_WB, (0, 0, top + 0.06))
        touch = at(X_WB, (0, 0, top + 0.004))
        deep = at(X_WB, (0, 0, top - 0.85 * self.height))
        frames = [Waypoint(up(above, 0.03), R, 2.0, "approach"), Waypoint(above, R, 0.8, "approach")]
        frames.append(Waypoint(touch, R, 1.0, "approach"))
        frames += line_waypoints(touch, deep, 3, R, 2.0, "cut")
        frames += [Waypoint(deep, R, 0.8, "hold"), Waypoint(above, R, 1.2, "retreat")]
        return frames


@dataclass
class WrenchTask(Task):
    """Turn a square nut on a screw joint with an open-end wrench."""

    name: str = "wrench"
    tool_class: str = "wrench"
    nut_z: float = 0.06
    nut_h: float = 0.016
    pitch: float = 0.004  # m per revolution; positive rotation raises the nut
    turn: float = np.deg2rad(85.0)

    def add_mechanism(self, plant: MultibodyPlant) -> None:
        """A bolt on a block (welded) and a nut on a vertical screw joint."""
        pieces = (box((0.05, 0.05, 0.04), (0, 0, 0.02)), Piece("cylinder", (0.008, 0.06), (0, 0, 0.07)))
        self.bolt = self.add_body(plant, "bolt", pieces, 1.0, rgba=BASE_RGBA, static=True)
        self.weld_to_base(plant, self.bolt)
        self.nut = self.add_body(plant, "nut", (box((NUT_SIZE, NUT_SIZE, self.nut_h), (0, 0, 0)),), 0.05)
        axis = plant.AddFrame(
            FixedOffsetFrame("nut_axis", self.bolt.body_frame(), RigidTransform([0, 0, self.nut_z]))
        )
        screw = ScrewJoint("nut_screw", axis, self.nut.body_frame(), self.pitch, 0.02)
        self.joint = cast(ScrewJoint, plant.AddJoint(screw))

    def filter_collisions(
        self, plant: MultibodyPlant, scene_graph: SceneGraph, tool_body: RigidBody, handle: list[GeometryId]
    ) -> None:
        """The nut is threaded on the bolt."""
        self.exclude_collisions(plant, scene_graph, [self.nut], [self.bolt])
        self.tool_body = tool_body

    def reset_mechanism(self, plant: MultibodyPlant, context: Context, rng: np.random.Generator) -> None:
        """A random nut angle in [-π/4, π/4)."""
        self._tool_yaw: float | None = None  # read on the first metrics call, after the reset
        self._turned = self._turned_by_tool = 0.0
        self._start = float(rng.uniform(-np.pi / 4, np.pi / 4))
        self.joint.set_translation(context, self._start * self.pitch / (2 * np.pi))
        self.joint.set_angular_velocity(context, 0.0)

    def metrics(self, plant: MultibodyPlant, context: Context) -> dict[str, float]:
        """``turned``: clockwise rotation of the nut since reset (rad); ``turned_by_tool``: the part
        of it during which the tool turned clockwise about the vertical as well, summed step by
        step as ``min(Δnut, Δtool)`` over the steps where both turned clockwise (rad); ``progress``:
        the lesser of the two, each over its goal."""
        turned = self._start - self.joint.get_rotation(context)
        R = plant.EvalBodyPoseInWorld(context, self.tool_body).rotation().matrix()
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))  # heading of the tool's x axis (along the handle)
        if self._tool_yaw is not None:
            nut_step, tool_step = turned - self._turned, wrap_angle(self._tool_yaw - yaw)
            self._turned_by_tool += max(0.0, min(nut_step, tool_step))
        self._tool_yaw, self._turned = yaw, turned
        progress = min(turned / TURN_GOAL, self._turned_by_tool / TOOL_TURN_GOAL)
        return {
            "turned": turned,
            "turned_by_tool": self._turned_by_tool,
            "progress": float(np.clip(progress, 0.0, 1.0)),
        }

    def keyframes(self, plant: MultibodyPlant, context: Context, tool: ToolSpec) -> list[Waypoint]:
        """Jaw over the nut (aligned with a face), down around it, an arc about the bolt, up."""
        X_WB = self.X_WB(plant, context)
        centre = at(X_WB, (0, 0, self.nut_z))
        nut_yaw = self.base_yaw(plant, context) + self.joint.get_rotation(context)
        candidates = [nut_yaw + k * np.pi / 2 for k in range(-4, 5)]
        yaw0 = radial_choice(candidates, centre, offset=0.5 * self.turn)
        above = up(centre, 0.05)
        frames = [Waypoint(up(above, 0.03), tool_down(yaw0), 2.0, "approach")]
        frames += [
            Waypoint(above, tool_down(yaw0), 0.8, "approach"),
            Waypoint(centre, tool_down(yaw0), 1.0, "engage"),
        ]
        steps = 6
        for i in range(1, steps + 1):
            frames.append(Waypoint(centre, tool_down(yaw0 - self.turn * i / steps), 0.45, "turn"))
        frames.append(Waypoint(above, tool_down(yaw0 - self.turn), 0.8, "retreat"))
        return frames


TASKS: dict[str, type[Task]] = {
    "hammer": HammerTask,
    "spatula": SpatulaTask,
    "knife": KnifeTask,
    "wrench": WrenchTask,
}


def make_task(name: str) -> Task:
    """A fresh task object by name; raises ``ValueError`` for an unknown task."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose from {tuple(TASKS)}")
    return TASKS[name]()
