"""Procedurally generated tools: hammers, spatulas, knives and wrenches.

Every tool is a rigid body made of convex pieces (boxes and cylinders), expressed in the tool
frame T:

- origin at the grasp point on the handle (the point held between the Panda's fingers);
- ``+x`` along the handle, towards the working head;
- ``+z`` the working direction (hammer face normal, spatula blade normal, knife edge, the
  wrench's jaw plane normal); in the nominal grasp it is the hand's approach axis, pointing down
  when the gripper points down;
- ``+y = z × x``.

Each tool carries three keypoints in T: ``head`` (the functional point: hammer face centre,
spatula blade centre, knife edge midpoint, wrench jaw centre), ``tail`` (the end of the handle)
and ``side`` (a point beside the head along ``+y``, fixing the lateral axis). Instances of a
class differ in their dimensions; they are drawn from a fixed seed per (class, instance), so
instance ``k`` is the same tool on every machine. This module needs only numpy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

TOOL_CLASSES: tuple[str, ...] = ("hammer", "spatula", "knife", "wrench")
#: Instances per tool class (valid ``tool_instance`` values are ``0 .. NUM_INSTANCES - 1``).
NUM_INSTANCES = 5
HANDLE_BACK = 0.04  # handle length behind the grasp point (m)
HANDLE_WIDTH = 0.022  # handle cross-section along y_T and z_T (m)

#: Fixed size of the square wrench nut (m); jaws are generated to fit it.
NUT_SIZE = 0.032


class UnknownToolError(ValueError):
    """Raised for a tool class or instance that does not exist."""


@dataclass(frozen=True)
class Piece:
    """One convex collision/visual piece of a tool, posed in the tool frame.

    ``size`` is (x, y, z) full lengths for a box and (radius, length along local z) for a
    cylinder; ``rpy`` are roll-pitch-yaw angles (radians) of the piece in T.
    """

    shape: Literal["box", "cylinder"]
    size: tuple[float, ...]
    translation: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    role: Literal["handle", "head"] = "head"


@dataclass(frozen=True)
class ToolSpec:
    """A generated tool: its pieces, keypoints (tool frame, metres) and mass (kg)."""

    tool_class: str
    instance: int
    pieces: tuple[Piece, ...]
    keypoints: dict[str, np.ndarray] = field(hash=False)
    mass: float
    params: dict[str, float] = field(hash=False)

    @property
    def name(self) -> str:
        """Stable name, e.g. ``wrench_2``."""
        return f"{self.tool_class}_{self.instance}"


def _check(tool_class: str, instance: int) -> None:
    if tool_class not in TOOL_CLASSES:
        raise UnknownToolError(f"unknown tool class {tool_class!r}; choose from {TOOL_CLASSES}")
    if not 0 <= int(instance) < NUM_INSTANCES or int(instance) != instance:
        raise UnknownToolError(
            f"tool instance {instance!r} of {tool_class!r} does not exist; "
            f"valid instances are 0..{NUM_INSTANCES - 1}"
        )


def _draw(tool_class: str, instance: int, ranges: dict[str, tuple[float, float]]) -> dict:
    """Dimensions of one instance: instance 0 takes the range midpoints, others a fixed draw."""
    rng = np.random.default_rng([TOOL_CLASSES.index(tool_class), instance, 7])
    if instance == 0:
        return {k: 0.5 * (lo + hi) for k, (lo, hi) in ranges.items()}
    return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in ranges.items()}


def _handle(length: float) -> Piece:
    centre = 0.5 * (length - HANDLE_BACK)
    return Piece("box", (length + HANDLE_BACK, HANDLE_WIDTH, HANDLE_WIDTH), (centre, 0, 0), role="handle")


def _keypoints(head: Sequence[float], side_offset: float) -> dict[str, np.ndarray]:
    return {
        "head": np.asarray(head, float),
        "tail": np.array([-HANDLE_BACK, 0.0, 0.0]),
        "side": np.asarray(head, float) + np.array([0.0, side_offset, 0.0]),
    }


def _hammer(p: dict) -> tuple[tuple[Piece, ...], dict[str, np.ndarray]]:
    """A handle with a box head across its end; the striking face looks along +z_T."""
    x = p["handle"] + 0.5 * p["head_x"]
    z_centre = p["face"] - 0.5 * p["head_z"]
    head = Piece("box", (p["head_x"], p["head_y"], p["head_z"]), (x, 0, z_centre))
    return (_handle(p["handle"]), head), _keypoints([x, 0, p["face"]], 0.5 * p["head_y"])


def _spatula(p: dict) -> tuple[tuple[Piece, ...], dict[str, np.ndarray]]:
    """A handle with a thin flat blade continuing it; head = blade centre."""
    x = p["handle"] + 0.5 * p["blade_x"]
    blade = Piece("box", (p["blade_x"], p["blade_y"], p["thickness"]), (x, 0, 0))
    keypoints = _keypoints([x, 0, 0], 0.5 * p["blade_y"])
    keypoints["tip"] = np.array([p["handle"] + p["blade_x"], 0.0, 0.0])
    return (_handle(p["handle"]), blade), keypoints


def _knife(p: dict) -> tuple[tuple[Piece, ...], dict[str, np.ndarray]]:
    """A handle with a thin blade below it (along +z_T); head = midpoint of the edge."""
    x = p["handle"] + 0.5 * p["blade_x"]
    z_top = -0.5 * HANDLE_WIDTH
    blade_z = p["blade_z"] - z_top
    blade = Piece("box", (p["blade_x"], p["thickness"], blade_z), (x, 0, z_top + 0.5 * blade_z))
    return (_handle(p["handle"]), blade), _keypoints([x, 0, p["blade_z"]], 0.5 * p["thickness"])


def _wrench(p: dict) -> tuple[tuple[Piece, ...], dict[str, np.ndarray]]:
    """An open-end wrench: a bridge at the handle end and two prongs along +x_T."""
    gap, prong_w, prong_l = NUT_SIZE + p["clearance"], p["prong_w"], p["prong_l"]
    bridge_x = p["handle"] + 0.5 * prong_w
    bridge = Piece("box", (prong_w, gap + 2 * prong_w, HANDLE_WIDTH * 0.7), (bridge_x, 0, 0))
    prong_x = p["handle"] + prong_w + 0.5 * prong_l
    y = 0.5 * (gap + prong_w)
    size = (prong_l, prong_w, HANDLE_WIDTH * 0.7)
    prongs = (Piece("box", size, (prong_x, y, 0)), Piece("box", size, (prong_x, -y, 0)))
    head = [p["handle"] + prong_w + 0.5 * NUT_SIZE + 0.5 * p["clearance"], 0, 0]
    return (_handle(p["handle"]), bridge, *prongs), _keypoints(head, 0.5 * gap)


_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "hammer": {
        "handle": (0.10, 0.15),
        "head_x": (0.025, 0.035),
        "head_y": (0.025, 0.04),
        "head_z": (0.07, 0.10),
        "face": (0.035, 0.05),
    },
    "spatula": {
        "handle": (0.09, 0.13),
        "blade_x": (0.07, 0.10),
        "blade_y": (0.045, 0.060),
        "thickness": (0.004, 0.006),
    },
    "knife": {
        "handle": (0.08, 0.12),
        "blade_x": (0.08, 0.12),
        "blade_z": (0.035, 0.05),
        "thickness": (0.002, 0.004),
    },
    "wrench": {
        "handle": (0.10, 0.15),
        "clearance": (0.006, 0.010),
        "prong_w": (0.010, 0.014),
        "prong_l": (0.035, 0.045),
    },
}
_BUILDERS = {"hammer": _hammer, "spatula": _spatula, "knife": _knife, "wrench": _wrench}
_MASS = {"hammer": 0.5, "spatula": 0.2, "knife": 0.2, "wrench": 0.3}


def make_tool(tool_class: str, instance: int) -> ToolSpec:
    """Generate instance ``instance`` of ``tool_class``; raises :class:`UnknownToolError`."""
    _check(tool_class, instance)
    params = _draw(tool_class, int(instance), _RANGES[tool_class])
    pieces, keypoints = _BUILDERS[tool_class](params)
    return ToolSpec(tool_class, int(instance), pieces, keypoints, _MASS[tool_class], params)
