"""Writes the URDF of a random, plausible serial arm with mesh collision geometry (STL and OBJ files).

    python experiments/mesh_arm.py results/mesh_arm --seed 1            # a 6-joint arm
    python experiments/mesh_arm.py results/mesh_arm7 --joints 7 --seed 2
    python experiments/add_robot.py results/mesh_arm/mesh_arm.urdf --output results/mesh_arm_robot

An arm nobody prepared by hand, for testing add_robot.py and the controller on arms they have not
seen: a base yaw joint, then pitch and roll joints alternating like the common industrial and
collaborative arms (6 joints: yaw, pitch, pitch, roll, pitch, roll; 7: yaw, pitch, roll, pitch,
roll, pitch, roll), with link lengths, radii, joint ranges and efforts drawn from the seed. Each
link's collision (and visual) geometry is a capsule mesh written to a file (STL and OBJ
alternating, referenced as package://, the way exported robot descriptions do); its inertial is
that of a solid cylinder of the link's size at an aluminium-like density. No acceleration or jerk
limits and no plant gains: a URDF has no field for them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("output", type=Path, help="folder for <name>.urdf and its meshes/")
    parser.add_argument("--joints", type=int, default=6, choices=(6, 7))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--name", default="mesh_arm")
    return parser.parse_args(argv)


if __name__ == "__main__":
    parse_args()  # --help answers before the imports below

import numpy as np  # noqa: E402

YAW, PITCH, ROLL = "0 0 1", "0 1 0", "0 0 1"  # joint axes in the link frame (links point along +z)
PATTERNS = {6: (YAW, PITCH, PITCH, ROLL, PITCH, ROLL), 7: (YAW, PITCH, ROLL, PITCH, ROLL, PITCH, ROLL)}
DENSITY = 900.0  # [kg/m^3]: aluminium at a third full (hollow links, motors) -- ~3-5 kg upper arms


def _inertial(length: float, radius: float) -> str:
    mass = DENSITY * np.pi * radius**2 * length
    side = mass * (3 * radius**2 + length**2) / 12
    axial = mass * radius**2 / 2
    return (f'<inertial><origin xyz="0 0 {length / 2:.5f}"/><mass value="{mass:.4f}"/>'
            f'<inertia ixx="{side:.6f}" ixy="0" ixz="0" iyy="{side:.6f}" iyz="0" izz="{axial:.6f}"/></inertial>')


def write_mesh_arm(folder: Path, joints: int = 6, seed: int = 0, name: str = "mesh_arm") -> Path:
    """Writes folder/<name>.urdf and folder/meshes/link<i>.(stl|obj); returns the URDF's path."""
    import trimesh

    rng = np.random.default_rng(seed)
    folder = Path(folder)
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    axes = PATTERNS[joints]
    # upper arm and forearm long, the wrist links short; base column 0.1-0.2 m
    long_links = (1, 2) if joints == 6 else (1, 3)
    lengths = [rng.uniform(0.1, 0.2)] + [rng.uniform(0.3, 0.45) if i in long_links else rng.uniform(0.08, 0.14)
                                         for i in range(1, joints + 1)]
    radii = [rng.uniform(0.055, 0.07)] + [rng.uniform(0.045, 0.06) if i in long_links else rng.uniform(0.035, 0.045)
                                          for i in range(1, joints + 1)]
    links, joint_rows = [], []
    for i, (length, radius) in enumerate(zip(lengths, radii)):
        # a capsule from z = 0 to z = length, shortened by its radius at both ends so that it ends
        # at the joints; the link frame sits on the joint below
        body = max(length - 2 * radius, 0.01)
        mesh = trimesh.creation.capsule(height=body, radius=radius, count=[12, 12])
        mesh.apply_translation([0, 0, length / 2])
        suffix = "stl" if i % 2 == 0 else "obj"
        mesh.export(folder / "meshes" / f"link{i}.{suffix}")
        geometry = f'<geometry><mesh filename="package://{name}/meshes/link{i}.{suffix}"/></geometry>'
        links.append(f'<link name="link{i}">{_inertial(length, radius)}<visual>{geometry}</visual>'
                     f'<collision>{geometry}</collision></link>')
    for j, axis in enumerate(axes):
        span = rng.uniform(2.6, 3.05) if axis != PITCH or j == 0 else rng.uniform(2.0, 2.6)
        effort = 150.0 if j < 2 else (80.0 if j < 3 else 25.0)
        joint_rows.append(f'<joint name="joint{j + 1}" type="revolute"><parent link="link{j}"/>'
                          f'<child link="link{j + 1}"/><origin xyz="0 0 {lengths[j]:.5f}" rpy="0 0 0"/>'
                          f'<axis xyz="{axis}"/><limit lower="{-span:.4f}" upper="{span:.4f}" effort="{effort:g}" '
                          f'velocity="{rng.uniform(2.0, 3.0):.3f}"/></joint>')
    links.append('<link name="tool"/>')
    joint_rows.append(f'<joint name="tool_joint" type="fixed"><parent link="link{joints}"/><child link="tool"/>'
                      f'<origin xyz="0 0 {lengths[joints]:.5f}" rpy="0 0 0"/></joint>')
    path = folder / f"{name}.urdf"
    path.write_text(f'<?xml version="1.0"?>\n<!-- written by experiments/mesh_arm.py: {joints} joints, seed {seed} -->\n'
                    f'<robot name="{name}">\n' + "\n".join(links + joint_rows) + "\n</robot>\n")
    return path


def main(argv=None) -> int:
    args = parse_args(argv)
    print(f"wrote {write_mesh_arm(args.output, args.joints, args.seed, args.name)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
