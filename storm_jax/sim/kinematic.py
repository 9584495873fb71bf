"""The controller's own model as a plant: each command is executed exactly (or with a gain error).

    plant = make_kinematic_plant(chain, control_dt=0.02)                     # perfect execution
    plant = make_kinematic_plant(chain, 0.02, velocity_gain=1.05)            # actuators 5 % fast
    loop = make_closed_loop(controller, plant, LoopConfig(num_steps=150))    # the same loop as MJX
    state = plant.step(plant.reset(q0), command)                            # or by hand (storm_jax.sim.Plant)
    plant = make_kinematic_plant(chain, 0.02, sensors=my_sensors)           # + an observation source

The plant integrates the commanded velocity over the period, scaled by `velocity_gain` g:
qd' = g qd_cmd, q' = q + g control_dt qd_cmd (a velocity-driven joint: the commanded position is not
servoed, so an execution error accumulates unless the controller corrects it from the measured
positions). The controller's command is q_cmd = q_start + control_dt qd_cmd, so with g = 1 the
command becomes the next state (no dynamics, no tracking error): the loop then tests the controller
alone. A gain error is the simplest model error a real arm has (actuator gains, a timing error of
the control period); together with the loop's latency and measurement noise (`LoopConfig`) it is
the robustness matrix of the benchmark. No contacts and no torques are simulated (both log as 0).

`sensors` (optional): what else the plant measures, a jittable (joint_positions [dof], step [] int32,
key) -> dict of arrays, e.g. a point cloud from a camera model ("points" [P, 3], "point_valid" [P])
or an obstacle's position ("obstacle_position" [3]): the loop's task_update and world_update read
it as the observation, as they read the MJX plant's (`storm_jax.sim.plant.plant_sensors`). A scripted
source without physics: it tests the perception side of the loop with no MJX step to compile.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np

from storm_jax.robot.chain import KinematicChain
from storm_jax.sim.interface import Observation, Plant, at_rest, no_contacts, sensor_key
from storm_jax.types import JointState


class KinematicState(NamedTuple):
    """One world of the kinematic plant: joint positions and velocities [dof], the command it
    executed last, the control periods run [] int32 and its sensors' key."""

    qpos: jnp.ndarray
    qvel: jnp.ndarray
    command: JointState
    step: jnp.ndarray
    key: jnp.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class KinematicPlant(Plant):
    """A built kinematic plant (see the module docstring); one world per call, batched by vmap."""

    joint_names: tuple[str, ...]
    control_dt: float
    velocity_gain: float
    sensors: Callable | None = None  # (q [dof], step, key) -> dict of observed arrays, or None

    def reset(self, joint_positions, joint_velocities=None, key=None) -> KinematicState:
        """The plant at q [dof] (velocities default to 0)."""
        command = at_rest(joint_positions, joint_velocities)
        return KinematicState(command.joint_positions, command.joint_velocities, command, jnp.zeros((), jnp.int32),
                              sensor_key(key))

    def step(self, state: KinematicState, command: JointState) -> KinematicState:
        """One control period: the command's velocity (a JointState of [dof]) executed with the gain."""
        velocity = self.velocity_gain * command.joint_velocities
        return KinematicState(state.qpos + self.control_dt * velocity, velocity, command, state.step + 1, state.key)

    def observe(self, state: KinematicState) -> Observation:
        sensors = None if self.sensors is None else self.sensors(state.qpos, state.step, state.key)
        return Observation(state.qpos, state.qvel, state.command.joint_accelerations, state.command,
                           jnp.zeros_like(state.qpos), no_contacts(), sensors)


def make_kinematic_plant(chain: KinematicChain, control_dt: float, velocity_gain: float = 1.0,
                         sensors: Callable | None = None) -> KinematicPlant:
    """The kinematic plant of `chain`'s joints; velocity_gain > 0 scales the executed motion;
    sensors: an observation source (module docstring) or None."""
    if not isinstance(chain, KinematicChain):
        raise TypeError(f"chain must be a KinematicChain, got {type(chain).__name__}")
    if not control_dt > 0:
        raise ValueError(f"control_dt must be > 0, got {control_dt!r}")
    if not (np.isfinite(velocity_gain) and velocity_gain > 0):
        raise ValueError(f"velocity_gain must be a finite number > 0, got {velocity_gain!r}")
    if sensors is not None and not callable(sensors):
        raise TypeError(f"sensors must be a function (q, step, key) -> dict or None, got {type(sensors).__name__}")
    return KinematicPlant(tuple(chain.joint_names), float(control_dt), float(velocity_gain), sensors)
