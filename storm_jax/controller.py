"""One jitted control step: sample, integrate, kinematics, costs, MPPI update (Algorithm 1).

    controller = make_mpc(robot, MPCConfig(), task=ReachTask())    # robot: a Robot or a KinematicChain
    params = controller.init(state, goal, jax.random.key(0))       # goal: the task's parameters
    params = controller.init(state, goal, key, world=make_world_model(primitives=...))   # obstacles
    command, params, info = controller.step(state, params)          # checks inputs, then the jitted step

`controller.mpc_step` is the bare jitted function (no input checks, so it can be `vmap`ped over
many problems or called inside a user's own `jit`). The task parameters, the world model, the cost
weights and the MPPI temperature are all part of `params`: changing any of them every call does
not recompile (with the same shapes), and
`jax.vmap(controller.mpc_step)` over params that differ only in their weights runs a whole weight
sweep through one compiled step (`controller.with_weights`).

A loop that only needs the command: `MPCConfig(info="none")` (no diagnostics are computed;
`StepInfo`'s fields are None) or "costs" (the costs only). The command and the params are the
same at every level.

Compiling before the loop (so its first call does not pay seconds of compile):

    compiled = controller.compile(state, params)        # checks the inputs, lowers, compiles
    command, params, info = compiled(state, params)     # no checks; the same shapes and dtypes only

`compile(..., batch=True)` does the same for `jax.vmap(mpc_step)` over stacked problems, and
`donate_params=True` lets the step reuse the params' buffers (read its caveat). To keep compiled
executables across processes, turn on JAX's persistent compilation cache yourself before the
first compile, e.g. `jax.config.update("jax_compilation_cache_dir", "/tmp/jax-cache")`: storm_jax
sets no JAX option.

The step is composed of module-level stages, each a plain function of the controller's static
`MPCSetup` (computed once by `make_setup`; `controller.setup`) and pytrees, with its shapes in its
docstring: `start_state` (feedback correction), `particle_noise` + `particle_controls` (sampled,
mean, null and brake particles), `rollout` (integration + kinematics of one particle),
`trajectory_costs` (the task's terms, with the terminal ones), `discounted_costs` (all particles),
`mppi_update`, `mppi_iteration` / `optimise` (the MPPI loop), `refine` (storm_jax.refine),
`shift` (the warm start), `step_outputs` (command, carried params, diagnostics) and `mpc_step`
(all of them). `make_mpc` checks its inputs, builds the setup and jits `mpc_step` bound to it; the
latency benchmark times the same stages, e.g. `rollout(controller.setup, state, controls)`.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.config import MPCConfig
from storm_jax.costs.base import Rollout, evaluate_terms
from storm_jax.integrate import dt_schedule, integrate
from storm_jax.policy import GaussianPolicy, shift_policy, time_shift_matrix, update_policy
from storm_jax.refine import integrator_preconditioner, refine_plan
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.kinematics import check_joint_vector, frames, jacobian_from_frames, reach_sphere
from storm_jax.robot.robot import Robot, as_robot
from storm_jax.sampling import make_noise_bank, sample_noise
from storm_jax.tasks.base import TERMINAL_PREFIX, Task, concrete
from storm_jax.tasks.reach import ReachTask
from storm_jax.types import JointState
from storm_jax.validation import finite_in_float32
from storm_jax.world.model import WorldModel, check_world_model

@struct.dataclass
class MPCParams:
    """What one step carries to the next (all data: none of it recompiles when it changes).

    policy: the Gaussian policy (mean [horizon, dof], covariance [dof]); task_params: the task's
    parameter pytree (for ReachTask a Goal); task_state: what the task carries beside them
    (`Task.init_state`; ReachTask: its tracked posture [dof]); a caller who replaces
    task_params keeps it; world: the WorldModel the collision terms read
    (obstacle primitives, a voxel SDF, a learned scene code; empty: WorldModel()); key: the PRNG
    key; command: the JointState the
    previous step issued (after `init`: the initial state); the step plans from it blended with the
    measurement (MPCConfig.feedback_position / feedback_velocity), so a plant that executes commands
    imperfectly does not feed its error back into the next command. command_offset: [dof] the
    estimated steady offset of the plant (MPCConfig.offset_gain; zeros while it is off): `command`
    is the plan plus it. weights: {term name: {weight
    field: [] float32}} the cost weights (terminal terms as "terminal_<name>"); temperature: []
    the MPPI temperature beta. All fields gain a leading axis under vmap.
    """

    policy: GaussianPolicy
    task_params: Any
    task_state: Any
    world: WorldModel
    key: jax.Array
    command: JointState
    command_offset: jnp.ndarray
    weights: dict
    temperature: jnp.ndarray


@struct.dataclass
class StepInfo:
    """Diagnostics of one step (all for the updated mean unless named otherwise).

    How much is computed is static (`MPCConfig.info`, recorded here as `level`): "full" fills
    every field; "costs" the costs, the covariance and goal_beyond_reach (the trajectories and
    paths are None); "none" nothing (every field None: no rollout is re-run for it). A field that
    is None is absent, not zero: the structure is fixed per level, so jit and vmap see the same
    pytree every call.
    """

    total_cost: jnp.ndarray | None = None  # [] discounted cost of the mean trajectory
    best_cost: jnp.ndarray | None = None  # [] lowest discounted cost among the sampled particles
    term_costs: dict | None = None  # {name: [] discounted cost of the mean trajectory}
    mean_trajectory: JointState | None = None  # [horizon, dof] each
    best_trajectory: JointState | None = None
    mean_ee_path: jnp.ndarray | None = None  # [horizon, 3]
    top_ee_paths: jnp.ndarray | None = None  # [num_top_paths, horizon, 3]
    covariance: jnp.ndarray | None = None  # [dof]
    # [] m: how far the task's target lies outside the sphere the end-effector can reach
    # (kinematics.reach_sphere; 0 inside it, and for tasks without a target position)
    goal_beyond_reach: jnp.ndarray | None = None
    level: str = struct.field(pytree_node=False, default="full")  # MPCConfig.info of the step


def make_state(joint_positions, joint_velocities=None, joint_accelerations=None, robot=None) -> JointState:
    """A JointState from positions [dof] (velocities and accelerations default to zero), float32.

    The three vectors must have one shape; with `robot` (a Robot or a KinematicChain) the state
    is also checked against it as `controller.step` would (dof, finite values, limits). Real
    numbers only: a complex, boolean or non-numeric array is a TypeError.
    """
    def real(name, value):
        dtype = np.asarray(value).dtype if concrete(value) else jnp.asarray(value).dtype
        if not (np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer)) or dtype == np.bool_:
            raise TypeError(f"{name} must hold real numbers (float or int), got dtype {dtype}")
        return jnp.asarray(value, jnp.float32)

    q = real("joint_positions", joint_positions)
    if q.ndim != 1:
        raise ValueError(f"joint_positions must be one joint vector [dof], got shape {q.shape} (stack states with "
                         "stack_problems)")
    zeros = jnp.zeros_like(q)
    qd = zeros if joint_velocities is None else real("joint_velocities", joint_velocities)
    qdd = zeros if joint_accelerations is None else real("joint_accelerations", joint_accelerations)
    for name, value in (("joint_velocities", qd), ("joint_accelerations", qdd)):
        if value.shape != q.shape:
            raise ValueError(f"{name} must have the shape of joint_positions {q.shape}, got {value.shape}")
    state = JointState(q, qd, qdd)
    if robot is not None:
        state = check_state(as_robot(robot, "make_state").chain, state)
    return state


def stack_problems(trees):
    """Stacks per-problem pytrees (states, params, goals) into one batch for `jax.vmap(mpc_step)`;
    a leaf whose shape or dtype differs between problems is named in the error."""
    trees = list(trees)
    if not trees:
        raise ValueError("stack_problems needs at least one pytree")
    structure = jax.tree.structure(trees[0])
    for index, tree in enumerate(trees[1:], 1):
        if jax.tree.structure(tree) != structure:
            raise ValueError(f"stack_problems: problem {index} has a different structure than problem 0 "
                             f"({jax.tree.structure(tree)} vs {structure})")
    first = jax.tree_util.tree_flatten_with_path(trees[0])[0]
    for index, tree in enumerate(trees[1:], 1):
        for (path, a), b in zip(first, jax.tree.leaves(tree)):
            if jnp.shape(a) != jnp.shape(b) or jnp.result_type(a) != jnp.result_type(b):
                raise ValueError(f"stack_problems: leaf {jax.tree_util.keystr(path) or '(root)'} is "
                                 f"{jnp.result_type(a)}{list(jnp.shape(a))} in problem 0 but "
                                 f"{jnp.result_type(b)}{list(jnp.shape(b))} in problem {index}")
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def check_batch(states, params) -> int:
    """The number of problems B of a batch for `jax.vmap(controller.mpc_step)`, after checking that
    every leaf of the states and the params has the same leading axis B (the first that has not is
    named): the clear error vmap itself does not give."""
    sizes = []
    for name, tree in (("states", states), ("params", params)):
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            sizes.append((f"{name}{jax.tree_util.keystr(path)}", jnp.shape(leaf)))
    if not sizes:
        raise ValueError("check_batch: no arrays in the states and params")
    batch = sizes[0][1][0] if sizes[0][1] else None
    for name, shape in sizes:
        if not shape or shape[0] != batch:
            raise ValueError(
                f"{name} has shape {tuple(shape)}, but {sizes[0][0]} has a leading batch axis of {batch}: every "
                "leaf of a batch needs it. Stack the per-problem states and params with stack_problems([...]), or "
                "share unbatched params: jax.vmap(controller.mpc_step, in_axes=(0, None)).")
    return int(batch)


def brake_profile(dt, brake_times) -> np.ndarray:
    """[len(brake_times), horizon]: per brake particle, the share of the start velocity each step removes.

    A brake particle decelerates at a constant rate from the start velocity to rest in T seconds
    and then stays at rest: step h (lasting dt[h]) gets acceleration -qd_0 * profile[h] with
    profile[h] = (its time inside [0, T]) / (dt[h] T), so the velocities reach exactly 0 at T (or
    at the end of the horizon, if T is longer). The controller clips them to the acceleration limit
    like every particle, so from a high speed a short brake stops later than T.
    """
    dt = np.asarray(dt, np.float64)
    ends = np.cumsum(dt)
    profiles = []
    for duration in brake_times:
        duration = min(float(duration), float(ends[-1]))
        inside = np.clip(np.minimum(ends, duration) - (ends - dt), 0.0, None)
        profiles.append(inside / (dt * duration))
    return np.asarray(profiles, np.float32).reshape(len(profiles), dt.shape[0])


# A measured velocity this many times the joint's limit is not noise: the wrong unit (deg/s is 57x),
# the wrong joint order, or a robot out of control. The plan would start from it and keep it.
VELOCITY_LIMIT_FACTOR = 1.5


def traced_inputs(state, params, params_type: type) -> JointState:
    """The structure checks of a jitted step's inputs (this runs while tracing: the values are the
    checked `step`'s business): `state` a (q, qd, qdd) triple, `params` of `params_type` (what the
    controller's init returns). Returns the state as a float32 JointState."""
    if not (isinstance(state, tuple) and len(state) == 3):
        raise TypeError(f"state must be a JointState(joint_positions, joint_velocities, joint_accelerations) "
                        f"(e.g. make_state(q)), got {type(state).__name__} {getattr(state, 'shape', '')}")
    if not isinstance(params, params_type):
        raise TypeError(f"params must be the {params_type.__name__} returned by init, got {type(params).__name__}")
    return JointState(*(jnp.asarray(x, jnp.float32) for x in state))


