"""The plant interface every plant implements, and what a plant reports.

    plant = make_kinematic_plant(chain, control_dt)         # or make_plant(robot, dt), MujocoPlant(...)
    state = plant.reset(q0)                                   # q0 [dof]
    seen = plant.observe(state)                               # Observation of [dof] arrays
    state = plant.step(state, command)                        # one control period, a JointState [dof]
    states = plant.reset_batch(starts)                        # the same with a leading world axis
    states = plant.step_batch(states, commands)               # [worlds, dof] ...

A plant is a subclass of `Plant` that defines either the one-world methods (`reset`, `step`,
`observe`: a JAX plant, batched by `jax.vmap`) or the batched ones (`reset_batch`, `step_batch`,
`observe_batch`: a plant that steps its worlds together, on the host or in a wrapper); the base
class derives the other three. The state is a pytree the plant alone reads; everything the loop or
a user needs comes from `observe`. The previous command (the start of a period's joint reference)
is kept in the state, so `step` takes the new command only.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from storm_jax.types import Array, JointState


class ContactSummary(NamedTuple):
    """Contacts over one control period, maxima over its substeps (each [] per world).

    Depths are penetration depths [m] (0 without contact); `self_` is robot vs robot, `scene_` is
    robot vs floor/table; num_contacts counts contacts with negative distance.
    """

    self_penetration: Array
    scene_penetration: Array
    num_contacts: Array


def no_contacts() -> ContactSummary:
    """The ContactSummary of a period without contact (a plant that simulates none)."""
    zero = jnp.zeros((), jnp.float32)
    return ContactSummary(zero, zero, jnp.zeros((), jnp.int32))


class Observation(NamedTuple):
    """What a plant reports at the end of a control period (one world: [dof] arrays; a batch adds a
    leading [worlds] axis).

    joint_accelerations: what the robot reports as its acceleration: the acceleration of the
        command it executed (a robot measures no accelerations; STORM feeds back the command's);
        `PerturbedPlant` replaces it with a finite difference or zeros.
    command: the command executed in the period that just ended (at reset: at rest at the start).
    torques: actuator torques of the period's last substep [Nm] (zeros: a plant without dynamics).
    sensors: what else the plant measures, a dict of arrays (a tray's ball, a moving obstacle,
        camera clouds), or None.
    """

    joint_positions: Array  # [dof]
    joint_velocities: Array  # [dof]
    joint_accelerations: Array  # [dof]
    command: JointState  # [dof] each
    torques: Array  # [dof]
    contacts: ContactSummary  # [] each
    sensors: dict | None = None


def at_rest(joint_positions, joint_velocities=None) -> JointState:
    """The command that holds q [..., dof] (with qd, default 0, and no acceleration): what a plant
    has 'executed' at reset, the start of its first period's reference."""
    q = jnp.asarray(joint_positions, jnp.float32)
    qd = jnp.zeros_like(q) if joint_velocities is None else jnp.asarray(joint_velocities, jnp.float32)
    return JointState(q, qd, jnp.zeros_like(q))


def _leading(tree):
    return jax.tree.map(lambda x: x[None], tree)


def _first(tree):
    return jax.tree.map(lambda x: x[0], tree)


class Plant:
    """The plant interface (module docstring). Subclasses set `joint_names` and `control_dt` and
    define the one-world or the batched methods; the others come from these.

    reset(joint_positions [dof], joint_velocities=None [dof], key=None) -> state: the plant at rest
        at q (or moving at qd); key: its sensors' noise (default key(0)).
    step(state, command: JointState of [dof]) -> state: one control period tracking `command`.
    observe(state) -> Observation.
    reset_batch / step_batch / observe_batch: the same with a leading [worlds] axis on every
        argument and result (keys: [worlds] PRNG keys or None); the worlds of a batch are stepped
        together (their step counts are equal).
    """

    joint_names: tuple[str, ...]
    control_dt: float

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def reset(self, joint_positions, joint_velocities=None, key=None):
        return _first(self.reset_batch(_leading(joint_positions), _leading(joint_velocities), _leading(key)))

    def step(self, state, command: JointState):
        return _first(self.step_batch(_leading(state), _leading(command)))

    def observe(self, state) -> Observation:
        return _first(self.observe_batch(_leading(state)))

    def reset_batch(self, joint_positions, joint_velocities=None, keys=None):
        return jax.vmap(self.reset)(joint_positions, joint_velocities, keys)

    def step_batch(self, states, commands: JointState):
        return jax.vmap(self.step)(states, commands)

    def observe_batch(self, states) -> Observation:
        return jax.vmap(self.observe)(states)


def sensor_key(key):
    """A plant's sensor key: `key`, or key(0) when None."""
    return jax.random.key(0) if key is None else key


def simulate_commands(plant: Plant, start_positions, commands: JointState, start_velocities=None):
    """Open loop (no controller): one world of a JAX plant tracking a given command sequence.

    commands: JointState of [steps, dof] arrays, one per control period. Returns
    (joint_positions [steps, dof], joint_velocities [steps, dof], ContactSummary of [steps]) at the
    end of each period. Jit-able (wrap in jax.jit with `plant` closed over).
    """
    def period(state, command):
        state = plant.step(state, command)
        seen = plant.observe(state)
        return state, (seen.joint_positions, seen.joint_velocities, seen.contacts)

    _, (q, qd, contacts) = jax.lax.scan(period, plant.reset(start_positions, start_velocities), commands)
    return q, qd, contacts
