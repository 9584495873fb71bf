"""Where the robot descriptions shipped with storm_jax live (the shortcuts that load them,
`load_robot` and its kind, are in `storm_jax.robot.robot`).

The repository keeps them in its top-level `robots/` folder; an installed wheel carries the same
files as `storm_jax/robots/` (pyproject.toml maps one onto the other), so `robots_dir()` finds
them in an installed package and in a source checkout (editable install) alike.
"""

from __future__ import annotations

import os
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent.parent  # storm_jax/


def robots_dir() -> Path:
    """The shipped `robots/` folder: `$STORM_JAX_ROBOTS` when set, else the installed package's
    `storm_jax/robots/`, else the `robots/` folder of the source checkout this package runs from."""
    override = os.environ.get("STORM_JAX_ROBOTS")
    if override:
        folder = Path(override)
        if not folder.is_dir():
            raise FileNotFoundError(f"STORM_JAX_ROBOTS={override!r} is not a folder")
        return folder
    installed = _PACKAGE / "robots"
    if installed.is_dir():
        return installed
    # A checkout (editable install): robots/ beside the package, next to pyproject.toml. The
    # pyproject check keeps an unrelated site-packages/robots from being taken for ours.
    checkout = _PACKAGE.parent / "robots"
    if checkout.is_dir() and (_PACKAGE.parent / "pyproject.toml").is_file():
        return checkout
    raise FileNotFoundError(
        f"robot descriptions not found (neither {installed} nor a checkout's {checkout}): reinstall "
        "storm_jax, or set STORM_JAX_ROBOTS to a robots/ folder"
    )


PANDA_URDF = ("franka_panda", "panda.urdf")
PLANAR_ARM_URDF = ("planar", "planar_arm.urdf")
POINT_ROBOT_URDF = ("planar", "point_robot.urdf")


def robot_file(*parts: str) -> Path:
    """A file below `robots_dir()`, e.g. robot_file("franka_panda", "robot.json")."""
    path = robots_dir().joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(f"robot file not found: {path}")
    return path
