"""A Franka arm (or the franky-sim server) as a `Plant`: a plant whose step waits for the clock.

    plant = FrankaPlant(robot, BridgeConfig(host="127.0.0.1"))   # connects; needs the [sim] extra too
    loop = make_closed_loop(controller, plant, LoopConfig(num_steps=250))
    log = loop.run(start[None], goal, keys)     # one world: the arm moves to `start`, then 250 periods

`reset_batch` moves the arm to the start (franky's joint motion, under the arm's own limits) and
starts the clock; `step_batch` checks the command against the limits (`JointLimits`), sends it
(`command_motion`: reached when the period ends), waits for the period's end on a monotonic clock
and reads the arm; a step that starts after its period ended sends nothing (the command was planned
for the past) and counts a deadline miss. Both are `jax.pure_callback`s on the host, like the C
MuJoCo plant's, so the one jitted closed loop runs against the arm unchanged: the controller's
step and the callback alternate inside the loop's scan. One world only (there is one arm). There is
no watchdog here (the loop is the caller's): `close()` stops the arm; use `FrankaBridge` for a
loop that must stay safe on its own.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from storm_jax.bridge.franka import (BridgeConfig, JointLimits, LimitViolation, command_motion, connect_arm,
                                     import_franky, stop_motion)
from storm_jax.robot.robot import Robot
from storm_jax.sim.interface import Observation, Plant, at_rest, no_contacts
from storm_jax.types import JointState


class FrankaState(NamedTuple):
    """Measured joints (each [dof]) at the end of the last period and the command executed in it (a
    batch adds a leading [worlds] axis, of size 1)."""

    joint_positions: jnp.ndarray
    joint_velocities: jnp.ndarray
    command: JointState


@dataclasses.dataclass(eq=False)
class FrankaPlant(Plant):
    """The arm behind the plant interface (module docstring). deadline_misses counts the periods
    whose command was not sent. arm: as FrankaBridge's."""

    robot: Robot
    config: BridgeConfig = BridgeConfig()
    arm: object = None  # a franky.Robot already connected (FrankaBridge's `arm`); default: connect
    deadline_misses: int = dataclasses.field(default=0, init=False)

    def __post_init__(self):
        if self.robot.chain.dof != 7:
            raise ValueError(f"a Franka arm has 7 joints, the robot has {self.robot.chain.dof}")
        self._arm = connect_arm(self.config) if self.arm is None else self.arm
        self.limits = JointLimits.of(self.robot, self.config, self._arm)
        self._deadline = None
        self._previous_acceleration = np.zeros(7)

    joint_names = property(lambda self: self.robot.chain.joint_names)
    control_dt = property(lambda self: self.config.period)

    def _read(self):
        joints = self._arm.current_joint_state
        return (np.asarray(joints.position, np.float32)[None], np.asarray(joints.velocity, np.float32)[None])

    def _host_reset(self, q, qd):
        if q.shape[0] != 1:
            raise ValueError(f"FrankaPlant drives one arm: a batch of one world, got {q.shape[0]}")
        franky = import_franky()
        self._arm.move(franky.JointMotion(franky.JointState(np.asarray(q[0], float))))
        self._deadline = time.monotonic() + self.config.period
        self._previous_acceleration = np.zeros(7)
        return self._read()

    def _host_step(self, q, qd, qdd):
        command = JointState(*(np.asarray(x[0], float) for x in (q, qd, qdd)))
        now = time.monotonic()
        if now < self._deadline:
            problems = self.limits.violations(command, self._previous_acceleration, self.config.period)
            if problems:
                self.close()
                raise LimitViolation("command not sent: " + "; ".join(problems))
            self._arm.move(command_motion(self.config, command, self._deadline - now), asynchronous=True)
            self._previous_acceleration = command.joint_accelerations
            time.sleep(max(0.0, self._deadline - time.monotonic()))
            self._deadline += self.config.period
        else:  # planned for the past: skipped, and the clock moves on to the next period's end
            self.deadline_misses += 1
            periods = int((now - self._deadline) // self.config.period) + 1
            self._deadline += periods * self.config.period
        return self._read()

    def reset_batch(self, joint_positions, joint_velocities=None, keys=None) -> FrankaState:
        command = at_rest(joint_positions, joint_velocities)
        shape = jax.ShapeDtypeStruct(command.joint_positions.shape, jnp.float32)
        q, qd = jax.pure_callback(self._host_reset, (shape, shape), command.joint_positions,
                                  command.joint_velocities)
        return FrankaState(q, qd, command)

    def step_batch(self, states: FrankaState, commands: JointState) -> FrankaState:
        shape = jax.ShapeDtypeStruct(states.joint_positions.shape, jnp.float32)
        q, qd = jax.pure_callback(self._host_step, (shape, shape), *commands)
        return FrankaState(q, qd, commands)

    def observe_batch(self, states: FrankaState) -> Observation:
        worlds = states.joint_positions.shape[0]
        contacts = jax.tree.map(lambda x: jnp.broadcast_to(x, (worlds,)), no_contacts())
        return Observation(states.joint_positions, states.joint_velocities, states.command.joint_accelerations,
                           states.command, jnp.zeros_like(states.joint_positions), contacts)

    def close(self) -> None:
        """A smooth stop (franky's stop motion); waits until it has ended."""
        self._arm.move(stop_motion(self.config), asynchronous=True)
        self._arm.join_motion(timeout=self.config.stop_timeout_s)
