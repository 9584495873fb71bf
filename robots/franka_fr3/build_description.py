"""Writes `fr3_primitives.urdf` (primitive collision geometry) and `robot.json` from the tables below.

Run `python robots/franka_fr3/build_description.py` after editing a table, then
`python experiments/add_robot.py robots/franka_fr3/fr3_primitives.urdf --output robots/franka_fr3` to
refit the collision spheres (a test checks that the committed files are what the script writes).
Where each number comes from is in this folder's README.md.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

# Franka's published modified Denavit-Hartenberg parameters (the FR3 keeps the Panda's kinematics):
# joint i sits at Rx(alpha_{i-1}) Tx(a_{i-1}) Tz(d_i) of link i-1 and turns about its own z axis.
DH_A = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
DH_D = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
DH_ALPHA = (0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2)
FLANGE_OFFSET = 0.107  # flange along link 7's z
HAND_YAW = -math.pi / 4  # the Franka Hand sits at -45 deg about the flange axis
FINGER_OFFSET = 0.0584  # finger joints along the hand's z
TCP_OFFSET = 0.1034  # tool-centre point between the fingertips, along the hand's z
FINGER_TRAVEL, FINGER_VELOCITY, FINGER_FORCE = 0.04, 0.2, 20.0

LINKS = tuple(f"fr3_link{i}" for i in range(8))
JOINTS = tuple(f"fr3_joint{i}" for i in range(1, 8))

# FR3 datasheet ("Robot and interface specifications", joint space).
POSITION_LOWER = (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159)
POSITION_UPPER = (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159)
VELOCITY = (2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26)
ACCELERATION = (10.0,) * 7
JERK = (5000.0,) * 7
TORQUE = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
# The simulated joint impedance gains: libfranka's joint impedance example (as for the Panda).
STIFFNESS = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
DAMPING = (50.0, 50.0, 50.0, 20.0, 20.0, 20.0, 10.0)
# Link masses [kg], approximate (the FR3's are not in its datasheet; these are the Panda's identified
# masses rounded): the controller never reads them, the MJX plant does.
MASS = {"fr3_link0": 2.8, "fr3_link1": 5.0, "fr3_link2": 0.65, "fr3_link3": 3.2, "fr3_link4": 3.6,
        "fr3_link5": 1.2, "fr3_link6": 1.7, "fr3_link7": 0.74, "fr3_hand": 0.73,
        "fr3_leftfinger": 0.015, "fr3_rightfinger": 0.015}

# Collision primitives per link, link frame (origin on the joint axis, z along it):
# (centre, axis, radius, length) cylinders sized by eye around the kinematic skeleton (the joint
# housings are ~0.12 m across); add_robot.py covers them with spheres.
X, Y, Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
GEOMETRY = {
    "fr3_link0": [((0.0, 0.0, 0.08), Z, 0.08, 0.16), ((-0.05, 0.0, 0.05), X, 0.07, 0.1)],
    "fr3_link1": [((0.0, 0.0, -0.09), Z, 0.06, 0.18)],
    "fr3_link2": [((0.0, 0.0, 0.0), Z, 0.06, 0.12), ((0.0, -0.08, 0.0), Y, 0.06, 0.16)],
    "fr3_link3": [((0.0, 0.0, -0.08), Z, 0.06, 0.16), ((0.04, 0.0, 0.0), X, 0.055, 0.08)],
    "fr3_link4": [((0.0, 0.0, 0.0), Z, 0.06, 0.12), ((-0.04, 0.0, 0.0), X, 0.055, 0.08),
                  ((-0.0825, 0.05, 0.0), Y, 0.055, 0.1)],
    "fr3_link5": [((0.0, 0.0, -0.13), Z, 0.06, 0.26)],
    "fr3_link6": [((0.0, 0.0, 0.0), Z, 0.055, 0.1), ((0.044, 0.0, 0.0), X, 0.055, 0.088)],
    "fr3_link7": [((0.0, 0.0, 0.03), Z, 0.05, 0.1)],
    "fr3_hand": [((0.0, 0.0, 0.03), Y, 0.035, 0.18)],
    "fr3_leftfinger": [((0.0, 0.01, 0.025), Z, 0.012, 0.03)],
    "fr3_rightfinger": [((0.0, -0.01, 0.025), Z, 0.012, 0.03)],
}


def _number(value: float) -> str:
    return f"{float(value):.10g}"


def _vector(values) -> str:
    return " ".join(_number(v + 0.0) for v in values)


def _axis_rpy(axis) -> tuple[float, float, float]:
    """URDF rpy that turns a primitive's own z axis onto `axis` (x, y or z)."""
    return {X: (0.0, math.pi / 2, 0.0), Y: (math.pi / 2, 0.0, 0.0), Z: (0.0, 0.0, 0.0)}[tuple(axis)]


