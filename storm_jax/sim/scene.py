"""The MuJoCo scene the controller is judged on, built from the robot's own URDF.

    robot = load_robot("franka_panda")
    model = build_model(robot, SceneConfig())   # a mujoco.MjModel of robot.urdf_path, MJX-ready
    xml = scene_xml(robot)                      # the same scene as MJCF text

The URDF stays the one source of truth for kinematics, inertias, joint limits and torque limits
(MuJoCo reads URDF files directly). On top of it this module adds only what a URDF cannot say:

- joints the controller does not drive (the Panda's fingers) are removed, which welds their
  bodies at a frozen position (0 clipped into the joint's range, as `load_chain` freezes them);
- a floor plane (z = 0), an optional table box and static obstacles (a `storm_jax.world.World`:
  boxes, spheres, capsules), and optionally one obstacle that moves on a scripted path
  (`MovingObstacle`: a mocap body the plant moves every simulator step);
- contact filtering: robot vs scene, and robot vs itself between links that are neither
  parent/child (MuJoCo skips those itself) nor listed in the robot's spheres file's "skip_pairs";
- one joint-impedance actuator per driven joint (see `SceneConfig` for the control law; the gains
  are the robot's, `Robot.stiffness` / `damping`, unless the SceneConfig sets its own; a robot
  that ships none gets `derived_joint_gains`, from its URDF's link masses and inertias);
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

import mujoco
import numpy as np

from storm_jax.robot.robot import Robot
from storm_jax.validation import check_finite
from storm_jax.world.shapes import Box, Sphere, World

# contype / conaffinity bits: robot geoms collide with scene geoms, and with each other only when
# self-collision is on. Scene geoms never collide with each other.
_ROBOT_BIT, _SCENE_BIT = 1, 2
# the tray and its ball: the ball collides with the tray (and the floor), nothing else does
_BALL_BIT = 4
TRAY_BODY, BALL_BODY = "tray", "ball"

MOVING_BODY = "moving_obstacle"

_INTEGRATORS = {"implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST, "euler": mujoco.mjtIntegrator.mjINT_EULER}


@dataclasses.dataclass(frozen=True)
class MovingObstacle:
    """An obstacle that moves on a scripted straight path (a MuJoCo mocap body: it pushes the robot
    but nothing pushes it).

    shape: a Sphere or Box (storm_jax.world) at the path's start (its center). end [3]: where the
    path ends [m]; speed [m/s]; start_time [s]: it waits at the start until then; back_and_forth:
    after reaching the end it returns and repeats, else it stays at the end.
    """

    shape: Box | Sphere
    end: tuple[float, float, float]
    speed: float = 0.3
    start_time: float = 0.0
    back_and_forth: bool = False

    def __post_init__(self):
        if not isinstance(self.shape, (Box, Sphere)):
            raise TypeError(f"MovingObstacle.shape must be a storm_jax.world Box or Sphere, got "
                            f"{type(self.shape).__name__}")
        end = check_finite("MovingObstacle.end", self.end, 3)
        if np.allclose(end, self.shape.center):
            raise ValueError("MovingObstacle.end must differ from its shape's center (the path's start)")
        object.__setattr__(self, "end", end)
        for name, minimum, strict in (("speed", 0.0, True), ("start_time", 0.0, False)):
            value = getattr(self, name)
            number = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
            if not number or (value <= minimum if strict else value < minimum):
                raise ValueError(f"MovingObstacle.{name} must be a finite number {'>' if strict else '>='} "
                                 f"{minimum:g}, got {value!r}")
            object.__setattr__(self, name, float(value))
        object.__setattr__(self, "back_and_forth", bool(self.back_and_forth))

    @property
    def start(self) -> tuple[float, float, float]:
        return self.shape.center

    def position(self, time):
        """The obstacle's centre [..., 3] at times [...] s (jnp; numpy in works too)."""
        import jax.numpy as jnp

        start, end = jnp.asarray(self.start, jnp.float32), jnp.asarray(self.end, jnp.float32)
        length = float(np.linalg.norm(np.subtract(self.end, self.start)))
        travelled = jnp.maximum(self.speed * (jnp.asarray(time, jnp.float32) - self.start_time), 0.0)
        if self.back_and_forth:  # a triangle wave between 0 and the length
            travelled = length - jnp.abs(jnp.mod(travelled, 2 * length) - length)
        fraction = jnp.minimum(travelled / length, 1.0)
        return start + fraction[..., None] * (end - start)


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

    stiffness / damping: None (the default) takes the robot's (`Robot.stiffness` / `damping`, from
    its robot.json; the Panda's are Franka's joint impedance example gains); for a robot that
    ships none, `derived_joint_gains` derives them from the URDF's masses and inertias.
    """

    timestep: float = 0.002  # simulator step [s]; control_dt must be a whole multiple of it
    stiffness: tuple[float, ...] | None = None  # [dof] Nm/rad; None: the robot's
    damping: tuple[float, ...] | None = None  # [dof] Nm s/rad; None: the robot's
    torque_limits: tuple[float, ...] | None = None  # [dof] Nm; None: the URDF's joint efforts
    armature: float = 0.0  # reflected rotor inertia added to every driven joint [kg m^2] (URDF: none)
    joint_damping: float = 0.0  # passive viscous joint friction [Nm s/rad] (URDF: none)
    floor: bool = True  # a plane at z = 0 (the robot base stands on it)
    table: Box | None = None
    # Static obstacles, a storm_jax.world.World of boxes, spheres and capsules (robot vs obstacle
    # contacts only; they never touch the floor or each other). `obstacle_world()` adds the table
    # and the floor: one description for the plant and the collision costs.
    obstacles: World = World()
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
    # A tray fixed to the end-effector link and a free ball on it (storm_jax.tasks.tray.Tray). The
    # ball touches only the tray and the floor; the tray touches only the ball. The ball's free
    # joint comes after the robot's joints in qpos / qvel.
    tray: object | None = None
    # One obstacle on a scripted path (MovingObstacle), or None. Not in `obstacle_world()` (its
    # start pose is in `obstacle_world(moving=True)`); the plant's observation reports its position.
    moving_obstacle: MovingObstacle | None = None
    # Depth cameras (storm_jax.perception.DepthCamera) that the MJX plant ray-casts at their rate:
    # its observation then carries their joined point cloud (storm_jax.sim.perception).
    cameras: tuple = ()

    def __post_init__(self):
        if not (isinstance(self.timestep, (int, float)) and self.timestep > 0):
            raise ValueError(f"SceneConfig.timestep must be > 0, got {self.timestep!r}")
        for name in ("stiffness", "damping"):
            if getattr(self, name) is None:
                continue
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
        if not isinstance(self.obstacles, World):
            raise TypeError(f"SceneConfig.obstacles must be a storm_jax.world.World (e.g. World(boxes=(Box(...),))), "
                            f"got {type(self.obstacles).__name__}")
        if self.obstacles.table_height is not None:
            raise ValueError("SceneConfig.obstacles.table_height must be None: the scene's ground is "
                             "SceneConfig.floor (z = 0) and its table SceneConfig.table (a Box)")
        if self.tray is not None:
            from storm_jax.tasks.tray import Tray

            if not isinstance(self.tray, Tray):
                raise TypeError(f"SceneConfig.tray must be a storm_jax.tasks.tray.Tray or None, got "
                                f"{type(self.tray).__name__}")
        object.__setattr__(self, "frozen_joint_positions",
                           tuple((str(k), float(v)) for k, v in dict(self.frozen_joint_positions).items()))
        if self.moving_obstacle is not None and not isinstance(self.moving_obstacle, MovingObstacle):
            raise TypeError(f"SceneConfig.moving_obstacle must be a MovingObstacle or None, got "
                            f"{type(self.moving_obstacle).__name__}")
        from storm_jax.perception import DepthCamera

        cameras = (self.cameras,) if isinstance(self.cameras, DepthCamera) else tuple(self.cameras)
        for index, camera in enumerate(cameras):
            if not isinstance(camera, DepthCamera):
                raise TypeError(f"SceneConfig.cameras[{index}] must be a storm_jax.perception.DepthCamera, got "
                                f"{type(camera).__name__}")
        if len({camera.rate_hz for camera in cameras}) > 1:
            raise ValueError("SceneConfig.cameras must share one rate_hz (the plant delivers their clouds together)")
        object.__setattr__(self, "cameras", cameras)

    def replace(self, **changes) -> "SceneConfig":
        return dataclasses.replace(self, **changes)

    def gains(self, robot: Robot) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(stiffness, damping), each [dof]: this config's where set, else the robot's."""
        if not isinstance(robot, Robot):
            raise TypeError(f"robot must be a storm_jax Robot (load_robot(...)), got {type(robot).__name__}")
        gains, derived = [], None
        for index, name in enumerate(("stiffness", "damping")):
            values = getattr(self, name)
            if values is None:
                values = getattr(robot, name)
            if values is None:  # neither here nor in robot.json: the description's rule
                derived = derived_joint_gains(robot) if derived is None else derived
                values = derived[index]
            if len(values) != robot.dof:
                raise ValueError(f"SceneConfig.{name} has {len(values)} values; the scene drives {robot.dof} joints")
            gains.append(tuple(values))
        return gains[0], gains[1]

    @property
    def boxes(self) -> tuple[Box, ...]:
        """The table (if any) and the box obstacles, in that order."""
        return ((self.table,) if self.table is not None else ()) + self.obstacles.boxes

    def obstacle_world(self, *, floor: bool | None = None, moving: bool = False) -> World:
        """Everything the robot can hit as a `storm_jax.world.World` for the collision costs: the table
        and the obstacles, and the floor (when `floor`, default: the scene's) as the half-space z < 0.
        `.arrays()` of it is the PrimitiveWorld a task's parameters carry. moving: also the moving
        obstacle at its start, last of its kind (`storm_jax.sim.perception.tracked_obstacle_update`
        moves it in the arrays)."""
        floor = self.floor if floor is None else bool(floor)
        boxes, spheres = self.boxes, self.obstacles.spheres
        if moving and self.moving_obstacle is not None:
            shape = self.moving_obstacle.shape
            boxes, spheres = (boxes + (shape,), spheres) if isinstance(shape, Box) else (boxes, spheres + (shape,))
        return World(boxes=boxes, spheres=spheres, capsules=self.obstacles.capsules,
                     table_height=0.0 if floor else None)


