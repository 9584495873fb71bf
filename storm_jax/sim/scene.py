"""The MuJoCo scene the controller is judged on, built from the robot's own URDF.

    model = build_model(("panda_joint1", ..., "panda_joint7"))   # a mujoco.MjModel, MJX-ready
    xml = scene_xml(joint_names)                                  # the same scene as MJCF text

The URDF stays the one source of truth for kinematics, inertias, joint limits and torque limits
(MuJoCo reads URDF files directly). On top of it this module adds only what a URDF cannot say:

- joints the controller does not drive (the Panda's fingers) are removed, which welds their
  bodies at a frozen position (0 clipped into the joint's range, as `load_chain` freezes them);
- a floor plane (z = 0), an optional table box and static obstacles (boxes, spheres);
- contact filtering: robot vs scene, and robot vs itself between links that are neither
  parent/child (MuJoCo skips those itself) nor listed in `collision_spheres.json`'s "skip_pairs";
- one joint-impedance actuator per driven joint (see `SceneConfig` for the control law and gains);
- solver options chosen for MJX on the CPU (implicitfast integrator, few solver iterations, a cap
  on the number of contacts MJX carries).

Collision geometry is the URDF's spheres (primitives only: meshes make MJX unusable).
"""

from __future__ import annotations

import dataclasses
import json
import math
import xml.etree.ElementTree as ElementTree
from pathlib import Path
from typing import Sequence

import mujoco
import numpy as np

from storm_jax.assets import PANDA_URDF, robot_file

# Franka's joint impedance example gains (libfranka examples, joint_impedance_control): stiffness
# [Nm/rad], damping [Nm s/rad]. Stiff shoulder/elbow joints, soft wrist joints.
PANDA_STIFFNESS = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
PANDA_DAMPING = (50.0, 50.0, 50.0, 20.0, 20.0, 20.0, 10.0)

# contype / conaffinity bits: robot geoms collide with scene geoms, and with each other only when
# self-collision is on. Scene geoms never collide with each other.
_ROBOT_BIT, _SCENE_BIT = 1, 2

_INTEGRATORS = {"implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST, "euler": mujoco.mjtIntegrator.mjINT_EULER}


def _finite_tuple(owner: str, name: str, value, size: int) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be {size} finite numbers, got {value!r}") from None
    if len(values) != size or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{owner}.{name} must be {size} finite numbers, got {value!r}")
    return values


@dataclasses.dataclass(frozen=True)
class Box:
    """A box in the world (robot base) frame: centre [3], half sizes [3] (metres), and orientation
    as a unit quaternion (w, x, y, z) from the box frame to the world (default: axis-aligned)."""

    center: tuple[float, float, float]
    half_size: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        object.__setattr__(self, "center", _finite_tuple("Box", "center", self.center, 3))
        object.__setattr__(self, "half_size", _finite_tuple("Box", "half_size", self.half_size, 3))
        quaternion = _finite_tuple("Box", "quaternion", self.quaternion, 4)
        norm = math.sqrt(sum(v * v for v in quaternion))
        if not all(v > 0 for v in self.half_size):
            raise ValueError(f"Box.half_size must be positive, got {self.half_size}")
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"Box.quaternion must be a unit quaternion (w, x, y, z), got {quaternion} (norm {norm:.4f})")
        object.__setattr__(self, "quaternion", tuple(v / norm for v in quaternion))


