"""The controller in the loop with a plant: one jitted function for every plant and task.

    loop = make_closed_loop(controller, plant, LoopConfig(num_steps=100))
    log = loop.run(start_positions, task_params, keys)      # [worlds, steps, ...], one jitted call
    log = loop.run(starts, goals, keys, schedule=moving_goals)   # task parameters replaced every step
    log = loop.run(starts, goals, keys, perturbations=[{}, {"latency_steps": 1}])  # errors per world
    log = loop.run(starts, goals, keys, world=make_world_model(...))   # the obstacles the controller knows

`plant` is any `storm_jax.sim.Plant`: the MJX plant (make_plant: a batch of worlds in MJX),
`MujocoPlant(plant)` (the same model in C MuJoCo through callbacks: one or a few worlds, the
reference), a `KinematicPlant` (make_kinematic_plant: the controller's own model, optionally with a
velocity gain error), or a wrapper of one. The loop uses only the plant interface (reset_batch /
step_batch / observe_batch); it wraps the plant in a `PerturbedPlant` with LoopConfig's errors (or
the per-world ones of `run(..., perturbations=...)`).

One control step k: the plant's state at t_k = k * control_dt is observed (q, qd from the plant,
plus Gaussian velocity noise if configured; qdd as `LoopConfig.acceleration_estimate` says); the
task parameters for step k are set (from `schedule`, then `task_update`, when given) and the
controller's world model (`MPCParams.world`, by `world_update`, when given: e.g. perception);
`controller.mpc_step` returns a command for t_{k+1}; the plant executes the command issued
`LoopConfig.latency_steps` periods earlier (0: this one) for one control period. The log's row k is
the state at the end of that period, t_{k+1}, next to the command the plant executed, so
`commanded_positions[:, k] - joint_positions[:, k]` is the tracking error; `task_log` holds what the
task logs of the parameters used at step k (ReachTask: the goal pose).

The loop is one `jax.jit`: `lax.scan` over control steps of `vmap` over worlds of (controller step,
plant period). Each world has its own start configuration, task parameters, world model, PRNG key
and (through `initial_params(..., weights=...)`) its own cost weights, so a weight sweep is a batch
of worlds.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.controller import Controller, MPCParams, make_state, stack_problems
from storm_jax.robot.kinematics import link_pose
from storm_jax.sim.interface import Plant
from storm_jax.sim.kinematic import KinematicPlant
from storm_jax.sim.perturbed import (ACCELERATION_ESTIMATES, DYNAMICS_FIELDS, NO_ERRORS, Perturbations, PerturbedPlant,
                                    check_setting)
from storm_jax.sim.plant import MjxPlant, check_joint_array
from storm_jax.types import Array, JointState
from storm_jax.validation import check_int, finite_in_float32
from storm_jax.world.model import WorldModel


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
    log_top_paths: also log `info.top_ee_paths` ([worlds, steps, top, horizon, 3]: large) and the
        mean's planned end-effector path (`mean_ee_paths`, [worlds, steps, horizon, 3]); needs
        MPCConfig.info "full". (With info "none" the log's `cost` is None.)
    log_world: also log the world model the controller used at each step (`EpisodeLog.world`,
        [worlds, steps, ...] leaves: a voxel SDF per step is large).
    """

    num_steps: int = 100
    acceleration_estimate: str = "command"
    latency_steps: int = 0
    velocity_noise: float = 0.0
    log_top_paths: bool = False
    log_world: bool = False

    def __post_init__(self):
        check_int("LoopConfig.num_steps", self.num_steps, 1)
        check_int("LoopConfig.latency_steps", self.latency_steps, 0)
        if self.acceleration_estimate not in ACCELERATION_ESTIMATES:
            raise ValueError(f"LoopConfig.acceleration_estimate must be one of {ACCELERATION_ESTIMATES}, "
                             f"got {self.acceleration_estimate!r}")
        if not (finite_in_float32(self.velocity_noise) and self.velocity_noise >= 0):
            raise ValueError(f"LoopConfig.velocity_noise must be a finite number >= 0, got {self.velocity_noise!r}")


