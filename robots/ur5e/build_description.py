"""Writes `ur5e_primitives.urdf` (primitive collision geometry) and `robot.json` from the tables below.

Run `python robots/ur5e/build_description.py` after editing a table, then
`python experiments/add_robot.py robots/ur5e/ur5e_primitives.urdf --output robots/ur5e` to refit the
collision spheres (a test checks that the committed files are what the two commands write).
Where each number comes from is in this folder's README.md.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

# Universal Robots' published standard Denavit-Hartenberg parameters of the UR5e, joint i:
# T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

LINKS = ("base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
         "wrist_3_link")
JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
          "wrist_3_joint")
FLANGE = "tool0"

# Position limits: +-2 pi, except the elbow at +-pi (beyond it the forearm folds into the upper arm).
POSITION_LIMIT = (2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
VELOCITY = (math.pi,) * 6  # 180 deg/s every joint (datasheet)
TORQUE = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # joint sizes 3, 3, 3, 1, 1, 1
# Published link masses [kg] and centres of mass [m] in the DH frame of each link (frame i).
MASS = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
CENTRE_OF_MASS = ((0.0, -0.02561, 0.00193), (0.2125, 0.0, 0.11336), (0.15, 0.0, 0.0265),
                  (0.0, -0.0018, 0.01634), (0.0, 0.0018, 0.01634), (0.0, 0.0, -0.001159))
BASE_MASS = 4.0  # not published; the base is bolted down, so it only matters to nothing moving

# The simulated joint impedance gains (UR publishes none): the Panda's example gains by joint
# size, stiff base/shoulder/elbow, soft wrists.
STIFFNESS = (600.0, 600.0, 600.0, 150.0, 150.0, 50.0)
DAMPING = (50.0, 50.0, 50.0, 20.0, 20.0, 10.0)

# Collision primitives per link, in the URDF link frame (origin on joint i's axis, z along it; the
# DH frame i-1 turned by q_i): ("cylinder", centre, axis, radius, length). Sized from the datasheet's drawing (footprint 149 mm,
# joint housings ~120 mm / ~90 mm), rounded; the tubes sit on the published joint offsets.
X, Y, Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
GEOMETRY = {
    "base_link": [("cylinder", (0.0, 0.0, 0.0425), Z, 0.075, 0.085)],
    "shoulder_link": [("cylinder", (0.0, 0.0, 0.15375), Z, 0.06, 0.1375),
                      ("cylinder", (0.0, -0.035, 0.1625), Y, 0.06, 0.07)],
    "upper_arm_link": [("cylinder", (0.0, 0.0, 0.13), Z, 0.06, 0.12),
                       ("cylinder", (-0.2125, 0.0, 0.138), X, 0.043, 0.37),
                       ("cylinder", (-0.425, 0.0, 0.12), Z, 0.055, 0.12)],
    "forearm_link": [("cylinder", (0.0, 0.0, 0.02), Z, 0.05, 0.08),
                     ("cylinder", (-0.196, 0.0, 0.007), X, 0.038, 0.3),
                     ("cylinder", (-0.3922, 0.0, 0.03), Z, 0.045, 0.09)],
    "wrist_1_link": [("cylinder", (0.0, 0.0, 0.11), Z, 0.045, 0.07),
                     ("cylinder", (0.0, -0.04, 0.1333), Y, 0.045, 0.08)],
    "wrist_2_link": [("cylinder", (0.0, 0.0, 0.07), Z, 0.045, 0.06),
                     ("cylinder", (0.0, 0.03, 0.0997), Y, 0.045, 0.06)],
    "wrist_3_link": [("cylinder", (0.0, 0.0, 0.075), Z, 0.0375, 0.05)],
}


def dh_transform(index: int) -> np.ndarray:
    """Tz(d_i) Tx(a_i) Rx(alpha_i) of joint `index` (0-based): link i's frame -> DH frame i."""
    c, s = math.cos(DH_ALPHA[index]), math.sin(DH_ALPHA[index])
    out = np.eye(4)
    out[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    out[:3, 3] = (DH_A[index], 0.0, DH_D[index])
    return out


def _number(value: float) -> str:
    return f"{float(value):.10g}"


def _vector(values) -> str:
    return " ".join(_number(v) for v in values)


def _axis_rpy(axis) -> tuple[float, float, float]:
    """URDF rpy that turns a primitive's own z axis onto `axis` (x, y or z)."""
    return {X: (0.0, math.pi / 2, 0.0), Y: (math.pi / 2, 0.0, 0.0), Z: (0.0, 0.0, 0.0)}[tuple(axis)]


def _cylinder_inertia(mass: float, radius: float, length: float, axis) -> np.ndarray:
    axial = 0.5 * mass * radius**2
    transverse = mass * (3 * radius**2 + length**2) / 12
    return np.diag([axial if a else transverse for a in axis])


def link_inertial(link: str) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass, centre of mass [3], inertia about it [3, 3]) in the link frame: the published mass and
    centre of mass; the inertia of the link's primitives as uniform solids of that mass."""
    shapes = GEOMETRY[link]
    volumes = np.array([math.pi * radius**2 * length for _, _, _, radius, length in shapes])
    if link == "base_link":
        mass, centre = BASE_MASS, np.array(shapes[0][1])
    else:
        index = LINKS.index(link) - 1
        mass = MASS[index]
        centre = (dh_transform(index) @ np.append(CENTRE_OF_MASS[index], 1.0))[:3]
    inertia = np.zeros((3, 3))
    for (_, shape_centre, axis, radius, length), volume in zip(shapes, volumes):
        part = mass * volume / volumes.sum()
        offset = np.asarray(shape_centre) - centre  # parallel-axis shift to the centre of mass
        inertia += _cylinder_inertia(part, radius, length, axis) + part * (offset @ offset * np.eye(3)
                                                                          - np.outer(offset, offset))
    return mass, centre, inertia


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
    for _, centre, axis, radius, length in GEOMETRY[link]:
        collision = ElementTree.SubElement(element, "collision")
        ElementTree.SubElement(collision, "origin", xyz=_vector(centre), rpy=_vector(_axis_rpy(axis)))
        geometry = ElementTree.SubElement(collision, "geometry")
        ElementTree.SubElement(geometry, "cylinder", radius=_number(radius), length=_number(length))


