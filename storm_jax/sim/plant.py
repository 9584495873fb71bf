"""The physics plant: a MuJoCo model of the robot tracking the controller's joint commands (MJX).

    plant = make_plant(robot, control_dt=0.02)          # robot = load_robot("franka_panda")
    state = plant.reset(q0)                             # MjxState (mjx.Data inside), jit/vmap-able
    state = plant.step(state, command)                  # one control period (a JointState [dof])
    seen = plant.observe(state)                         # Observation: joints, torques, contacts, sensors
    states = plant.step_batch(states, commands)         # a batch of worlds (storm_jax.sim.Plant)

Between two control calls the plant runs `substeps = control_dt / timestep` simulator steps. The
joint reference over the period comes from the previous command and the new one (see
`TrackingConfig`); each substep the actuators get ctrl = stiffness * q_ref + damping * qd_ref +
tau_ff (the actuator bias subtracts stiffness * q + damping * qd, see `SceneConfig`), with
tau_ff = M(q) qdd_ref + c(q, qd) (gravity, Coriolis) when `feedforward` is on, else gravity and
Coriolis only: the real Panda's joint impedance mode compensates gravity itself.

What this models: a robot whose joint controller runs at 1 kHz / 500 Hz (here: every 2 ms
simulator step) and receives a position / velocity / acceleration target every control period
(50 Hz), like a joint-impedance interface streaming a trajectory (franka_ros's joint impedance
example, libfranka's joint-impedance gains). The controller interpolates the 50 Hz targets
linearly (or holds them) and, at each of its own ticks, compares the reference *for that instant*
with the state it has just measured: tau = K (q_ref(t) - q(t)) + D (qd_ref(t) - qd(t)) + M(q) qdd_ref
+ c(q, qd). The command for period k is the state the controller wants at its end, so the plant
lags a smooth reference by the impedance tracking error only (~1e-4 rad at the Panda's gains).

M and c are read from the data of the previous substep (MuJoCo fills them during `mj_step`
before integrating), so they lag the state by one simulator step (2 ms): the same in MJX and in
C MuJoCo, and like a real torque loop working from the last measurement.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import sys
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from storm_jax.perception import DepthCamera, PointCloud, cloud_from_ranges, is_frame_step, join_clouds
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.robot import Robot
from storm_jax.sim.interface import ContactSummary, Observation, Plant, at_rest, no_contacts, sensor_key
from storm_jax.sim.scene import BALL_BODY, MOVING_BODY, TRAY_BODY, SceneConfig, build_model
from storm_jax.types import JointState

INTERPOLATIONS = ("linear", "hold")


# What `from mujoco import mjx` prints when its optional Warp (GPU) backend is not installed: one
# line for warp, one for mujoco_warp. We never use that backend, so those lines are only noise.
MISSING_WARP_LINES = ("Failed to import warp: No module named 'warp'",
                      "Failed to import mujoco_warp: No module named 'warp'")


def _import_mjx():
    # Imported on first use (importing storm_jax.sim prints nothing), with the missing-Warp lines
    # dropped; anything else the import prints (a broken Warp install, say) still comes through.
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        from mujoco import mjx
    sys.stdout.write("".join(line for line in printed.getvalue().splitlines(keepends=True)
                             if line.rstrip("\n") not in MISSING_WARP_LINES))
    return mjx


# the geom types mjx.ray intersects (mujoco-mjx 3.17: mujoco/mjx/_src/ray.py)
RAY_GEOM_TYPES = (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
                  mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_MESH)


def check_ray_geoms(model: mujoco.MjModel) -> None:
    """Raises if a visible geom of `model` has a type mjx.ray cannot intersect (it would be
    invisible to the simulated cameras)."""
    visible = model.geom_rgba[:, 3] != 0
    unsupported = sorted({mujoco.mjtGeom(int(t)).name for t in model.geom_type[visible]
                          if int(t) not in [int(k) for k in RAY_GEOM_TYPES]})
    if unsupported:
        from importlib import metadata

        raise ValueError(f"the scene has visible geoms of types {unsupported}, which mjx.ray (mujoco-mjx "
                         f"{metadata.version('mujoco-mjx')}) cannot intersect: the cameras would not see them")


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    """How the plant turns a JointState into a joint reference over one control period.

    interpolation: "linear": q_ref and qd_ref move linearly from the previous command to the new
        one over the period, reaching the new one at its end (a continuous reference, like a
        robot-side trajectory interpolator); "hold": the new command from the start of the period.
    feedforward: add M(q) qdd_cmd to the torque (computed-torque feedforward); gravity and
        Coriolis torques are always added.
    """

    interpolation: str = "linear"
    feedforward: bool = True

    def __post_init__(self):
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"TrackingConfig.interpolation must be one of {INTERPOLATIONS}, "
                             f"got {self.interpolation!r}")


class MjxState(NamedTuple):
    """One world of the MJX plant: the simulator data, the command it executed last (the start of
    the next period's reference), the contacts of the last period, the control periods run []
    int32 and the sensors' key."""

    data: Any  # mjx.Data
    command: JointState
    contacts: ContactSummary
    step: jnp.ndarray
    key: jnp.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class MjxPlant(Plant):
    """A built plant: the MuJoCo model, its MJX copy, and the static facts the loops need; one
    world per call (`reset` / `step` / `observe`), batched by vmap (storm_jax.sim.Plant)."""

    model: mujoco.MjModel
    mjx_model: Any  # mjx.Model
    scene: SceneConfig
    tracking: TrackingConfig
    joint_names: tuple[str, ...]
    control_dt: float
    substeps: int
    stiffness: np.ndarray  # [dof] float32
    damping: np.ndarray  # [dof]
    torque_limits: np.ndarray  # [dof]
    robot_geoms: np.ndarray  # [ngeom] bool: geoms on robot bodies (not the world, tray or ball)
    tray_body: int = -1  # body ids of the tray and the ball (SceneConfig.tray), -1 without one
    ball_body: int = -1
    moving_mocap: int = -1  # mocap index of SceneConfig.moving_obstacle's body, -1 without one

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def has_sensors(self) -> bool:
        """Whether the plant measures more than the joints (a tray's ball, a moving obstacle, cameras)."""
        return self.ball_body >= 0 or self.moving_mocap >= 0 or bool(self.scene.cameras)

    def reset(self, joint_positions, joint_velocities=None, key=None) -> MjxState:
        """The plant at rest at q [dof] (velocities default to 0), after one forward pass.

        The forward pass fills M and the bias forces that the first substep's feedforward reads; it
        also gives the data the same pytree types as `step` returns (no retrace in scan).
        """
        mjx = _import_mjx()
        command = at_rest(joint_positions, joint_velocities)
        q, qd = command.joint_positions, command.joint_velocities
        data = mjx.make_data(self.mjx_model)
        extra_v = data.qvel.shape[0] - qd.shape[0]  # a tray scene's free ball
        data = data.replace(qpos=jnp.concatenate([q, data.qpos[q.shape[0]:]]),
                            qvel=jnp.concatenate([qd, jnp.zeros(extra_v, jnp.float32)]))
        if self.ball_body >= 0:  # put the ball on the tray, at rest, where the tray is at q
            data = mjx.kinematics(self.mjx_model, data)
            ball = ball_start_position(self, data.xpos[self.tray_body], data.xmat[self.tray_body])
            data = data.replace(qpos=data.qpos.at[-7:].set(jnp.concatenate([ball, jnp.array([1.0, 0, 0, 0])])))
        data = mjx.forward(self.mjx_model, place_moving_obstacle(self, data))
        return MjxState(data, command, no_contacts(), jnp.zeros((), jnp.int32), sensor_key(key))

    def step(self, state: MjxState, command: JointState) -> MjxState:
        """Runs one control period (`substeps` MJX steps) from the last command to `command`."""
        mjx = _import_mjx()
        model = self.mjx_model
        stiffness, damping = jnp.asarray(self.stiffness), jnp.asarray(self.damping)
        previous, dof = state.command, self.dof

        def substep(data, index):
            q_ref, qd_ref, qdd_ref = joint_reference(self, previous, command, index)
            feedforward = data.qfrc_bias
            if self.tracking.feedforward:  # the robot's rows of M (q) [qdd_ref, 0 for a free ball]
                padded = jnp.concatenate([qdd_ref, jnp.zeros(feedforward.shape[0] - dof, qdd_ref.dtype)])
                feedforward = feedforward + mjx.mul_m(model, data, padded)
            data = place_moving_obstacle(self, data)  # where its path has it at the step's start
            data = mjx.step(model, data.replace(ctrl=stiffness * q_ref + damping * qd_ref + feedforward[:dof]))
            # contact distances of this step are those of the state it started from (mj_step order)
            return data, _contact_summary_mjx(self, data)

        data, per_step = jax.lax.scan(substep, state.data, jnp.arange(self.substeps))
        contacts = ContactSummary(per_step.self_penetration.max(), per_step.scene_penetration.max(),
                                  per_step.num_contacts.max())
        return MjxState(data, command, contacts, state.step + 1, state.key)

    def _joints(self, state: MjxState) -> Observation:
        data, command = state.data, state.command
        return Observation(data.qpos[:self.dof], data.qvel[:self.dof], command.joint_accelerations, command,
                           data.actuator_force, state.contacts)

    def observe(self, state: MjxState) -> Observation:
        sensors = plant_sensors(self, state.data, state.step, state.key) if self.has_sensors else None
        return self._joints(state)._replace(sensors=sensors)

    def observe_batch(self, states: MjxState) -> Observation:
        """observe over [worlds]; the cameras' frame test reads the step count of the first world
        (a batch is stepped together), so steps without a frame skip the cast for every world."""
        seen = jax.vmap(self._joints)(states)
        if not self.has_sensors:
            return seen
        sensors = jax.vmap(plant_sensors, in_axes=(None, 0, None, 0))(self, states.data, states.step[0], states.key)
        return seen._replace(sensors=sensors)


def make_plant(robot: Robot, control_dt: float, scene: SceneConfig = SceneConfig(),
               tracking: TrackingConfig = TrackingConfig()) -> MjxPlant:
    """Builds the scene of `robot` (its URDF, joints and gains, see `build_spec`) and checks it
    matches `robot.chain` (same joints, order, limits).

    control_dt: the controller's period (MPCConfig.control_dt); a whole multiple of the timestep.
    scene: floor, table, obstacles, solver; its stiffness / damping default to the robot's.
    """
    if isinstance(robot, KinematicChain):
        raise TypeError("make_plant takes a Robot, not a bare KinematicChain: storm_jax.load_robot(name) "
                        "(e.g. 'franka_panda'), or Robot.from_chain(chain, urdf_path) with SceneConfig gains")
    if not isinstance(robot, Robot):
        raise TypeError(f"robot must be a storm_jax Robot (load_robot(...)), got {type(robot).__name__}")
    if not isinstance(scene, SceneConfig):
        raise TypeError(f"scene must be a SceneConfig, got {type(scene).__name__}")
    if not isinstance(tracking, TrackingConfig):
        raise TypeError(f"tracking must be a TrackingConfig, got {type(tracking).__name__}")
    if jax.config.jax_enable_x64:
        # MJX inside lax.scan breaks with 64-bit types (int32 vs int64 carries): keep float32.
        raise RuntimeError("the MJX plant needs JAX_ENABLE_X64 off (jax.config.update('jax_enable_x64', False))")
    ratio = float(control_dt) / scene.timestep
    substeps = int(round(ratio))
    if substeps < 1 or abs(ratio - substeps) > 1e-6:
        raise ValueError(f"control_dt ({control_dt}) must be a whole multiple of the simulator timestep "
                         f"({scene.timestep})")
    chain = robot.chain
    model = build_model(robot, scene)
    names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt))
    # The loops read qpos[:dof] / qvel[:dof] as the controller's q / qd: the order must be the
    # chain's; a tray scene's ball adds one free joint after them.
    extra = 1 if scene.tray is not None else 0
    robot_names = names[:len(names) - extra]
    free = 7 * extra, 6 * extra
    if robot_names != tuple(chain.joint_names) or model.nq != chain.dof + free[0] or model.nv != chain.dof + free[1]:
        raise ValueError(f"the scene's joints {robot_names} do not match the chain's {chain.joint_names}")
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    if not np.allclose(model.jnt_range[:chain.dof], np.stack([lower, upper], -1), atol=1e-5):
        raise ValueError("the scene's joint ranges differ from the chain's limits (different URDFs?)")
    tray_body = ball_body = -1
    if scene.tray is not None:
        tray_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TRAY_BODY)
        ball_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, BALL_BODY)
    moving_body = moving_mocap = -1
    if scene.moving_obstacle is not None:
        moving_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, MOVING_BODY)
        moving_mocap = int(model.body_mocapid[moving_body])
    robot_geoms = (model.geom_bodyid != 0) & ~np.isin(model.geom_bodyid, [tray_body, ball_body, moving_body])
    if scene.cameras:
        check_ray_geoms(model)
    mjx_model = _import_mjx().put_model(model)
    return MjxPlant(
        model=model, mjx_model=mjx_model, scene=scene, tracking=tracking, joint_names=robot_names,
        control_dt=float(control_dt), substeps=substeps,
        stiffness=(-model.actuator_biasprm[:, 1]).astype(np.float32),
        damping=(-model.actuator_biasprm[:, 2]).astype(np.float32),
        torque_limits=model.actuator_forcerange[:, 1].astype(np.float32),
        robot_geoms=robot_geoms, tray_body=int(tray_body), ball_body=int(ball_body), moving_mocap=moving_mocap,
    )