# derived_joint_gains: every joint a critically damped spring of this natural frequency on its
# reference inertia. 20 rad/s is what the hand-set gains of the Panda, the FR3 and the UR5e give
# their shoulder and elbow joints (15-26 rad/s on MuJoCo's mass matrix at their start).
DERIVED_GAINS_FREQUENCY = 20.0  # [rad/s]
DERIVED_GAINS_DAMPING_RATIO = 1.0
# A wrist's own inertia is ~1 % of the shoulder's; springs that soft would let every disturbance
# through, so no joint's reference inertia is below this fraction of the largest one (the hand-set
# gains stiffen the wrists in the same way).
DERIVED_GAINS_INERTIA_FLOOR = 0.1


def derived_joint_gains(robot: Robot) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(stiffness [dof] Nm/rad, damping [dof] Nm s/rad) from the URDF's link masses and inertias,
    for a robot whose robot.json has none.

    The rule: I_j = max(M_jj(q_ref), DERIVED_GAINS_INERTIA_FLOOR * max_k M_kk(q_ref)), with M(q)
    MuJoCo's joint-space mass matrix of the URDF and q_ref the robot's "start" configuration (else
    the middle of the joint ranges); stiffness_j = I_j w^2 and damping_j = 2 zeta I_j w, with
    w = DERIVED_GAINS_FREQUENCY and zeta = DERIVED_GAINS_DAMPING_RATIO. A ValueError names the
    robot when its URDF has no mass on the driven joints (nothing to derive them from).
    """
    if robot.urdf_path is None:
        raise ValueError(f"no stiffness for robot {robot.name!r}: it has no URDF to derive gains from; set "
                         f"SceneConfig(stiffness=..., damping=...) with {robot.dof} values")
    advice = f"set SceneConfig(stiffness=..., damping=...) with {robot.dof} values"
    try:
        model = mujoco.MjModel.from_xml_path(str(robot.urdf_path))
    except ValueError as error:  # MuJoCo refuses moving bodies without mass
        raise ValueError(f"no stiffness for robot {robot.name!r}: robot.json has no \"stiffness\" / \"damping\" and "
                         f"MuJoCo cannot derive them from its URDF {robot.urdf_path} ({' '.join(str(error).split())}); "
                         f"{advice}") from error
    data = mujoco.MjData(model)
    chain = robot.chain
    if "start" in robot.configuration_names:
        reference = robot.configuration("start").astype(np.float64)
    else:
        lower, upper = np.asarray(chain.lower_limits, np.float64), np.asarray(chain.upper_limits, np.float64)
        bounded = np.isfinite(lower) & np.isfinite(upper)
        reference = np.where(bounded, (np.where(bounded, lower, 0.0) + np.where(bounded, upper, 0.0)) / 2, 0.0)
    dofs = []
    for name, q in zip(robot.joint_names, reference):
        joint = model.joint(name)
        data.qpos[joint.qposadr[0]] = q
        dofs.append(joint.dofadr[0])
    mujoco.mj_forward(model, data)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    own = np.diag(mass)[dofs]
    if not np.all(np.isfinite(own)) or not own.max() > 0:
        raise ValueError(f"no stiffness for robot {robot.name!r}: robot.json has no \"stiffness\" / \"damping\" and "
                         f"its URDF {robot.urdf_path} has no link masses to derive them from; {advice}")
    inertia = np.maximum(own, DERIVED_GAINS_INERTIA_FLOOR * own.max())
    frequency, ratio = DERIVED_GAINS_FREQUENCY, DERIVED_GAINS_DAMPING_RATIO
    return (tuple(float(v) for v in np.round(inertia * frequency**2, 3)),
            tuple(float(v) for v in np.round(2 * ratio * frequency * inertia, 3)))


def _urdf_efforts(urdf_path: Path) -> dict[str, float]:
    """{joint: effort} from the URDF's <limit effort=...> (MuJoCo keeps it as actuatorfrcrange too)."""
    efforts = {}
    for joint in ElementTree.parse(urdf_path).getroot().iter("joint"):
        limit = joint.find("limit")
        if limit is not None and limit.get("effort") is not None:
            efforts[joint.get("name")] = float(limit.get("effort"))
    return efforts


