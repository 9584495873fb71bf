"""Where the robot descriptions shipped in `robots/` live, and shortcuts to load them."""

from __future__ import annotations

import os
from pathlib import Path

from storm_jax.robot.chain import KinematicChain, load_chain


def robots_dir() -> Path:
    """The `robots/` folder of this checkout (or `$STORM_JAX_ROBOTS` when set)."""
    override = os.environ.get("STORM_JAX_ROBOTS")
    folder = Path(override) if override else Path(__file__).resolve().parent.parent / "robots"
    if not folder.is_dir():
        raise FileNotFoundError(
            f"robot descriptions not found at {folder}: install storm_jax from its checkout "
            "(pip install -e .) or set STORM_JAX_ROBOTS to the robots/ folder"
        )
    return folder


PANDA_URDF = ("franka_panda", "panda.urdf")
PLANAR_ARM_URDF = ("planar", "planar_arm.urdf")
POINT_ROBOT_URDF = ("planar", "point_robot.urdf")


def robot_file(*parts: str) -> Path:
    path = robots_dir().joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(f"robot file not found: {path}")
    return path


def load_panda(end_effector_link: str = "panda_tcp", **kwargs) -> KinematicChain:
    """The Franka Panda arm (7 joints) from `robots/franka_panda/panda.urdf`."""
    return load_chain(robot_file(*PANDA_URDF), "panda_link0", end_effector_link, **kwargs)


def load_point_robot(**kwargs) -> KinematicChain:
    """The 2-D holonomic point robot (two slides) of the paper's Fig. 3."""
    return load_chain(robot_file(*POINT_ROBOT_URDF), "world_base", "point", **kwargs)


def load_planar_arm(**kwargs) -> KinematicChain:
    """A 3-link planar arm with a slide, used by the tests to show nothing is Panda-specific."""
    return load_chain(robot_file(*PLANAR_ARM_URDF), "base", "tool", **kwargs)