def mass_matrix_function(plant: MjxPlant):
    """A jittable q [dof] -> M(q) [dof, dof] of the plant's MJX model (armature included: the M the
    plant's feedforward applies), for the OSC baseline (`storm_jax.make_osc(robot,
    mass_matrix_function(plant))`). The arm's coordinates come first in the model; a tray scene's free
    ball after them is decoupled from the arm and cut off. Runs only the position stages M needs
    (kinematics, com_pos, crb), not MJX's collision."""
    if not isinstance(plant, MjxPlant):
        raise TypeError(f"mass_matrix_function needs an MJX plant (make_plant), got {type(plant).__name__}")
    mjx = _import_mjx()
    model, dof = plant.mjx_model, plant.dof
    rest = mjx.make_data(model)

    def mass_matrix(q):
        data = rest.replace(qpos=rest.qpos.at[:dof].set(q))
        data = mjx.crb(model, mjx.com_pos(model, mjx.kinematics(model, data)))
        return mjx.full_m(model, data)[:dof, :dof].astype(jnp.float32)

    return mass_matrix


def check_joint_array(plant: Plant, values, name: str, batched: bool = False) -> np.ndarray:
    """Checks joint values: [dof], or [worlds, dof] when batched; finite. Returns float32 numpy."""
    array = np.asarray(values, dtype=np.float64)
    if batched:
        ok = array.ndim == 2 and array.shape[0] > 0 and array.shape[1] == plant.dof
    else:
        ok = array.shape == (plant.dof,)
    if not ok:
        expected = "[worlds, dof]" if batched else "[dof]"
        raise ValueError(f"{name} must have shape {expected} with dof = {plant.dof} "
                         f"(joints {', '.join(plant.joint_names)}), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or inf")
    return array.astype(np.float32)