@dataclasses.dataclass(frozen=True)
class Sphere:
    """A sphere obstacle in the world (robot base) frame: centre [3] and radius, metres."""

    center: tuple[float, float, float]
    radius: float

    def __post_init__(self):
        object.__setattr__(self, "center", _finite_tuple("Sphere", "center", self.center, 3))
        if isinstance(self.radius, bool) or not isinstance(self.radius, (int, float)) or not self.radius > 0 \
                or not math.isfinite(self.radius):
            raise ValueError(f"Sphere.radius must be a finite number > 0, got {self.radius!r}")
        object.__setattr__(self, "radius", float(self.radius))


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Everything static about the simulated scene. Changing a field means a new model (and compile).

    Actuation: each driven joint gets one MuJoCo `general` actuator with force

        tau = clip(ctrl - stiffness * q - damping * qd, -torque_limit, torque_limit)

    (gain 1, affine bias [0, -stiffness, -damping]). The plant sets
    ctrl = stiffness * q_ref + damping * qd_ref + tau_ff, which makes tau the joint impedance law
    stiffness (q_ref - q) + damping (qd_ref - qd) + tau_ff, clipped at the torque limit like the
    real robot's motor torques. Keeping the velocity term in the actuator bias (rather than in
    ctrl) lets the implicitfast integrator treat the damping implicitly, so the light wrist joints
    stay stable at a 2 ms step.
    """

    timestep: float = 0.002  # simulator step [s]; control_dt must be a whole multiple of it
    stiffness: tuple[float, ...] = PANDA_STIFFNESS  # [dof] Nm/rad
    damping: tuple[float, ...] = PANDA_DAMPING  # [dof] Nm s/rad
    torque_limits: tuple[float, ...] | None = None  # [dof] Nm; None: the URDF's joint efforts
    armature: float = 0.0  # reflected rotor inertia added to every driven joint [kg m^2] (URDF: none)
    joint_damping: float = 0.0  # passive viscous joint friction [Nm s/rad] (URDF: none)
    floor: bool = True  # a plane at z = 0 (the robot base stands on it)
    table: Box | None = None
    # Static obstacles (robot vs obstacle contacts only; they never touch the floor or each other).
    # `world()` turns table + obstacles into the controller's PrimitiveWorld: one description for
    # the plant and the collision costs.
    obstacles: tuple[Box | Sphere, ...] = ()
    self_collision: bool = True
    # MJX tests every candidate geom pair and hands every contact to the solver, statically sized
    # (the Panda's 82 spheres give ~2,200 pairs). Per pair type (sphere-sphere, sphere-box; not
    # plane pairs), it tests only the `max_contact_pairs` pairs whose bounding spheres are
    # closest, and the solver gets the `max_contacts` deepest contacts. Bounding spheres are exact
    # for spheres but loose for a box (a table's is ~0.5 m), so with a table every robot-table
    # pair must be kept: None picks max_contacts without a table and the number of robot geoms
    # with one (measured: ~30% fewer MJX steps/s at 32 worlds); every box (table or obstacle) adds
    # one pair per robot geom to the sphere-box budget. Plain MuJoCo ignores both.
    max_contacts: int = 16
    max_contact_pairs: int | None = None
    solver_iterations: int = 4
    line_search_iterations: int = 8
    integrator: str = "implicitfast"
    frozen_joint_positions: tuple[tuple[str, float], ...] = ()  # (joint, value) for removed joints

    def __post_init__(self):
        if not (isinstance(self.timestep, (int, float)) and self.timestep > 0):
            raise ValueError(f"SceneConfig.timestep must be > 0, got {self.timestep!r}")
        for name in ("stiffness", "damping"):
            values = tuple(float(v) for v in getattr(self, name))
            if not all(v >= 0 and math.isfinite(v) for v in values):
                raise ValueError(f"SceneConfig.{name} must be finite and >= 0, got {values}")
            object.__setattr__(self, name, values)
        if self.torque_limits is not None:
            values = tuple(float(v) for v in self.torque_limits)
            if not all(v > 0 for v in values):
                raise ValueError(f"SceneConfig.torque_limits must be > 0, got {values}")
            object.__setattr__(self, "torque_limits", values)
        for name in ("armature", "joint_damping"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SceneConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("max_contacts", "max_contact_pairs", "solver_iterations", "line_search_iterations"):
            value = getattr(self, name)
            if name == "max_contact_pairs" and value is None:
                continue
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"SceneConfig.{name} must be an integer >= 1, got {value!r}")
        if self.integrator not in _INTEGRATORS:
            raise ValueError(f"SceneConfig.integrator must be one of {tuple(_INTEGRATORS)}, got {self.integrator!r}")
        if self.table is not None and not isinstance(self.table, Box):
            raise TypeError(f"SceneConfig.table must be a Box or None, got {type(self.table).__name__}")
        if isinstance(self.obstacles, (Box, Sphere)):
            raise TypeError("SceneConfig.obstacles must be a tuple of Box / Sphere, got a single obstacle: "
                            "write obstacles=(obstacle,)")
        obstacles = tuple(self.obstacles)
        for index, obstacle in enumerate(obstacles):
            if not isinstance(obstacle, (Box, Sphere)):
                raise TypeError(f"SceneConfig.obstacles[{index}] must be a Box or a Sphere, "
                                f"got {type(obstacle).__name__}")
        object.__setattr__(self, "obstacles", obstacles)
        object.__setattr__(self, "frozen_joint_positions",
                           tuple((str(k), float(v)) for k, v in dict(self.frozen_joint_positions).items()))

    def replace(self, **changes) -> "SceneConfig":
        return dataclasses.replace(self, **changes)

    @property
    def boxes(self) -> tuple[Box, ...]:
        """The table (if any) and the box obstacles, in that order."""
        return ((self.table,) if self.table is not None else ()) + tuple(o for o in self.obstacles if isinstance(o, Box))

    @property
    def spheres(self) -> tuple[Sphere, ...]:
        return tuple(o for o in self.obstacles if isinstance(o, Sphere))

    def world(self, *, floor: bool | None = None, max_spheres: int | None = None, max_boxes: int | None = None,
              max_capsules: int = 0):
        """The scene's obstacles as a `storm_jax.world.PrimitiveWorld` for the collision costs.

        Table and box obstacles become (oriented) boxes, sphere obstacles spheres, and the floor
        (when `floor`, default: the scene's) the half-space z < 0. max_*: padded counts (default:
        exactly this scene's); keep them equal across the worlds one jitted controller sees.
        """
        from storm_jax.world import make_world

        boxes = [dict(center=b.center, half_size=b.half_size, quaternion=b.quaternion) for b in self.boxes]
        spheres = [s.center + (s.radius,) for s in self.spheres]
        floor = self.floor if floor is None else bool(floor)
        return make_world(spheres=spheres, boxes=boxes, table_height=0.0 if floor else None,
                          max_spheres=len(spheres) if max_spheres is None else max_spheres,
                          max_boxes=len(boxes) if max_boxes is None else max_boxes, max_capsules=max_capsules)


def _urdf_efforts(urdf_path: Path) -> dict[str, float]:
    """{joint: effort} from the URDF's <limit effort=...> (MuJoCo keeps it as actuatorfrcrange too)."""
    efforts = {}
    for joint in ElementTree.parse(urdf_path).getroot().iter("joint"):
        limit = joint.find("limit")
        if limit is not None and limit.get("effort") is not None:
            efforts[joint.get("name")] = float(limit.get("effort"))
    return efforts


def _skip_pairs(urdf_path: Path) -> list[tuple[str, str]]:
    """Link pairs excluded from self-collision: `collision_spheres.json` beside the URDF, if any."""
    spheres = urdf_path.parent / "collision_spheres.json"
    if not spheres.is_file():
        return []
    return [tuple(pair) for pair in json.loads(spheres.read_text()).get("skip_pairs", [])]


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, np.float64), np.asarray(b, np.float64))
    return out


