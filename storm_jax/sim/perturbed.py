"""Execution and sensing errors, and the faults a real robot's loop produces, as a wrapper around
any plant, with the same interface.

    errors = Perturbations.same(worlds, latency_steps=1, velocity_noise=0.01)   # or per world:
    errors = Perturbations.from_settings([{}, {"measurement_delay": 2}, {"nonfinite_probability": 0.05}])
    plant = PerturbedPlant(make_plant(robot, dt), errors, velocity_limits=robot.chain.velocity_limits)
    states = plant.reset_batch(starts, keys=keys)          # keys: [worlds] (sensor and noise keys)
    states = plant.step_batch(states, commands)            # executes the command issued latency periods ago
    seen = plant.observe_batch(states)                     # what the robot's driver reports

The closed loop wraps its plant in one (from `LoopConfig` or `ClosedLoop.run(...,
perturbations=...)`) and logs the wrapped plant's true state; a user may wrap a plant by hand too.
Every error is a [worlds] array, so worlds with different errors share one compile; what is
static (and compiles anew when it changes) is only which kinds of error some world has and the
longest queues (`Perturbations`' static fields).

On the command side (what the plant executes):

- latency_steps l: the plant executes the command issued l periods earlier (before the first one
  arrives it holds the start: the queue starts filled with the command at rest);
- velocity_gain g: the plant executes g times the commanded velocity (a KinematicPlant's error:
  a physics plant's execution error is its own, `actuator_gain`);
- velocity_saturation s: the plant moves no joint faster than s times its velocity limit (the
  command's velocity is clipped, its position moves at most that far from the last one, its
  acceleration is 0 where it was clipped); inf: no saturation. Needs the plant's velocity limits;
- actuator_gain a (the MJX plant): every actuator gives a times its torque (the joint controller's
  stiffness, damping and feed-forward are all a times too strong / weak);
- torque_saturation f (MJX): the actuators' torque limits are f times the model's;
- payload m [kg] (MJX): an unmodelled weight m g pulls down on the last link (at its centre of
  mass; the robot's gravity compensation does not know it).

On the sensing side (what the robot reports), in this order:

- velocity_noise s / position_noise p: Gaussian noise on the measured joint velocities [rad/s] /
  positions [rad] (fresh draws each period, from the world's key);
- acceleration_estimate: the observed acceleration is the executed command's ("command"), the
  finite difference of the observed velocities over the last period ("finite_difference"), or 0
  ("zero": a robot that does not measure accelerations);
- measurement_delay d: the measurement reported is the one taken d periods earlier (the start
  before there is one);
- stale_probability: each period, with this probability, the driver repeats the last report;
- dropout_probability, dropout_steps n: each period (outside a dropout), with this probability a
  dropout of n periods starts, during which the last report is repeated;
- nonfinite_probability: each period, with this probability one entry of the reported joint
  positions or velocities is NaN, +inf or -inf (a driver's glitch; the next period is clean).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.sim.interface import Observation, Plant, at_rest
from storm_jax.types import Array, JointState
from storm_jax.validation import finite_in_float32

ACCELERATION_ESTIMATES = ("command", "finite_difference", "zero")
# every error field and its value without the error
NO_ERRORS = dict(velocity_gain=1.0, latency_steps=0, velocity_noise=0.0, acceleration_estimate="command",
                 position_noise=0.0, measurement_delay=0, stale_probability=0.0, dropout_probability=0.0,
                 dropout_steps=1, nonfinite_probability=0.0, velocity_saturation=math.inf, actuator_gain=1.0,
                 torque_saturation=1.0, payload=0.0)
PERTURBATION_FIELDS = tuple(NO_ERRORS)
# the errors only a physics plant (MjxPlant) can have: they change its model or its applied forces
DYNAMICS_FIELDS = ("actuator_gain", "torque_saturation", "payload")
INTEGER_FIELDS = ("latency_steps", "measurement_delay", "dropout_steps")
PROBABILITY_FIELDS = ("stale_probability", "dropout_probability", "nonfinite_probability")
# the world key's folds: the plant's sensors, the velocity noise and the sensing faults draw from separate streams
SENSOR_FOLD, NOISE_FOLD, FAULT_FOLD = 0x5E45, 0x5EED, 0xFA17
GRAVITY = 9.81  # [m/s^2] of the payload's weight


def _number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def check_setting(index: int, setting) -> dict:
    """One world's errors {field: value} (None: none) checked, with NO_ERRORS for the fields not
    given; the errors name the world (`perturbations[index]`) and the field."""
    setting = {} if setting is None else setting
    where = f"perturbations[{index}]"
    if not isinstance(setting, dict):
        raise TypeError(f"{where} must be a dict {{field: value}} or None, got {type(setting).__name__}")
    unknown = sorted(set(setting) - set(PERTURBATION_FIELDS))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; known: {', '.join(PERTURBATION_FIELDS)}")
    row = dict(NO_ERRORS, **setting)
    if row["acceleration_estimate"] not in ACCELERATION_ESTIMATES:
        raise ValueError(f"{where}: acceleration_estimate must be one of {ACCELERATION_ESTIMATES}, "
                         f"got {row['acceleration_estimate']!r}")
    for name in INTEGER_FIELDS:
        value, least = row[name], 1 if name == "dropout_steps" else 0
        if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= least):
            raise ValueError(f"{where}: {name} must be an integer >= {least}, got {value!r}")
    rules = dict(velocity_gain=("a finite number > 0", lambda v: finite_in_float32(v) and v > 0),
                 actuator_gain=("a finite number > 0", lambda v: finite_in_float32(v) and v > 0),
                 velocity_noise=("a finite number >= 0", lambda v: finite_in_float32(v) and v >= 0),
                 position_noise=("a finite number >= 0", lambda v: finite_in_float32(v) and v >= 0),
                 velocity_saturation=("a number > 0 (inf: none)", lambda v: v > 0),
                 torque_saturation=("a number in (0, 1]", lambda v: 0 < v <= 1),
                 payload=("a finite mass [kg]", finite_in_float32),
                 **{name: ("a probability in [0, 1]", lambda v: 0 <= v <= 1) for name in PROBABILITY_FIELDS})
    for name, (what, valid) in rules.items():
        value = row[name]
        if not (_number(value) and valid(float(value))):
            raise ValueError(f"{where}: {name} must be {what}, got {value!r}")
    return row


@struct.dataclass
class Perturbations:
    """Per-world errors, as data (module docstring); arrays are [worlds].

    acceleration_estimate: the index of the option in ACCELERATION_ESTIMATES. Static (what a
    compiled loop is specialised to): `buffer`, the largest latency (the command queue's length);
    `delay`, the largest measurement delay; `noisy`, whether any world has velocity noise;
    `estimates`, the options the worlds use (only these are computed); `sensing`, whether any
    world has a sensing fault (position noise, delay, stale reports, dropouts, non-finite
    values); `saturating`, whether any world's velocity saturates; `dynamics`, whether any world
    has an actuator gain or torque saturation (each world then steps its own model); `loaded`,
    whether any world carries a payload.
    """

    velocity_gain: Array  # [worlds] float32
    latency_steps: Array  # [worlds] int32
    velocity_noise: Array  # [worlds] float32
    acceleration_estimate: Array  # [worlds] int32
    position_noise: Array  # [worlds] float32
    measurement_delay: Array  # [worlds] int32
    stale_probability: Array  # [worlds] float32
    dropout_probability: Array  # [worlds] float32
    dropout_steps: Array  # [worlds] int32
    nonfinite_probability: Array  # [worlds] float32
    velocity_saturation: Array  # [worlds] float32 (inf: none)
    actuator_gain: Array  # [worlds] float32
    torque_saturation: Array  # [worlds] float32
    payload: Array  # [worlds] float32 kg
    buffer: int = struct.field(pytree_node=False, default=0)
    noisy: bool = struct.field(pytree_node=False, default=False)
    estimates: tuple = struct.field(pytree_node=False, default=("command",))
    delay: int = struct.field(pytree_node=False, default=0)
    sensing: bool = struct.field(pytree_node=False, default=False)
    saturating: bool = struct.field(pytree_node=False, default=False)
    dynamics: bool = struct.field(pytree_node=False, default=False)
    loaded: bool = struct.field(pytree_node=False, default=False)

    @classmethod
    def from_settings(cls, settings) -> "Perturbations":
        """One world per {field: value} dict of `settings` (None or {}: no errors), checked
        (`check_setting`); the static fields follow from the values."""
        rows = [check_setting(index, setting) for index, setting in enumerate(settings)]
        if not rows:
            raise ValueError("Perturbations.from_settings needs the settings of at least one world")
        column = {name: [row[name] for row in rows] for name in PERTURBATION_FIELDS}
        estimates = column.pop("acceleration_estimate")
        arrays = {name: jnp.asarray(values, jnp.int32 if name in INTEGER_FIELDS else jnp.float32)
                  for name, values in column.items()}
        sensing = (any(v > 0 for v in column["position_noise"]) or max(column["measurement_delay"]) > 0
                   or any(v > 0 for name in PROBABILITY_FIELDS for v in column[name]))
        return cls(**arrays,
                   acceleration_estimate=jnp.asarray([ACCELERATION_ESTIMATES.index(v) for v in estimates], jnp.int32),
                   buffer=max(column["latency_steps"]), noisy=any(v > 0 for v in column["velocity_noise"]),
                   estimates=tuple(name for name in ACCELERATION_ESTIMATES if name in estimates),
                   delay=max(column["measurement_delay"]), sensing=sensing,
                   saturating=any(math.isfinite(v) for v in column["velocity_saturation"]),
                   dynamics=any(v != 1.0 for name in ("actuator_gain", "torque_saturation") for v in column[name]),
                   loaded=any(v != 0.0 for v in column["payload"]))

    @classmethod
    def same(cls, worlds: int, velocity_gain: float = 1.0, latency_steps: int = 0, velocity_noise: float = 0.0,
             acceleration_estimate: str = "command", **faults) -> "Perturbations":
        """The same errors for each of `worlds` worlds (faults: more PERTURBATION_FIELDS)."""
        setting = dict(velocity_gain=velocity_gain, latency_steps=latency_steps, velocity_noise=velocity_noise,
                       acceleration_estimate=acceleration_estimate, **faults)
        return cls.from_settings([setting] * int(worlds))


class PerturbedState(NamedTuple):
    """A batch of the wrapper's worlds (leading [worlds] axis on every field)."""

    plant: Any  # the wrapped plant's state
    executed: JointState  # [worlds, dof] the command executed in the last period (before gain and saturation)
    pending: JointState  # [worlds, buffer, dof] issued, not yet executed, oldest first
    noise_key: Array  # [worlds] PRNG keys of the velocity noise
    noise: Array  # [worlds, dof] the standard normal draw of the current observation (zeros: no noise)
    last_velocity: Array  # [worlds, dof] the velocity observed one period earlier (finite_difference)
    fault_key: Array  # [worlds] PRNG keys of the sensing faults
    measured: JointState  # [worlds, delay + 1, dof] the measurements (before the driver's faults), newest last
    reported: JointState  # [worlds, dof] what the driver reports now (before the non-finite glitch)
    dropout_left: Array  # [worlds] int32 periods of the current dropout still to come
    glitch: Array  # [worlds, 2, dof] added to the reported positions / velocities: 0, NaN or +-inf


def _draw(keys, dof: int):
    split = jax.vmap(jax.random.split)(keys)
    return split[:, 0], jax.vmap(lambda key: jax.random.normal(key, (dof,)))(split[:, 1])


def _where(condition, yes: JointState, no: JointState) -> JointState:
    """Per world ([worlds] condition): yes where true, else no."""
    return jax.tree.map(lambda a, b: jnp.where(condition.reshape(condition.shape + (1,) * (a.ndim - 1)), a, b),
                        yes, no)


@dataclasses.dataclass(frozen=True, eq=False)
class PerturbedPlant(Plant):
    """`plant` with `perturbations` (module docstring); batched methods, the one-world ones are a
    batch of one. velocity_limits [dof] (rad/s): what velocity_saturation is a fraction of (needed
    only when some world saturates)."""

    plant: Plant
    perturbations: Perturbations
    velocity_limits: Any = None

    joint_names = property(lambda self: self.plant.joint_names)
    control_dt = property(lambda self: self.plant.control_dt)

    def __post_init__(self):
        errors = self.perturbations
        if errors.saturating and self.velocity_limits is None:
            raise ValueError("velocity_saturation needs the joints' velocity limits: "
                             "PerturbedPlant(plant, errors, velocity_limits=chain.velocity_limits)")
        if errors.dynamics or errors.loaded:
            from storm_jax.sim.plant import MjxPlant  # the physics plant's model is what these errors change

            if not isinstance(self.plant, MjxPlant):
                raise ValueError(f"{', '.join(DYNAMICS_FIELDS)} need the MJX plant (make_plant), got a "
                                 f"{type(self.plant).__name__}")

    def reset_batch(self, joint_positions, joint_velocities=None, keys=None) -> PerturbedState:
        rest = at_rest(joint_positions, joint_velocities)
        worlds, dof = rest.joint_positions.shape
        keys = jax.random.split(jax.random.key(0), worlds) if keys is None else keys
        plant = self.plant.reset_batch(joint_positions, joint_velocities,
                                       jax.vmap(lambda key: jax.random.fold_in(key, SENSOR_FOLD))(keys))
        if self.perturbations.loaded:
            plant = self._load(plant)
        noise_keys = jax.vmap(lambda key: jax.random.fold_in(key, NOISE_FOLD))(keys)
        fault_keys = jax.vmap(lambda key: jax.random.fold_in(key, FAULT_FOLD))(keys)
        noise = jnp.zeros((worlds, dof), jnp.float32)
        if self.perturbations.noisy:  # static: a noise-free plant draws no random numbers
            noise_keys, noise = _draw(noise_keys, dof)
        pending = jax.tree.map(lambda x: jnp.repeat(x[:, None], self.perturbations.buffer, axis=1), rest)
        zeros = jnp.zeros((worlds, dof), jnp.float32)
        states = PerturbedState(plant, rest, pending, noise_keys, noise, zeros, fault_keys,
                                jax.tree.map(lambda x: x[:, None], rest), rest, jnp.zeros(worlds, jnp.int32),
                                jnp.zeros((worlds, 2, dof), jnp.float32))
        if not self.perturbations.sensing:
            return states
        first = self._sensed(states)  # the start, as the sensors see it, fills the delay line
        return states._replace(measured=jax.tree.map(lambda x: jnp.repeat(x[:, None], self.perturbations.delay + 1, 1),
                                                     first), reported=first)

    def _load(self, plant_states):
        """The MJX plant's states with each world's payload weight on the last link (xfrc_applied
        persists over the simulator's steps)."""
        body = int(self.plant.model.jnt_bodyid[self.plant.dof - 1])
        data = plant_states.data
        force = data.xfrc_applied.at[:, body, 2].add(-GRAVITY * self.perturbations.payload)
        return plant_states._replace(data=data.replace(xfrc_applied=force))

    def _measured_velocity(self, velocity, noise):
        if not self.perturbations.noisy:
            return velocity
        return velocity + self.perturbations.velocity_noise[:, None] * noise

    def _saturated(self, states: PerturbedState, command: JointState) -> JointState:
        """The command as a plant that cannot exceed velocity_saturation x the limits executes it."""
        limit = self.perturbations.velocity_saturation[:, None] * jnp.asarray(self.velocity_limits, jnp.float32)
        previous = self.plant.observe_batch(states.plant).command.joint_positions
        velocity = jnp.clip(command.joint_velocities, -limit, limit)
        step = limit * self.control_dt
        position = previous + jnp.clip(command.joint_positions - previous, -step, step)
        clipped = velocity != command.joint_velocities
        return JointState(position, velocity, jnp.where(clipped, 0.0, command.joint_accelerations))

    def _step_plant(self, plant_states, command: JointState):
        errors = self.perturbations
        if not errors.dynamics:
            return self.plant.step_batch(plant_states, command)
        model = self.plant.mjx_model

        def one(gain, torque, state, command):  # this world's actuators: gain x the torque, torque x the limits
            scaled = model.replace(actuator_gainprm=gain * model.actuator_gainprm,
                                   actuator_biasprm=gain * model.actuator_biasprm,
                                   actuator_forcerange=torque * model.actuator_forcerange)
            return dataclasses.replace(self.plant, mjx_model=scaled).step(state, command)

        return jax.vmap(one)(errors.actuator_gain, errors.torque_saturation, plant_states, command)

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
        if errors.saturating:
            executing = self._saturated(states, executing)
        plant = self._step_plant(states.plant, executing)
        noise_keys, noise = states.noise_key, states.noise
        if errors.noisy:
            noise_keys, noise = _draw(noise_keys, noise.shape[-1])
        stepped = states._replace(plant=plant, executed=current, pending=pending, noise_key=noise_keys, noise=noise,
                                  last_velocity=last_velocity)
        return self._report(stepped) if errors.sensing else stepped

    def _report(self, states: PerturbedState) -> PerturbedState:
        """The driver's side of a period: measure (with position noise), delay, repeat (stale,
        dropout), glitch."""
        errors = self.perturbations
        worlds, dof = states.noise.shape
        split = jax.vmap(lambda key: jax.random.split(key, 5))(states.fault_key)
        normal = jax.vmap(lambda key: jax.random.normal(key, (dof,)))(split[:, 1])
        uniform = jax.vmap(lambda key: jax.random.uniform(key, (3,)))(split[:, 2])
        sensed = self._sensed(states)
        sensed = sensed._replace(joint_positions=sensed.joint_positions + errors.position_noise[:, None] * normal)
        measured = jax.tree.map(lambda line, new: jnp.concatenate([line[:, 1:], new[:, None]], 1),
                                states.measured, sensed)
        slot = errors.delay - errors.measurement_delay
        delayed = jax.tree.map(lambda x: jax.vmap(lambda row, i: row[i])(x, slot), measured)
        in_dropout = states.dropout_left > 0
        starts_dropout = ~in_dropout & (uniform[:, 1] < errors.dropout_probability)
        dropout_left = jnp.where(in_dropout, states.dropout_left - 1,
                                 jnp.where(starts_dropout, errors.dropout_steps - 1, 0))
        repeats = (uniform[:, 0] < errors.stale_probability) | in_dropout | starts_dropout
        reported = _where(repeats, states.reported, delayed)
        # the glitch: one of the 2 x dof reported entries becomes NaN, +inf or -inf
        entry = jax.vmap(lambda key: jax.random.randint(key, (), 0, 2 * dof))(split[:, 3])
        kind = jax.vmap(lambda key: jax.random.randint(key, (), 0, 3))(split[:, 4])
        value = jnp.asarray([jnp.nan, jnp.inf, -jnp.inf], jnp.float32)[kind]
        hit = (uniform[:, 2] < errors.nonfinite_probability)[:, None] & (jnp.arange(2 * dof)[None] == entry[:, None])
        glitch = jnp.where(hit, value[:, None], 0.0).reshape(worlds, 2, dof)
        return states._replace(fault_key=split[:, 0], measured=measured, reported=reported,
                               dropout_left=dropout_left, glitch=glitch)

    def _sensed(self, states: PerturbedState) -> JointState:
        seen = self._observed(states)
        return JointState(seen.joint_positions, seen.joint_velocities, seen.joint_accelerations)

    def _observed(self, states: PerturbedState) -> Observation:
        """The plant's observation with velocity noise and the acceleration estimate."""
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

    def observe_batch(self, states: PerturbedState) -> Observation:
        seen = self._observed(states)
        if not self.perturbations.sensing:
            return seen
        reported = states.reported
        return seen._replace(joint_positions=reported.joint_positions + states.glitch[:, 0],
                             joint_velocities=reported.joint_velocities + states.glitch[:, 1],
                             joint_accelerations=reported.joint_accelerations)
