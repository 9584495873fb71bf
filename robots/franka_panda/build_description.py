"""Writes `panda.urdf`, `collision_spheres.json` and `robot.json` from the parameter tables below.

Run `python robots/franka_panda/build_description.py` after editing a table; a test checks that the
committed files are what this script writes. Where each number comes from is in this folder's
README.md.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

HERE = Path(__file__).resolve().parent

# Kinematics: Franka's published modified-DH parameters, written as URDF joint origins
# (xyz, rpy); each revolute joint turns about its own z axis.
ARM_JOINTS = [
    # name, parent, child, xyz, rpy
    ("panda_joint1", "panda_link0", "panda_link1", (0, 0, 0.333), (0, 0, 0)),
    ("panda_joint2", "panda_link1", "panda_link2", (0, 0, 0), (-math.pi / 2, 0, 0)),
    ("panda_joint3", "panda_link2", "panda_link3", (0, -0.316, 0), (math.pi / 2, 0, 0)),
    ("panda_joint4", "panda_link3", "panda_link4", (0.0825, 0, 0), (math.pi / 2, 0, 0)),
    ("panda_joint5", "panda_link4", "panda_link5", (-0.0825, 0.384, 0), (-math.pi / 2, 0, 0)),
    ("panda_joint6", "panda_link5", "panda_link6", (0, 0, 0), (math.pi / 2, 0, 0)),
    ("panda_joint7", "panda_link6", "panda_link7", (0.088, 0, 0), (math.pi / 2, 0, 0)),
]

# Datasheet limits per joint (Franka "Robot and interface specifications", joint space).
POSITION_LOWER = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
POSITION_UPPER = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
VELOCITY = [2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100]
ACCELERATION = [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]
JERK = [7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]
TORQUE = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]
# The simulated joint impedance controller's gains: Franka's joint impedance example (libfranka
# examples, joint_impedance_control), stiffness [Nm/rad] and damping [Nm s/rad]. Stiff shoulder and
# elbow joints, soft wrist joints.
STIFFNESS = [600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0]
DAMPING = [50.0, 50.0, 50.0, 20.0, 20.0, 20.0, 10.0]

# Identified inertial parameters (Gaz et al., IEEE RA-L 2019): mass [kg], centre of mass [m],
# inertia about the centre of mass (ixx, ixy, ixz, iyy, iyz, izz) [kg m^2].
INERTIALS = {
    "panda_link0": (2.814271, (-0.025566, -2.88e-05, 0.057332),
                    (0.0075, -1.0e-06, 0.0004, 0.0102, 0.0, 0.0096)),
    "panda_link1": (4.970684, (0.003875, 0.002081, -0.04762),
                    (0.70337, -0.000139, 0.006772, 0.70661, 0.019169, 0.009117)),
    "panda_link2": (0.646926, (-0.003141, -0.02872, 0.003495),
                    (0.007962, -0.003925, 0.010254, 0.02811, 0.000704, 0.025995)),
    "panda_link3": (3.228604, (0.027518, 0.039252, -0.066502),
                    (0.037242, -0.004761, -0.011396, 0.036155, -0.012805, 0.01083)),
    "panda_link4": (3.587895, (-0.05317, 0.104419, 0.027454),
                    (0.025853, 0.007796, -0.001332, 0.019552, 0.008641, 0.028323)),
    "panda_link5": (1.225946, (-0.011953, 0.041065, -0.038437),
                    (0.035549, -0.002117, -0.004037, 0.029474, 0.000229, 0.008627)),
    "panda_link6": (1.666555, (0.060149, -0.014117, -0.010517),
                    (0.001964, 0.000109, -0.001158, 0.004354, 0.000341, 0.005433)),
    "panda_link7": (0.735522, (0.010517, -0.004252, 0.061597),
                    (0.012516, -0.000428, -0.001196, 0.010027, -0.000741, 0.004815)),
    "panda_hand": (0.73, (-0.01, 0.0, 0.03), (0.001, 0.0, 0.0, 0.0025, 0.0, 0.0017)),
    "panda_leftfinger": (0.015, (0.0, 0.0, 0.0), (2.375e-06, 0.0, 0.0, 2.375e-06, 0.0, 7.5e-07)),
    "panda_rightfinger": (0.015, (0.0, 0.0, 0.0), (2.375e-06, 0.0, 0.0, 2.375e-06, 0.0, 7.5e-07)),
}

FLANGE_OFFSET = 0.107  # flange along link7 z
HAND_YAW = -math.pi / 4  # hand mounted at -45 deg about the flange axis
FINGER_OFFSET = 0.0584  # finger joints along the hand z
TCP_OFFSET = 0.1034  # tool-centre point between the fingertips, along the hand z
FINGER_TRAVEL = 0.04
FINGER_VELOCITY = 0.2
FINGER_FORCE = 20.0

# Collision capsules fitted by hand around the links (link frame): (start, end, radius).
# They are cut into spheres for the controller's collision costs and the simulator.
CAPSULES = {
    "panda_link0": [((0.0, 0.0, 0.05), (0.0, 0.0, 0.15), 0.08), ((-0.09, 0.0, 0.05), (0.0, 0.0, 0.05), 0.07)],
    "panda_link1": [((0.0, 0.0, -0.18), (0.0, 0.0, 0.0), 0.06)],
    "panda_link2": [((0.0, 0.0, -0.05), (0.0, 0.0, 0.05), 0.06), ((0.0, 0.0, 0.0), (0.0, -0.16, 0.0), 0.06)],
    "panda_link3": [((0.0, 0.0, -0.16), (0.0, 0.0, 0.0), 0.06), ((0.0, 0.0, 0.0), (0.0825, 0.0, 0.0), 0.055)],
    "panda_link4": [((0.0, 0.0, -0.05), (0.0, 0.0, 0.05), 0.06), ((0.0, 0.0, 0.0), (-0.0825, 0.1, 0.0), 0.055)],
    "panda_link5": [((0.0, 0.0, -0.26), (0.0, 0.0, 0.0), 0.06)],
    "panda_link6": [((0.0, 0.0, 0.0), (0.088, 0.0, 0.0), 0.055)],
    "panda_link7": [((0.0, 0.0, -0.02), (0.0, 0.0, 0.08), 0.05)],
    "panda_hand": [((0.0, -0.08, 0.03), (0.0, 0.08, 0.03), 0.035)],
    "panda_leftfinger": [((0.0, 0.01, 0.01), (0.0, 0.01, 0.04), 0.012)],
    "panda_rightfinger": [((0.0, -0.01, 0.01), (0.0, -0.01, 0.04), 0.012)],
}
# Spheres are spaced at most this fraction of their radius apart, so the surface between two
# neighbours sags by under 5% of the radius.
SPHERE_SPACING = 0.6
# Link pairs whose spheres overlap by construction (neighbours across a joint): a self-collision
# check skips them.
ADJACENT_PAIRS = [
    ("panda_link0", "panda_link1"), ("panda_link1", "panda_link2"), ("panda_link2", "panda_link3"),
    ("panda_link3", "panda_link4"), ("panda_link4", "panda_link5"), ("panda_link5", "panda_link6"),
    ("panda_link6", "panda_link7"), ("panda_link7", "panda_hand"), ("panda_hand", "panda_leftfinger"),
    ("panda_hand", "panda_rightfinger"), ("panda_leftfinger", "panda_rightfinger"),
    ("panda_link5", "panda_link7"), ("panda_link6", "panda_hand"),
    ("panda_link0", "panda_link2"), ("panda_link1", "panda_link3"),
]


def capsule_spheres(start, end, radius):
    length = math.dist(start, end)
    count = max(1, math.ceil(length / (SPHERE_SPACING * radius))) + 1
    return [
        [round(start[i] + (end[i] - start[i]) * k / (count - 1), 5) for i in range(3)] + [radius]
        for k in range(count)
    ]


def link_spheres():
    return {link: [s for cap in caps for s in capsule_spheres(*cap)] for link, caps in CAPSULES.items()}


def _fmt(values):
    return " ".join(f"{v:.10g}" for v in values)


def _inertial(link):
    mass, com, (ixx, ixy, ixz, iyy, iyz, izz) = INERTIALS[link]
    return (
        f'    <inertial>\n      <origin xyz="{_fmt(com)}" rpy="0 0 0"/>\n      <mass value="{mass}"/>\n'
        f'      <inertia ixx="{ixx}" ixy="{ixy}" ixz="{ixz}" iyy="{iyy}" iyz="{iyz}" izz="{izz}"/>\n'
        f"    </inertial>\n"
    )


def _link(name, spheres):
    body = _inertial(name) if name in INERTIALS else ""
    for x, y, z, r in spheres:
        body += (
            f'    <collision>\n      <origin xyz="{_fmt((x, y, z))}" rpy="0 0 0"/>\n'
            f'      <geometry><sphere radius="{r}"/></geometry>\n    </collision>\n'
        )
    return f'  <link name="{name}">\n{body}  </link>\n'


def _joint(name, kind, parent, child, xyz, rpy, axis=None, limit=None):
    text = f'  <joint name="{name}" type="{kind}">\n    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
    text += f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n'
    if axis is not None:
        text += f'    <axis xyz="{_fmt(axis)}"/>\n'
    if limit is not None:
        lower, upper, effort, velocity = limit
        text += f'    <limit lower="{lower}" upper="{upper}" effort="{effort}" velocity="{velocity}"/>\n'
    return text + "  </joint>\n"


def urdf_text():
    spheres = link_spheres()
    links = ["panda_link0"] + [j[2] for j in ARM_JOINTS] + ["panda_link8", "panda_hand", "panda_tcp",
                                                           "panda_leftfinger", "panda_rightfinger"]
    out = ['<?xml version="1.0"?>\n', "<!-- Written by build_description.py; do not edit by hand. -->\n",
           '<robot name="franka_panda">\n',
           # MuJoCo's URDF importer would merge fixed-joint links (flange, hand, tcp) into their
           # parents; keep them as bodies so their frames can be compared one to one.
           '  <mujoco>\n    <compiler fusestatic="false" discardvisual="false" angle="radian"/>\n  </mujoco>\n']
    out += [_link(name, spheres.get(name, [])) for name in links]
    for i, (name, parent, child, xyz, rpy) in enumerate(ARM_JOINTS):
        out.append(_joint(name, "revolute", parent, child, xyz, rpy, (0, 0, 1),
                          (POSITION_LOWER[i], POSITION_UPPER[i], TORQUE[i], VELOCITY[i])))
    out.append(_joint("panda_joint8", "fixed", "panda_link7", "panda_link8", (0, 0, FLANGE_OFFSET), (0, 0, 0)))
    out.append(_joint("panda_hand_joint", "fixed", "panda_link8", "panda_hand", (0, 0, 0), (0, 0, HAND_YAW)))
    out.append(_joint("panda_tcp_joint", "fixed", "panda_hand", "panda_tcp", (0, 0, TCP_OFFSET), (0, 0, 0)))
    limit = (0.0, FINGER_TRAVEL, FINGER_FORCE, FINGER_VELOCITY)
    out.append(_joint("panda_finger_joint1", "prismatic", "panda_hand", "panda_leftfinger",
                      (0, 0, FINGER_OFFSET), (0, 0, 0), (0, 1, 0), limit))
    out.append(_joint("panda_finger_joint2", "prismatic", "panda_hand", "panda_rightfinger",
                      (0, 0, FINGER_OFFSET), (0, 0, 0), (0, -1, 0), limit))
    out.append("</robot>\n")
    return "".join(out)


def spheres_document():
    return {
        "description": "Collision spheres per link (link frame): [x, y, z, radius] in metres. "
                       "Cut from the capsules by build_description.py.",
        "capsules": {link: [[list(a), list(b), r] for a, b, r in caps] for link, caps in CAPSULES.items()},
        "spheres": link_spheres(),
        "skip_pairs": [list(pair) for pair in ADJACENT_PAIRS],
    }


def spheres_text():
    return json.dumps(spheres_document(), indent=1) + "\n"


def robot_document():
    """What a URDF has no field for (read by `storm_jax.load_robot`; the schema is in
    storm_jax/robot/robot.py): higher-derivative limits, named configurations, the simulated joint
    impedance gains, and the files that go with the URDF (paths relative to this folder)."""
    return {
        "base_link": "panda_link0",
        "end_effector_link": "panda_tcp",
        "acceleration_limits": ACCELERATION,
        "jerk_limits": JERK,
        "configurations": {
            # STORM's Franka start state and its retract (ready) pose.
            "start": [0.8, 0.3, 0.0, -1.57, 0.0, 1.86, 0.0],
            "ready": [0.0, -0.7853, 0.0, -2.356, 0.0, 1.5707, 0.7853],
        },
        "name": "franka_panda",
        "urdf": "panda.urdf",
        "collision_spheres": "collision_spheres.json",
        # Written by experiments/train_self_collision.py, not by this script.
        "self_collision_net": "self_collision_net.npz",
        "stiffness": STIFFNESS,
        "damping": DAMPING,
        # The base's spheres never move (it is bolted to the world): world-collision costs skip them.
        "static_links": ["panda_link0"],
    }


DOCUMENTS = {
    "panda.urdf": urdf_text,
    "collision_spheres.json": spheres_text,
    "robot.json": lambda: json.dumps(robot_document(), indent=1) + "\n",
}


def main():
    for name, text in DOCUMENTS.items():
        (HERE / name).write_text(text())
        print(f"wrote {HERE / name}")


if __name__ == "__main__":
    main()