@struct.dataclass
class EpisodeLog:
    """What a closed-loop run records; row k is the plant at t = (k + 1) * control_dt.

    Arrays carry a leading world axis.
    """

    joint_positions: Array  # [worlds, steps, dof] plant qpos
    joint_velocities: Array  # [worlds, steps, dof] plant qvel
    commanded_positions: Array  # [worlds, steps, dof] the command executed in period k (target for row k)
    commanded_velocities: Array  # [worlds, steps, dof]
    commanded_accelerations: Array  # [worlds, steps, dof]
    ee_positions: Array  # [worlds, steps, 3] chain FK of the plant qpos (end-effector link)
    ee_rotations: Array  # [worlds, steps, 3, 3]
    torques: Array  # [worlds, steps, dof] actuator torques of the period's last substep [Nm] (0: kinematic)
    self_penetration: Array  # [worlds, steps] deepest robot-robot penetration in the period [m]
    scene_penetration: Array  # [worlds, steps] deepest robot-floor/table penetration [m]
    num_contacts: Array  # [worlds, steps] most penetrating contacts at one substep of the period
    cost: Array | None  # [worlds, steps] the controller's discounted cost of its mean trajectory (None: MPCConfig.info "none")
    start_positions: Array  # [worlds, dof]
    task_log: dict  # {name: [worlds, steps, ...]} Task.log of the parameters used at step k
    top_ee_paths: Array | None = None  # [worlds, steps, top, horizon, 3] when LoopConfig.log_top_paths
    mean_ee_paths: Array | None = None  # [worlds, steps, horizon, 3] when LoopConfig.log_top_paths
    world: WorldModel | None = None  # [worlds, steps, ...] leaves: the world model used at step k (LoopConfig.log_world)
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

    def _logged(self, name: str):
        if name not in self.task_log:
            raise KeyError(f"this episode's task logs no {name!r} (it logs: {', '.join(sorted(self.task_log)) or 'nothing'})")
        return self.task_log[name]

    @property
    def goal_positions(self):
        """[worlds, steps, 3] the reaching target of each step (tasks that log "goal_position")."""
        return self._logged("goal_position")

    @property
    def goal_quaternions(self):
        """[worlds, steps, 4] (w, x, y, z) the target orientation of each step."""
        return self._logged("goal_quaternion")

    def to_numpy(self) -> "EpisodeLog":
        return jax.tree.map(np.asarray, self)


class ClosedLoop(NamedTuple):
    """A built closed loop (see the module docstring)."""

    run: Callable  # (start_positions [W, dof], task_params, keys, weights=None, schedule=None, temperature=None,
    #                 perturbations=None, world=None)
    simulate: Callable  # the jitted loop: (start_positions [W, dof], batched params, schedule, Perturbations) -> EpisodeLog
    initial_params: Callable  # (start_positions, task_params, keys, weights=None, temperature=None, world=None)
    perturbations: Callable  # (settings, worlds) -> Perturbations: per-world errors, checked
    controller: Controller  # or a baseline (storm_jax.baselines): see check_controller
    plant: Plant
    config: LoopConfig


def _task_param_list(task_params, worlds: int) -> list:
    """One task-parameter pytree per world, from a list or a pytree batched in front ([worlds, ...])."""
    if isinstance(task_params, (list, tuple)):
        task_params = list(task_params)
    else:
        leaves = jax.tree.leaves(task_params)
        if not leaves or any(np.ndim(x) == 0 or np.shape(x)[0] != worlds for x in leaves):
            raise ValueError(f"task parameters must be a list of {worlds} pytrees (one per world) or one pytree whose "
                             f"arrays all have a leading axis of {worlds}")
        task_params = [jax.tree.map(lambda x, i=i: x[i], task_params) for i in range(worlds)]
    if len(task_params) != worlds:
        raise ValueError(f"{len(task_params)} task parameters for {worlds} start configurations: give one per world")
    return task_params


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


# What the loop reads of a controller: the MPC's Controller has all of it; any other object (the
# operational-space baselines, storm_jax.baselines) is accepted when it has it too.
CONTROLLER_FIELDS = ("chain", "task", "config", "init", "mpc_step")
CONTROLLER_CONFIG_FIELDS = ("control_dt", "info")


