"""`KinematicChain`: a robot's kinematic tree as a pytree, built once from a URDF by yourdfpy.

The topology (link order, parents, joint kinds, which joint drives which degree of freedom) is
static; the joint origins, axes and limits are arrays, so a chain can be passed to jitted code and
batched like any other pytree.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import jax.numpy as jnp
import numpy as np
from flax import struct

FIXED, REVOLUTE, PRISMATIC = 0, 1, 2
_KIND = {"fixed": FIXED, "revolute": REVOLUTE, "continuous": REVOLUTE, "prismatic": PRISMATIC}


@struct.dataclass
class KinematicChain:
    """A tree of links below `base_link`, each reached from its parent through one joint.

    Links are stored in topological order (a parent before its children); link 0 is the base.
    Arrays are float32. `dof` is the number of controlled joints (the controller's degrees of
    freedom): by default the movable joints between the base and the end-effector. Movable joints
    off that path (e.g. fingers) are frozen at `frozen_joint_positions` at build time.
    """

    # [links, 3, 3] joint origin rotation R_o, and R_o K, R_o K^2 (K = skew(axis)): the local
    # rotation of a revolute joint at angle a is R_o + sin(a) R_o K + (1 - cos(a)) R_o K^2.
    origin_rotation: jnp.ndarray
    origin_rotation_k: jnp.ndarray
    origin_rotation_k2: jnp.ndarray
    origin_translation: jnp.ndarray  # [links, 3]
    axis_in_parent: jnp.ndarray  # [links, 3] joint axis in the parent link frame (R_o axis)
    axis: jnp.ndarray  # [links, 3] joint axis in the joint frame
    joint_multiplier: jnp.ndarray  # [links] angle = multiplier * q[dof_index] + offset (mimic)
    joint_offset: jnp.ndarray  # [links]
    lower_limits: jnp.ndarray  # [dof] (-inf for continuous joints)
    upper_limits: jnp.ndarray  # [dof]
    velocity_limits: jnp.ndarray  # [dof]
    acceleration_limits: jnp.ndarray  # [dof]
    jerk_limits: jnp.ndarray  # [dof]

    link_names: tuple[str, ...] = struct.field(pytree_node=False)
    parents: tuple[int, ...] = struct.field(pytree_node=False)  # -1 for the base
    joint_kinds: tuple[int, ...] = struct.field(pytree_node=False)  # FIXED / REVOLUTE / PRISMATIC
    dof_indices: tuple[int, ...] = struct.field(pytree_node=False)  # -1 where the joint is fixed
    joint_names: tuple[str, ...] = struct.field(pytree_node=False)  # the dof joints, in q order
    end_effector: int = struct.field(pytree_node=False)
    name: str = struct.field(pytree_node=False, default="robot")

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def num_links(self) -> int:
        return len(self.link_names)

    @property
    def base_link(self) -> str:
        return self.link_names[0]

    @property
    def end_effector_link(self) -> str:
        return self.link_names[self.end_effector]

    def link_index(self, link: str | int) -> int:
        """Index of a link by name (or a checked index); a clear error for unknown names."""
        if isinstance(link, (int, np.integer)) and not isinstance(link, bool):
            if not 0 <= int(link) < self.num_links:
                raise ValueError(f"link index {link} out of range: {self.name} has {self.num_links} links")
            return int(link)
        if not isinstance(link, str):
            raise TypeError(f"a link is named by a string or an index, got {type(link).__name__}")
        try:
            return self.link_names.index(link)
        except ValueError:
            raise ValueError(
                f"unknown link {link!r} in {self.name} (below {self.base_link!r}); "
                f"links: {', '.join(self.link_names)}"
            ) from None

    def ancestors(self, link: str | int) -> tuple[int, ...]:
        """Indices from the link up to the base, the link itself first."""
        index = self.link_index(link)
        path = []
        while index >= 0:
            path.append(index)
            index = self.parents[index]
        return tuple(path)

    def with_end_effector(self, link: str | int) -> "KinematicChain":
        return self.replace(end_effector=self.link_index(link))


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    k = _skew(axis)
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def _load_urdf(path: Path):
    import yourdfpy  # imported here: only chain building needs it

    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    # yourdfpy retries a file that is not well-formed XML with lxml's recovering parser, which
    # silently drops whatever follows the error (a truncated file loads as a smaller robot): parse
    # strictly first.
    import xml.etree.ElementTree as ElementTree

    try:
        ElementTree.parse(path)
    except ElementTree.ParseError as error:
        raise ValueError(f"could not parse URDF {path}: malformed XML: {error}") from error
    try:
        urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    except Exception as error:  # yourdfpy raises lxml / value errors of several kinds
        raise ValueError(f"could not parse URDF {path}: {error}") from error
    if urdf.robot is None or not urdf.robot.links:
        raise ValueError(f"URDF {path} has no links")
    return urdf


def read_robot_json(path: str | Path) -> dict:
    """The JSON object in a robot description file (see storm_jax/robot/robot.py for its keys)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"robot description not found: {path}")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"malformed robot metadata {path}: {error}") from error
    if not isinstance(meta, dict):
        raise ValueError(f"malformed robot metadata {path}: expected a JSON object, got {type(meta).__name__}")
    return meta