def joint_reference(plant: MjxPlant, previous: JointState, command: JointState, substep):
    """(q_ref, qd_ref, qdd_ref), each [dof], for substep `substep` (0-based) of a control period.

    The reference is the one for the substep's start time, `substep / substeps` of the way: the
    torque of a substep is computed from the state at its start (the last measurement), as a real
    1 kHz impedance loop compares the measured joint state with the reference interpolated at the
    same instant. A reference for the substep's *end* (one simulator step ahead of the state it is
    compared with) adds stiffness * qd * timestep of torque in the direction of motion, so the plant
    ends each period ~1.5 % faster than commanded; a controller that builds its next command from
    the measured state then compounds that (zero-acceleration commands grew |qd| from 0.38 to 2.2
    rad/s in 2 s). Works on jnp and np arrays alike.
    """
    if plant.tracking.interpolation == "hold":
        return command.joint_positions, command.joint_velocities, command.joint_accelerations
    fraction = substep / plant.substeps
    q = previous.joint_positions + fraction * (command.joint_positions - previous.joint_positions)
    qd = previous.joint_velocities + fraction * (command.joint_velocities - previous.joint_velocities)
    return q, qd, command.joint_accelerations


def place_moving_obstacle(plant: MjxPlant, data):
    """`data` with the moving obstacle (if the scene has one) where its path has it at data.time:
    MJX data (jnp, returns new data) or MuJoCo's MjData (numpy, in place, returned)."""
    if plant.moving_mocap < 0:
        return data
    position = plant.scene.moving_obstacle.position(data.time)
    if isinstance(data, mujoco.MjData):
        data.mocap_pos[plant.moving_mocap] = np.asarray(position, np.float64)
        return data
    return data.replace(mocap_pos=data.mocap_pos.at[plant.moving_mocap].set(position))


