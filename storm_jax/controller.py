"""One jitted control step: sample, integrate, kinematics, costs, MPPI update (Algorithm 1).

    controller = make_mpc(chain, MPCConfig())
    params = controller.init(state, goal, jax.random.key(0))
    command, params, info = controller.step(state, params)   # checks inputs, then the jitted step

`controller.mpc_step` is the bare jitted function (no input checks, so it can be `vmap`ped over
many problems or called inside a user's own `jit`). The goal is part of `params`: changing it
every call does not recompile.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.config import MPCConfig
from storm_jax.costs.base import Rollout, evaluate_terms
from storm_jax.integrate import dt_schedule, integrate
from storm_jax.policy import GaussianPolicy, shift_policy, time_shift_matrix, update_policy
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.kinematics import _frames, _jacobian_from_frames, check_joint_vector
from storm_jax.sampling import make_noise_bank, sample_noise
from storm_jax.types import JointCommand, JointTrajectory, RobotState


@struct.dataclass
class Goal:
    """A reaching goal: end-effector position [3], orientation (w, x, y, z) [4], posture [dof].

    `world` (a storm_jax.world.PrimitiveWorld) and `voxel_sdf` (a VoxelSDF) are optional data
    that collision costs read; like the rest of the goal they can change every call without a
    recompile (as long as their shapes stay the same).
    """

    position: jnp.ndarray
    quaternion: jnp.ndarray
    posture: jnp.ndarray
    world: Any = None
    voxel_sdf: Any = None


@struct.dataclass
class MPCParams:
    """What one step carries to the next: the policy, the goal, the PRNG key and the last command.

    `command` is the JointCommand the previous step issued (after `init`: the initial state). The
    step's start state blends it with the measurement (MPCConfig.feedback_position /
    feedback_velocity), so a plant that executes commands imperfectly does not feed its error back
    into the next command.
    """

    policy: GaussianPolicy
    goal: Any
    key: jax.Array
    command: Any  # JointCommand of [dof] arrays (batched in front under vmap)


@struct.dataclass
class StepInfo:
    """Diagnostics of one step (all for the updated mean unless named otherwise)."""

    total_cost: jnp.ndarray  # [] discounted cost of the mean trajectory
    best_cost: jnp.ndarray  # [] lowest discounted cost among the sampled particles
    term_costs: dict  # {name: [] discounted cost of the mean trajectory}
    mean_trajectory: JointTrajectory  # [horizon, dof] each
    best_trajectory: JointTrajectory
    mean_ee_path: jnp.ndarray  # [horizon, 3]
    top_ee_paths: jnp.ndarray  # [num_top_paths, horizon, 3]
    covariance: jnp.ndarray  # [dof]


def make_state(joint_positions, joint_velocities=None, joint_accelerations=None) -> RobotState:
    """A RobotState from positions (velocities and accelerations default to zero), float32."""
    q = jnp.asarray(joint_positions, jnp.float32)
    zeros = jnp.zeros_like(q)
    qd = zeros if joint_velocities is None else jnp.asarray(joint_velocities, jnp.float32)
    qdd = zeros if joint_accelerations is None else jnp.asarray(joint_accelerations, jnp.float32)
    return RobotState(q, qd, qdd)


def stack_problems(trees):
    """Stacks per-problem pytrees (states, params, goals) into one batch for `jax.vmap(mpc_step)`."""
    trees = list(trees)
    if not trees:
        raise ValueError("stack_problems needs at least one pytree")
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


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


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_state(chain: KinematicChain, state, tolerance: float = 0.02) -> RobotState:
    """Shape/dtype/finite checks of a RobotState, and that it lies within the joint limits."""
    if not isinstance(state, RobotState):
        if isinstance(state, (tuple, list)) and len(state) == 3:
            state = RobotState(*state)
        else:
            raise TypeError(f"state must be a RobotState(joint_positions, joint_velocities, joint_accelerations), "
                            f"got {type(state).__name__}")
    q = check_joint_vector(chain, state.joint_positions, "state.joint_positions")
    qd = check_joint_vector(chain, state.joint_velocities, "state.joint_velocities")
    qdd = check_joint_vector(chain, state.joint_accelerations, "state.joint_accelerations")
    if _concrete(q):
        lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
        values = np.asarray(q)
        outside = (values < lower - tolerance) | (values > upper + tolerance)
        if outside.any():
            bad = [f"{chain.joint_names[i]}={values[i]:.4f} not in [{lower[i]:.4f}, {upper[i]:.4f}]"
                   for i in np.flatnonzero(outside)]
            raise ValueError(f"state.joint_positions outside the joint limits: {'; '.join(bad)}")
    return RobotState(q, qd, qdd)


def make_goal(chain: KinematicChain, position, quaternion=None, posture=None, world=None, voxel_sdf=None) -> Goal:
    """A checked Goal: finite position [3], unit quaternion (w, x, y, z) [4], posture [dof]."""
    position = np.asarray(position, dtype=np.float64) if _concrete(position) else position
    quaternion = np.array([1.0, 0.0, 0.0, 0.0]) if quaternion is None else quaternion
    quaternion = np.asarray(quaternion, dtype=np.float64) if _concrete(quaternion) else quaternion
    if posture is None:
        lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
        posture = np.where(np.isfinite(lower) & np.isfinite(upper), 0.5 * (lower + upper), 0.0)
    goal = Goal(position=position, quaternion=quaternion, posture=posture, world=world, voxel_sdf=voxel_sdf)
    return check_goal(chain, goal)


def check_goal(chain: KinematicChain, goal) -> Goal:
    if not isinstance(goal, Goal):
        raise TypeError(f"goal must be a storm_jax Goal (see make_goal), got {type(goal).__name__}")
    for name, shape in (("position", (3,)), ("quaternion", (4,)), ("posture", (chain.dof,))):
        value = getattr(goal, name)
        if tuple(np.shape(value)) != shape:
            raise ValueError(f"goal.{name} must have shape {shape}, got {tuple(np.shape(value))}")
        if _concrete(value):
            array = np.asarray(value)
            if not np.issubdtype(array.dtype, np.floating):
                raise TypeError(f"goal.{name} must be floating point, got dtype {array.dtype}")
            if not np.all(np.isfinite(array)):
                raise ValueError(f"goal.{name} contains NaN or inf: {array}")
    if _concrete(goal.quaternion):
        norm = float(np.linalg.norm(np.asarray(goal.quaternion)))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"goal.quaternion must be a unit quaternion (w, x, y, z), its norm is {norm:.6f}")
    return goal.replace(**{n: jnp.asarray(getattr(goal, n), jnp.float32) for n in ("position", "quaternion", "posture")})


class Controller(NamedTuple):
    """A built controller: pure functions closed over a chain and a config."""

    init: Any  # (state, goal, key) -> MPCParams
    step: Any  # (state, params) -> (JointCommand, MPCParams, StepInfo), with input checks
    mpc_step: Any  # the same, jitted, no checks
    rollout: Any  # (state, controls [H, dof]) -> Rollout
    trajectory_costs: Any  # (rollout, goal) -> ({name: [H]}, total [H])
    particle_controls: Any  # (policy, noise [sampled, H, dof], start velocities [dof]) -> controls [particles, H, dof]
    step_outputs: Any  # (state, policy, key, controls, totals, goal) -> mpc_step's outputs (its epilogue)
    config: MPCConfig
    chain: KinematicChain
    dt: np.ndarray  # [horizon]


def make_mpc(chain: KinematicChain, config: MPCConfig = MPCConfig()) -> Controller:
    """Builds the controller for a robot chain and a static config."""
    if not isinstance(chain, KinematicChain):
        raise TypeError(f"chain must be a KinematicChain (see load_chain), got {type(chain).__name__}")
    if not isinstance(config, MPCConfig):
        raise TypeError(f"config must be an MPCConfig, got {type(config).__name__}")
    horizon, dof = config.horizon, chain.dof
    dt = dt_schedule(horizon, config.dt, config.max_dt, config.fixed_dt_steps)
    discount = jnp.asarray(config.gamma ** np.arange(horizon), jnp.float32)
    limit = np.asarray(chain.acceleration_limits, np.float64)
    if config.max_acceleration is not None:
        limit = np.minimum(limit, config.max_acceleration)
    if not np.all(np.isfinite(limit)):
        raise ValueError("the chain has no acceleration limits for some joints: set MPCConfig.max_acceleration")
    acceleration_limit = jnp.asarray(limit, jnp.float32)
    num_sampled = config.num_sampled_particles
    bank = None
    if config.sampler.fixed_bank:
        bank = jnp.asarray(make_noise_bank(config.sampler, num_sampled, horizon, dof, seed=0))

    def rollout(state: RobotState, controls: jnp.ndarray) -> Rollout:
        trajectory = integrate(state.joint_positions, state.joint_velocities, controls, dt)

        def kinematics(q):
            rotations, positions = _frames(chain, q)
            jac = _jacobian_from_frames(chain, rotations, positions, chain.end_effector)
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

    def trajectory_costs(traj: Rollout, goal):
        terms = evaluate_terms(config.costs, traj, goal, chain)
        total = sum(terms.values()) if terms else jnp.zeros(horizon, jnp.float32)
        if config.terminal_costs:
            last = jax.tree_util.tree_map(lambda x: x[-1:] if x.ndim and x.shape[0] == horizon else x, traj)
            terminal = evaluate_terms(config.terminal_costs, last, goal, chain)
            for name, value in terminal.items():
                step_cost = jnp.zeros(horizon, jnp.float32).at[-1].set(value[0])
                terms[f"terminal_{name}"] = step_cost
                total = total + step_cost
        return terms, total

    def discounted(per_step):
        return (per_step * discount).sum(-1)

    time_shift = (jnp.asarray(time_shift_matrix(dt, config.shift_steps, config.shift_fill))
                  if config.shift_mode == "time" else None)
    noise_scale = jnp.asarray(config.particle_noise_scales()[:, None, None], jnp.float32)  # [sampled, 1, 1]

    brake_profiles = jnp.asarray(brake_profile(dt, config.brake_times))  # [brakes, H]

    def particle_controls(policy: GaussianPolicy, noise: jnp.ndarray, start_velocities: jnp.ndarray) -> jnp.ndarray:
        """Sampled, mean, null and brake particles, clipped: [particles, H, dof].

        noise [sampled, H, dof]; start_velocities [dof]: the brake particles decelerate from them.
        """
        sampled = policy.mean + jnp.sqrt(policy.covariance) * noise_scale * noise  # [sampled, H, dof]
        parts = [sampled]
        if config.include_mean_particle:
            parts.append(policy.mean[None])
        if config.num_null_particles:
            parts.append(jnp.zeros((config.num_null_particles, horizon, dof), jnp.float32))
        if config.brake_times:
            parts.append(-brake_profiles[:, :, None] * start_velocities)
        controls = jnp.concatenate(parts, axis=0)
        return jnp.clip(controls, -acceleration_limit, acceleration_limit)

    def evaluate(state, goal, controls):
        rollouts = jax.vmap(rollout, in_axes=(None, 0))(state, controls)
        _, per_step = jax.vmap(trajectory_costs, in_axes=(0, None))(rollouts, goal)
        return rollouts, discounted(per_step)

    def optimise(state, params: MPCParams):
        def iteration(_, carry):
            policy, key, _, _ = carry
            key, noise_key = jax.random.split(key)
            noise = bank if bank is not None else sample_noise(config.sampler, noise_key, num_sampled, horizon, dof)
            controls = particle_controls(policy, noise, state.joint_velocities)
            _, totals = evaluate(state, params.goal, controls)
            policy = update_policy(
                policy, controls, totals, beta=config.beta, step_size_mean=config.step_size_mean,
                step_size_covariance=config.step_size_covariance, covariance_type=config.covariance_type,
                adapt_covariance=config.adapt_covariance, covariance_floor=config.covariance_floor,
                relative_temperature=config.relative_temperature)
            return policy, key, controls, totals

        if config.shift_mode == "time":
            policy = params.policy.replace(mean=time_shift @ params.policy.mean)
        else:
            policy = shift_policy(params.policy, config.shift_steps, config.shift_fill)
        empty = (jnp.zeros((config.num_particles, horizon, dof), jnp.float32), jnp.zeros(config.num_particles, jnp.float32))
        return jax.lax.fori_loop(0, config.iterations, iteration, (policy, params.key) + empty)

    def step_outputs(state: RobotState, policy: GaussianPolicy, key, controls, totals, goal):
        """The end of a step: the command, the carried params and the diagnostics, from the last
        iteration's policy, particle controls [particles, H, dof] and discounted costs [particles]."""
        _, top = jax.lax.top_k(-totals, max(config.num_top_paths, 1))
        best_controls = controls[top[0]]
        mean = jnp.clip(policy.mean, -acceleration_limit, acceleration_limit)
        # Mean, best and the top paths re-run as one batch rather than three rollouts: the same
        # time on the CPU (measured); on a GPU, where this epilogue is latency-bound (0.29 ms of a
        # 0.50 ms step on an H100), fewer separate kernel strings (not measured yet).
        shown = jnp.concatenate([mean[None], best_controls[None], controls[top[: config.num_top_paths]]], 0)
        shown_rollouts = jax.vmap(rollout, in_axes=(None, 0))(state, shown)
        mean_rollout = jax.tree_util.tree_map(lambda x: x[0], shown_rollouts)
        best_rollout = jax.tree_util.tree_map(lambda x: x[1], shown_rollouts)
        terms, total = trajectory_costs(mean_rollout, goal)

        first = (mean if config.command_from == "mean" else best_controls)[0]
        velocity = state.joint_velocities + config.control_dt * first
        command = JointCommand(state.joint_positions + config.control_dt * velocity, velocity, first)
        info = StepInfo(
            total_cost=discounted(total),
            best_cost=totals[top[0]],
            term_costs={name: discounted(value) for name, value in terms.items()},
            mean_trajectory=JointTrajectory(mean_rollout.joint_positions, mean_rollout.joint_velocities,
                                            mean_rollout.joint_accelerations),
            best_trajectory=JointTrajectory(best_rollout.joint_positions, best_rollout.joint_velocities,
                                            best_rollout.joint_accelerations),
            mean_ee_path=mean_rollout.ee_positions,
            top_ee_paths=shown_rollouts.ee_positions[2:],
            covariance=policy.covariance,
        )
        return command, MPCParams(policy=policy, goal=goal, key=key, command=command), info

    def start_state(measured: RobotState, last: JointCommand) -> RobotState:
        """The state the step plans from: the last command corrected toward the measurement."""
        q = last.joint_positions + config.feedback_position * (measured.joint_positions - last.joint_positions)
        qd = last.joint_velocities + config.feedback_velocity * (measured.joint_velocities - last.joint_velocities)
        return RobotState(q, qd, measured.joint_accelerations)

    def mpc_step(state: RobotState, params: MPCParams):
        state = RobotState(*(jnp.asarray(x, jnp.float32) for x in state))
        state = start_state(state, params.command)
        policy, key, controls, totals = optimise(state, params)
        return step_outputs(state, policy, key, controls, totals, params.goal)

    jitted_step = jax.jit(mpc_step)

    def init(state, goal, key) -> MPCParams:
        """Initial params: zero mean, the configured covariance, the goal, the PRNG key, and the
        state as the last command."""
        state = check_state(chain, state, config.state_limit_tolerance)
        goal = check_goal(chain, goal)
        if not (isinstance(key, jax.Array) and (jnp.issubdtype(key.dtype, jax.dtypes.prng_key) or key.shape == (2,))):
            raise TypeError("key must be a JAX PRNG key, e.g. jax.random.key(0)")
        policy = GaussianPolicy(mean=jnp.zeros((horizon, dof), jnp.float32),
                                covariance=jnp.full((dof,), config.initial_covariance, jnp.float32))
        return MPCParams(policy=policy, goal=goal, key=key, command=JointCommand(*state))

    def step(state, params: MPCParams):
        """Checks the state and goal (clear errors before tracing), then runs the jitted step."""
        state = check_state(chain, state, config.state_limit_tolerance)
        if not isinstance(params, MPCParams):
            raise TypeError(f"params must be the MPCParams returned by init, got {type(params).__name__}")
        params = params.replace(goal=check_goal(chain, params.goal))
        if params.policy.mean.shape != (horizon, dof):
            raise ValueError(f"params.policy.mean must have shape {(horizon, dof)}, got {params.policy.mean.shape}")
        if not isinstance(params.command, JointCommand):
            raise TypeError("params.command must be the JointCommand of the last step (use the params init returns)")
        return jitted_step(state, params)

    return Controller(init=init, step=step, mpc_step=jitted_step, rollout=rollout,
                      trajectory_costs=trajectory_costs, particle_controls=particle_controls,
                      step_outputs=step_outputs, config=config,
                      chain=chain, dt=dt)
