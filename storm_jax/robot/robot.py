"""`Robot`: everything storm_jax knows about one robot, as one object.

    robot = load_robot("franka_panda")        # a shipped name, a folder, a robot .json or a .urdf
    robot.chain                                # KinematicChain: the controller's kinematic model
    robot.collision_model                      # its link spheres and self-collision pairs (or None)
    robot.self_collision_net                   # its learned self-distance net (or None)
    q0 = robot.configuration("start")          # [dof] float32, a named configuration
    plant = make_plant(robot, control_dt=0.02) # MuJoCo scene of robot.urdf_path, robot's gains

A robot is a URDF plus a robot description (JSON) for what a URDF has no field for. Which
description belongs to a URDF: `<stem>.json` beside it, else `robot.json` beside it (unless that
names another URDF); see `storm_jax.robot.chain.robot_json_for`. Every key is optional; paths are
relative to the JSON file:

    name                 str        default: the URDF's <robot name>
    urdf                 path       default: `<stem>.urdf`, or the one *.urdf beside a robot.json
    base_link            str        the chain's root (default: the URDF's root link)
    end_effector_link    str        (default: the deepest link below the base)
    acceleration_limits  [dof]      per controlled joint (default: inf)
    jerk_limits          [dof]
    configurations       {name: [dof]}   named joint configurations (e.g. "start", "ready")
    collision_spheres    path       per-link spheres (default: collision_spheres.json beside the
                                    URDF when there is one); loaded into Robot.collision_model
    self_collision_net   path       learned self-collision weights; loaded into Robot.self_collision_net
    stiffness, damping   [dof]      the simulated joint impedance gains (Nm/rad, Nm s/rad)
    static_links         [str]      links whose collision spheres never move (the bolted base)
    manipulability_scale float      the arm's typical manipulability relative to the Panda's
                                    (`storm_jax.robot.kinematics.manipulability_scale`; add_robot.py
                                    writes it): scales the manipulability cost's threshold (default 1)

Per-joint lists follow the chain's default controlled joints (URDF order from base to end
effector). When `joint_names=` picks other joints, lists of the wrong length are dropped (limits
become inf, gains None, such configurations left out) rather than misassigned, as `load_chain`
does for its limits; static links that are not in the chain are left out too.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import numpy as np
from flax import struct

from storm_jax.robot.assets import robot_file
from storm_jax.robot.chain import KinematicChain, load_chain, read_robot_json, robot_json_for
from storm_jax.robot.collision_model import RobotCollisionModel, robot_collision_model
from storm_jax.robot.self_collision_net import SelfCollisionNet, load_self_collision_net

# Robots shipped in the package's robots/ folder: name -> description file (relative to it).
SHIPPED_ROBOTS: dict[str, tuple[str, ...]] = {
    "franka_panda": ("franka_panda", "robot.json"),
    "franka_fr3": ("franka_fr3", "robot.json"),
    "planar_arm": ("planar", "planar_arm.json"),
    "point_robot": ("planar", "point_robot.json"),
    "ur5e": ("ur5e", "robot.json"),
}

Configurations = tuple[tuple[str, tuple[float, ...]], ...]


def _optional_path(owner: str, value) -> str | None:
    if value is None:
        return None
    if not isinstance(value, (str, Path)):
        raise TypeError(f"Robot.{owner} must be a path (str) or None, got {type(value).__name__}")
    return str(value)


def _joint_values(owner: str, values, dof: int | None, *, minimum: float | None = None) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{owner} must be a list of numbers, got {values!r}") from None
    if dof is not None and len(values) != dof:
        raise ValueError(f"{owner} has {len(values)} values; the robot has {dof} joints")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{owner} must be finite, got {values}")
    if minimum is not None and not all(v >= minimum for v in values):
        raise ValueError(f"{owner} must be >= {minimum}, got {values}")
    return values


def _configurations(value, dof: int | None) -> Configurations:
    items = value.items() if isinstance(value, Mapping) else tuple(value)
    out = []
    for item in items:
        try:
            name, q = item
        except (TypeError, ValueError):
            raise ValueError(f"Robot.configurations must be {{name: [dof]}} or ((name, [dof]), ...), "
                             f"got the entry {item!r}") from None
        out.append((str(name), _joint_values(f"configuration {name!r}", q, dof)))
    names = [name for name, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"Robot.configurations has duplicate names: {names}")
    return tuple(out)


@struct.dataclass
class Robot:
    """A robot: its `KinematicChain` (the only pytree node) and static, hashable facts and data about it.

    Static fields (change them with `robot.replace(...)`; a jitted function that takes the robot
    recompiles when they change):
        name: the robot's name (e.g. "franka_panda").
        urdf_path: the URDF the chain was built from; the MuJoCo plant builds its scene from it.
            None for a chain without a file (no plant then).
        spheres_file: its collision_spheres.json (per-link spheres, "skip_pairs"), or None.
        collision_model: the spheres of spheres_file on the chain and their self-collision pairs
            (`storm_jax.robot.collision_model`), loaded once (`from_chain` / `load_robot`), or None.
        self_collision_net_file: the learned self-collision weights (.npz), or None.
        self_collision_net: the net of that file (`SelfCollisionNet`), loaded once, or None.
        configurations: named joint configurations, ((name, (q_1, ..., q_dof)), ...); a dict is
            accepted and converted.
        stiffness, damping: [dof] joint impedance gains of the simulated plant, or None when the
            robot ships none (then `SceneConfig` must set them).
        static_links: links whose collision spheres never move (e.g. ("panda_link0",)).
        manipulability_scale: the arm's typical manipulability relative to the Panda's (> 0);
            `ManipulabilityCost` (and the IK posture's and goal sets' manipulability floors) use
            their threshold times this, so "near a singularity" means the same on every arm.
    """

    chain: KinematicChain
    name: str = struct.field(pytree_node=False, default="robot")
    urdf_path: str | None = struct.field(pytree_node=False, default=None)
    spheres_file: str | None = struct.field(pytree_node=False, default=None)
    self_collision_net_file: str | None = struct.field(pytree_node=False, default=None)
    configurations: Configurations = struct.field(pytree_node=False, default=())
    stiffness: tuple[float, ...] | None = struct.field(pytree_node=False, default=None)
    damping: tuple[float, ...] | None = struct.field(pytree_node=False, default=None)
    static_links: tuple[str, ...] = struct.field(pytree_node=False, default=())
    manipulability_scale: float = struct.field(pytree_node=False, default=1.0)
    # numpy data, hashed and compared by content (ConstantData): loaded once, never rebuilt by a step
    collision_model: RobotCollisionModel | None = struct.field(pytree_node=False, default=None)
    self_collision_net: SelfCollisionNet | None = struct.field(pytree_node=False, default=None)

    def __post_init__(self):
        # Also runs on every pytree unflatten (jit, vmap): the chain's leaves may be tracers then,
        # so only its static fields are read here.
        chain = self.chain
        dof = chain.dof if isinstance(chain, KinematicChain) else None
        links = chain.link_names if isinstance(chain, KinematicChain) else None
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Robot.name must be a non-empty string, got {self.name!r}")
        for field in ("urdf_path", "spheres_file", "self_collision_net_file"):
            object.__setattr__(self, field, _optional_path(field, getattr(self, field)))
        for field, kind in (("collision_model", RobotCollisionModel), ("self_collision_net", SelfCollisionNet)):
            value = getattr(self, field)
            if value is not None and not isinstance(value, kind):
                raise TypeError(f"Robot.{field} must be a {kind.__name__} or None, got {type(value).__name__} "
                                "(Robot.from_chain loads it from a file)")
        object.__setattr__(self, "configurations", _configurations(self.configurations, dof))
        for field in ("stiffness", "damping"):
            value = getattr(self, field)
            if value is not None:
                object.__setattr__(self, field, _joint_values(f"Robot.{field}", value, dof, minimum=0.0))
        if isinstance(self.static_links, str):
            raise TypeError(f"Robot.static_links must be a tuple of link names, got the string "
                            f"{self.static_links!r}: write ({self.static_links!r},)")
        static_links = tuple(str(link) for link in self.static_links)
        unknown = [link for link in static_links if links is not None and link not in links]
        if unknown:
            raise ValueError(f"Robot.static_links {unknown} are not links of the chain; links: {', '.join(links)}")
        object.__setattr__(self, "static_links", static_links)
        scale = self.manipulability_scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
            raise ValueError(f"Robot.manipulability_scale must be a finite number > 0, got {scale!r}")
        object.__setattr__(self, "manipulability_scale", float(scale))

    def __repr__(self) -> str:
        # The default repr would print every array of the chain.
        return (f"Robot(name={self.name!r}, dof={self.dof}, joints={self.joint_names}, "
                f"urdf_path={self.urdf_path!r}, configurations={self.configuration_names})")

    @classmethod
    def from_chain(cls, chain: KinematicChain, urdf_path: str | Path | None = None, *, name: str | None = None,
                   **facts) -> "Robot":
        """A robot around a bare chain: no spheres, net, gains or configurations unless given in
        `facts` (any other field: spheres_file, self_collision_net_file, configurations, stiffness,
        ...). The collision model of a spheres_file and the net of a self_collision_net_file are
        loaded here, once. urdf_path: the chain's URDF, needed only for the MuJoCo plant."""
        if not isinstance(chain, KinematicChain):
            raise TypeError(f"chain must be a KinematicChain, got {type(chain).__name__}")
        if facts.get("spheres_file") is not None and facts.get("collision_model") is None:
            facts["collision_model"] = robot_collision_model(chain, facts["spheres_file"])
        if facts.get("self_collision_net_file") is not None and facts.get("self_collision_net") is None:
            facts["self_collision_net"] = load_self_collision_net(facts["self_collision_net_file"])
        return cls(chain=chain, name=chain.name if name is None else name, urdf_path=urdf_path, **facts)

    @property
    def dof(self) -> int:
        return self.chain.dof

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The controlled joints, in q order."""
        return self.chain.joint_names

    @property
    def link_names(self) -> tuple[str, ...]:
        return self.chain.link_names

    @property
    def base_link(self) -> str:
        return self.chain.base_link

    @property
    def end_effector_link(self) -> str:
        return self.chain.end_effector_link

    @property
    def configuration_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.configurations)

    @property
    def has_gains(self) -> bool:
        """Whether the robot ships both plant gains (stiffness and damping)."""
        return self.stiffness is not None and self.damping is not None

    def configuration(self, name: str) -> np.ndarray:
        """The named joint configuration, [dof] float32 (a fresh copy)."""
        for known, q in self.configurations:
            if known == name:
                return np.array(q, dtype=np.float32)
        known = ", ".join(repr(n) for n in self.configuration_names) or "none"
        raise KeyError(f"robot {self.name!r} has no configuration {name!r}; known configurations: {known}")

    def with_end_effector(self, link: str | int) -> "Robot":
        """The same robot with another end-effector link (same joints)."""
        return self.replace(chain=self.chain.with_end_effector(link))


def _resolve_description(name_or_path: str | Path) -> tuple[Path | None, Path | None]:
    """(robot description JSON or None, URDF or None: then the JSON names it)."""
    if isinstance(name_or_path, str) and name_or_path in SHIPPED_ROBOTS:
        return robot_file(*SHIPPED_ROBOTS[name_or_path]), None
    if not isinstance(name_or_path, (str, Path)):
        raise TypeError(f"load_robot takes a robot name or a path, got {type(name_or_path).__name__}")
    path = Path(name_or_path).expanduser()
    if not path.exists():
        text = str(name_or_path)
        if isinstance(name_or_path, str) and "/" not in text and "\\" not in text and not path.suffix:
            raise ValueError(f"unknown robot {text!r}; shipped robots: {', '.join(SHIPPED_ROBOTS)} "
                             "(or pass a folder, a robot .json or a .urdf file)")
        raise FileNotFoundError(f"robot description not found: {path}")
    if path.is_dir():
        if (path / "robot.json").is_file():
            return path / "robot.json", None
        urdfs = sorted(path.glob("*.urdf"))
        if len(urdfs) == 1:
            return robot_json_for(urdfs[0]), urdfs[0]
        if not urdfs:
            raise FileNotFoundError(f"no robot.json and no .urdf file in {path}")
        raise ValueError(f"{path} holds several URDFs ({', '.join(u.name for u in urdfs)}) and no robot.json: "
                         "pass one of the files")
    if path.suffix == ".json":
        return path, None
    if path.suffix == ".urdf":
        return robot_json_for(path), path
    raise ValueError(f"a robot is a folder, a robot .json or a .urdf file; got {path}")


def _urdf_of(description: Path, meta: dict) -> Path:
    if "urdf" in meta:
        return description.parent / str(meta["urdf"])
    if description.name != "robot.json":
        return description.with_suffix(".urdf")
    urdfs = sorted(description.parent.glob("*.urdf"))
    if len(urdfs) != 1:
        raise ValueError(f"{description} names no \"urdf\" and its folder holds {len(urdfs)} URDF files: "
                         "add a \"urdf\" key")
    return urdfs[0]


def _file_of(description: Path | None, meta: dict, key: str) -> str | None:
    if key not in meta or meta[key] is None:
        return None
    path = description.parent / str(meta[key])
    if not path.is_file():
        raise FileNotFoundError(f"{description} names {key} {meta[key]!r}, which is not a file: {path}")
    return str(path)


def load_robot(name_or_path: str | Path, *, end_effector_link: str | None = None, **chain_kwargs) -> Robot:
    """Loads a robot: a shipped name (`SHIPPED_ROBOTS`: "franka_panda", "planar_arm",
    "point_robot", "ur5e"), a folder (its robot.json, or its only *.urdf), a robot .json, or a .urdf file
    (with its description, if it has one; see the module docstring).

    end_effector_link: overrides the description's; chain_kwargs go to `load_chain` (base_link,
        joint_names, frozen_joint_positions, acceleration_limits, jerk_limits).
    Raises ValueError for an unknown name (listing the shipped ones), FileNotFoundError for a
    missing file.
    """
    description, urdf = _resolve_description(name_or_path)
    meta = {} if description is None else read_robot_json(description)
    if urdf is None:
        urdf = _urdf_of(description, meta)
    if not urdf.is_file():
        raise FileNotFoundError(f"URDF file not found: {urdf}" + (f" (named by {description})" if description else ""))

    kwargs = dict(chain_kwargs)
    kwargs.setdefault("base_link", meta.get("base_link"))
    if description is not None and description != robot_json_for(urdf):
        # load_chain reads the URDF's own description; a different one is passed explicitly.
        for key in ("acceleration_limits", "jerk_limits"):
            kwargs.setdefault(key, meta.get(key))
    chain = load_chain(urdf, end_effector_link=end_effector_link or meta.get("end_effector_link"), **kwargs)

    def per_joint(key):
        # Gains follow the default controlled joints; dropped when joint_names= picked others.
        values = meta.get(key)
        return None if values is None or len(values) != chain.dof else values

    spheres = _file_of(description, meta, "collision_spheres")
    if "collision_spheres" not in meta and (urdf.parent / "collision_spheres.json").is_file():
        spheres = str(urdf.parent / "collision_spheres.json")
    configurations = {name: q for name, q in (meta.get("configurations") or {}).items() if len(q) == chain.dof}
    return Robot.from_chain(
        chain,
        str(urdf),
        name=str(meta.get("name") or chain.name),
        spheres_file=spheres,
        self_collision_net_file=_file_of(description, meta, "self_collision_net"),
        configurations=configurations,
        stiffness=per_joint("stiffness"),
        damping=per_joint("damping"),
        static_links=tuple(link for link in meta.get("static_links", ()) if link in chain.link_names),
        manipulability_scale=meta.get("manipulability_scale", 1.0),
    )


def as_robot(robot, owner: str) -> Robot:
    """`robot` as a Robot: a Robot as it is, a bare KinematicChain through `Robot.from_chain` (no
    spheres, net or gains); anything else a TypeError naming `owner` (the function it was given to)."""
    if isinstance(robot, Robot):
        return robot
    if isinstance(robot, KinematicChain):
        return Robot.from_chain(robot)
    raise TypeError(f"{owner} takes a Robot (load_robot(...)) or a KinematicChain, got {type(robot).__name__}")


__all__ = ["Robot", "SHIPPED_ROBOTS", "as_robot", "load_robot"]
