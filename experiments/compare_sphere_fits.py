"""The Panda through add_robot.py, against its hand-cut spheres (README: "Adding a robot").

The Panda's URDF carries its hand-cut spheres; the geometry they were cut from is the capsules in
its collision_spheres.json. This script writes a copy of panda.urdf whose collision geometry is
those capsules (each as a cylinder and its two end spheres: the same solid, in URDF primitives),
runs add_robot.py on it into a temporary folder, and prints per link the sphere count, surface
coverage (a 2.5 mm grid), worst uncovered gap and volumes of both sphere sets.

    python experiments/compare_sphere_fits.py
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import xml.etree.ElementTree as ElementTree
from pathlib import Path


def parse_args(argv=None):
    return argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
                                   ).parse_args(argv)


if __name__ == "__main__":
    parse_args()  # --help answers at once, before the slow imports below

import numpy as np  # noqa: E402

import add_robot  # noqa: E402
from storm_jax.robot.assets import robot_file  # noqa: E402
from storm_jax.robot.spheres import (  # noqa: E402
    inside_any,
    primitive_surface_points,
    read_collision_primitives,
    sphere_volume_excess,
)


def _rpy_of_z_onto(direction: np.ndarray) -> tuple[float, float, float]:
    """URDF rpy of a rotation taking z onto `direction` (the shortest arc)."""
    z = np.array([0.0, 0.0, 1.0])
    d = direction / np.linalg.norm(direction)
    v, c = np.cross(z, d), float(z @ d)
    if np.linalg.norm(v) < 1e-12:
        rotation = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        rotation = np.eye(3) + k + k @ k / (1 + c)
    return (float(np.arctan2(rotation[2, 1], rotation[2, 2])), float(np.arcsin(-rotation[2, 0])),
            float(np.arctan2(rotation[1, 0], rotation[0, 0])))


def capsule_urdf(path: Path) -> Path:
    """panda.urdf with the capsules of collision_spheres.json as its collision geometry."""
    capsules = json.loads(robot_file("franka_panda", "collision_spheres.json").read_text())["capsules"]
    root = ElementTree.parse(robot_file("franka_panda", "panda.urdf")).getroot()
    for link in root.iter("link"):
        for collision in link.findall("collision"):
            link.remove(collision)
        for start, end, radius in capsules.get(link.get("name"), []):
            start, end = np.asarray(start, float), np.asarray(end, float)
            parts = [((start + end) / 2, _rpy_of_z_onto(end - start),
                      ("cylinder", {"radius": str(radius), "length": str(np.linalg.norm(end - start))}))]
            parts += [(point, (0.0, 0.0, 0.0), ("sphere", {"radius": str(radius)})) for point in (start, end)]
            for centre, rpy, (kind, size) in parts:
                collision = ElementTree.SubElement(link, "collision")
                ElementTree.SubElement(collision, "origin", xyz=" ".join(map(str, centre)), rpy=" ".join(map(str, rpy)))
                ElementTree.SubElement(ElementTree.SubElement(collision, "geometry"), kind, **size)
    ElementTree.ElementTree(root).write(path)
    return path


def main() -> int:
    hand = json.loads(robot_file("franka_panda", "collision_spheres.json").read_text())["spheres"]
    with tempfile.TemporaryDirectory() as folder:
        urdf = capsule_urdf(Path(folder) / "panda_capsules.urdf")
        output = Path(folder) / "franka_panda"
        add_robot.main([str(urdf), "--output", str(output), "--name", "franka_panda", "--no-plot",
                        "--start", "0.8", "0.3", "0.0", "-1.57", "0.0", "1.86", "0.0"])
        fitted = json.loads((output / "collision_spheres.json").read_text())
        primitives = read_collision_primitives(urdf)
    print("| link | hand spheres | hand surface covered | hand worst gap [mm] | hand volume outside | tool spheres | "
          "tool surface covered | tool excess bound [cm] | tool volume outside |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for link, shapes in primitives.items():
        spheres = np.asarray(hand[link])
        check = np.concatenate([primitive_surface_points(p, 0.0025) for p in shapes])
        gap = (np.linalg.norm(check[:, None] - spheres[None, :, :3], axis=-1) - spheres[None, :, 3]).min(1).max()
        outside, _ = sphere_volume_excess(shapes, spheres)
        tool = fitted["fit"]["links"][link]
        print(f"| {link} | {len(spheres)} | {inside_any(check, spheres, 1e-9).mean():.1%} | {1000 * max(gap, 0):.1f} | "
              f"{outside:.0%} | {tool['spheres']} | {tool['surface_coverage']:.1%} | {100 * tool['max_excess_m']:.1f} | "
              f"{tool['volume_excess']:.0%} |")
    print(f"total: hand {sum(len(s) for s in hand.values())} spheres, tool {fitted['fit']['total_spheres']}; "
          f"tool's skipped pairs {fitted['skip_pairs']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