def ball_start_position(plant: MjxPlant, tray_position, tray_rotation):
    """World position [3] of the ball at reset: `Tray.ball_start` on the tray surface (jnp or np)."""
    tray = plant.scene.tray
    offset = tray_rotation @ np.array([tray.ball_start[0], tray.ball_start[1], tray.ball_radius], np.float32)
    return tray_position + offset


def ball_observation(plant: MjxPlant, qpos, qvel) -> dict | None:
    """What a tray scene measures of its ball: world position [3] and linear velocity [3] (None
    without a tray). Works on jnp and np arrays."""
    if plant.ball_body < 0:
        return None
    return {"ball_position": qpos[-7:-4], "ball_velocity": qvel[-6:-3]}


def _contact_summary_mjx(plant: MjxPlant, data) -> ContactSummary:
    contact = data._impl.contact  # MJX keeps contacts in the backend-specific part of Data
    if contact.dist.shape[0] == 0:
        zero = jnp.zeros((), jnp.float32)
        return ContactSummary(zero, zero, jnp.zeros((), jnp.int32))
    robot = jnp.asarray(plant.robot_geoms)
    is_self = robot[contact.geom1] & robot[contact.geom2]
    is_scene = robot[contact.geom1] ^ robot[contact.geom2]  # not the ball on its tray
    depth = jnp.maximum(-contact.dist, 0.0)
    return ContactSummary(
        self_penetration=jnp.max(jnp.where(is_self, depth, 0.0)),
        scene_penetration=jnp.max(jnp.where(is_scene, depth, 0.0)),
        num_contacts=jnp.sum(contact.dist < 0).astype(jnp.int32),
    )


