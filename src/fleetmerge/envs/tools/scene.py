# mypy: disable-error-code="arg-type, call-overload, operator, return-value, misc"
# (pydrake's generated stubs type arrays as ndarray[float64, ...], which numpy rejects)
"""Build a FLEET-TOOLS scene: Panda, table, a procedurally generated tool in the hand, one task.

The tool is welded to ``panda_hand`` through a ``FixedOffsetFrame`` (the *grasp frame*); its
pose is a context parameter, so every reset can draw a new relative pose without rebuilding the
plant. Optional depth cameras (``RgbdSensor`` with a headless ``RenderEngineVtk``) give the
rendered point clouds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import numpy as np
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    GeometryId,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import FixedOffsetFrame, Frame, ModelInstanceIndex, RigidBody
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from .geometry import add_rigid_body
from .panda import HAND_FRAME, add_panda
from .task_base import Task
from .tasks import make_task
from .toolgen import Piece, ToolSpec, make_tool

TOOL_RGBA = (0.2, 0.35, 0.8, 1.0)
TABLE_RGBA = (0.75, 0.65, 0.5, 1.0)
#: Nominal grasp: tool origin at the Panda's grasp target, tool axes = hand axes.
X_HT_NOMINAL = RigidTransform([0.0, 0.0, 0.105])
RENDERER = "vtk"


@dataclass(frozen=True)
class CameraConfig:
    """A depth camera looking at ``target`` from ``eye`` (world, metres)."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float] = (0.56, 0.0, 0.05)
    width: int = 160
    height: int = 120
    fov_y: float = np.pi / 4


DEFAULT_CAMERAS: tuple[CameraConfig, ...] = (
    CameraConfig(eye=(1.05, 0.45, 0.45)),
    CameraConfig(eye=(1.05, -0.45, 0.45)),
)


@dataclass(frozen=True)
class SceneConfig:
    """What to build: task, tool instance, physics step (s) and cameras (empty: none)."""

    task: str
    tool_instance: int = 0
    time_step: float = 2e-3
    cameras: tuple[CameraConfig, ...] = ()


@dataclass
class Scene:
    """Handles into a built scene."""

    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: SceneGraph
    task: Task
    tool: ToolSpec
    robot: ModelInstanceIndex
    tool_body: RigidBody
    hand_frame: Frame
    grasp_frame: FixedOffsetFrame
    cameras: list[RgbdSensor] = field(default_factory=list)
    camera_poses: list[RigidTransform] = field(default_factory=list)


def sample_grasp(rng: np.random.Generator) -> RigidTransform:
    """A random tool-in-hand pose X_HT around the nominal grasp.

    Slide along the handle ±1.5 cm, ±5 mm along the approach axis, roll about the handle
    ±0.15 rad, pitch ±0.08 rad and yaw ±0.1 rad.
    """
    shift = np.array([rng.uniform(-0.015, 0.015), 0.0, rng.uniform(-0.005, 0.005)])
    R = (
        RotationMatrix.MakeXRotation(rng.uniform(-0.15, 0.15))
        @ RotationMatrix.MakeYRotation(rng.uniform(-0.08, 0.08))
        @ RotationMatrix.MakeZRotation(rng.uniform(-0.1, 0.1))
    )
    return RigidTransform(R, X_HT_NOMINAL.translation() + shift)


def look_at(eye: np.ndarray, target: np.ndarray) -> RigidTransform:
    """Camera pose X_WC (Drake convention: +z forward, +x right, +y down)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    down = np.array([0.0, 0.0, -1.0])
    y = down - down.dot(z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return RigidTransform(RotationMatrix(np.stack([x, y, z], axis=1)), eye)


def _add_table(plant: MultibodyPlant) -> None:
    model = plant.AddModelInstance("table")
    top = (Piece("box", (1.2, 1.0, 0.05), (0.0, 0.0, -0.025)),)
    table = add_rigid_body(plant, model, "table", top, 20.0, TABLE_RGBA, compliant=False)
    plant.WeldFrames(plant.world_frame(), table.body_frame(), RigidTransform([0.4, 0.0, 0.0]))


def _add_tool(plant: MultibodyPlant, tool: ToolSpec) -> tuple[RigidBody, FixedOffsetFrame]:
    model = plant.AddModelInstance("tool")
    body = add_rigid_body(plant, model, tool.name, tool.pieces, tool.mass, TOOL_RGBA)
    hand = plant.GetFrameByName(HAND_FRAME)
    grasp = cast(FixedOffsetFrame, plant.AddFrame(FixedOffsetFrame("tool_grasp", hand, X_HT_NOMINAL)))
    plant.WeldFrames(grasp, body.body_frame())
    plant.set_gravity_enabled(model, False)
    return body, grasp


def _handle_geometries(
    plant: MultibodyPlant, scene_graph: SceneGraph, body: RigidBody, tool: ToolSpec
) -> list[GeometryId]:
    """The collision geometries of the tool's handle pieces (named ``<tool>_c<piece index>``)."""
    inspector = scene_graph.model_inspector()
    ids = plant.GetCollisionGeometriesForBody(body)
    return [g for g in ids if tool.pieces[int(inspector.GetName(g).rsplit("_c", 1)[1])].role == "handle"]


def _add_cameras(
    builder: DiagramBuilder, scene_graph: SceneGraph, configs: tuple[CameraConfig, ...]
) -> tuple[list[RgbdSensor], list[RigidTransform]]:
    sensors, poses = [], []
    for i, cfg in enumerate(configs):
        info = CameraInfo(cfg.width, cfg.height, cfg.fov_y)
        core = RenderCameraCore(RENDERER, info, ClippingRange(0.05, 3.0), RigidTransform())
        X_WC = look_at(np.asarray(cfg.eye, float), np.asarray(cfg.target, float))
        sensor = RgbdSensor(
            scene_graph.world_frame_id(),
            X_WC,
            ColorRenderCamera(core, False),
            DepthRenderCamera(core, DepthRange(0.06, 2.9)),
        )
        sensor.set_name(f"camera_{i}")
        builder.AddSystem(sensor)
        builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
        sensors.append(sensor)
        poses.append(X_WC)
    return sensors, poses


def build_scene(config: SceneConfig) -> Scene:
    """Build and finalise the diagram for ``config``; raises for unknown task or tool."""
    task = make_task(config.task)
    tool = make_tool(task.tool_class, config.tool_instance)
    builder = DiagramBuilder()
    plant_config = MultibodyPlantConfig(time_step=config.time_step, discrete_contact_approximation="sap")
    plant, scene_graph = AddMultibodyPlant(plant_config, builder)
    if config.cameras:
        params = RenderEngineVtkParams(backend="EGL")
        scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(params))
    robot = add_panda(plant)
    _add_table(plant)
    tool_body, grasp = _add_tool(plant, tool)
    task.add(plant)
    plant.Finalize()
    handle = _handle_geometries(plant, scene_graph, tool_body, tool)
    task.filter_collisions(plant, scene_graph, tool_body, handle)
    sensors, poses = _add_cameras(builder, scene_graph, config.cameras)
    diagram = builder.Build()
    hand = plant.GetFrameByName(HAND_FRAME)
    return Scene(diagram, plant, scene_graph, task, tool, robot, tool_body, hand, grasp, sensors, poses)