def check_state(chain: KinematicChain, state, tolerance: float = 0.02) -> JointState:
    """Shape/dtype/finite checks of a JointState, that it lies within the joint limits (by
    `tolerance`, rad or m) and that no velocity exceeds VELOCITY_LIMIT_FACTOR x its limit."""
    if not isinstance(state, JointState):
        if isinstance(state, (tuple, list)) and len(state) == 3:
            state = JointState(*state)
        else:
            raise TypeError(f"state must be a JointState(joint_positions, joint_velocities, joint_accelerations), "
                            f"got {type(state).__name__}")
    q = check_joint_vector(chain, state.joint_positions, "state.joint_positions")
    qd = check_joint_vector(chain, state.joint_velocities, "state.joint_velocities")
    qdd = check_joint_vector(chain, state.joint_accelerations, "state.joint_accelerations")
    for name, value in (("joint_positions", q), ("joint_velocities", qd), ("joint_accelerations", qdd)):
        if concrete(value) and not np.all(np.isfinite(np.asarray(value))):  # finite in float64, inf in float32
            raise ValueError(f"state.{name} overflows float32 (|value| > 3.4e38): {np.asarray(value)}")
    if concrete(q):
        lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
        values = np.asarray(q)
        outside = (values < lower - tolerance) | (values > upper + tolerance)
        if outside.any():
            bad = [f"{chain.joint_names[i]}={values[i]:.4f} not in [{lower[i]:.4f}, {upper[i]:.4f}]"
                   for i in np.flatnonzero(outside)]
            raise ValueError(f"state.joint_positions outside the joint limits: {'; '.join(bad)}")
    if concrete(qd):
        limit = VELOCITY_LIMIT_FACTOR * np.asarray(chain.velocity_limits)
        values = np.asarray(qd)
        fast = np.abs(values) > limit
        if fast.any():
            bad = [f"{chain.joint_names[i]}={values[i]:.3f} rad/s (limit {chain.velocity_limits[i]:.3f})"
                   for i in np.flatnonzero(fast)]
            raise ValueError(f"state.joint_velocities beyond {VELOCITY_LIMIT_FACTOR:g} x the velocity limits: "
                             f"{'; '.join(bad)} (units rad/s or m/s, joints in the chain's order)")
    return JointState(q, qd, qdd)