def _skip_pairs(spheres_file: str | None) -> list[tuple[str, str]]:
    """Link pairs excluded from self-collision: the robot's spheres file's "skip_pairs", if any."""
    if spheres_file is None:
        return []
    return [tuple(pair) for pair in json.loads(Path(spheres_file).read_text()).get("skip_pairs", [])]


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


def build_spec(robot: Robot, config: SceneConfig = SceneConfig()) -> mujoco.MjSpec:
    """The scene of `robot` as an editable `mujoco.MjSpec` (see the module docstring for what it adds).

    The scene is `robot.urdf_path`; it drives `robot.joint_names`, in the controller's q order,
    and removes every other movable joint of the URDF (welded at its frozen position). Gains:
    `config.gains(robot)`; self-collision exclusions: `robot.spheres_file`'s "skip_pairs".
    """
    if not isinstance(robot, Robot):
        raise TypeError(f"robot must be a storm_jax Robot (load_robot(...) or Robot.from_chain(chain, urdf_path)), "
                        f"got {type(robot).__name__}")
    if not isinstance(config, SceneConfig):
        raise TypeError(f"config must be a SceneConfig, got {type(config).__name__}")
    if robot.urdf_path is None:
        raise ValueError(f"robot {robot.name!r} has no urdf_path: the MuJoCo scene is built from its URDF")
    path = Path(robot.urdf_path)
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    joint_names = tuple(robot.joint_names)
    dof = len(joint_names)
    if dof == 0:
        raise ValueError(f"robot {robot.name!r} drives no joints")
    # (not `damping`: the joint loop below has its own damping polynomial)
    actuator_stiffness, actuator_damping = config.gains(robot)

    spec = mujoco.MjSpec.from_file(str(path))
    available = [joint.name for joint in spec.joints]
    missing = [name for name in joint_names if name not in available]
    if missing:
        raise ValueError(f"joints {missing} not in {path}; joints: {', '.join(available)}")
    if config.torque_limits is not None and len(config.torque_limits) != dof:
        raise ValueError(f"SceneConfig.torque_limits has {len(config.torque_limits)} values; "
                         f"the scene drives {dof} joints")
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

    # Contact bits: robot geoms are everything the URDF brought (all on robot bodies).
    robot_affinity = _SCENE_BIT | (_ROBOT_BIT if config.self_collision else 0)
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = _ROBOT_BIT, robot_affinity
    robot_geom_count = len(spec.geoms)
    if config.floor:
        floor = spec.worldbody.add_geom()
        floor.name, floor.type, floor.size = "floor", mujoco.mjtGeom.mjGEOM_PLANE, [0.0, 0.0, 0.05]
        floor.contype, floor.conaffinity = _SCENE_BIT, _ROBOT_BIT
    shapes = config.obstacles.boxes + config.obstacles.spheres + config.obstacles.capsules
    named = ([("table", config.table)] if config.table is not None else []) + \
        [(f"obstacle_{i}", o) for i, o in enumerate(shapes)]
    for name, shape in named:
        geom = spec.worldbody.add_geom()
        geom.name = name
        if isinstance(shape, Box):
            geom.pos = list(shape.center)
            geom.type, geom.size, geom.quat = mujoco.mjtGeom.mjGEOM_BOX, list(shape.half_size), list(shape.quaternion)
        elif isinstance(shape, Sphere):
            geom.pos = list(shape.center)
            geom.type, geom.size = mujoco.mjtGeom.mjGEOM_SPHERE, [shape.radius, 0.0, 0.0]
        else:
            geom.type, geom.size = mujoco.mjtGeom.mjGEOM_CAPSULE, [shape.radius, 0.0, 0.0]
            geom.fromto = list(shape.start) + list(shape.end)
        geom.contype, geom.conaffinity = _SCENE_BIT, _ROBOT_BIT
    if config.moving_obstacle is not None:
        _add_moving_obstacle(spec, config.moving_obstacle)
    body_names = {body.name for body in spec.bodies}
    for first, second in _skip_pairs(robot.spheres_file):
        if first in body_names and second in body_names:
            exclude = spec.add_exclude()
            exclude.bodyname1, exclude.bodyname2 = first, second

    for name, kp, kd, limit in zip(joint_names, actuator_stiffness, actuator_damping, limits):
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

    if config.tray is not None:
        _add_tray(spec, robot, config)

    spec.option.timestep = config.timestep
    spec.option.integrator = _INTEGRATORS[config.integrator]
    spec.option.iterations = config.solver_iterations
    spec.option.ls_iterations = config.line_search_iterations
    pairs = config.max_contact_pairs
    if pairs is None:
        # A box's bounding sphere is loose: keep every robot-geom / box pair (spheres are exact).
        moving_box = isinstance(getattr(config.moving_obstacle, "shape", None), Box)
        pairs = max(config.max_contacts, robot_geom_count * (len(config.boxes) + moving_box))
    spec.add_numeric(name="max_geom_pairs", data=[pairs])
    spec.add_numeric(name="max_contact_points", data=[config.max_contacts])
    return spec