def _freeze_joint(joint, value: float) -> None:
    """Folds a joint's position into its body's pose (the joint is then deleted by the caller)."""
    body = joint.parent
    if np.any(np.asarray(joint.pos) != 0):
        raise NotImplementedError(f"cannot freeze joint {joint.name!r}: its anchor is not at the body origin")
    axis = np.asarray(joint.axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    if joint.type == mujoco.mjtJoint.mjJNT_SLIDE:
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, np.asarray(body.quat, np.float64))
        body.pos = np.asarray(body.pos) + rotation.reshape(3, 3) @ (axis * value)
    elif joint.type == mujoco.mjtJoint.mjJNT_HINGE:
        turn = np.zeros(4)
        mujoco.mju_axisAngle2Quat(turn, axis, value)
        body.quat = _quat_multiply(np.asarray(body.quat), turn)
    else:
        raise NotImplementedError(f"cannot freeze joint {joint.name!r} of type {joint.type}")


def build_spec(joint_names: Sequence[str], config: SceneConfig = SceneConfig(),
               urdf_path: str | Path | None = None) -> mujoco.MjSpec:
    """The scene as an editable `mujoco.MjSpec` (see the module docstring for what it adds).

    joint_names: the driven joints, in the controller's q order (e.g. `chain.joint_names`); every
        other movable joint of the URDF is removed (welded at its frozen position).
    urdf_path: default: the Panda's `robots/franka_panda/panda.urdf`.
    """
    if not isinstance(config, SceneConfig):
        raise TypeError(f"config must be a SceneConfig, got {type(config).__name__}")
    path = Path(urdf_path) if urdf_path is not None else robot_file(*PANDA_URDF)
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    joint_names = tuple(joint_names)
    dof = len(joint_names)
    if dof == 0 or len(set(joint_names)) != dof:
        raise ValueError(f"joint_names must be a non-empty list of distinct joints, got {joint_names}")

    spec = mujoco.MjSpec.from_file(str(path))
    available = [joint.name for joint in spec.joints]
    missing = [name for name in joint_names if name not in available]
    if missing:
        raise ValueError(f"joints {missing} not in {path}; joints: {', '.join(available)}")
    for name, values in (("stiffness", config.stiffness), ("damping", config.damping),
                         ("torque_limits", config.torque_limits)):
        if values is not None and len(values) != dof:
            raise ValueError(f"SceneConfig.{name} has {len(values)} values; the scene drives {dof} joints")
    frozen = dict(config.frozen_joint_positions)
    unknown = sorted(set(frozen) - set(available))
    if unknown:
        raise ValueError(f"SceneConfig.frozen_joint_positions names unknown joints {unknown}")

    # Remove the joints the controller does not drive, so the plant has exactly its dof.
    for joint in list(spec.joints):
        if joint.name in joint_names:
            continue
        low, high = joint.range
        value = frozen.get(joint.name, float(np.clip(0.0, low, high)) if low < high else 0.0)
        _freeze_joint(joint, value)
        spec.delete(joint)

    efforts = _urdf_efforts(path)
    if config.torque_limits is not None:
        limits = config.torque_limits
    else:
        absent = [name for name in joint_names if not efforts.get(name, 0) > 0]
        if absent:
            raise ValueError(f"the URDF gives no effort limit for {absent}: set SceneConfig.torque_limits")
        limits = tuple(efforts[name] for name in joint_names)

    for name in joint_names:
        joint = spec.joint(name)
        joint.armature = config.armature
        damping = np.zeros(3)  # mujoco 4 takes a damping polynomial; its linear term is the viscous one
        damping[0] = config.joint_damping
        joint.damping = damping

    # Contact bits: robot geoms are everything the URDF brought (all below panda_link0).
    robot_affinity = _SCENE_BIT | (_ROBOT_BIT if config.self_collision else 0)
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = _ROBOT_BIT, robot_affinity
    robot_geom_count = len(spec.geoms)
    if config.floor:
        floor = spec.worldbody.add_geom()
        floor.name, floor.type, floor.size = "floor", mujoco.mjtGeom.mjGEOM_PLANE, [0.0, 0.0, 0.05]
        floor.contype, floor.conaffinity = _SCENE_BIT, _ROBOT_BIT
    named = ([("table", config.table)] if config.table is not None else []) + \
        [(f"obstacle_{i}", o) for i, o in enumerate(config.obstacles)]
    for name, shape in named:
        geom = spec.worldbody.add_geom()
        geom.name, geom.pos = name, list(shape.center)
        if isinstance(shape, Box):
            geom.type, geom.size, geom.quat = mujoco.mjtGeom.mjGEOM_BOX, list(shape.half_size), list(shape.quaternion)
        else:
            geom.type, geom.size = mujoco.mjtGeom.mjGEOM_SPHERE, [shape.radius, 0.0, 0.0]
        geom.contype, geom.conaffinity = _SCENE_BIT, _ROBOT_BIT
    body_names = {body.name for body in spec.bodies}
    for first, second in _skip_pairs(path):
        if first in body_names and second in body_names:
            exclude = spec.add_exclude()
            exclude.bodyname1, exclude.bodyname2 = first, second

    for name, kp, kd, limit in zip(joint_names, config.stiffness, config.damping, limits):
        actuator = spec.add_actuator()
        actuator.name = f"{name}_impedance"
        actuator.trntype = mujoco.mjtTrn.mjTRN_JOINT
        actuator.target = name
        actuator.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        actuator.gainprm[0] = 1.0
        actuator.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        actuator.biasprm[0], actuator.biasprm[1], actuator.biasprm[2] = 0.0, -kp, -kd
        actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        actuator.forcerange = [-limit, limit]

    spec.option.timestep = config.timestep
    spec.option.integrator = _INTEGRATORS[config.integrator]
    spec.option.iterations = config.solver_iterations
    spec.option.ls_iterations = config.line_search_iterations
    pairs = config.max_contact_pairs
    if pairs is None:
        # A box's bounding sphere is loose: keep every robot-geom / box pair (spheres are exact).
        pairs = max(config.max_contacts, robot_geom_count * len(config.boxes))
    spec.add_numeric(name="max_geom_pairs", data=[pairs])
    spec.add_numeric(name="max_contact_points", data=[config.max_contacts])
    return spec


def build_model(joint_names: Sequence[str], config: SceneConfig = SceneConfig(),
                urdf_path: str | Path | None = None) -> mujoco.MjModel:
    """The compiled scene (see `build_spec`). Raises if it contains meshes (MJX cannot use them)."""
    model = build_spec(joint_names, config, urdf_path).compile()
    if model.nmesh:
        raise ValueError(f"the scene has {model.nmesh} meshes; MJX needs primitive geometry only")
    return model


def scene_xml(joint_names: Sequence[str], config: SceneConfig = SceneConfig(),
              urdf_path: str | Path | None = None) -> str:
    """The scene as MJCF text (for viewing or inspection; the URDF stays the source)."""
    spec = build_spec(joint_names, config, urdf_path)
    spec.compile()
    return spec.to_xml()