def check_weight_values(task: Task, weights: dict, temperature) -> tuple[dict, Any]:
    """Validates runtime weights against the task's active terms; returns float32 arrays."""
    terms = task.weighted_terms()
    if not isinstance(weights, dict):
        raise TypeError(f"weights must be a dict {{term name: {{field: value}}}}, got {type(weights).__name__}")
    checked = {}
    for name, fields in weights.items():
        if name not in terms:
            off = [t.name for t in task.costs if not t.active] + [TERMINAL_PREFIX + t.name for t in task.terminal_costs
                                                                   if not t.active]
            hint = " (it is off in the task: give it a weight > 0 there to sweep it)" if name in off else ""
            raise ValueError(f"no active cost term {name!r}{hint}; terms with weights: {', '.join(sorted(terms))}")
        if not isinstance(fields, dict):
            raise TypeError(f"weights[{name!r}] must be a dict {{field: value}}, got {type(fields).__name__}")
        allowed = terms[name].weight_fields()
        values = {}
        for field, value in fields.items():
            if field not in allowed:
                raise ValueError(f"{name!r} has no weight {field!r}; its weights: {', '.join(allowed)}")
            if concrete(value):
                array = np.asarray(value)
                if array.shape != () or not np.issubdtype(array.dtype, np.number) or not (
                        finite_in_float32(array) and array >= 0):
                    raise ValueError(f"weights[{name!r}][{field!r}] must be a finite number >= 0, got {value!r}")
            elif jnp.shape(value) != ():
                raise ValueError(f"weights[{name!r}][{field!r}] must be a scalar, got shape {jnp.shape(value)}")
            values[field] = jnp.asarray(value, jnp.float32)
        checked[name] = values
    if temperature is not None and concrete(temperature):
        array = np.asarray(temperature)
        if array.shape != () or not (finite_in_float32(array) and array > 0):
            raise ValueError(f"temperature must be a finite number > 0, got {temperature!r}")
    return checked, (None if temperature is None else jnp.asarray(temperature, jnp.float32))


# ---------------------------------------------------------------------------------------------
# What make_mpc computes once
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class MPCSetup:
    """The static part of a controller, computed once by `make_setup` from (robot, config, task);
    `task` is the task with its terms bound to the robot.

    Every stage below takes it as its first argument. The jitted step closes over it, so its
    arrays are compile-time constants, never traced arguments (changing one means a new
    controller). `eq=False`: compared and hashed by identity (it holds arrays).
    """

    chain: KinematicChain
    config: MPCConfig
    task: Task
    dt: np.ndarray  # [horizon] rollout time steps (integrate.dt_schedule)
    discount: jnp.ndarray  # [horizon] gamma ** h
    acceleration_limit: jnp.ndarray  # [dof] the chain's limits, clamped by MPCConfig.max_acceleration
    noise_bank: jnp.ndarray | None  # [sampled, horizon, dof] SamplerConfig.fixed_bank's noise, else None
    time_shift: jnp.ndarray | None  # [horizon, horizon] shift_mode "time"'s matrix, else None
    noise_scale: jnp.ndarray  # [sampled, 1, 1] each sampled particle's noise scale (MPCConfig.noise_scales)
    brake_profiles: jnp.ndarray  # [brakes, horizon] (brake_profile)
    terminal_names: dict  # {terminal term name: its weights' key "terminal_<name>"}
    refine_preconditioner: np.ndarray | None  # [horizon, horizon] for the grid L-BFGS, else None
    refined_costs: tuple  # the task's terms in the refinement's gradient
    refined_terminal_costs: tuple
    reach_centre: np.ndarray  # [3] the sphere the end-effector can reach (kinematics.reach_sphere)
    reach_radius: float
    # check_task_state's expected task-state shapes per task-parameter signature: an eval_shape of
    # init_state costs ~1 ms, too much for every checked control step
    task_state_shapes: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def horizon(self) -> int:
        return self.config.horizon

    @property
    def dof(self) -> int:
        return self.chain.dof

    @property
    def keeps_particles(self) -> bool:
        """Whether the last iteration's particles leave the MPPI loop: only when the epilogue reads
        them, for diagnostics (info "costs" / "full") or the best particle's command."""
        return self.config.info != "none" or self.config.command_from == "best"

    @property
    def refines_every_term(self) -> bool:
        """Every term is differentiated: the refined objective is the full cost, no separate score."""
        return (len(self.refined_costs) == len(self.task.costs)
                and len(self.refined_terminal_costs) == len(self.task.terminal_costs))