# The plant's sensors. Ray casting is `mujoco.mjx.ray`, vmapped over the pixels (and over the
# worlds in observe_batch). In mujoco-mjx 3.17 it intersects planes, spheres, capsules, ellipsoids, boxes and meshes; cylinders
# and height fields are not supported, so a scene with them would be missing from the cloud (the
# scenes here hold planes, spheres and boxes only; `ray_cast` refuses a model with unsupported
# visible geoms). Like MuJoCo's C `mj_ray` (the tests' reference), it skips geoms whose colour is
# fully transparent. The cast reads the geom poses of the data the plant returns, which MuJoCo
# computed at the start of the period's last simulator step (one 2 ms step old).
#
# The plant casts only at the cameras' rate (`storm_jax.perception.is_frame_step`: 30 Hz in a 50 Hz
# loop is 3 frames every 5 steps) under a `lax.cond` on the step index, which is the same for every
# world, so steps without a frame skip the cast rather than compute and discard it; on those steps
# the observation's cloud is empty and `perception_update` keeps the last world model
# (observe_batch keeps the frame test outside the vmap over worlds: a batched test would cast every step).


def ray_cast(plant: MjxPlant, data, camera: DepthCamera) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(ranges [P], geom_ids [P]): the distance [m] along each of the camera's unit rays to the
    first visible geom of one world's MJX data (-1 and geom -1 where the ray hits nothing); jittable."""
    if not isinstance(camera, DepthCamera):
        raise TypeError(f"camera must be a DepthCamera, got {type(camera).__name__}")
    mjx = _import_mjx()
    model = plant.mjx_model
    if model.mat_rgba.shape[0] == 0:
        # mjx.ray (3.17) reads mat_rgba[geom_matid] for every geom, which fails on a model without
        # materials (ours: the URDF brings none); one opaque row is never selected (geom_matid -1
        # takes the "no material" branch of its test) and makes the gather valid
        model = model.replace(mat_rgba=jnp.ones((1, 4), jnp.float32))
    origin, directions = camera.rays()
    origin = jnp.asarray(origin)
    return jax.vmap(lambda direction: mjx.ray(model, data, origin, direction))(jnp.asarray(directions))


