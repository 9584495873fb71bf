"""The controller in the loop with a plant: a batch of worlds (MJX or the kinematic model), or one
world in C MuJoCo.

    loop = make_closed_loop(controller, plant, LoopConfig(num_steps=100))
    log = loop.run(start_positions, goals, keys)      # [worlds, steps, ...], one jitted call
    log1 = loop.run_mujoco(start_position, goal, key)  # one world, plant in plain MuJoCo (C)

`plant` is the MJX `Plant` (make_plant) or a `KinematicPlant` (make_kinematic_plant: the model
itself, optionally with a velocity gain error). One control step k: the plant's state at t_k = k *
control_dt is measured (q, qd from the plant, plus Gaussian velocity noise if configured; qdd as
`LoopConfig.acceleration_estimate` says), `controller.mpc_step` returns a command for t_{k+1}, and
the plant executes the command issued `LoopConfig.latency_steps` periods earlier (0: this one)
for one control period. The log's row k is the state at the end of that period, t_{k+1}, next to
the command the plant executed, so `commanded_positions[:, k] - joint_positions[:, k]` is the
tracking error.

The batched loop is one `jax.jit`: `lax.scan` over control steps of `vmap` over worlds of
(controller step, plant period). Each world has its own start configuration, goal and PRNG key.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.controller import Controller, Goal, JointCommand, MPCParams, RobotState, make_state, stack_problems
from storm_jax.robot.kinematics import link_pose
from storm_jax.sim.kinematic import KinematicPlant, kinematic_advance, kinematic_reset
from storm_jax.sim.plant import (
    ContactSummary,
    Plant,
    advance_mujoco,
    check_joint_array,
    plant_advance,
    plant_reset,
    reset_mujoco,
)

ACCELERATION_ESTIMATES = ("command", "finite_difference", "zero")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static settings of a closed-loop episode (a change means a new compile).

    acceleration_estimate: the joint accelerations fed back to the controller: "command" (the
        acceleration commanded for the period just executed, as STORM feeds back),
        "finite_difference" of the plant's joint velocities over the last period, or "zero" (a
        robot that does not measure accelerations).
    latency_steps: the plant executes the command issued this many control periods earlier (0:
        the one just issued; before the first arrives it holds the start configuration).
    velocity_noise: standard deviation [rad/s] of Gaussian noise on the measured joint velocities
        (the controller sees it; the log records the true plant state).
    log_top_paths: also log `info.top_ee_paths` ([worlds, steps, top, horizon, 3]: large).
    """

    num_steps: int = 100
    acceleration_estimate: str = "command"
    latency_steps: int = 0
    velocity_noise: float = 0.0
    log_top_paths: bool = False

    def __post_init__(self):
        for name, minimum in (("num_steps", 1), ("latency_steps", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
                raise ValueError(f"LoopConfig.{name} must be an integer >= {minimum}, got {value!r}")
        if self.acceleration_estimate not in ACCELERATION_ESTIMATES:
            raise ValueError(f"LoopConfig.acceleration_estimate must be one of {ACCELERATION_ESTIMATES}, "
                             f"got {self.acceleration_estimate!r}")
        if not (np.isfinite(self.velocity_noise) and self.velocity_noise >= 0):
            raise ValueError(f"LoopConfig.velocity_noise must be a finite number >= 0, got {self.velocity_noise!r}")


@struct.dataclass
class EpisodeLog:
    """What a closed-loop run records; row k is the plant at t = (k + 1) * control_dt.

    Arrays carry a leading world axis (one world for `run_mujoco`).
    """

    joint_positions: Any  # [worlds, steps, dof] plant qpos
    joint_velocities: Any  # [worlds, steps, dof] plant qvel
    commanded_positions: Any  # [worlds, steps, dof] the command executed in period k (target for row k)
    commanded_velocities: Any  # [worlds, steps, dof]
    commanded_accelerations: Any  # [worlds, steps, dof]
    ee_positions: Any  # [worlds, steps, 3] chain FK of the plant qpos (end-effector link)
    ee_rotations: Any  # [worlds, steps, 3, 3]
    torques: Any  # [worlds, steps, dof] actuator torques of the period's last substep [Nm]
    self_penetration: Any  # [worlds, steps] deepest robot-robot penetration in the period [m]
    scene_penetration: Any  # [worlds, steps] deepest robot-floor/table penetration [m]
    num_contacts: Any  # [worlds, steps] most penetrating contacts at one substep of the period
    cost: Any  # [worlds, steps] the controller's discounted cost of its mean trajectory
    start_positions: Any  # [worlds, dof]
    goal_positions: Any  # [worlds, 3]
    goal_quaternions: Any  # [worlds, 4] (w, x, y, z)
    top_ee_paths: Any = None  # [worlds, steps, top, horizon, 3] when LoopConfig.log_top_paths
    control_dt: float = struct.field(pytree_node=False, default=0.02)

    @property
    def num_worlds(self) -> int:
        return int(np.shape(self.joint_positions)[0])

    @property
    def num_steps(self) -> int:
        return int(np.shape(self.joint_positions)[1])

    @property
    def time(self) -> np.ndarray:
        """[steps] the time of each row [s]."""
        return (np.arange(self.num_steps) + 1) * self.control_dt

    def to_numpy(self) -> "EpisodeLog":
        return jax.tree.map(np.asarray, self)


class ClosedLoop(NamedTuple):
    """A built closed loop (see the module docstring)."""

    run: Any  # (start_positions [W, dof], goals, keys) -> EpisodeLog, MJX plant
    run_mujoco: Any  # (start_position [dof], goal, key) -> EpisodeLog (1 world), C MuJoCo plant
    simulate: Any  # the jitted MJX loop: (start_positions [W, dof], batched MPCParams) -> EpisodeLog
    initial_params: Any  # (start_positions, goals, keys) -> batched MPCParams (checked)
    controller: Controller
    plant: Plant
    config: LoopConfig


def _goal_list(goals, worlds: int) -> list:
    """Goals as a list of `worlds` Goal objects, from a list or a batched Goal ([worlds, ...])."""
    if isinstance(goals, Goal):
        shape = np.shape(goals.position)
        if len(shape) != 2 or shape[1] != 3:
            raise ValueError(f"a batched Goal needs position [worlds, 3], got {shape}; pass a list of Goals or "
                             "stack them")
        goals = [jax.tree.map(lambda x, i=i: x[i], goals) for i in range(shape[0])]
    goals = list(goals)
    if len(goals) != worlds:
        raise ValueError(f"{len(goals)} goals for {worlds} start configurations: give one goal per world")
    return goals


def _key_list(keys, worlds: int) -> list:
    """Keys as a list of `worlds` PRNG keys: from an int seed, a key array [worlds] or a list."""
    if isinstance(keys, (int, np.integer)) and not isinstance(keys, bool):
        return list(jax.random.split(jax.random.key(int(keys)), worlds))
    if isinstance(keys, jax.Array) and jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        if keys.ndim != 1:
            raise ValueError(f"keys must be a key array of shape [worlds], got {keys.shape}")
        keys = [keys[i] for i in range(keys.shape[0])]
    keys = list(keys)
    if len(keys) != worlds:
        raise ValueError(f"{len(keys)} keys for {worlds} worlds: give one PRNG key per world (or an int seed)")
    return keys


class _PlantFunctions(NamedTuple):
    """How the loop drives one world of a plant: reset(q0), advance(state, previous, command)."""

    reset: Any  # (q [dof]) -> plant state
    advance: Any  # (state, previous JointCommand, command) -> (state, ContactSummary)
    torques: Any  # (state) -> [dof]


def _plant_functions(plant) -> _PlantFunctions:
    if isinstance(plant, Plant):
        return _PlantFunctions(lambda q: plant_reset(plant, q), lambda d, p, c: plant_advance(plant, d, p, c),
                               lambda d: d.actuator_force)
    if isinstance(plant, KinematicPlant):
        def advance(state, previous, command):
            zero = jnp.zeros((), jnp.float32)
            return kinematic_advance(plant, state, command), ContactSummary(zero, zero, jnp.zeros((), jnp.int32))

        return _PlantFunctions(lambda q: kinematic_reset(plant, q), advance, lambda state: jnp.zeros_like(state.qpos))
    raise TypeError(f"plant must be a Plant (make_plant) or a KinematicPlant (make_kinematic_plant), "
                    f"got {type(plant).__name__}")


def make_closed_loop(controller: Controller, plant, config: LoopConfig = LoopConfig()) -> ClosedLoop:
    """Builds the closed loop of a controller and a plant of the same robot: the MJX `Plant`
    (`run` batched in MJX, `run_mujoco` one world in C MuJoCo) or a `KinematicPlant` (`run` only)."""
    if not isinstance(controller, Controller):
        raise TypeError(f"controller must be a Controller (see make_mpc), got {type(controller).__name__}")
    functions = _plant_functions(plant)
    if not isinstance(config, LoopConfig):
        raise TypeError(f"config must be a LoopConfig, got {type(config).__name__}")
    chain = controller.chain
    if tuple(chain.joint_names) != plant.joint_names:
        raise ValueError(f"controller joints {chain.joint_names} differ from the plant's {plant.joint_names}")
    control_dt = controller.config.control_dt
    if abs(control_dt - plant.control_dt) > 1e-9:
        raise ValueError(f"the plant was built for control_dt {plant.control_dt}, the controller runs at {control_dt}")
    steps, latency = config.num_steps, config.latency_steps

    def measured(q, qd, executed: JointCommand, last_velocity, noise=None):
        """What the controller sees of the plant (q, qd [+ noise]) after it executed `executed`."""
        if config.acceleration_estimate == "finite_difference":
            qdd = (qd - last_velocity) / control_dt
        elif config.acceleration_estimate == "zero":
            qdd = jnp.zeros_like(qd)
        else:
            qdd = executed.joint_accelerations
        if noise is not None:
            qd = qd + config.velocity_noise * noise
        return RobotState(q, qd, qdd)

    def simulate(start_positions, params: MPCParams) -> EpisodeLog:
        plant_state = jax.vmap(functions.reset)(start_positions)
        zeros = jnp.zeros_like(start_positions)
        at_rest = JointCommand(start_positions, zeros, zeros)
        # commands issued but not yet executed, oldest first: [latency, worlds, dof] per field
        pending = jax.tree.map(lambda x: jnp.repeat(x[None], latency, axis=0), at_rest)
        noise_keys = jax.vmap(lambda key: jax.random.fold_in(key, 0x5EED))(params.key)

        def control_step(carry, _):
            plant_state, params, executed, pending, last_velocity, noise_keys = carry
            noise = None
            if config.velocity_noise:  # static: a noise-free loop draws no random numbers
                split = jax.vmap(jax.random.split)(noise_keys)
                noise_keys, draw = split[:, 0], split[:, 1]
                noise = jax.vmap(lambda key: jax.random.normal(key, (chain.dof,)))(draw)
            state = measured(plant_state.qpos, plant_state.qvel, executed, last_velocity, noise)
            command, params, info = jax.vmap(controller.mpc_step)(state, params)
            if latency:
                queue = jax.tree.map(lambda p, c: jnp.concatenate([p, c[None]], 0), pending, command)
                current = jax.tree.map(lambda x: x[0], queue)
                pending = jax.tree.map(lambda x: x[1:], queue)
            else:
                current = command
            plant_state, contacts = jax.vmap(functions.advance)(plant_state, executed, current)
            ee_positions, ee_rotations = jax.vmap(lambda q: link_pose(chain, q))(plant_state.qpos)
            record = dict(
                joint_positions=plant_state.qpos, joint_velocities=plant_state.qvel,
                commanded_positions=current.joint_positions, commanded_velocities=current.joint_velocities,
                commanded_accelerations=current.joint_accelerations,
                ee_positions=ee_positions, ee_rotations=ee_rotations, torques=jax.vmap(functions.torques)(plant_state),
                self_penetration=contacts.self_penetration, scene_penetration=contacts.scene_penetration,
                num_contacts=contacts.num_contacts, cost=info.total_cost,
            )
            if config.log_top_paths:
                record["top_ee_paths"] = info.top_ee_paths
            return (plant_state, params, current, pending, state.joint_velocities, noise_keys), record

        carry = (plant_state, params, at_rest, pending, zeros, noise_keys)
        _, records = jax.lax.scan(control_step, carry, None, length=steps)
        records = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), records)  # [steps, worlds] -> [worlds, steps]
        return EpisodeLog(start_positions=start_positions, goal_positions=params.goal.position,
                          goal_quaternions=params.goal.quaternion, control_dt=control_dt, **records)

    jitted = jax.jit(simulate)

    def initial_params(start_positions, goals, keys) -> MPCParams:
        """Checked, stacked controller params, one world per row of `start_positions` [W, dof]."""
        starts = check_joint_array(plant, start_positions, "start_positions", batched=True)
        worlds = starts.shape[0]
        goals, keys = _goal_list(goals, worlds), _key_list(keys, worlds)
        return stack_problems([controller.init(make_state(q), goal, key) for q, goal, key in zip(starts, goals, keys)])

    def run(start_positions, goals, keys) -> EpisodeLog:
        """The closed loop over a batch of worlds (MJX, or the kinematic plant), one jitted call.

        start_positions: [W, dof]; goals: W Goals (a list, or a Goal with [W, ...] fields); keys:
        an int seed, a PRNG key array [W], or a list of W keys. Returns an EpisodeLog of numpy.
        """
        params = initial_params(start_positions, goals, keys)
        starts = jnp.asarray(check_joint_array(plant, start_positions, "start_positions", batched=True))
        return jitted(starts, params).to_numpy()

    fk = jax.jit(jax.vmap(lambda q: link_pose(chain, q)))

    def run_mujoco(start_position, goal, key) -> EpisodeLog:
        """The same loop for one world with the plant in plain MuJoCo (float64, C); the controller is
        still the jitted `controller.mpc_step`. Returns an EpisodeLog with one world."""
        if not isinstance(plant, Plant):
            raise TypeError("run_mujoco needs the MuJoCo Plant (make_plant), not a kinematic plant")
        if latency or config.velocity_noise:
            raise ValueError("run_mujoco runs without latency or measurement noise: use `run` (MJX) for those")
        start = check_joint_array(plant, start_position, "start_position")
        if not isinstance(goal, Goal):
            raise TypeError(f"goal must be a single Goal (see make_goal), got {type(goal).__name__}")
        if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
            key = jax.random.key(int(key))
        params = controller.init(make_state(start), goal, key)
        data = reset_mujoco(plant, start)
        zeros = np.zeros(plant.dof, np.float32)
        previous = JointCommand(start, zeros, zeros)
        last_velocity = zeros
        rows = []
        for _ in range(steps):
            q, qd = data.qpos.astype(np.float32), data.qvel.astype(np.float32)
            state = measured(q, qd, previous, last_velocity)
            command, params, info = controller.mpc_step(RobotState(*(jnp.asarray(x) for x in state)), params)
            command = JointCommand(*(np.asarray(x) for x in command))
            contacts = advance_mujoco(plant, data, previous, command)
            row = dict(
                joint_positions=data.qpos.copy(), joint_velocities=data.qvel.copy(),
                commanded_positions=command.joint_positions, commanded_velocities=command.joint_velocities,
                commanded_accelerations=command.joint_accelerations, torques=data.actuator_force.copy(),
                self_penetration=contacts.self_penetration, scene_penetration=contacts.scene_penetration,
                num_contacts=contacts.num_contacts, cost=np.asarray(info.total_cost),
            )
            if config.log_top_paths:
                row["top_ee_paths"] = np.asarray(info.top_ee_paths)
            rows.append(row)
            previous, last_velocity = command, qd
        records = {name: np.stack([row[name] for row in rows])[None] for name in rows[0]}
        ee_positions, ee_rotations = fk(jnp.asarray(records["joint_positions"][0], jnp.float32))
        return EpisodeLog(
            ee_positions=np.asarray(ee_positions)[None], ee_rotations=np.asarray(ee_rotations)[None],
            start_positions=start[None], goal_positions=np.asarray(params.goal.position)[None],
            goal_quaternions=np.asarray(params.goal.quaternion)[None], control_dt=control_dt, **records)

    return ClosedLoop(run=run, run_mujoco=run_mujoco, simulate=jitted, initial_params=initial_params,
                      controller=controller, plant=plant, config=config)


def stack_goals(goals: Sequence[Goal]) -> Goal:
    """A batched Goal ([worlds, ...] fields) from a list of Goals."""
    return stack_problems(list(goals))