def make_setup(robot: Robot, config: MPCConfig, task: Task) -> MPCSetup:
    """The MPCSetup of a checked (robot, config, task), with the task's terms bound to the robot
    (`Task.bind`); a ValueError if a joint has no acceleration limit or a term needs robot data
    (spheres, a net) the robot lacks."""
    chain = robot.chain
    task = task.bind(robot)
    horizon, dof = config.horizon, chain.dof
    dt = dt_schedule(horizon, config.dt, config.max_dt, config.fixed_dt_steps)
    discount = jnp.asarray(config.gamma ** np.arange(horizon), jnp.float32)
    limit = np.asarray(chain.acceleration_limits, np.float64)
    if config.max_acceleration is not None:
        limit = np.minimum(limit, config.max_acceleration)
    if not np.all(np.isfinite(limit)):
        raise ValueError("the chain has no acceleration limits for some joints: set MPCConfig.max_acceleration")
    bank = None
    if config.sampler.fixed_bank:
        bank = jnp.asarray(make_noise_bank(config.sampler, config.num_sampled_particles, horizon, dof, seed=0))
    time_shift = (jnp.asarray(time_shift_matrix(dt, config.shift_steps, config.shift_fill))
                  if config.shift_mode == "time" else None)
    # only the grid L-BFGS reads it (refine_plan ignores it for Adam and the zoom search)
    grid_lbfgs = config.refine.method == "lbfgs" and config.refine.line_search == "grid"
    preconditioner = (integrator_preconditioner(dt, np.asarray(discount), config.refine.damping)
                      if config.refine.enabled and grid_lbfgs and config.refine.preconditioner == "integrator"
                      else None)

    def in_gradient(term) -> bool:
        return term.differentiable and term.name not in config.refine.exclude_from_gradient

    reach_centre, reach_radius = reach_sphere(chain)
    return MPCSetup(
        chain=chain, config=config, task=task, dt=dt, discount=discount,
        acceleration_limit=jnp.asarray(limit, jnp.float32), noise_bank=bank, time_shift=time_shift,
        noise_scale=jnp.asarray(config.particle_noise_scales()[:, None, None], jnp.float32),
        brake_profiles=jnp.asarray(brake_profile(dt, config.brake_times)),
        terminal_names={term.name: TERMINAL_PREFIX + term.name for term in task.terminal_costs},
        refine_preconditioner=preconditioner,
        refined_costs=tuple(term for term in task.costs if in_gradient(term)),
        refined_terminal_costs=tuple(term for term in task.terminal_costs if in_gradient(term)),
        reach_centre=reach_centre, reach_radius=reach_radius)


# ---------------------------------------------------------------------------------------------
# The stages of one step (traced: plain functions of the setup and pytrees)
# ---------------------------------------------------------------------------------------------


def start_state(setup: MPCSetup, measured: JointState, last: JointState) -> JointState:
    """The state the step plans from: the last command [dof] each corrected toward the measurement
    [dof] by MPCConfig.feedback_position / feedback_velocity (the measured accelerations as they are).

    A non-finite measured entry (a driver's NaN or inf) is replaced by the last command's: the step
    plans as if that joint were where it was commanded to be, so no NaN reaches a command (the
    checked `step` rejects such a state before tracing instead)."""
    config = setup.config
    measured = JointState(*(jnp.where(jnp.isfinite(m), m, c) for m, c in zip(measured, last)))
    q = last.joint_positions + config.feedback_position * (measured.joint_positions - last.joint_positions)
    qd = last.joint_velocities + config.feedback_velocity * (measured.joint_velocities - last.joint_velocities)
    return JointState(q, qd, measured.joint_accelerations)


def updated_offset(setup: MPCSetup, measured: JointState, params: MPCParams) -> jnp.ndarray:
    """[dof] the plant's steady position offset, estimated (MPCConfig.offset_gain): the old estimate
    moved toward last command - measurement by the gain (falling to 0 as the last command's joint
    speed reaches offset_speed), by at most offset_rate * control_dt, within +-offset_limit. A
    non-finite measured entry leaves its joint's estimate as it was."""
    config, offset = setup.config, params.command_offset
    residual = params.command.joint_positions - measured.joint_positions
    residual = jnp.where(jnp.isfinite(residual), residual, offset)
    near_rest = jnp.clip(1.0 - jnp.abs(params.command.joint_velocities) / config.offset_speed, 0.0, 1.0)
    largest = config.offset_rate * config.control_dt
    change = jnp.clip(config.offset_gain * near_rest * (residual - offset), -largest, largest)
    return jnp.clip(offset + change, -config.offset_limit, config.offset_limit)


def planned_command(params: MPCParams) -> JointState:
    """The last command as planned: the one sent, less the offset it carried."""
    command = params.command
    return command._replace(joint_positions=command.joint_positions - params.command_offset)


def offset_command(setup: MPCSetup, planned: JointState, offset: jnp.ndarray) -> JointState:
    """The command sent: the planned positions plus the offset, within the joint limits."""
    chain = setup.chain
    positions = jnp.clip(planned.joint_positions + offset, jnp.asarray(chain.lower_limits, jnp.float32),
                         jnp.asarray(chain.upper_limits, jnp.float32))
    return planned._replace(joint_positions=positions)


def particle_noise(setup: MPCSetup, key: jax.Array) -> jnp.ndarray:
    """[sampled, H, dof] the sampled particles' noise: the fixed bank, or fresh samples from `key`."""
    if setup.noise_bank is not None:
        return setup.noise_bank
    return sample_noise(setup.config.sampler, key, setup.config.num_sampled_particles, setup.horizon, setup.dof)