def robot_json_for(urdf_path: str | Path) -> Path | None:
    """The robot description of a URDF file, if it has one: `<stem>.json` beside it (one folder can
    hold several robots, e.g. robots/planar/planar_arm.json), else `robot.json` beside it unless
    that names another URDF (its "urdf" key)."""
    path = Path(urdf_path)
    own = path.with_suffix(".json")
    if own.is_file():
        return own
    shared = path.parent / "robot.json"
    if shared.is_file() and read_robot_json(shared).get("urdf", path.name) == path.name:
        return shared
    return None


def _robot_metadata(path: Path) -> dict:
    """The URDF's robot description (acceleration/jerk limits, links), or {} without one."""
    meta = robot_json_for(path)
    return {} if meta is None else read_robot_json(meta)


def load_chain(
    urdf_path: str | Path,
    base_link: str | None = None,
    end_effector_link: str | None = None,
    *,
    joint_names: Sequence[str] | None = None,
    frozen_joint_positions: dict[str, float] | None = None,
    acceleration_limits: Sequence[float] | None = None,
    jerk_limits: Sequence[float] | None = None,
) -> KinematicChain:
    """Builds a `KinematicChain` from a URDF file.

    base_link: the root of the chain (world frame of the kinematics); default: the `base_link` of
        the URDF's robot description (`robot_json_for`: `<stem>.json` or `robot.json` beside it),
        else the URDF's root link.
    end_effector_link: must lie below the base; default: the robot description's, else the deepest leaf.
    joint_names: the controlled joints in q order; default: the movable joints on the path from
        the base to the end-effector. Other movable joints are frozen at
        `frozen_joint_positions[name]` (default: 0 clipped into the joint's limits).
    acceleration_limits, jerk_limits: per controlled joint; a URDF has no field for them. Default:
        the robot description when it lists one value per controlled joint, else inf.
    """
    path = Path(urdf_path)
    urdf = _load_urdf(path)
    meta = _robot_metadata(path)
    joints = {j.name: j for j in urdf.robot.joints}
    child_joint = {j.child: j for j in urdf.robot.joints}
    link_names_all = [link.name for link in urdf.robot.links]
    for joint in joints.values():
        for end in (joint.parent, joint.child):
            if end not in link_names_all:
                raise ValueError(f"URDF {path}: joint {joint.name!r} names unknown link {end!r}")
        if joint.type not in _KIND and joint.type != "floating" and joint.type != "planar":
            raise ValueError(f"URDF {path}: joint {joint.name!r} has unknown type {joint.type!r}")
        if joint.type in ("floating", "planar"):
            raise ValueError(f"URDF {path}: joint {joint.name!r}: {joint.type} joints are not supported")
    children: dict[str, list[str]] = {}
    for joint in urdf.robot.joints:
        children.setdefault(joint.parent, []).append(joint.child)
    roots = [name for name in link_names_all if name not in child_joint]

    base = base_link or meta.get("base_link") or roots[0]
    if base not in link_names_all:
        raise ValueError(f"unknown base link {base!r} in {path}; links: {', '.join(link_names_all)}")

    # Breadth-first below the base: a parent is always stored before its children.
    order, parents = [base], [-1]
    head = 0
    while head < len(order):
        for child in children.get(order[head], []):
            order.append(child)
            parents.append(head)
        head += 1

    if end_effector_link is None:
        end_effector_link = meta.get("end_effector_link")
        if end_effector_link not in order:
            depth = [0] * len(order)
            for i in range(1, len(order)):
                depth[i] = depth[parents[i]] + 1
            end_effector_link = order[int(np.argmax(depth))]
    if end_effector_link not in link_names_all:
        raise ValueError(
            f"unknown end-effector link {end_effector_link!r} in {path}; links: {', '.join(link_names_all)}"
        )
    if end_effector_link not in order:
        raise ValueError(
            f"end-effector link {end_effector_link!r} is not downstream of base link {base!r} in {path}"
        )
    ee_index = order.index(end_effector_link)

    path_links = []
    index = ee_index
    while index > 0:
        path_links.append(order[index])
        index = parents[index]
    path_joints = [child_joint[link].name for link in reversed(path_links)]
    below_base = [child_joint[link].name for link in order[1:]]
    if joint_names is None:
        joint_names = [n for n in path_joints if joints[n].type != "fixed" and joints[n].mimic is None]
    joint_names = list(joint_names)
    for name in joint_names:
        if name not in joints:
            raise ValueError(f"unknown joint {name!r} in {path}; joints: {', '.join(joints)}")
        if name not in below_base:
            raise ValueError(f"joint {name!r} is not below base link {base!r}")
        if joints[name].type == "fixed":
            raise ValueError(f"joint {name!r} is fixed and cannot be controlled")
    if len(set(joint_names)) != len(joint_names):
        raise ValueError(f"joint_names has duplicates: {joint_names}")
    frozen = dict(frozen_joint_positions or {})
    for name in frozen:
        if name not in joints:
            raise ValueError(f"unknown joint {name!r} in frozen_joint_positions")

    def limits_of(joint):
        limit = joint.limit
        if joint.type == "continuous" or limit is None or limit.lower is None or limit.upper is None:
            lower, upper = -np.inf, np.inf
        else:
            lower, upper = float(limit.lower), float(limit.upper)
        velocity = float(limit.velocity) if limit is not None and limit.velocity else np.inf
        return lower, upper, velocity

    n = len(order)
    rot = np.zeros((n, 3, 3))
    rot_k = np.zeros((n, 3, 3))
    rot_k2 = np.zeros((n, 3, 3))
    trans = np.zeros((n, 3))
    axes = np.zeros((n, 3))
    multiplier = np.zeros(n)
    offset = np.zeros(n)
    kinds, dof_indices = [FIXED] * n, [-1] * n
    rot[0] = np.eye(3)
    for i in range(1, n):
        joint = child_joint[order[i]]
        origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=np.float64)
        r_o, t_o = origin[:3, :3], origin[:3, 3]
        kind = _KIND[joint.type]
        axis = np.array([1.0, 0.0, 0.0]) if joint.axis is None else np.asarray(joint.axis, dtype=np.float64)
        if kind != FIXED:
            norm = np.linalg.norm(axis)
            if not norm > 0:
                raise ValueError(f"URDF {path}: joint {joint.name!r} has a zero axis")
            axis = axis / norm
        source, mult, off = joint.name, 1.0, 0.0
        if joint.mimic is not None:
            source = joint.mimic.joint
            mult = 1.0 if joint.mimic.multiplier is None else float(joint.mimic.multiplier)
            off = 0.0 if joint.mimic.offset is None else float(joint.mimic.offset)
        if kind != FIXED and source in joint_names:
            kinds[i], dof_indices[i] = kind, joint_names.index(source)
            multiplier[i], offset[i] = mult, off
        elif kind != FIXED:
            # A movable joint the controller does not drive: fold its frozen position into the origin.
            lower, upper, _ = limits_of(joints[source])
            value = frozen.get(source, float(np.clip(0.0, lower, upper)))
            value = mult * value + off
            if kind == REVOLUTE:
                r_o = r_o @ _rotation_about(axis, value)
            else:
                t_o = t_o + r_o @ (axis * value)
        k = _skew(axis)
        rot[i], rot_k[i], rot_k2[i], trans[i] = r_o, r_o @ k, r_o @ k @ k, t_o
        axes[i] = axis if kinds[i] != FIXED else 0.0

    lower = np.array([limits_of(joints[name])[0] for name in joint_names])
    upper = np.array([limits_of(joints[name])[1] for name in joint_names])
    velocity = np.array([limits_of(joints[name])[2] for name in joint_names])

    def per_dof(values, key, label):
        if values is None:
            values = meta.get(key)
            if values is None or len(values) != len(joint_names):
                return np.full(len(joint_names), np.inf)
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (len(joint_names),):
            raise ValueError(f"{label} needs {len(joint_names)} values (one per joint), got shape {values.shape}")
        if not np.all(values > 0):
            raise ValueError(f"{label} must be positive, got {values}")
        return values

    f32 = lambda a: jnp.asarray(a, dtype=jnp.float32)  # noqa: E731
    return KinematicChain(
        origin_rotation=f32(rot),
        origin_rotation_k=f32(rot_k),
        origin_rotation_k2=f32(rot_k2),
        origin_translation=f32(trans),
        axis_in_parent=f32(np.einsum("nij,nj->ni", rot, axes)),
        axis=f32(axes),
        joint_multiplier=f32(multiplier),
        joint_offset=f32(offset),
        lower_limits=f32(lower),
        upper_limits=f32(upper),
        velocity_limits=f32(velocity),
        acceleration_limits=f32(per_dof(acceleration_limits, "acceleration_limits", "acceleration_limits")),
        jerk_limits=f32(per_dof(jerk_limits, "jerk_limits", "jerk_limits")),
        link_names=tuple(order),
        parents=tuple(parents),
        joint_kinds=tuple(kinds),
        dof_indices=tuple(dof_indices),
        joint_names=tuple(joint_names),
        end_effector=ee_index,
        name=urdf.robot.name or path.stem,
    )
