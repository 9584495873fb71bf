"""Operational-space control (Khatib): a torque-level task-space PD law shaped by the MJX model's
joint-space inertia, with a posture in the dynamically consistent null space. A baseline for the
MPC, run through the same closed loop and the same plant.

    controller = make_osc(robot, sim.mass_matrix_function(plant), OSCConfig())   # M(q) of an MJX plant's model
    params = controller.init(state, goal, jax.random.key(0))
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=200))

The law, each control step from the measured state (q, qd), base frame, J the end-effector's
geometric Jacobian [6, dof] (storm_jax.robot.kinematics), M(q) the MJX mass matrix [dof, dof]
(mjx.kinematics -> com_pos -> crb -> full_m, armature included, the same M the plant uses):

    e = (p_goal - p, r), R_goal = exp(r) R                 the reach metrics' errors (common.pose_error)
    v_des = clip(Kp / Kd e, max speed) (+ goal velocity)    velocity-saturated PD (per linear / angular part)
    a = Kd (v_des - J qd) - Jdot qd                        desired task acceleration [6]; = Kp e - Kd J qd
                                                           while unsaturated
    Lambda = (J M^-1 J^T + damping I)^-1                   task-space inertia [6, 6], damped near singularities
    tau_task = J^T Lambda a
    tau_posture = M (kp_posture w (posture - q) - kd_posture qd + limit_gain * limit push)
    tau = tau_task + (I - J^T Lambda J M^-1) tau_posture   the null space of Khatib's dynamically consistent
                                                           inverse: tau_posture adds no task acceleration
    qdd = M^-1 tau                                         (gravity and Coriolis c(q, qd) are compensated: below)

**What the plant applies.** The OSC is torque-level, the plant's interface is a JointState, so
the controller hands over the joint acceleration its torque produces, qdd = M^-1 tau, after the
limits of `common.limited_velocity` (by one factor for all joints, direction kept: the next
velocity within velocity_fraction x the velocity limits, no joint accelerating faster than
max_acceleration; per joint: a joint that has to brake to stop before its position limit), as
JointState(q + qd dt + qdd dt^2 / 2, qd + qdd dt, qdd): the exact constant-acceleration motion
over the period. The MJX plant with its computed-torque feedforward (TrackingConfig.feedforward=
True, the default) then applies, at every 2 ms simulator step,

    tau_plant = M(q) qdd + c(q, qd) + K (q_ref - q) + D (qd_ref - qd)

with M and c of the simulator state (one substep old, storm_jax.sim.plant): M qdd is the OSC torque
(tau_task + the null-space torque; where a limit scaled qdd, the torque of the scaled acceleration),
c(q, qd) the gravity/Coriolis compensation, and the joint impedance acts on the deviation from the
reference only: the plant interpolates q_ref linearly between the commands, at most qdd dt^2 / 8
(0.25 mrad at 5 rad/s^2) from the constant-acceleration path, and the model is the plant's own, so
the deviation stays small (0.1 mrad tracking error on the benchmark's local goals; more where the
arm touches itself or a joint limit). The law runs at the control rate (50 Hz: qdd is held over
each 20 ms period, its torque M(q(t)) qdd recomputed at the simulator rate); a real OSC would hold
tau, which differs by the change of M over 20 ms. The same plant and the same interface as the
MPC; the only model the OSC reads is the plant's own MJX model (no estimation error), which
favours it over a real robot.

On the kinematic plant (no dynamics) the same command is a resolved-acceleration controller: the
plant executes qd + qdd dt.

The gains are data (`OSCGains` in the params): a new goal or new gains never recompile.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.baselines.common import (
    BaselineConfig,
    BaselineController,
    acceleration_limits,
    check_reach_task,
    clip_norm,
    limit_repulsion,
    limited_velocity,
    make_entry_points,
    pose_error,
    position_limit_box,
)
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.kinematics import frames, jacobian_from_frames
from storm_jax.tasks.reach import ReachTask
from storm_jax.types import JointState


@struct.dataclass
class OSCGains:
    """The OSC gains (a pytree of [] float32 in the params; Python floats in the config).

    Stiffnesses in 1/s^2 and dampings in 1/s: they act on accelerations (the task through Lambda,
    the posture through M), so they are the same for a light and a heavy arm. Critical damping is
    2 sqrt(stiffness). Tuned on the benchmark's seed 0 (docs/baselines.md).
    """

    position_stiffness: float = 64.0  # [1/s^2]
    position_damping: float = 16.0  # [1/s] (critical: 2 sqrt(stiffness))
    orientation_stiffness: float = 36.0  # [1/s^2]
    orientation_damping: float = 12.0  # [1/s]
    max_linear_speed: float = 1.0  # [m/s] v_des's linear part is scaled down to this
    max_angular_speed: float = 2.0  # [rad/s]
    # added to J M^-1 J^T before the inverse (its entries are ~0.1-10 for the Panda, in 1/kg and
    # 1/(kg m^2)): bounds Lambda near singularities. 1e-3 and 1e-2 let the arm run through near-
    # singular poses at full acceleration and circle there (hard set, seed 0: 11-17 of 32 held);
    # 0.1-0.3: 20-22 of 32
    damping: float = 0.3
    posture_stiffness: float = 16.0  # [1/s^2] null-space pull to the goal's posture
    posture_damping: float = 8.0  # [1/s] null-space joint damping (also damps the null-space motion)
    limit_gain: float = 16.0  # [1/s^2] null-space push away from joint limits (rad inside the margin)


POSITIVE_GAINS = ("position_damping", "orientation_damping", "max_linear_speed", "max_angular_speed")


@dataclasses.dataclass(frozen=True)
class OSCConfig(BaselineConfig):
    """Static settings of the OSC (a change means a new compile).

    gains: the default gains (init's `weights={name: value}` or `with_gains` change them as data);
    the other fields: BaselineConfig's.
    """

    gains: OSCGains = OSCGains()
    gains_type: ClassVar[type] = OSCGains
    positive_gains: ClassVar[tuple[str, ...]] = POSITIVE_GAINS


def osc_torque(chain: KinematicChain, mass_matrix: jnp.ndarray, q: jnp.ndarray, qd: jnp.ndarray, goal,
               gains: OSCGains, limit_margin: float) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(tau [dof], qdd = M^-1 tau [dof]) of the law in the module docstring, before the limits, at
    (q, qd) [dof] with the mass matrix M(q) [dof, dof]; gravity and Coriolis not included (the
    plant compensates them)."""
    def pose_jacobian(configuration):
        rotations, positions = frames(chain, configuration)
        index = chain.end_effector
        return (positions[index], rotations[index]), jacobian_from_frames(chain, rotations, positions, index)

    # one FK pass and its tangent along qd: the pose, J and Jdot = dJ/dq . qd
    ((position, rotation), jacobian), (_, jacobian_rate) = jax.jvp(pose_jacobian, (q,), (qd,))
    error = pose_error(position, rotation, goal.position, goal.quaternion)
    twist = jacobian @ qd
    linear = clip_norm(gains.position_stiffness / gains.position_damping * error[:3], gains.max_linear_speed)
    if goal.velocity is not None:  # static: a moving target's velocity as feedforward
        linear = linear + goal.velocity
    angular = clip_norm(gains.orientation_stiffness / gains.orientation_damping * error[3:], gains.max_angular_speed)
    acceleration = jnp.concatenate([gains.position_damping * (linear - twist[:3]),
                                    gains.orientation_damping * (angular - twist[3:])]) - jacobian_rate @ qd
    inverse_mass_jt = jnp.linalg.solve(mass_matrix, jacobian.T)  # M^-1 J^T [dof, 6]
    rows = jacobian.shape[0]
    task_inertia_inverse = jacobian @ inverse_mass_jt + gains.damping * jnp.eye(rows, dtype=jacobian.dtype)
    # J^T Lambda x for a task vector x, without forming Lambda
    def task_force(x):
        return jacobian.T @ jnp.linalg.solve(task_inertia_inverse, x)

    posture = (gains.posture_stiffness * goal.posture_weight * (goal.posture - q) - gains.posture_damping * qd
               + gains.limit_gain * limit_repulsion(q, chain.lower_limits, chain.upper_limits, limit_margin))
    posture_torque = mass_matrix @ posture
    # (I - J^T Lambda J M^-1) tau_0; J M^-1 tau_0 = (M^-1 J^T)^T tau_0 as M is symmetric
    null_torque = posture_torque - task_force(inverse_mass_jt.T @ posture_torque)
    torque = task_force(acceleration) + null_torque
    return torque, jnp.linalg.solve(mass_matrix, torque)


def make_osc(robot, mass_matrix, config: OSCConfig = OSCConfig(), task: ReachTask | None = None) -> BaselineController:
    """The OSC of `robot` (a storm_jax Robot or its KinematicChain) for a ReachTask's goals.

    mass_matrix: a jittable q [dof] -> M(q) [dof, dof], the arm's joint-space inertia; for the MJX
    plant the controller is judged on, `storm_jax.sim.mass_matrix_function(plant)` (its own model:
    the same M the plant applies; obstacles do not change it). The controller layer builds no
    physics model itself.
    """
    from storm_jax.robot.robot import as_robot

    chain = as_robot(robot, "make_osc").chain
    if not isinstance(config, OSCConfig):
        raise TypeError(f"config must be an OSCConfig, got {type(config).__name__}")
    task = check_reach_task(ReachTask() if task is None else task)
    if not callable(mass_matrix):
        raise TypeError("make_osc needs the arm's mass matrix, a function q [dof] -> M(q) [dof, dof] "
                        f"(storm_jax.sim.mass_matrix_function(plant)), got {type(mass_matrix).__name__}")
    shape = jax.eval_shape(mass_matrix, jax.ShapeDtypeStruct((chain.dof,), jnp.float32)).shape
    if tuple(shape) != (chain.dof, chain.dof):
        raise ValueError(f"mass_matrix(q) must be [{chain.dof}, {chain.dof}] for the chain's {chain.dof} joints, got {tuple(shape)}")
    dt = np.float32(config.control_dt)
    velocity_limits = config.velocity_fraction * np.asarray(chain.velocity_limits, np.float32)
    accelerations = acceleration_limits(chain, config.max_acceleration)

    def raw_step(state: JointState, goal, gains: OSCGains) -> JointState:
        q, qd = state.joint_positions, state.joint_velocities
        _, acceleration = osc_torque(chain, mass_matrix(q), q, qd, goal, gains, config.limit_margin)
        box = position_limit_box(q, chain.lower_limits, chain.upper_limits, accelerations, dt)
        velocity = limited_velocity(qd, qd + dt * acceleration, box, velocity_limits, accelerations * dt)
        acceleration = (velocity - qd) / dt
        return JointState(q + dt * qd + 0.5 * dt * dt * acceleration, velocity, acceleration)

    controller = make_entry_points("osc", chain, task, config, config.gains, POSITIVE_GAINS, raw_step)
    return controller._replace(mass_matrix=mass_matrix)