def _add_joint(robot, name, kind, parent, child, origin: np.ndarray, limit=None) -> None:
    joint = ElementTree.SubElement(robot, "joint", name=name, type=kind)
    ElementTree.SubElement(joint, "parent", link=parent)
    ElementTree.SubElement(joint, "child", link=child)
    rotation = origin[:3, :3]
    # every DH twist here is a rotation about x only, so rpy is (roll, 0, 0)
    roll = math.atan2(rotation[2, 1], rotation[1, 1])
    ElementTree.SubElement(joint, "origin", xyz=_vector(origin[:3, 3] + 0.0), rpy=_vector((roll, 0.0, 0.0)))
    if limit is not None:
        ElementTree.SubElement(joint, "axis", xyz="0 0 1")
        lower, upper, effort, velocity = limit
        ElementTree.SubElement(joint, "limit", lower=_number(lower), upper=_number(upper), effort=_number(effort),
                               velocity=_number(velocity))


def urdf_text() -> str:
    robot = ElementTree.Element("robot", name="ur5e")
    # Keep the flange a body of its own in MuJoCo (its importer merges fixed-joint links otherwise).
    mujoco = ElementTree.SubElement(robot, "mujoco")
    ElementTree.SubElement(mujoco, "compiler", fusestatic="false", discardvisual="false", angle="radian")
    for link in LINKS + (FLANGE,):
        _add_link(robot, link)
    for i, joint in enumerate(JOINTS):
        # Joint i turns link i about its z axis; it sits where DH frame i-1 is, i.e. at link i-1's
        # Tz(d) Tx(a) Rx(alpha) (identity for the first joint).
        origin = np.eye(4) if i == 0 else dh_transform(i - 1)
        limit = (-POSITION_LIMIT[i], POSITION_LIMIT[i], TORQUE[i], VELOCITY[i])
        _add_joint(robot, joint, "revolute", LINKS[i], LINKS[i + 1], origin, limit)
    _add_joint(robot, "flange_joint", "fixed", LINKS[-1], FLANGE, dh_transform(5))
    ElementTree.indent(robot, space="  ")
    comment = "<!-- Written by build_description.py; do not edit by hand. -->\n"
    return '<?xml version="1.0"?>\n' + comment + ElementTree.tostring(robot, encoding="unicode") + "\n"


def robot_document() -> dict:
    """What a URDF has no field for (schema: storm_jax/robot/robot.py). The plant URDF and the spheres
    are written by experiments/add_robot.py from ur5e.urdf, the net by train_self_collision.py."""
    return {
        "name": "ur5e",
        "urdf": "ur5e.urdf",
        "base_link": "base_link",
        "end_effector_link": FLANGE,
        "configurations": {
            # Upper arm raised 69 degrees, elbow bent 80, the flange pointing straight down 0.64 m in
            # front of the base: manipulability 0.105 (the Panda's start: 0.098), collision free.
            "start": [0.0, -1.2, 1.4, -1.7708, -1.5708, 0.0],
        },
        "stiffness": list(STIFFNESS),
        "damping": list(DAMPING),
        "static_links": ["base_link"],
        "collision_spheres": "collision_spheres.json",
        # storm_jax.robot.kinematics.manipulability_scale(chain), the rule add_robot.py applies
        # (tests/test_add_robot_mesh.py checks it is what the rule gives)
        "manipulability_scale": 0.49,
        # Written by experiments/train_self_collision.py --robot ur5e.
        "self_collision_net": "self_collision_net.npz",
    }


def _robot_json() -> str:
    return json.dumps(robot_document(), indent=1) + "\n"


DOCUMENTS = {"ur5e_primitives.urdf": urdf_text, "robot.json": _robot_json}


def write_documents(folder: Path = HERE) -> list[Path]:
    """Writes every document into `folder`; returns their paths."""
    paths = [folder / name for name in DOCUMENTS]
    for path, text in zip(paths, DOCUMENTS.values()):
        path.write_text(text())
    return paths


if __name__ == "__main__":
    print("wrote", ", ".join(str(path) for path in write_documents()))
