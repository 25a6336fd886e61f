# mypy: disable-error-code="arg-type, call-overload, operator, return-value, misc"
# (pydrake's generated stubs type arrays as ndarray[float64, ...], which numpy rejects)
"""Point clouds of the tool and the task object, expressed in the hand frame.

Every cloud is an array ``(num_points, 4)`` of float32: ``x, y, z`` in metres in the hand frame
``panda_hand``, and a mask channel that is ``0`` for tool points and ``1`` for object points.
The first half of the rows are tool points, the second half object points.

Two sources share that layout:

- :class:`SampledCloud` (fast, the default): points sampled once on the convex pieces of each
  body, moved with the bodies' current poses; each call draws a random subset from the env RNG.
- :class:`RenderedCloud`: depth images from Drake ``RgbdSensor`` cameras, unprojected, labelled
  with the rendered label image (one ``RenderLabel`` per body) and resampled to a fixed size.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydrake.geometry import Role, SceneGraphInspector
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import RigidBody
from pydrake.systems.framework import Context
from pydrake.systems.sensors import RgbdSensor

from .geometry import piece_area, sample_surface
from .toolgen import Piece

POOL_SIZE = 2048  # points pre-sampled per body


def _stack(tool: np.ndarray, obj: np.ndarray) -> np.ndarray:
    mask = np.concatenate([np.zeros(len(tool)), np.ones(len(obj))])[:, None]
    return np.concatenate([np.concatenate([tool, obj]), mask], axis=1).astype(np.float32)


def _choose(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of ``points`` (with replacement only if there are fewer); zeros if empty."""
    if len(points) == 0:
        return np.zeros((n, 3))
    idx = rng.choice(len(points), size=n, replace=len(points) < n)
    return points[idx]


class SampledCloud:
    """Geometry-sampled clouds: surface points of each body, posed by the plant."""

    def __init__(
        self,
        tool: tuple[RigidBody, Sequence[Piece]],
        objects: Sequence[tuple[RigidBody, Sequence[Piece]]],
        num_points: int,
    ) -> None:
        rng = np.random.default_rng(0)
        self.num_points = num_points
        self.tool_body, self.tool_pool = tool[0], sample_surface(tool[1], POOL_SIZE, rng)
        areas = np.array([sum(piece_area(p) for p in pieces) for _, pieces in objects])
        counts = np.maximum(1, np.round(POOL_SIZE * areas / areas.sum())).astype(int)
        self.objects = [
            (body, sample_surface(pieces, int(n), rng))
            for (body, pieces), n in zip(objects, counts, strict=True)
        ]

    def __call__(
        self, plant: MultibodyPlant, context: Context, X_WH: RigidTransform, rng: np.random.Generator
    ) -> np.ndarray:
        """The cloud ``(num_points, 4)`` in the hand frame."""
        X_HW = X_WH.inverse()
        half = self.num_points // 2
        tool = _posed(X_HW @ plant.EvalBodyPoseInWorld(context, self.tool_body), self.tool_pool)
        obj = np.concatenate(
            [_posed(X_HW @ plant.EvalBodyPoseInWorld(context, b), pool) for b, pool in self.objects]
        )
        return _stack(_choose(tool, half, rng), _choose(obj, self.num_points - half, rng))


def _posed(X: RigidTransform, points: np.ndarray) -> np.ndarray:
    return points @ X.rotation().matrix().T + X.translation()


class RenderedCloud:
    """Depth-camera clouds: unproject every pixel whose label is the tool or an object body."""

    def __init__(
        self,
        sensors: Sequence[RgbdSensor],
        camera_poses: Sequence[RigidTransform],
        tool_labels: set[int],
        object_labels: set[int],
        num_points: int,
    ) -> None:
        self.sensors, self.poses = list(sensors), list(camera_poses)
        self.tool_labels, self.object_labels = tool_labels, object_labels
        self.num_points = num_points
        info = self.sensors[0].default_depth_render_camera().core().intrinsics()
        u, v = np.meshgrid(np.arange(info.width()), np.arange(info.height()))
        self._rays = np.stack(
            [(u - info.center_x()) / info.focal_x(), (v - info.center_y()) / info.focal_y()], -1
        )

    def camera_points(self, diagram_context: Context, index: int) -> tuple[np.ndarray, np.ndarray]:
        """World points (n, 3) and their labels (n,) seen by camera ``index``."""
        sensor = self.sensors[index]
        context = sensor.GetMyContextFromRoot(diagram_context)
        depth = sensor.depth_image_32F_output_port().Eval(context).data[..., 0]  # type: ignore[attr-defined]
        label = sensor.label_image_output_port().Eval(context).data[..., 0]  # type: ignore[attr-defined]
        valid = np.isfinite(depth) & (depth > 0)
        z = depth[valid]
        rays = self._rays[valid]
        local = np.stack([rays[:, 0] * z, rays[:, 1] * z, z], axis=1)
        return _posed(self.poses[index], local), label[valid]

    def __call__(
        self, diagram_context: Context, X_WH: RigidTransform, rng: np.random.Generator
    ) -> np.ndarray:
        """The cloud ``(num_points, 4)`` in the hand frame from all cameras."""
        points, labels = zip(
            *(self.camera_points(diagram_context, i) for i in range(len(self.sensors))),
            strict=True,
        )
        pts, lab = np.concatenate(points), np.concatenate(labels)
        pts = _posed(X_WH.inverse(), pts)
        tool = pts[np.isin(lab, list(self.tool_labels))]
        obj = pts[np.isin(lab, list(self.object_labels))]
        half = self.num_points // 2
        return _stack(_choose(tool, half, rng), _choose(obj, self.num_points - half, rng))


def body_labels(
    plant: MultibodyPlant, inspector: SceneGraphInspector, bodies: Sequence[RigidBody]
) -> set[int]:
    """Render labels (``("label", "id")`` perception property) of the bodies' visual geometry."""
    labels: set[int] = set()
    for body in bodies:
        frame = plant.GetBodyFrameIdOrThrow(body.index())
        for gid in inspector.GetGeometries(frame, Role.kPerception):
            props = inspector.GetPerceptionProperties(gid)
            labels.add(int(props.GetProperty("label", "id")))
    return labels