def camera_cloud(plant: MjxPlant, data, key) -> PointCloud:
    """The joined cloud [sum of the cameras' pixels] of the scene's cameras (SceneConfig.cameras)
    for one world's MJX data, with each camera's noise and dropout (keys folded from `key`)."""
    cameras = plant.scene.cameras
    if not cameras:
        raise ValueError("the plant's scene has no cameras: SceneConfig(cameras=(DepthCamera(...),))")
    clouds = []
    for index, camera in enumerate(cameras):
        ranges, _ = ray_cast(plant, data, camera)
        clouds.append(cloud_from_ranges(camera, jnp.where(ranges < 0, jnp.inf, ranges), jax.random.fold_in(key, index)))
    return join_clouds(clouds)


def cloud_size(scene: SceneConfig) -> int:
    """Points per cloud of the scene's cameras (the static size of every observation)."""
    return sum(camera.num_pixels for camera in scene.cameras)


def plant_sensors(plant: MjxPlant, data, step, key) -> dict | None:
    """Everything one world of the MJX plant measures beyond the joints, at control step `step`
    (a traced int32, the same for every world) with sensor noise from `key`:

    - "ball_position", "ball_velocity" [3] (a tray scene: `ball_observation`);
    - "obstacle_position" [3]: the moving obstacle's centre now (SceneConfig.moving_obstacle);
    - "points" [P, 3], "point_valid" [P]: the cameras' cloud on a frame step, else all invalid.

    None when the plant measures nothing more.
    """
    observation = dict(ball_observation(plant, data.qpos, data.qvel) or {})
    if plant.moving_mocap >= 0:
        observation["obstacle_position"] = plant.scene.moving_obstacle.position(data.time)
    cameras = plant.scene.cameras
    if cameras:
        size = cloud_size(plant.scene)

        def capture(_):
            cloud = camera_cloud(plant, data, jax.random.fold_in(key, step))
            return cloud.points, cloud.valid

        def no_frame(_):
            return jnp.zeros((size, 3), jnp.float32), jnp.zeros(size, bool)

        frame = is_frame_step(step, cameras[0].rate_hz, plant.control_dt)
        observation["points"], observation["point_valid"] = jax.lax.cond(frame, capture, no_frame, None)
    return observation or None