def _add_moving_obstacle(spec: mujoco.MjSpec, obstacle: MovingObstacle) -> None:
    """The moving obstacle as a mocap body (the plant sets its position every simulator step)."""
    body = spec.worldbody.add_body()
    body.name, body.mocap, body.pos = MOVING_BODY, True, list(obstacle.start)
    geom = body.add_geom()
    geom.name = MOVING_BODY
    shape = obstacle.shape
    if isinstance(shape, Box):
        geom.type, geom.size, geom.quat = mujoco.mjtGeom.mjGEOM_BOX, list(shape.half_size), list(shape.quaternion)
    else:
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_SPHERE, [shape.radius, 0.0, 0.0]
    geom.contype, geom.conaffinity = _SCENE_BIT, _ROBOT_BIT


def _add_tray(spec: mujoco.MjSpec, robot: Robot, config: SceneConfig) -> None:
    """The tray as a body fixed to the end-effector link, the ball as a free body (see Tray)."""
    tray = config.tray
    link = robot.chain.link_names[robot.chain.end_effector]
    parent = spec.body(link)
    if parent is None:
        raise ValueError(f"the scene has no body {link!r} (the end-effector link) to fix the tray to")
    # tray frame: half a turn about the link's x axis, `offset` along the link's z (LINK_TO_TRAY)
    body = parent.add_body()
    body.name, body.pos, body.quat = TRAY_BODY, [0.0, 0.0, tray.offset], [0.0, 1.0, 0.0, 0.0]
    plate = body.add_geom()
    plate.name, plate.type = "tray_plate", mujoco.mjtGeom.mjGEOM_BOX
    plate.size = [tray.half_size[0], tray.half_size[1], 0.5 * tray.thickness]
    plate.pos = [0.0, 0.0, -0.5 * tray.thickness]  # the body origin is the top surface's centre
    plate.mass, plate.friction = tray.tray_mass, list(tray.friction)
    plate.contype, plate.conaffinity = _BALL_BIT, 0
    ball = spec.worldbody.add_body()
    ball.name = BALL_BODY
    ball.add_freejoint().name = "ball_free"
    sphere = ball.add_geom()
    sphere.name, sphere.type, sphere.size = "ball", mujoco.mjtGeom.mjGEOM_SPHERE, [tray.ball_radius, 0.0, 0.0]
    sphere.mass, sphere.friction = tray.ball_mass, list(tray.friction)
    sphere.condim = 6  # rolling friction too: without it a ball keeps rolling on a level tray forever
    sphere.contype, sphere.conaffinity = _BALL_BIT, _BALL_BIT | _SCENE_BIT


def build_model(robot: Robot, config: SceneConfig = SceneConfig()) -> mujoco.MjModel:
    """The compiled scene (see `build_spec`). Raises if it contains meshes (MJX cannot use them)."""
    model = build_spec(robot, config).compile()
    if model.nmesh:
        raise ValueError(f"the scene has {model.nmesh} meshes; MJX needs primitive geometry only")
    return model


def scene_xml(robot: Robot, config: SceneConfig = SceneConfig()) -> str:
    """The scene as MJCF text (for viewing or inspection; the URDF stays the source)."""
    spec = build_spec(robot, config)
    spec.compile()
    return spec.to_xml()
