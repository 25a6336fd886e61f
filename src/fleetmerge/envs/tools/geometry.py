# mypy: disable-error-code="arg-type, call-overload, operator, return-value, misc"
# (pydrake's generated stubs type arrays as ndarray[float64, ...], which numpy rejects)
"""Convex pieces as Drake bodies, and points sampled on their surfaces.

Tools and task objects are both described as tuples of :class:`~.toolgen.Piece` in their body
frame; this module registers them with a ``MultibodyPlant`` (collision + visual) and samples
surface points from them for the geometry-sampled point clouds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    Cylinder,
    ProximityProperties,
    Shape,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import (
    ModelInstanceIndex,
    RigidBody,
    RotationalInertia,
    SpatialInertia,
    UnitInertia,
)

from .toolgen import Piece

FRICTION = CoulombFriction(static_friction=0.8, dynamic_friction=0.6)


def piece_shape(piece: Piece) -> Shape:
    """The Drake shape of a piece (box full sizes, or cylinder radius and length)."""
    if piece.shape == "box":
        return Box(*piece.size)
    if piece.shape == "cylinder":
        return Cylinder(*piece.size)
    raise ValueError(f"unknown piece shape {piece.shape!r}")


def piece_pose(piece: Piece) -> RigidTransform:
    """Pose of the piece in its body frame."""
    return RigidTransform(RollPitchYaw(*piece.rpy), np.asarray(piece.translation, float))


POINT_STIFFNESS = 3.0e4  # N/m (only for a point-contact fallback)
DISSIPATION = 1.0  # Hunt-Crossley dissipation, s/m
HYDRO_MODULUS = 2.0e6  # Pa, compliant hydroelastic modulus of moving bodies
RESOLUTION = 0.006  # m, mesh resolution hint for cylinders


def _proximity(compliant: bool) -> ProximityProperties:
    """Hydroelastic contact: point contact between boxes is unusable (objects sink through
    their supports), so moving bodies are compliant and static ones rigid."""
    props = ProximityProperties()
    AddContactMaterial(DISSIPATION, POINT_STIFFNESS, FRICTION, props)
    if compliant:
        AddCompliantHydroelasticProperties(RESOLUTION, HYDRO_MODULUS, props)
    else:
        AddRigidHydroelasticProperties(RESOLUTION, props)
    return props


def _box_inertia(pieces: Sequence[Piece], mass: float) -> SpatialInertia:
    """A solid-box inertia about the origin spanning the pieces' bounding box (a fine
    approximation for these small tools and objects)."""
    lo, hi = bounding_box(pieces)
    size = np.maximum(hi - lo, 1e-3)
    centre = 0.5 * (lo + hi)
    diagonal = np.diag(UnitInertia.SolidBox(*size).CopyToFullMatrix3()) * mass
    return SpatialInertia.MakeFromCentralInertia(mass, centre, RotationalInertia(*diagonal))


def bounding_box(pieces: Sequence[Piece]) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (lo, hi) of the pieces' corners in the body frame."""
    corners = [piece_pose(p).multiply(c) for p in pieces for c in _local_corners(p).T]
    pts = np.array(corners)
    return pts.min(axis=0), pts.max(axis=0)


def _local_corners(piece: Piece) -> np.ndarray:
    if piece.shape == "box":
        half = np.asarray(piece.size) / 2
    else:
        half = np.array([piece.size[0], piece.size[0], piece.size[1] / 2])
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1)
    return signs * half[:, None]


def add_rigid_body(
    plant: MultibodyPlant,
    model: ModelInstanceIndex,
    name: str,
    pieces: Sequence[Piece],
    mass: float,
    rgba: Sequence[float],
    compliant: bool = True,
) -> RigidBody:
    """Add a body made of ``pieces`` with collision and visual geometry.

    ``compliant`` selects compliant hydroelastic contact (moving bodies) or rigid (static).
    """
    body = plant.AddRigidBody(name, model, _box_inertia(pieces, mass))
    for i, piece in enumerate(pieces):
        shape, pose = piece_shape(piece), piece_pose(piece)
        props = _proximity(compliant)
        plant.RegisterCollisionGeometry(body, pose, shape, f"{name}_c{i}", props)
        plant.RegisterVisualGeometry(body, pose, shape, f"{name}_v{i}", np.asarray(rgba))
    return body


def _box_surface(size: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    axis = rng.choice(3, size=n, p=np.repeat(areas, 1) / areas.sum())
    pts = (rng.random((n, 3)) - 0.5) * size
    sign = rng.choice([-1.0, 1.0], size=n)
    pts[np.arange(n), axis] = sign * size[axis] / 2
    return pts


def _cylinder_surface(radius: float, length: float, n: int, rng: np.random.Generator) -> np.ndarray:
    side, cap = 2 * np.pi * radius * length, np.pi * radius**2
    on_side = rng.random(n) < side / (side + 2 * cap)
    theta = rng.uniform(0, 2 * np.pi, n)
    r = np.where(on_side, radius, radius * np.sqrt(rng.random(n)))
    z = np.where(on_side, rng.uniform(-length / 2, length / 2, n), rng.choice([-1, 1], n) * length / 2)
    return np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=1)


def piece_area(piece: Piece) -> float:
    """Surface area of a piece (m²)."""
    if piece.shape == "box":
        x, y, z = piece.size
        return 2 * (x * y + y * z + x * z)
    radius, length = piece.size
    return 2 * np.pi * radius * (radius + length)


def sample_surface(pieces: Sequence[Piece], n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points (n, 3) on the pieces' surfaces in the body frame, area-weighted."""
    areas = np.array([piece_area(p) for p in pieces])
    counts = rng.multinomial(n, areas / areas.sum())
    chunks = []
    for piece, count in zip(pieces, counts, strict=True):
        if piece.shape == "box":
            local = _box_surface(np.asarray(piece.size), count, rng)
        else:
            local = _cylinder_surface(piece.size[0], piece.size[1], count, rng)
        pose = piece_pose(piece)
        chunks.append(local @ pose.rotation().matrix().T + pose.translation())
    return np.concatenate(chunks, axis=0)