def particle_controls(setup: MPCSetup, policy: GaussianPolicy, noise: jnp.ndarray,
                      start_velocities: jnp.ndarray) -> jnp.ndarray:
    """Sampled, mean, null and brake particles, clipped to the acceleration limit: [particles, H, dof].

    policy: mean [H, dof], covariance [dof]; noise [sampled, H, dof]; start_velocities [dof]: the
    brake particles decelerate from them.
    """
    config, horizon = setup.config, setup.horizon
    sampled = policy.mean + jnp.sqrt(policy.covariance) * setup.noise_scale * noise  # [sampled, H, dof]
    parts = [sampled]
    if config.include_mean_particle:
        parts.append(policy.mean[None])
    if config.num_null_particles:
        parts.append(jnp.zeros((config.num_null_particles, horizon, setup.dof), jnp.float32))
    if config.brake_times:
        parts.append(-setup.brake_profiles[:, :, None] * start_velocities)
    controls = jnp.concatenate(parts, axis=0)
    return jnp.clip(controls, -setup.acceleration_limit, setup.acceleration_limit)


def rollout(setup: MPCSetup, state: JointState, controls: jnp.ndarray) -> Rollout:
    """One particle: controls [H, dof] integrated from `state` ([dof] each), with the FK of every
    link ([H, links, 3], [H, links, 3, 3]) and the end-effector Jacobian [H, 6, dof]."""
    chain, dt = setup.chain, setup.dt
    trajectory = integrate(state.joint_positions, state.joint_velocities, controls, dt)

    def kinematics(q):
        rotations, positions = frames(chain, q)
        jac = jacobian_from_frames(chain, rotations, positions, chain.end_effector)
        return jnp.stack(positions), jnp.stack(rotations), jac

    link_positions, link_rotations, jacobians = jax.vmap(kinematics)(trajectory.joint_positions)
    return Rollout(
        joint_positions=trajectory.joint_positions,
        joint_velocities=trajectory.joint_velocities,
        joint_accelerations=trajectory.joint_accelerations,
        dt=jnp.asarray(dt),
        ee_positions=link_positions[:, chain.end_effector],
        ee_rotations=link_rotations[:, chain.end_effector],
        ee_jacobians=jacobians,
        link_positions=link_positions,
        link_rotations=link_rotations,
        start_accelerations=state.joint_accelerations,
    )


def trajectory_costs(setup: MPCSetup, traj: Rollout, task_params, world: WorldModel, weights: dict, costs=None,
                     terminal_costs=None):
    """({name: [H]} weighted cost per term, total [H]) of one rollout, the terms reading the task
    parameters and the world model; terminal terms at H-1 (named "terminal_<name>").

    costs / terminal_costs: the terms to evaluate (None: the task's; the refinement passes the
    differentiable ones)."""
    task, chain, horizon = setup.task, setup.chain, setup.horizon
    costs = task.costs if costs is None else costs
    terminal_costs = task.terminal_costs if terminal_costs is None else terminal_costs
    terms = evaluate_terms(costs, traj, task_params, world, chain, weights)
    total = sum(terms.values()) if terms else jnp.zeros(horizon, jnp.float32)
    if terminal_costs:
        last = jax.tree_util.tree_map(lambda x: x[-1:] if x.ndim and x.shape[0] == horizon else x, traj)
        terminal_weights = {term: weights[name] for term, name in setup.terminal_names.items() if name in weights}
        terminal = evaluate_terms(terminal_costs, last, task_params, world, chain, terminal_weights)
        for name, value in terminal.items():
            step_cost = jnp.zeros(horizon, jnp.float32).at[-1].set(value[0])
            terms[TERMINAL_PREFIX + name] = step_cost
            total = total + step_cost
    return terms, total


def discounted(setup: MPCSetup, per_step: jnp.ndarray) -> jnp.ndarray:
    """[...] the discounted sum over the last axis of per-step costs [..., H]."""
    return (per_step * setup.discount).sum(-1)


def discounted_costs(setup: MPCSetup, state: JointState, task_params, world: WorldModel, weights: dict,
                     controls: jnp.ndarray):
    """(rollouts [P, ...], discounted total costs [P]) of controls [P, H, dof] from `state`."""
    rollouts = jax.vmap(functools.partial(rollout, setup), in_axes=(None, 0))(state, controls)
    _, per_step = jax.vmap(functools.partial(trajectory_costs, setup), in_axes=(0, None, None, None))(
        rollouts, task_params, world, weights)
    return rollouts, discounted(setup, per_step)


def mppi_update(setup: MPCSetup, policy: GaussianPolicy, controls: jnp.ndarray, totals: jnp.ndarray,
                temperature: jnp.ndarray) -> GaussianPolicy:
    """The MPPI update (eq. 4-5) of the policy from controls [P, H, dof] and their costs [P] at the
    temperature [], with the config's step sizes and covariance settings."""
    config = setup.config
    return update_policy(
        policy, controls, totals, beta=temperature, step_size_mean=config.step_size_mean,
        step_size_covariance=config.step_size_covariance, covariance_type=config.covariance_type,
        adapt_covariance=config.adapt_covariance, covariance_floor=config.covariance_floor,
        relative_temperature=config.relative_temperature)


def shift(setup: MPCSetup, policy: GaussianPolicy) -> GaussianPolicy:
    """The warm start: the plan [H, dof] moved on by one control period (MPCConfig.shift_mode)."""
    config = setup.config
    if config.shift_mode == "time":
        return policy.replace(mean=setup.time_shift @ policy.mean)
    return shift_policy(policy, config.shift_steps, config.shift_fill)


def mppi_iteration(setup: MPCSetup, state: JointState, params: MPCParams, carry: tuple) -> tuple:
    """One iteration of Algorithm 1: sample, roll out, cost, update.

    carry: (policy, key) and, when `setup.keeps_particles`, the last iteration's controls
    [P, H, dof] and costs [P]; returns the same structure.
    """
    policy, key = carry[0], carry[1]
    key, noise_key = jax.random.split(key)
    controls = particle_controls(setup, policy, particle_noise(setup, noise_key), state.joint_velocities)
    _, totals = discounted_costs(setup, state, params.task_params, params.world, params.weights, controls)
    policy = mppi_update(setup, policy, controls, totals, params.temperature)
    return (policy, key, controls, totals) if setup.keeps_particles else (policy, key)


