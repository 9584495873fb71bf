"""C MuJoCo (float64, one `MjData` per world) as a plant of the one jitted closed loop.

    plant = make_plant(robot, control_dt)                 # the MJX plant ...
    loop = make_closed_loop(controller, MujocoPlant(plant))   # ... run in plain MuJoCo instead
    data = reset_mujoco(plant, q0)                        # or by hand on the host: MjData, in place
    contacts = advance_mujoco(plant, data, previous, command)

The simulation state lives in `MjData` objects on the host; the plant's state pytree carries a
slot number per world and float32 copies of qpos / qvel / actuator torques. `reset_batch` and
`step_batch` are `jax.pure_callback`s that reset / advance every world of the batch on the host, in
order (`advance_mujoco`: the same substeps, reference and feed-forward as the MJX plant, see
storm_jax.sim.plant); in the loop's scan each step depends on the previous state and every output
is used. A reset drops the host data of the batch before (one batch at a time: the one-world
`reset` is a batch of one). The callbacks keep the MuJoCo side off the accelerator, so this plant is
for one or a few worlds on the CPU: the reference against which the batched MJX plant is checked.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from storm_jax.sim.interface import ContactSummary, Observation, Plant, at_rest
from storm_jax.sim.plant import (MjxPlant, ball_start_position, check_joint_array, joint_reference,
                                 place_moving_obstacle)
from storm_jax.types import JointState


class MujocoState(NamedTuple):
    """The C MuJoCo plant's worlds: float32 copies (each [dof]), the host slot [] int32, the command
    executed last and the contacts of the last period (a batch adds a leading [worlds] axis)."""

    qpos: jnp.ndarray
    qvel: jnp.ndarray
    torques: jnp.ndarray
    slot: jnp.ndarray
    command: JointState
    contacts: ContactSummary


@dataclasses.dataclass(eq=False)
class MujocoPlant(Plant):
    """The MJX plant's model simulated in C MuJoCo, its batch reset / step as pure callbacks
    (module docstring)."""

    plant: MjxPlant
    _data: list = dataclasses.field(default_factory=list, init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.plant, MjxPlant):
            raise TypeError(f"MujocoPlant wraps the MJX plant of make_plant, got {type(self.plant).__name__}")
        if self.plant.ball_body >= 0:
            raise ValueError("MujocoPlant does not run tray scenes (SceneConfig.tray): use the MJX plant itself")

    joint_names = property(lambda self: self.plant.joint_names)
    control_dt = property(lambda self: self.plant.control_dt)

    def _host_reset(self, q, qd):
        self._data = [reset_mujoco(self.plant, np.asarray(a, np.float64), np.asarray(b, np.float64))
                      for a, b in zip(q, qd)]
        return (np.stack([d.qpos.astype(np.float32) for d in self._data]),
                np.stack([d.qvel.astype(np.float32) for d in self._data]), np.arange(len(self._data), dtype=np.int32))

    def _host_step(self, slots, previous, command):
        rows = []
        for world, slot in enumerate(np.asarray(slots)):
            data = self._data[int(slot)]
            contacts = advance_mujoco(self.plant, data, JointState(*(x[world] for x in previous)),
                                      JointState(*(x[world] for x in command)))
            rows.append((data.qpos.astype(np.float32), data.qvel.astype(np.float32),
                         data.actuator_force.astype(np.float32), np.float32(contacts.self_penetration),
                         np.float32(contacts.scene_penetration), np.int32(contacts.num_contacts)))
        return tuple(np.stack(column) for column in zip(*rows))

    def reset_batch(self, joint_positions, joint_velocities=None, keys=None) -> MujocoState:
        command = at_rest(joint_positions, joint_velocities)
        worlds, dof = command.joint_positions.shape
        vectors = jax.ShapeDtypeStruct((worlds, dof), jnp.float32)
        q, qd, slots = jax.pure_callback(self._host_reset, (vectors, vectors, jax.ShapeDtypeStruct((worlds,), jnp.int32)),
                                         command.joint_positions, command.joint_velocities)
        zero = jnp.zeros(worlds, jnp.float32)
        return MujocoState(q, qd, jnp.zeros_like(q), slots, command,
                           ContactSummary(zero, zero, jnp.zeros(worlds, jnp.int32)))

    def step_batch(self, states: MujocoState, commands: JointState) -> MujocoState:
        worlds, dof = states.qpos.shape
        vectors = jax.ShapeDtypeStruct((worlds, dof), jnp.float32)
        scalars = jax.ShapeDtypeStruct((worlds,), jnp.float32)
        shapes = (vectors, vectors, vectors, scalars, scalars, jax.ShapeDtypeStruct((worlds,), jnp.int32))
        q, qd, torques, self_depth, scene_depth, count = jax.pure_callback(
            self._host_step, shapes, states.slot, tuple(states.command), tuple(commands))
        return MujocoState(q, qd, torques, states.slot, commands, ContactSummary(self_depth, scene_depth, count))

    def observe_batch(self, states: MujocoState) -> Observation:
        return Observation(states.qpos, states.qvel, states.command.joint_accelerations, states.command,
                           states.torques, states.contacts)


def reset_mujoco(plant: MjxPlant, joint_positions, joint_velocities=None) -> mujoco.MjData:
    """Plain MuJoCo data at q [dof] (velocities default to 0), after mj_forward."""
    data = mujoco.MjData(plant.model)
    dof = plant.dof
    data.qpos[:dof] = check_joint_array(plant, joint_positions, "joint_positions")
    if joint_velocities is not None:
        data.qvel[:dof] = check_joint_array(plant, joint_velocities, "joint_velocities")
    if plant.ball_body >= 0:
        mujoco.mj_kinematics(plant.model, data)
        rotation = data.xmat[plant.tray_body].reshape(3, 3)
        data.qpos[-7:] = np.concatenate([ball_start_position(plant, data.xpos[plant.tray_body], rotation), [1, 0, 0, 0]])
    mujoco.mj_forward(plant.model, place_moving_obstacle(plant, data))
    return data


def _contact_summary_mujoco(plant: MjxPlant, data: mujoco.MjData) -> ContactSummary:
    n = data.ncon
    if n == 0:
        return ContactSummary(0.0, 0.0, 0)
    dist = np.asarray(data.contact.dist[:n])
    first, second = plant.robot_geoms[data.contact.geom1[:n]], plant.robot_geoms[data.contact.geom2[:n]]
    is_self, is_scene = first & second, first ^ second
    depth = np.maximum(-dist, 0.0)
    return ContactSummary(float(np.max(np.where(is_self, depth, 0.0))), float(np.max(np.where(is_scene, depth, 0.0))),
                          int(np.sum(dist < 0)))


def advance_mujoco(plant: MjxPlant, data: mujoco.MjData, previous: JointState, command: JointState) -> ContactSummary:
    """`MjxPlant.step` in plain MuJoCo (float64, in place on `data`); commands as numpy [dof]."""
    model = plant.model
    previous = JointState(*(np.asarray(x, np.float64) for x in previous))
    command = JointState(*(np.asarray(x, np.float64) for x in command))
    stiffness, damping = plant.stiffness.astype(np.float64), plant.damping.astype(np.float64)
    inertial, padded = np.zeros(model.nv), np.zeros(model.nv)
    dof = plant.dof
    summaries = []
    for index in range(plant.substeps):
        q_ref, qd_ref, qdd_ref = joint_reference(plant, previous, command, index)
        feedforward = data.qfrc_bias.copy()
        if plant.tracking.feedforward:
            padded[:dof] = qdd_ref
            mujoco.mj_mulM(model, data, inertial, padded)
            feedforward += inertial
        data.ctrl[:] = stiffness * q_ref + damping * qd_ref + feedforward[:dof]
        mujoco.mj_step(model, place_moving_obstacle(plant, data))
        summaries.append(_contact_summary_mujoco(plant, data))
    return ContactSummary(max(s.self_penetration for s in summaries), max(s.scene_penetration for s in summaries),
                          max(s.num_contacts for s in summaries))
