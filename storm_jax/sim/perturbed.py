"""Execution and sensing errors as a wrapper around any plant, with the same interface.

    errors = Perturbations.same(worlds, latency_steps=1, velocity_noise=0.01)   # or per world
    plant = PerturbedPlant(make_plant(robot, dt), errors)
    states = plant.reset_batch(starts, keys=keys)          # keys: [worlds] (sensor and noise keys)
    states = plant.step_batch(states, commands)            # executes the command issued latency periods ago
    seen = plant.observe_batch(states)                     # noisy velocities, the acceleration estimate

The closed loop wraps its plant in one (from `LoopConfig` or `ClosedLoop.run(...,
perturbations=...)`) and logs the wrapped plant's true state; a user may wrap a plant by hand too.
Errors, per world ([worlds] arrays, so worlds with different errors share one compile):

- latency_steps l: the plant executes the command issued l periods earlier (before the first one
  arrives it holds the start: the queue starts filled with the command at rest);
- velocity_gain g: the plant executes g times the commanded velocity (a KinematicPlant's error:
  a physics plant's execution error is its own);
- velocity_noise s: the observed joint velocities get s times a standard normal draw (a fresh one
  each period, from the world's key);
- acceleration_estimate: the observed acceleration is the executed command's ("command"), the
  finite difference of the observed velocities over the last period ("finite_difference"), or 0
  ("zero": a robot that does not measure accelerations).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from storm_jax.sim.interface import Observation, Plant, at_rest
from storm_jax.types import Array, JointState

ACCELERATION_ESTIMATES = ("command", "finite_difference", "zero")
PERTURBATION_FIELDS = ("velocity_gain", "latency_steps", "velocity_noise", "acceleration_estimate")
# the world key's folds: the plant's sensors and the velocity noise draw from separate streams
SENSOR_FOLD, NOISE_FOLD = 0x5E45, 0x5EED


@struct.dataclass
class Perturbations:
    """Per-world execution and sensing errors, as data (module docstring); arrays are [worlds].

    acceleration_estimate: the index of the option in ACCELERATION_ESTIMATES. Static: `buffer`,
    the largest latency (the command queue's length); `noisy`, whether any world has velocity
    noise; `estimates`, the options the worlds use (only these are computed).
    """

    velocity_gain: Array  # [worlds] float32
    latency_steps: Array  # [worlds] int32
    velocity_noise: Array  # [worlds] float32
    acceleration_estimate: Array  # [worlds] int32
    buffer: int = struct.field(pytree_node=False, default=0)
    noisy: bool = struct.field(pytree_node=False, default=False)
    estimates: tuple = struct.field(pytree_node=False, default=("command",))

    @classmethod
    def same(cls, worlds: int, velocity_gain: float = 1.0, latency_steps: int = 0, velocity_noise: float = 0.0,
             acceleration_estimate: str = "command") -> "Perturbations":
        """The same errors for each of `worlds` worlds."""
        if acceleration_estimate not in ACCELERATION_ESTIMATES:
            raise ValueError(f"acceleration_estimate must be one of {ACCELERATION_ESTIMATES}, got {acceleration_estimate!r}")
        return cls(velocity_gain=jnp.full(worlds, velocity_gain, jnp.float32),
                   latency_steps=jnp.full(worlds, latency_steps, jnp.int32),
                   velocity_noise=jnp.full(worlds, velocity_noise, jnp.float32),
                   acceleration_estimate=jnp.full(worlds, ACCELERATION_ESTIMATES.index(acceleration_estimate), jnp.int32),
                   buffer=int(latency_steps), noisy=bool(velocity_noise > 0), estimates=(acceleration_estimate,))


class PerturbedState(NamedTuple):
    """A batch of the wrapper's worlds (leading [worlds] axis on every field)."""

    plant: Any  # the wrapped plant's state
    executed: JointState  # [worlds, dof] the command executed in the last period (before the gain)
    pending: JointState  # [worlds, buffer, dof] issued, not yet executed, oldest first
    noise_key: Array  # [worlds] PRNG keys of the velocity noise
    noise: Array  # [worlds, dof] the standard normal draw of the current observation (zeros: no noise)
    last_velocity: Array  # [worlds, dof] the velocity observed one period earlier (finite_difference)


def _draw(keys, dof: int):
    split = jax.vmap(jax.random.split)(keys)
    return split[:, 0], jax.vmap(lambda key: jax.random.normal(key, (dof,)))(split[:, 1])


@dataclasses.dataclass(frozen=True, eq=False)
class PerturbedPlant(Plant):
    """`plant` with `perturbations` (module docstring); batched methods, the one-world ones are a
    batch of one."""

    plant: Plant
    perturbations: Perturbations

    joint_names = property(lambda self: self.plant.joint_names)
    control_dt = property(lambda self: self.plant.control_dt)

    def reset_batch(self, joint_positions, joint_velocities=None, keys=None) -> PerturbedState:
        rest = at_rest(joint_positions, joint_velocities)
        worlds, dof = rest.joint_positions.shape
        keys = jax.random.split(jax.random.key(0), worlds) if keys is None else keys
        plant = self.plant.reset_batch(joint_positions, joint_velocities,
                                       jax.vmap(lambda key: jax.random.fold_in(key, SENSOR_FOLD))(keys))
        noise_keys = jax.vmap(lambda key: jax.random.fold_in(key, NOISE_FOLD))(keys)
        noise = jnp.zeros((worlds, dof), jnp.float32)
        if self.perturbations.noisy:  # static: a noise-free plant draws no random numbers
            noise_keys, noise = _draw(noise_keys, dof)
        pending = jax.tree.map(lambda x: jnp.repeat(x[:, None], self.perturbations.buffer, axis=1), rest)
        return PerturbedState(plant, rest, pending, noise_keys, noise, jnp.zeros((worlds, dof), jnp.float32))

    def _measured_velocity(self, velocity, noise):
        if not self.perturbations.noisy:
            return velocity
        return velocity + self.perturbations.velocity_noise[:, None] * noise

    def step_batch(self, states: PerturbedState, commands: JointState) -> PerturbedState:
        errors = self.perturbations
        last_velocity = states.last_velocity
        if "finite_difference" in errors.estimates:  # static: only then the velocity before the period
            before = self.plant.observe_batch(states.plant).joint_velocities
            last_velocity = self._measured_velocity(before, states.noise)
        if errors.buffer:
            # queue[:, i]: the command issued buffer - i periods ago; a world of latency l runs queue[:, buffer - l]
            queue = jax.tree.map(lambda p, c: jnp.concatenate([p, c[:, None]], 1), states.pending, commands)
            slot = errors.buffer - errors.latency_steps
            current = jax.tree.map(lambda x: jax.vmap(lambda row, i: row[i])(x, slot), queue)
            pending = jax.tree.map(lambda x: x[:, 1:], queue)
        else:
            current, pending = commands, states.pending
        executing = current._replace(joint_velocities=errors.velocity_gain[:, None] * current.joint_velocities)
        plant = self.plant.step_batch(states.plant, executing)
        noise_keys, noise = states.noise_key, states.noise
        if errors.noisy:
            noise_keys, noise = _draw(noise_keys, noise.shape[-1])
        return PerturbedState(plant, current, pending, noise_keys, noise, last_velocity)

    def observe_batch(self, states: PerturbedState) -> Observation:
        seen = self.plant.observe_batch(states.plant)
        velocity = seen.joint_velocities
        estimates = {"finite_difference": lambda: (velocity - states.last_velocity) / self.control_dt,
                     "zero": lambda: jnp.zeros_like(velocity),
                     "command": lambda: states.executed.joint_accelerations}
        used = self.perturbations.estimates
        if len(used) == 1:
            acceleration = estimates[used[0]]()
        else:
            choice = self.perturbations.acceleration_estimate[:, None]
            acceleration = sum(jnp.where(choice == ACCELERATION_ESTIMATES.index(name), estimates[name](), 0.0)
                               for name in used)
        return seen._replace(joint_velocities=self._measured_velocity(velocity, states.noise),
                             joint_accelerations=acceleration, command=states.executed)