def optimise(setup: MPCSetup, state: JointState, params: MPCParams):
    """MPCConfig.iterations MPPI iterations from the shifted plan: (policy, key, controls
    [P, H, dof], costs [P]) of the last iteration (controls and costs None unless kept)."""
    config = setup.config
    start = (shift(setup, params.policy), params.key)
    iteration = lambda _, carry: mppi_iteration(setup, state, params, carry)  # noqa: E731
    if not setup.keeps_particles:
        return jax.lax.fori_loop(0, config.iterations, iteration, start) + (None, None)
    empty = (jnp.zeros((config.num_particles, setup.horizon, setup.dof), jnp.float32),
             jnp.zeros(config.num_particles, jnp.float32))
    return jax.lax.fori_loop(0, config.iterations, iteration, start + empty)


def refine(setup: MPCSetup, state: JointState, policy: GaussianPolicy, params: MPCParams) -> GaussianPolicy:
    """The sampled mean [H, dof] after MPCConfig.refine's gradient steps (storm_jax.refine): the
    gradient of the differentiable terms not in `exclude_from_gradient`; with terms left out,
    the full cost judges the steps (and the result is never worse by it than the sampled plan)."""
    def cost_of(costs, terminal_costs):
        def cost(controls):
            _, per_step = trajectory_costs(setup, rollout(setup, state, controls), params.task_params, params.world,
                                           params.weights, costs, terminal_costs)
            return discounted(setup, per_step)
        return cost

    task = setup.task
    objective = cost_of(setup.refined_costs, setup.refined_terminal_costs)
    score = None if setup.refines_every_term else cost_of(task.costs, task.terminal_costs)
    refined = refine_plan(objective, policy.mean, setup.acceleration_limit, setup.config.refine, score=score,
                          preconditioner=setup.refine_preconditioner)
    return policy.replace(mean=refined.controls)


def beyond_reach(setup: MPCSetup, task_params) -> jnp.ndarray:
    """[] m: how far the task's target lies outside the end-effector's reach sphere (0 inside, or
    without a target)."""
    target = setup.task.target_position(task_params)
    if target is None:
        return jnp.zeros((), jnp.float32)
    distance = jnp.linalg.norm(jnp.asarray(target, jnp.float32) - jnp.asarray(setup.reach_centre, jnp.float32))
    return jnp.maximum(distance - setup.reach_radius, 0.0)


def step_outputs(setup: MPCSetup, state: JointState, policy: GaussianPolicy, key, controls, totals,
                 params: MPCParams):
    """The end of a step: (command, carried params, StepInfo with as much as MPCConfig.info asks
    for), from the last iteration's policy, particle controls [particles, H, dof] and discounted
    costs [particles] (both may be None with info "none" and command_from "mean": nothing reads
    them then)."""
    config, limit = setup.config, setup.acceleration_limit
    mean = jnp.clip(policy.mean, -limit, limit)
    top = None
    if config.info == "full" and config.num_top_paths:
        _, top = jax.lax.top_k(-totals, config.num_top_paths)
    # the lowest cost: top_k's first where the full diagnostics sort anyway, else argmin (both
    # give the first of equal minima)
    best = top[0] if top is not None else (None if totals is None else jnp.argmin(totals))
    if config.command_from == "mean":
        first = mean[0]
    else:
        first = controls[best, 0]
    velocity = state.joint_velocities + config.control_dt * first
    command = JointState(state.joint_positions + config.control_dt * velocity, velocity, first)
    carried = params.replace(policy=policy, key=key, command=command)
    if config.info == "none":
        return command, carried, StepInfo(level="none")
    one_rollout = functools.partial(rollout, setup)
    if config.info == "costs":
        mean_rollout = one_rollout(state, mean)
        shown_rollouts = None
    else:
        # mean, best and the top paths re-run as one batch rather than three rollouts
        # (docs/decisions.md, "Measured notes moved from the controller's docstrings")
        shown = [mean[None], controls[best][None]]
        if top is not None:
            shown.append(controls[top])
        shown_rollouts = jax.vmap(one_rollout, in_axes=(None, 0))(state, jnp.concatenate(shown, 0))
        mean_rollout = jax.tree_util.tree_map(lambda x: x[0], shown_rollouts)
    terms, total = trajectory_costs(setup, mean_rollout, params.task_params, params.world, params.weights)
    info = StepInfo(
        total_cost=discounted(setup, total),
        best_cost=totals[best],
        term_costs={name: discounted(setup, value) for name, value in terms.items()},
        covariance=policy.covariance,
        goal_beyond_reach=beyond_reach(setup, params.task_params),
        level=config.info,
    )
    if shown_rollouts is not None:
        best_rollout = jax.tree_util.tree_map(lambda x: x[1], shown_rollouts)
        info = info.replace(
            mean_trajectory=JointState(mean_rollout.joint_positions, mean_rollout.joint_velocities,
                                            mean_rollout.joint_accelerations),
            best_trajectory=JointState(best_rollout.joint_positions, best_rollout.joint_velocities,
                                            best_rollout.joint_accelerations),
            mean_ee_path=mean_rollout.ee_positions,
            top_ee_paths=shown_rollouts.ee_positions[2:],
        )
    return command, carried, info


def mpc_step(setup: MPCSetup, state: JointState, params: MPCParams):
    """One control step, unchecked (traceable): (state [dof] each, params) -> (JointState,
    MPCParams, StepInfo). `make_mpc` jits it with the setup bound."""
    measured = traced_inputs(state, params, MPCParams)
    integral = setup.config.offset_gain > 0  # static: without it the step never reads the offset
    if integral:
        offset = updated_offset(setup, measured, params)
        state = start_state(setup, measured, planned_command(params))
    else:
        state = start_state(setup, measured, params.command)
    carried_task_params = params.task_params
    # the task's view of its parameters for this step (e.g. ReachTask's tracked posture)
    task_params, task_state = setup.task.step_params(params.task_params, params.task_state, state.joint_positions,
                                                        setup.chain)
    params = params.replace(task_params=task_params, task_state=task_state)
    policy, key, controls, totals = optimise(setup, state, params)
    if setup.config.refine.enabled:
        policy = refine(setup, state, policy, params)
    command, carried, info = step_outputs(setup, state, policy, key, controls, totals, params)
    if integral:
        command = offset_command(setup, command, offset)
        carried = carried.replace(command=command, command_offset=offset)
    return command, carried.replace(task_params=carried_task_params), info


