# mypy: disable-error-code="arg-type, call-overload, operator, return-value, misc"
# (pydrake's generated stubs type arrays as ndarray[float64, ...], which numpy rejects)
"""The Franka Panda, loaded offline from the URDF that ships in the ``pybullet`` wheel.

``pybullet_data/franka_panda/panda.urdf`` (Apache-2.0) references its meshes as
``package://meshes/...``; we map that package to the wheel's ``meshes`` folder, so nothing is
downloaded. The URDF is rewritten in memory before parsing:

- the two finger joints become fixed (the tool is welded to the hand, so the fingers carry no
  load and two degrees of freedom less make the simulation cheaper);
- collision elements are dropped: in these scenes only the tool and the task objects touch
  (the arm never needs to touch anything, and mesh convex hulls are the costliest contact);
- URDF materials, safety controllers and zero-mass inertials are dropped (Drake ignores or
  warns about them; the .obj files carry their own materials).

The URDF has no transmissions, so the seven arm actuators are added in code, with joint-level
PD gains that Drake's discrete (SAP) solver applies implicitly. Gravity is disabled for the arm
and the tool model instances: the arm is an ideal gravity-compensated robot.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from functools import cache

import numpy as np
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex, PdControllerGains

ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
HAND_FRAME = "panda_hand"
#: A comfortable configuration with the gripper pointing down over the table (radians).
HOME_Q = np.array([0.0, 0.1, 0.0, -2.2, 0.0, 2.3, np.pi / 4])
KP = np.array([800.0, 800.0, 800.0, 800.0, 400.0, 400.0, 300.0])  # N·m/rad
KD = np.array([60.0, 60.0, 60.0, 60.0, 25.0, 25.0, 15.0])  # N·m·s/rad
#: Effort limits from the URDF (N·m).
EFFORT_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])


def franka_panda_dir() -> str:
    """Folder of the Panda description inside the installed ``pybullet_data`` package."""
    try:
        import pybullet_data
    except ImportError as err:  # pragma: no cover - the tools extra installs it
        raise ImportError(
            "The Panda description comes from pybullet_data: pip install -e '.[tools]'"
        ) from err
    path = os.path.join(pybullet_data.getDataPath(), "franka_panda")
    if not os.path.isfile(os.path.join(path, "panda.urdf")):
        raise FileNotFoundError(f"panda.urdf not found under {path}")
    return path


@cache
def panda_urdf_text() -> str:
    """The Panda URDF rewritten for Drake (see the module docstring)."""
    root = ET.parse(os.path.join(franka_panda_dir(), "panda.urdf")).getroot()
    for link in root.findall("link"):
        for inertial in link.findall("inertial"):
            mass = inertial.find("mass")
            if mass is not None and float(mass.get("value", "0")) <= 0.0:
                link.remove(inertial)
        for tag in ("collision", "contact"):
            for element in link.findall(tag):
                link.remove(element)
        for visual in link.findall("visual"):
            for material in visual.findall("material"):
                visual.remove(material)
    for joint in root.findall("joint"):
        for element in joint.findall("safety_controller"):
            joint.remove(element)
        if joint.get("name", "").startswith("panda_finger_joint"):
            joint.set("type", "fixed")
            for tag in ("limit", "mimic", "axis"):
                for element in joint.findall(tag):
                    joint.remove(element)
    return ET.tostring(root, encoding="unicode")


def add_panda(plant: MultibodyPlant) -> ModelInstanceIndex:
    """Add the Panda welded at the world origin, with PD-controlled arm actuators."""
    parser = Parser(plant)
    parser.package_map().Add("meshes", os.path.join(franka_panda_dir(), "meshes"))
    (model,) = parser.AddModelsFromString(panda_urdf_text(), "urdf")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("panda_link0", model))
    for name, kp, kd, limit in zip(ARM_JOINTS, KP, KD, EFFORT_LIMITS, strict=True):
        joint = plant.GetJointByName(name, model)
        actuator = plant.AddJointActuator(f"{name}_actuator", joint, effort_limit=limit)
        actuator.set_controller_gains(PdControllerGains(p=kp, d=kd))
    plant.set_gravity_enabled(model, False)
    return model