def link_inertial(link: str) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass, centre of mass [3], inertia about it [3, 3]) in the link frame: the link's primitives
    as uniform solid cylinders sharing its mass."""
    shapes = GEOMETRY[link]
    volumes = np.array([math.pi * radius**2 * length for _, _, radius, length in shapes])
    parts = MASS[link] * volumes / volumes.sum()
    centres = np.array([centre for centre, _, _, _ in shapes])
    centre = parts @ centres / parts.sum()
    inertia = np.zeros((3, 3))
    for (shape_centre, axis, radius, length), part in zip(shapes, parts):
        axial, transverse = 0.5 * part * radius**2, part * (3 * radius**2 + length**2) / 12
        offset = np.asarray(shape_centre) - centre  # parallel-axis shift to the centre of mass
        inertia += np.diag([axial if a else transverse for a in axis])
        inertia += part * (offset @ offset * np.eye(3) - np.outer(offset, offset))
    return MASS[link], centre, inertia


def _add_link(robot: ElementTree.Element, link: str) -> None:
    element = ElementTree.SubElement(robot, "link", name=link)
    if link not in GEOMETRY:
        return
    mass, centre, inertia = link_inertial(link)
    inertial = ElementTree.SubElement(element, "inertial")
    ElementTree.SubElement(inertial, "origin", xyz=_vector(centre), rpy="0 0 0")
    ElementTree.SubElement(inertial, "mass", value=_number(mass))
    ElementTree.SubElement(inertial, "inertia", ixx=_number(inertia[0, 0]), ixy=_number(inertia[0, 1]),
                           ixz=_number(inertia[0, 2]), iyy=_number(inertia[1, 1]), iyz=_number(inertia[1, 2]),
                           izz=_number(inertia[2, 2]))
    for centre, axis, radius, length in GEOMETRY[link]:
        collision = ElementTree.SubElement(element, "collision")
        ElementTree.SubElement(collision, "origin", xyz=_vector(centre), rpy=_vector(_axis_rpy(axis)))
        geometry = ElementTree.SubElement(collision, "geometry")
        ElementTree.SubElement(geometry, "cylinder", radius=_number(radius), length=_number(length))


def _add_joint(robot, name, kind, parent, child, xyz, rpy, axis=None, limit=None) -> None:
    joint = ElementTree.SubElement(robot, "joint", name=name, type=kind)
    ElementTree.SubElement(joint, "parent", link=parent)
    ElementTree.SubElement(joint, "child", link=child)
    ElementTree.SubElement(joint, "origin", xyz=_vector(xyz), rpy=_vector(rpy))
    if axis is not None:
        ElementTree.SubElement(joint, "axis", xyz=_vector(axis))
    if limit is not None:
        lower, upper, effort, velocity = limit
        ElementTree.SubElement(joint, "limit", lower=_number(lower), upper=_number(upper), effort=_number(effort),
                               velocity=_number(velocity))


def urdf_text() -> str:
    robot = ElementTree.Element("robot", name="franka_fr3")
    # Keep the flange, hand and TCP bodies of their own in MuJoCo (its importer merges fixed links).
    mujoco = ElementTree.SubElement(robot, "mujoco")
    ElementTree.SubElement(mujoco, "compiler", fusestatic="false", discardvisual="false", angle="radian")
    for link in LINKS + ("fr3_link8", "fr3_hand", "fr3_hand_tcp", "fr3_leftfinger", "fr3_rightfinger"):
        _add_link(robot, link)
    for i, joint in enumerate(JOINTS):
        # modified DH: Rx(alpha) Tx(a) Tz(d), the translation (a, 0, 0) + Rx(alpha) (0, 0, d)
        xyz = (DH_A[i], -math.sin(DH_ALPHA[i]) * DH_D[i], math.cos(DH_ALPHA[i]) * DH_D[i])
        limit = (POSITION_LOWER[i], POSITION_UPPER[i], TORQUE[i], VELOCITY[i])
        _add_joint(robot, joint, "revolute", LINKS[i], LINKS[i + 1], np.round(xyz, 10), (DH_ALPHA[i], 0, 0), Z,
                   limit)
    _add_joint(robot, "fr3_joint8", "fixed", "fr3_link7", "fr3_link8", (0, 0, FLANGE_OFFSET), (0, 0, 0))
    _add_joint(robot, "fr3_hand_joint", "fixed", "fr3_link8", "fr3_hand", (0, 0, 0), (0, 0, HAND_YAW))
    _add_joint(robot, "fr3_hand_tcp_joint", "fixed", "fr3_hand", "fr3_hand_tcp", (0, 0, TCP_OFFSET), (0, 0, 0))
    finger_limit = (0.0, FINGER_TRAVEL, FINGER_FORCE, FINGER_VELOCITY)
    _add_joint(robot, "fr3_finger_joint1", "prismatic", "fr3_hand", "fr3_leftfinger", (0, 0, FINGER_OFFSET),
               (0, 0, 0), Y, finger_limit)
    _add_joint(robot, "fr3_finger_joint2", "prismatic", "fr3_hand", "fr3_rightfinger", (0, 0, FINGER_OFFSET),
               (0, 0, 0), (0.0, -1.0, 0.0), finger_limit)
    ElementTree.indent(robot, space="  ")
    comment = "<!-- Written by build_description.py; do not edit by hand. -->\n"
    return '<?xml version="1.0"?>\n' + comment + ElementTree.tostring(robot, encoding="unicode") + "\n"


def robot_document() -> dict:
    """What a URDF has no field for (schema: storm_jax/robot/robot.py). The plant URDF and the spheres
    are written by experiments/add_robot.py from fr3_primitives.urdf, the net by
    train_self_collision.py."""
    return {
        "name": "franka_fr3",
        "urdf": "franka_fr3.urdf",
        "base_link": "fr3_link0",
        "end_effector_link": "fr3_hand_tcp",
        "acceleration_limits": list(ACCELERATION),
        "jerk_limits": list(JERK),
        "configurations": {
            # The Panda's (STORM's) start and ready poses: both inside the FR3's narrower ranges.
            "start": [0.8, 0.3, 0.0, -1.57, 0.0, 1.86, 0.0],
            "ready": [0.0, -0.7853, 0.0, -2.356, 0.0, 1.5707, 0.7853],
        },
        "stiffness": list(STIFFNESS),
        "damping": list(DAMPING),
        "static_links": ["fr3_link0"],
        "collision_spheres": "collision_spheres.json",
        # storm_jax.robot.kinematics.manipulability_scale(chain), the rule add_robot.py applies
        # (tests/test_add_robot_mesh.py checks it is what the rule gives)
        "manipulability_scale": 1.1,
        # Written by experiments/train_self_collision.py --robot franka_fr3.
        "self_collision_net": "self_collision_net.npz",
    }


def _robot_json() -> str:
    return json.dumps(robot_document(), indent=1) + "\n"


DOCUMENTS = {"fr3_primitives.urdf": urdf_text, "robot.json": _robot_json}


def write_documents(folder: Path = HERE) -> list[Path]:
    """Writes every document into `folder`; returns their paths."""
    paths = [folder / name for name in DOCUMENTS]
    for path, text in zip(paths, DOCUMENTS.values()):
        path.write_text(text())
    return paths


if __name__ == "__main__":
    print("wrote", ", ".join(str(path) for path in write_documents()))