# ---------------------------------------------------------------------------------------------
# Host side: params and the checks before tracing
# ---------------------------------------------------------------------------------------------


def default_weights(task: Task) -> dict:
    """{name: {field: value}} of every active term as the task configures it (float32)."""
    return {name: {field: jnp.asarray(value, jnp.float32) for field, value in term.default_weights().items()}
            for name, term in task.weighted_terms().items()}


def with_weights(task: Task, params: MPCParams, weights: dict | None = None, temperature=None) -> MPCParams:
    """params with some cost weights ({name: {field: value}}) and/or the temperature replaced
    (checked: active terms and their weight fields only, finite values >= 0, temperature > 0)."""
    if not isinstance(params, MPCParams):
        raise TypeError(f"params must be the MPCParams returned by init, got {type(params).__name__}")
    checked, temperature = check_weight_values(task, weights or {}, temperature)
    merged = {name: dict(fields) for name, fields in params.weights.items()}
    for name, fields in checked.items():
        merged[name].update(fields)
    return params.replace(weights=merged, temperature=params.temperature if temperature is None else temperature)


def init_params(setup: MPCSetup, state, task_params, key, weights: dict | None = None, temperature=None,
                world: WorldModel | None = None) -> MPCParams:
    """Initial params: zero mean, the configured covariance, the checked task parameters and world
    model (None: WorldModel(), no obstacles but the terms' static ones), the PRNG key, the state as
    the last command, the task's weights (updated by `weights`) and the config's temperature
    (MPCConfig.beta, unless `temperature` is given)."""
    chain, config, task = setup.chain, setup.config, setup.task
    state = check_state(chain, state, config.state_limit_tolerance)
    task_params = task.check_params(chain, task_params)
    world = check_world_model(world)
    if not (isinstance(key, jax.Array) and (jnp.issubdtype(key.dtype, jax.dtypes.prng_key) or key.shape == (2,))):
        raise TypeError("key must be a JAX PRNG key, e.g. jax.random.key(0)")
    policy = GaussianPolicy(mean=jnp.zeros((setup.horizon, setup.dof), jnp.float32),
                            covariance=jnp.full((setup.dof,), config.initial_covariance, jnp.float32))
    # the command is a copy: params sharing a buffer with the state could not be donated with it
    command = JointState(*(jnp.array(x, copy=True) for x in state))
    task_state = task.init_state(task_params, state.joint_positions, chain)
    params = MPCParams(policy=policy, task_params=task_params, task_state=task_state, world=world, key=key, command=command,
                       command_offset=jnp.zeros((setup.dof,), jnp.float32), weights=default_weights(task),
                       temperature=jnp.asarray(config.beta, jnp.float32))
    return with_weights(task, params, weights, temperature)


def check_inputs(setup: MPCSetup, state, params: MPCParams):
    """`step`'s checks: the state, the task parameters, the world model and the weights (clear
    errors before tracing)."""
    chain, task, shape = setup.chain, setup.task, (setup.horizon, setup.dof)
    state = check_state(chain, state, setup.config.state_limit_tolerance)
    if not isinstance(params, MPCParams):
        raise TypeError(f"params must be the MPCParams returned by init, got {type(params).__name__}")
    params = params.replace(task_params=task.check_params(chain, params.task_params),
                            world=check_world_model(params.world))
    if params.policy.mean.shape != shape:
        raise ValueError(f"params.policy.mean must have shape {shape}, got {params.policy.mean.shape}")
    check_task_state(setup, params)
    if not isinstance(params.command, JointState):
        raise TypeError("params.command must be the JointState of the last step (use the params init returns)")
    offset = params.command_offset
    if getattr(offset, "shape", None) != (setup.dof,) or (concrete(offset) and not np.all(np.isfinite(np.asarray(offset)))):
        raise ValueError(f"params.command_offset must be finite with shape ({setup.dof},) (use the params init "
                         f"returns), got {getattr(offset, 'shape', type(offset).__name__)}")
    expected = {name: set(term.weight_fields()) for name, term in task.weighted_terms().items()}
    if not isinstance(params.weights, dict) or {n: set(f) for n, f in params.weights.items()} != expected:
        raise ValueError("params.weights must hold every active term's weights (use init / with_weights)")
    check_weight_values(task, params.weights, params.temperature)
    return state, params


def check_task_state(setup: MPCSetup, params: MPCParams, batch: tuple = ()) -> None:
    """params.task_state has the structure and shapes the task's init_state gives (with a leading
    `batch` shape)."""
    # one problem's shapes and dtypes read off the leaves (a batch's leading axes dropped): no
    # slicing of device arrays on the control path
    leaves, structure = jax.tree.flatten(params.task_params)
    specs = tuple((tuple(np.shape(x))[len(batch):], np.result_type(x)) for x in leaves)
    signature = (structure, specs, batch)
    want = setup.task_state_shapes.get(signature)
    if want is None:
        example = jax.tree.unflatten(structure, [jax.ShapeDtypeStruct(shape, dtype) for shape, dtype in specs])
        expected = jax.eval_shape(lambda p: setup.task.init_state(p, jnp.zeros(setup.dof, jnp.float32), setup.chain),
                                  example)
        want = (jax.tree.structure(expected), jax.tree.map(lambda x: batch + tuple(x.shape), expected))
        setup.task_state_shapes[signature] = want
    shapes = jax.tree.map(lambda x: tuple(np.shape(x)), params.task_state)
    if jax.tree.structure(params.task_state) != want[0] or shapes != want[1]:
        raise ValueError(f"params.task_state must be what init gives ({want[1]}), got {shapes}: "
                         "replace task_params, keep the task_state")


def check_batch_inputs(setup: MPCSetup, states, params: MPCParams):
    """`step_batch`'s checks: the batch axis of every leaf, each problem's state, the params' structure."""
    if not (isinstance(states, tuple) and len(states) == 3):
        raise TypeError(f"states must be JointStates stacked with stack_problems, got {type(states).__name__}")
    if not isinstance(params, MPCParams):
        raise TypeError(f"params must be MPCParams stacked with stack_problems, got {type(params).__name__}")
    batch = check_batch(states, params)
    for index in range(batch):
        check_state(setup.chain, JointState(*(x[index] for x in states)), setup.config.state_limit_tolerance)
    if params.policy.mean.shape[1:] != (setup.horizon, setup.dof):
        raise ValueError(f"params.policy.mean must have shape [B, {setup.horizon}, {setup.dof}], "
                         f"got {params.policy.mean.shape}")
    check_task_state(setup, params, (batch,))
    return JointState(*states), params