def check_controller(controller) -> None:
    """A TypeError unless `controller` is a Controller (make_mpc) or an object with what the loop
    uses: `chain`, `task`, `config.control_dt`, `config.info`, `init(state, task_params, key,
    weights=None, temperature=None)` and `mpc_step(state, params) -> (JointState, params,
    StepInfo)` (vmapped over worlds; the log's cost is `info.total_cost`, None allowed)."""
    if isinstance(controller, Controller):
        return
    missing = [name for name in CONTROLLER_FIELDS if not hasattr(controller, name)]
    config = getattr(controller, "config", None)
    if config is not None:
        missing += [f"config.{name}" for name in CONTROLLER_CONFIG_FIELDS if not hasattr(config, name)]
    missing += [f"{name} (callable)" for name in ("init", "mpc_step")
                if hasattr(controller, name) and not callable(getattr(controller, name))]
    if missing:
        raise TypeError(f"controller must be a Controller (see make_mpc) or an object with chain, task, config "
                        f"(control_dt, info), init and mpc_step (e.g. storm_jax.baselines.make_resolved_rate); "
                        f"{type(controller).__name__} lacks {', '.join(missing)}")


def make_closed_loop(controller: Controller, plant, config: LoopConfig = LoopConfig(),
                     task_update: Callable | None = None, world_update: Callable | None = None) -> ClosedLoop:
    """Builds the closed loop of a controller and a plant of the same robot.

    controller: a Controller (make_mpc) or any object with the fields `check_controller` names
        (the operational-space baselines of storm_jax.baselines).

    task_update: optional `(step, state, task_params) -> task_params`, traced into the loop and
        applied before every controller call (step: [] int32 control step; state: the measured
        JointState of one world): task parameters that follow the plant, e.g. a perceived target.
        A plant that measures more than the joints (a tray scene's ball, a moving obstacle, camera
        clouds: `storm_jax.sim.plant.plant_sensors`) calls it as `(step, state, task_params,
        observation)`; the cameras cast only then, and only on their frame steps.
    world_update: optional `(step, state, world) -> world` (or `(step, state, world,
        observation) -> world` with such a plant), traced in the same place: the controller's
        WorldModel (`MPCParams.world`) that follows the plant, e.g. a voxel SDF rebuilt from the
        cameras (storm_jax.sim.perception). Needs a Controller (make_mpc) and a `world` in `run`.
    """
    check_controller(controller)
    if not isinstance(plant, Plant):
        raise TypeError(f"plant must be a storm_jax.sim.Plant: the MJX plant (make_plant), a MujocoPlant(plant), a "
                        f"KinematicPlant (make_kinematic_plant) or a wrapper of one, got {type(plant).__name__}")
    if not isinstance(config, LoopConfig):
        raise TypeError(f"config must be a LoopConfig, got {type(config).__name__}")
    if task_update is not None and not callable(task_update):
        raise TypeError("task_update must be a function (step, state, task_params) -> task_params")
    if world_update is not None and not callable(world_update):
        raise TypeError("world_update must be a function (step, state, world) -> world")
    if (world_update is not None or config.log_world) and not isinstance(controller, Controller):
        raise TypeError(f"world_update and LoopConfig.log_world need a Controller (make_mpc): a "
                        f"{type(controller).__name__} has no world model")
    chain, task = controller.chain, controller.task
    if tuple(chain.joint_names) != tuple(plant.joint_names):
        raise ValueError(f"controller joints {chain.joint_names} differ from the plant's {plant.joint_names}")
    control_dt = controller.config.control_dt
    if abs(control_dt - plant.control_dt) > 1e-9:
        raise ValueError(f"the plant was built for control_dt {plant.control_dt}, the controller runs at {control_dt}")
    steps = config.num_steps
    if config.log_top_paths and controller.config.info != "full":
        raise ValueError(f"LoopConfig.log_top_paths needs the controller's paths: MPCConfig.info='full' "
                         f"(this controller computes {controller.config.info!r})")

    def simulate(start_positions, params: MPCParams, schedule=None, perturbations: Perturbations | None = None
                 ) -> EpisodeLog:
        worlds = start_positions.shape[0]
        if perturbations is None:
            perturbations = Perturbations.same(worlds, latency_steps=config.latency_steps,
                                               velocity_noise=config.velocity_noise,
                                               acceleration_estimate=config.acceleration_estimate)
        perturbed = PerturbedPlant(plant, perturbations, velocity_limits=tuple(np.asarray(chain.velocity_limits)))
        # each world's key seeds its sensors (camera noise, dropout) and its velocity noise
        plant_state = perturbed.reset_batch(start_positions, keys=params.key)
        # the schedule's leaves are [worlds, steps, ...]: scan over steps
        scheduled = None if schedule is None else jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), schedule)

        def control_step(carry, inputs):
            plant_state, params = carry
            index, step_params = inputs
            seen = perturbed.observe_batch(plant_state)
            state = JointState(seen.joint_positions, seen.joint_velocities, seen.joint_accelerations)
            if step_params is not None:
                params = params.replace(task_params=step_params)
            for update, field in ((task_update, "task_params"), (world_update, "world")):
                if update is not None:
                    current = getattr(params, field)
                    if seen.sensors is None:
                        updated = jax.vmap(update, in_axes=(None, 0, 0))(index, state, current)
                    else:
                        updated = jax.vmap(update, in_axes=(None, 0, 0, 0))(index, state, current, seen.sensors)
                    params = params.replace(**{field: updated})
            used, used_world = params.task_params, (params.world if config.log_world else None)
            command, params, info = jax.vmap(controller.mpc_step)(state, params)
            plant_state = perturbed.step_batch(plant_state, command)
            current = plant_state.executed  # the command the plant ran this period (latency: an older one)
            after = plant.observe_batch(plant_state.plant)  # the true state, without the sensing errors
            ee_positions, ee_rotations = jax.vmap(lambda q: link_pose(chain, q))(after.joint_positions)
            record = dict(
                joint_positions=after.joint_positions, joint_velocities=after.joint_velocities,
                commanded_positions=current.joint_positions, commanded_velocities=current.joint_velocities,
                commanded_accelerations=current.joint_accelerations,
                ee_positions=ee_positions, ee_rotations=ee_rotations, torques=after.torques,
                self_penetration=after.contacts.self_penetration, scene_penetration=after.contacts.scene_penetration,
                num_contacts=after.contacts.num_contacts, cost=info.total_cost, task_log=jax.vmap(task.log)(used),
            )
            if config.log_world:
                record["world"] = used_world
            if config.log_top_paths:
                record["top_ee_paths"] = info.top_ee_paths
                record["mean_ee_paths"] = info.mean_ee_path
            return (plant_state, params), record

        _, records = jax.lax.scan(control_step, (plant_state, params), (jnp.arange(steps, dtype=jnp.int32), scheduled),
                                  length=steps)
        records = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), records)  # [steps, worlds] -> [worlds, steps]
        return EpisodeLog(start_positions=start_positions, control_dt=control_dt, **records)

    jitted = jax.jit(simulate)

    def initial_params(start_positions, task_params, keys, weights=None, temperature=None, world=None) -> MPCParams:
        """Checked, stacked controller params (`controller.init`'s), one world per row of
        `start_positions` [W, dof].

        weights: None (the task's), one {name: {field: value}} for every world, or a list of W of
        them; temperature: None (MPCConfig.beta), one value, or a list of W values (None: beta).
        A weight sweep is a batch of worlds with different settings, all through one compiled loop.
        world: None (no world model: the controller's default), one WorldModel for every world, or
        a list of W of them (one structure and shapes for all).
        """
        starts = check_joint_array(plant, start_positions, "start_positions", batched=True)
        worlds = starts.shape[0]
        task_params, keys = _task_param_list(task_params, worlds), _key_list(keys, worlds)
        weights = list(weights) if isinstance(weights, (list, tuple)) else [weights] * worlds
        temperature = list(temperature) if isinstance(temperature, (list, tuple)) else [temperature] * worlds
        if len(weights) != worlds or len(temperature) != worlds:
            raise ValueError(f"{len(weights)} weight settings and {len(temperature)} temperatures for {worlds} worlds: "
                             "give one per world (or one for all)")
        if world is None:
            if world_update is not None:
                raise ValueError("this loop's world_update needs a world model to update: run(..., world=WorldModel)")
            return stack_problems([controller.init(make_state(q), p, key, weights=w, temperature=t)
                                   for q, p, key, w, t in zip(starts, task_params, keys, weights, temperature)])
        if not isinstance(controller, Controller):
            raise TypeError(f"a world model needs a Controller (make_mpc): a {type(controller).__name__} has none")
        models = list(world) if isinstance(world, (list, tuple)) else [world] * worlds
        if len(models) != worlds:
            raise ValueError(f"{len(models)} world models for {worlds} worlds: give one per world (or one for all)")
        return stack_problems([controller.init(make_state(q), p, key, weights=w, temperature=t, world=m)
                               for q, p, key, w, t, m in zip(starts, task_params, keys, weights, temperature, models)])

    def check_schedule(schedule, worlds: int):
        """A schedule: one task-parameter pytree per world with a [steps] axis after the world axis."""
        if schedule is None:
            return None
        leaves = jax.tree.leaves(schedule)
        if not leaves or any(np.ndim(x) < 2 or np.shape(x)[:2] != (worlds, steps) for x in leaves):
            raise ValueError(f"schedule must be task parameters whose arrays are [worlds={worlds}, steps={steps}, ...]")
        for world in range(worlds):  # the checks run on each world's first step (the shapes of all)
            task.check_params(chain, jax.tree.map(lambda x, w=world: x[w, 0], schedule))
        if not all(np.all(np.isfinite(np.asarray(x))) for x in leaves if jnp.issubdtype(np.asarray(x).dtype, jnp.floating)):
            raise ValueError("schedule contains NaN or inf")
        return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
                            else jnp.asarray(x), schedule)

    def make_perturbations(settings, worlds: int) -> Perturbations:
        """Per-world errors from `settings`: one {field: value} for every world or a list of
        `worlds` of them (None or {}: LoopConfig's); fields: PERTURBATION_FIELDS, each defaulting
        to LoopConfig's value (velocity_gain to 1)."""
        settings = list(settings) if isinstance(settings, (list, tuple)) else [settings] * worlds
        if len(settings) != worlds:
            raise ValueError(f"{len(settings)} perturbation settings for {worlds} worlds: give one per world (or one for all)")
        defaults = dict(latency_steps=config.latency_steps, velocity_noise=config.velocity_noise,
                        acceleration_estimate=config.acceleration_estimate)
        for index, setting in enumerate(settings):
            if not (setting is None or isinstance(setting, dict)):
                raise TypeError(f"perturbations[{index}] must be a dict {{field: value}} or None, got {type(setting).__name__}")
            row = check_setting(index, dict(defaults, **(setting or {})))
            if row["velocity_gain"] != 1.0 and not isinstance(plant, KinematicPlant):
                raise ValueError(f"perturbations[{index}]: velocity_gain needs a KinematicPlant (a physics plant's "
                                 f"execution error is its own), this loop's plant is a {type(plant).__name__}")
            dynamics = [name for name in DYNAMICS_FIELDS if row[name] != NO_ERRORS[name]]
            if dynamics and not isinstance(plant, MjxPlant):
                raise ValueError(f"perturbations[{index}]: {', '.join(dynamics)} need the MJX plant (make_plant), "
                                 f"this loop's plant is a {type(plant).__name__}")
        return Perturbations.from_settings([dict(defaults, **(setting or {})) for setting in settings])

    def run(start_positions, task_params, keys, weights=None, schedule=None, temperature=None,
            perturbations=None, world=None) -> EpisodeLog:
        """The closed loop over a batch of worlds, one jitted call; returns an EpisodeLog of numpy.

        start_positions: [W, dof]; task_params: W task parameter pytrees (a list, or one pytree with
        [W, ...] arrays), the ones used before the schedule starts and, without a schedule, for the
        whole episode; keys: an int seed, a PRNG key array [W], or a list of W keys; weights: see
        `initial_params` (also for `temperature`); schedule: task parameters for every step ([W,
        steps, ...] arrays), e.g. a moving target; perturbations: None (LoopConfig's errors for
        every world), or one {field: value} for all / a list of W of them, fields
        PERTURBATION_FIELDS (e.g. {"velocity_gain": 1.05}, {"latency_steps": 1}): the robustness
        of one controller to several errors in one compiled loop (a new largest latency, or noise
        where there was none, compiles anew); world: the controller's world model(s), see
        `initial_params` (what `world_update` starts from).
        """
        params = initial_params(start_positions, task_params, keys, weights, temperature, world)
        starts = jnp.asarray(check_joint_array(plant, start_positions, "start_positions", batched=True))
        schedule = check_schedule(schedule, starts.shape[0])
        errors = None if perturbations is None else make_perturbations(perturbations, starts.shape[0])
        return jitted(starts, params, schedule, errors).to_numpy()

    return ClosedLoop(run=run, simulate=jitted, initial_params=initial_params, perturbations=make_perturbations,
                      controller=controller, plant=plant, config=config)


def stack_goals(goals: Sequence):
    """One pytree with [worlds, ...] arrays from a list of task parameters (e.g. Goals)."""
    return stack_problems(list(goals))
