"""Resolved-rate control: damped-least-squares joint velocities toward the goal pose, with posture
and joint-limit avoidance in the null space. A baseline for the MPC on the same closed loop.

    controller = make_resolved_rate(robot, ResolvedRateConfig())        # robot: a Robot or a KinematicChain
    params = controller.init(state, goal, jax.random.key(0))            # goal: a ReachTask Goal
    command, params, info = controller.step(state, params)              # info: StepInfo(level="none")
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=200))   # as with the MPC

Each control step, from the measured state (q, qd) only (no plan, no memory):

1. the task-space error e = (p_goal - p, r) with R_goal = exp(r) R (`common.pose_error`: the
   reach metrics' position and geodesic orientation errors);
2. the desired twist: position_gain * e_p clipped to max_linear_speed (plus the goal's velocity,
   for a moving target) and orientation_gain * e_r clipped to max_angular_speed (each scaled, not
   clipped per axis);
3. joint velocity by damped least squares, J^T (J J^T + damping^2 I)^-1 twist;
4. plus, in the null space (I - J+ J), a pull to the goal's posture (posture_gain * posture_weight *
   (posture - q): the IK posture of make_goal's posture_near; nothing for a goal without one) and
   a push away from joint limits within `limit_margin` of them (limit_gain); a joint that would
   run into its position limit (faster than it can still stop before it) is clamped and the task
   solved again without it (`resolved_rate_velocity`);
5. the velocity and acceleration limits, each by one factor for all joints (the direction is
   kept, `common.limited_velocity`): the velocity into velocity_fraction x the velocity limits,
   then the change from the measured velocity to max acceleration x control_dt (the chain's
   acceleration limits, capped at `max_acceleration`, 5 rad/s^2 like MPCConfig's).

The command is the MPC's form: JointState(q + control_dt qd_next, qd_next, (qd_next - qd) /
control_dt). The kinematic plant executes qd_next for a period (the command becomes the state);
the MJX plant's joint impedance tracks the reference interpolated from the previous command to
this one, with M(q) qdd as feedforward (storm_jax.sim.plant), exactly as it tracks the MPC.

The gains are data (`ResolvedRateGains` in the params): a new goal or new gains never recompile;
`ResolvedRateConfig` is static.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.baselines.common import (
    BaselineConfig,
    BaselineController,
    acceleration_limits,
    check_reach_task,
    clip_norm,
    damped_least_squares,
    limit_repulsion,
    limited_velocity,
    make_entry_points,
    null_space_projector,
    pose_error,
    position_limit_box,
)
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.kinematics import pose_and_jacobian
from storm_jax.robot.robot import as_robot
from storm_jax.tasks.reach import ReachTask
from storm_jax.types import JointState


@struct.dataclass
class ResolvedRateGains:
    """The resolved-rate gains (a pytree of [] float32 in the params; Python floats in the config).

    Tuned on the benchmark's seed 0 (docs/baselines.md).
    """

    position_gain: float = 4.0  # [1/s] twist per metre of position error
    orientation_gain: float = 4.0  # [1/s] angular velocity per radian of orientation error
    max_linear_speed: float = 1.0  # [m/s] the linear part of the twist is scaled down to this
    max_angular_speed: float = 2.0  # [rad/s]
    damping: float = 0.05  # lambda of the damped least squares [m / rad mixed, as J's rows]
    null_space_damping: float = 0.01  # lambda of the null-space projector's pseudo-inverse
    posture_gain: float = 1.0  # [1/s] null-space pull to the goal's posture
    limit_gain: float = 16.0  # [1/s] null-space push away from joint limits (rad inside the margin)


# gains that must be > 0 (the others may be 0: a term switched off)
POSITIVE_GAINS = ("max_linear_speed", "max_angular_speed")


@dataclasses.dataclass(frozen=True)
class ResolvedRateConfig(BaselineConfig):
    """Static settings of the resolved-rate controller (a change means a new compile).

    gains: the default gains (init's `weights={name: value}` or `with_gains` change them as data);
    the other fields: BaselineConfig's.
    """

    gains: ResolvedRateGains = ResolvedRateGains()
    gains_type: ClassVar[type] = ResolvedRateGains
    positive_gains: ClassVar[tuple[str, ...]] = POSITIVE_GAINS


# passes of the joint-limit clamping in `resolved_rate_velocity`: each can block more joints
CLAMP_PASSES = 3


def resolved_rate_velocity(chain: KinematicChain, q: jnp.ndarray, goal, gains: ResolvedRateGains,
                           limit_margin: float, position_box: tuple[jnp.ndarray, jnp.ndarray]) -> jnp.ndarray:
    """[dof] the desired joint velocity at q [dof] before the velocity and acceleration limits
    (steps 1-4 of the module docstring): DLS task velocity + null-space posture and limit terms.

    position_box: (lowest, highest) velocity [dof] of each joint that still stops before its
    position limit (common.position_limit_box). A joint whose velocity would leave it is clamped
    to its bound and the task is solved again with the other joints (its Jacobian column removed,
    the twist it still makes subtracted), CLAMP_PASSES times: a joint at its limit then stops
    while the others carry on with the task, instead of the whole arm stopping or the joint
    running through the limit.
    """
    position, rotation, jacobian = pose_and_jacobian(chain, q)
    error = pose_error(position, rotation, goal.position, goal.quaternion)
    linear = clip_norm(gains.position_gain * error[:3], gains.max_linear_speed)
    if goal.velocity is not None:  # static: a moving target's velocity as feedforward
        linear = linear + goal.velocity
    angular = clip_norm(gains.orientation_gain * error[3:], gains.max_angular_speed)
    twist = jnp.concatenate([linear, angular])
    secondary = (gains.posture_gain * goal.posture_weight * (goal.posture - q)
                 + gains.limit_gain * limit_repulsion(q, chain.lower_limits, chain.upper_limits, limit_margin))
    lowest, highest = position_box

    def solve(blocked, clamped):
        free = jnp.where(blocked, 0.0, 1.0)
        free_jacobian = jacobian * free  # the blocked joints' columns removed
        task = damped_least_squares(free_jacobian, twist - jacobian @ clamped, gains.damping)
        # the projector leaves a blocked joint's own (zeroed) coordinate in its null space: the
        # secondary terms are zeroed there so that the clamped value stays
        null = null_space_projector(free_jacobian, gains.null_space_damping) @ (free * secondary)
        return clamped + task + null

    blocked = jnp.zeros(chain.dof, bool)
    velocity = solve(blocked, jnp.zeros(chain.dof, jnp.float32))
    for _ in range(CLAMP_PASSES):
        blocked = blocked | (velocity > highest) | (velocity < lowest)
        velocity = solve(blocked, jnp.where(blocked, jnp.clip(velocity, lowest, highest), 0.0))
    return velocity


def make_resolved_rate(robot, config: ResolvedRateConfig = ResolvedRateConfig(),
                       task: ReachTask | None = None) -> BaselineController:
    """The resolved-rate controller of `robot` (a Robot or a KinematicChain) for a ReachTask's goals
    (the task's Goal check and log are used, its costs are not)."""
    chain = as_robot(robot, "make_resolved_rate").chain
    if not isinstance(config, ResolvedRateConfig):
        raise TypeError(f"config must be a ResolvedRateConfig, got {type(config).__name__}")
    task = check_reach_task(ReachTask() if task is None else task)
    dt = np.float32(config.control_dt)
    velocity_limits = config.velocity_fraction * np.asarray(chain.velocity_limits, np.float32)
    accelerations = acceleration_limits(chain, config.max_acceleration)

    def raw_step(state: JointState, goal, gains: ResolvedRateGains) -> JointState:
        q, qd = state.joint_positions, state.joint_velocities
        box = position_limit_box(q, chain.lower_limits, chain.upper_limits, accelerations, dt)
        desired = resolved_rate_velocity(chain, q, goal, gains, config.limit_margin, box)
        velocity = limited_velocity(qd, desired, box, velocity_limits, accelerations * dt)
        return JointState(q + dt * velocity, velocity, (velocity - qd) / dt)

    return make_entry_points("resolved_rate", chain, task, config, config.gains, POSITIVE_GAINS, raw_step)