def beyond_reach_warning(setup: MPCSetup, task_params) -> str | None:
    """The warning for a target outside the reach sphere, or None (on the host, in numpy: no extra
    dispatch per step)."""
    target = setup.task.target_position(task_params)
    if target is None:
        return None
    centre, radius, chain = setup.reach_centre, setup.reach_radius, setup.chain
    beyond = float(np.linalg.norm(np.asarray(target, np.float64) - centre)) - radius
    if beyond <= 0:
        return None
    return (f"the goal lies {beyond:.3f} m beyond the reach of {chain.name}'s {chain.end_effector_link} (a sphere "
            f"of {radius:.3f} m about {np.round(centre, 3).tolist()}): the arm stretches toward it and stops short; "
            "info.goal_beyond_reach has the distance every step")


# ---------------------------------------------------------------------------------------------
# The controller
# ---------------------------------------------------------------------------------------------


class Controller(NamedTuple):
    """A built controller: its setup and the functions bound to it (make_mpc)."""

    init: Callable  # (state, task_params, key, weights=None, temperature=None, world=None) -> MPCParams (checked)
    step: Callable  # (state, params) -> (JointState, MPCParams, StepInfo): checks inputs, then mpc_step
    mpc_step: Callable  # the same, jitted, no checks
    step_batch: Callable  # (states, params) stacked [B, ...]: checks the batch, then jax.vmap(mpc_step), jitted
    # (state, params, batch=False, donate_params=False) -> the step compiled ahead of time for these
    # example inputs (checked as step / step_batch check them): see `compile_step` in make_mpc
    compile: Callable
    with_weights: Callable  # (params, weights={name: {field: value}}, temperature=None) -> MPCParams (checked)
    default_weights: Callable  # () -> {name: {field: value}} the task's configured weights
    setup: MPCSetup  # what the stages take: rollout(controller.setup, state, controls), ...

    # what a closed loop reads of any controller (sim.check_controller; the baselines have them too)
    @property
    def config(self) -> MPCConfig:
        return self.setup.config

    @property
    def task(self) -> Task:
        return self.setup.task

    @property
    def chain(self) -> KinematicChain:
        return self.setup.chain


def make_mpc(robot, config: MPCConfig = MPCConfig(), task: Task | None = None) -> Controller:
    """Builds the controller for a robot (a `Robot` or a bare `KinematicChain`), a static config
    and a task (default: `ReachTask()`, STORM's reacher)."""
    robot = as_robot(robot, "make_mpc")
    if not isinstance(config, MPCConfig):
        raise TypeError(f"config must be an MPCConfig, got {type(config).__name__}")
    task = ReachTask() if task is None else task
    if not isinstance(task, Task):
        raise TypeError(f"task must be a storm_jax Task (e.g. ReachTask()), got {type(task).__name__}")
    setup = make_setup(robot, config, task)
    bound_step = functools.partial(mpc_step, setup)
    jitted_step = jax.jit(bound_step)
    jitted_batch = jax.jit(jax.vmap(bound_step))
    warned_beyond_reach = []  # one warning per controller, not one per step

    def checked_inputs(state, params: MPCParams):
        state, params = check_inputs(setup, state, params)
        message = None if warned_beyond_reach else beyond_reach_warning(setup, params.task_params)
        if message is not None:
            warned_beyond_reach.append(message)
            warnings.warn(message, stacklevel=3)
        return state, params

    def step(state, params: MPCParams):
        """Checks the state, the task parameters, the world model and the weights (clear errors
        before tracing), then runs the jitted step."""
        return jitted_step(*checked_inputs(state, params))

    def step_batch(states, params: MPCParams):
        """B problems in one call: states and params stacked by stack_problems ([B, ...] leaves).
        Checks that every leaf has the batch axis, each problem's state (as `step`) and the
        params' structure, then runs the jitted `jax.vmap(mpc_step)`."""
        return jitted_batch(*check_batch_inputs(setup, states, params))

    donating = {}  # the donating variants, built on first use

    def compile_step(state, params: MPCParams, batch: bool = False, donate_params: bool = False):
        """The step compiled ahead of time (`jax.jit(...).lower(state, params).compile()`), so the
        first call of a control loop does not pay the compile.

        state, params: example inputs, checked as `step` (or, batch=True, `step_batch`) checks them;
        the compiled step accepts exactly their shapes, dtypes and pytree structure (anything else
        is an error, never a recompile) and checks no values: (state, params) -> (command, params,
        info) like `mpc_step` (`jax.vmap(mpc_step)` with batch). Without donation, compiling also
        fills `mpc_step`'s (or `step_batch`'s) own cache, so they do not compile again either.

        donate_params: the compiled step may reuse the buffers of the `params` it is given for the
        params it returns (jit's donate_argnums). Every array in those params, the task
        parameters and weights included, is deleted by the call: pass each params object once
        and carry on with the returned one; an array you still hold (a goal used again later)
        must be copied into the params, not shared. Saves an allocation per carried array; the
        controller's carried arrays are small (the policy mean is horizon x dof), so measure
        before relying on it.
        """
        state, params = check_batch_inputs(setup, state, params) if batch else checked_inputs(state, params)
        if donate_params:
            if batch not in donating:
                donating[batch] = jax.jit(jax.vmap(bound_step) if batch else bound_step, donate_argnums=1)
            function = donating[batch]
        else:
            function = jitted_batch if batch else jitted_step
        return function.lower(state, params).compile()

    return Controller(init=functools.partial(init_params, setup), step=step, mpc_step=jitted_step,
                      step_batch=step_batch, compile=compile_step, with_weights=functools.partial(with_weights, setup.task),
                      default_weights=functools.partial(default_weights, setup.task), setup=setup)
