"""Inverse kinematics: joint configurations that put the end effector at a pose.

Damped least squares (Levenberg-Marquardt) from many seeds at once, clamped to the joint limits
shrunk by a margin; the solution kept is the converged one nearest to a reference configuration
(typically the robot's current one). The reaching task uses it for its posture: a sampling MPC
that only sees the end-effector pose gets stuck where reaching the goal needs a detour in joint
space (a wrist that has to unwind the long way past its limit, an elbow on the wrong side); a
joint-space pull toward a nearby IK solution removes those local minima
(docs/control-quality.md).

Everything here is float32, jitted once per (chain, IKConfig), and written for one seed, vmapped.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.costs.terms import gram_determinant
from storm_jax.geometry import quaternion_to_matrix, rotation_angle
from storm_jax.robot.chain import REVOLUTE, KinematicChain
from storm_jax.robot.kinematics import check_joint_vector, pose_and_jacobian


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """Static settings of `solve_ik`.

    num_seeds: start configurations solved in parallel (the reference configuration is one of
    them, the others uniform in the shrunk limits). iterations: damped least-squares steps per seed.
    damping: the Levenberg-Marquardt lambda (J^T (J J^T + lambda^2 I)^-1, units of the error).
    max_step: joint step norm per iteration [rad]. orientation_scale [m/rad]: weight of the rotation
    error against the position error in the least-squares error (0.1: 1 rad counts as 10 cm).
    margin_fraction: the joint limits are shrunk by this fraction of each joint's range (the
    reaching task's JointBoundsCost margin, so the solution is not penalised there).
    position_tolerance [m] / orientation_tolerance [rad]: a seed counts as converged within these.
    min_manipulability: converged solutions whose manipulability sqrt(det(J J^T)) is below this come
    after those above it (the reaching task passes its ManipulabilityCost threshold: a posture
    below it would pull the arm into the region that cost pushes it out of).
    path_samples: > 0 checks the straight joint-space path from the reference to each converged
    solution at this many points against self-collision (the robot's collision spheres:
    `spheres_file`, needed then, e.g. robot.spheres_file); solutions whose path penetrates the arm itself
    come after those whose path is free (a posture term pulls the arm along that line). 0: off.
    floor_height: with path_samples, the same path is also checked against the half-space z <
    floor_height [m] of the base frame (the floor the arm stands on: a plant's floor stops a link
    that a kinematic model lets through), the spheres of `static_links` (the base) left out; a
    path that dips a link below it comes after the free ones too. None: off.
    """

    num_seeds: int = 64
    iterations: int = 60
    damping: float = 0.05
    max_step: float = 0.4
    orientation_scale: float = 0.1
    margin_fraction: float = 0.05
    position_tolerance: float = 1e-3
    orientation_tolerance: float = 1e-2
    min_manipulability: float = 0.0
    path_samples: int = 0
    spheres_file: str | None = None
    floor_height: float | None = None
    static_links: tuple[str, ...] = ()

    def __post_init__(self):
        if isinstance(self.path_samples, bool) or not isinstance(self.path_samples, (int, np.integer)) \
                or self.path_samples < 0:
            raise ValueError(f"IKConfig.path_samples must be an integer >= 0, got {self.path_samples!r}")
        if self.spheres_file is not None:
            object.__setattr__(self, "spheres_file", str(self.spheres_file))
        elif self.path_samples > 0:
            raise ValueError("IKConfig.path_samples > 0 checks paths against the robot's collision spheres: "
                             "give spheres_file (e.g. load_robot(name).spheres_file)")
        for name in ("num_seeds", "iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"IKConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("damping", "max_step", "orientation_scale", "position_tolerance", "orientation_tolerance"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"IKConfig.{name} must be a finite number > 0, got {value!r}")
        if not np.isfinite(self.min_manipulability) or self.min_manipulability < 0:
            raise ValueError(f"IKConfig.min_manipulability must be a finite number >= 0, got {self.min_manipulability!r}")
        if self.floor_height is not None and not np.isfinite(self.floor_height):
            raise ValueError(f"IKConfig.floor_height must be a finite number or None, got {self.floor_height!r}")
        if isinstance(self.static_links, str):
            raise TypeError("IKConfig.static_links must be a tuple of link names, not one string")
        object.__setattr__(self, "static_links", tuple(str(name) for name in self.static_links))
        if not 0 <= self.margin_fraction < 0.5:
            raise ValueError(f"IKConfig.margin_fraction must be in [0, 0.5), got {self.margin_fraction!r}")


@struct.dataclass
class IKSolution:
    """joint_positions [dof]: the solution kept; position_error [m] / orientation_error [rad] of it;
    manipulability: sqrt(det(J J^T)) there; converged: whether it is within the tolerances;
    num_converged: how many seeds converged; path_self_distance [m]: with IKConfig.path_samples,
    the largest self-distance (> 0: penetration) on the straight path from the reference to the
    solution, else -inf; path_floor_distance [m]: with path_samples and floor_height, the deepest
    a moving link sphere goes below the floor on that path (> 0: penetration), else -inf."""

    joint_positions: jnp.ndarray
    position_error: jnp.ndarray
    orientation_error: jnp.ndarray
    manipulability: jnp.ndarray
    converged: jnp.ndarray
    num_converged: jnp.ndarray
    path_self_distance: jnp.ndarray
    path_floor_distance: jnp.ndarray


def _path_points(config: IKConfig, reference, solutions) -> jnp.ndarray:
    """[seeds, samples, dof] config.path_samples points on each straight joint path reference ->
    solution, the reference itself excluded (where the arm is now is no property of the solution)."""
    fractions = jnp.linspace(0.0, 1.0, config.path_samples + 1, dtype=jnp.float32)[1:]
    return reference + fractions[None, :, None] * (solutions - reference)[:, None, :]


def _path_floor_distance(chain: KinematicChain, config: IKConfig, paths) -> jnp.ndarray:
    """[seeds] the deepest any moving link sphere goes below z = config.floor_height on each path."""
    from storm_jax.costs.collision import moving_spheres  # it imports this module's neighbours
    from storm_jax.robot.collision_model import robot_collision_model
    from storm_jax.robot.kinematics import frames
    from storm_jax.robot.spheres import posed_sphere_planes

    spheres = moving_spheres(chain, robot_collision_model(chain, config.spheres_file), config.static_links)

    def depth(q):
        rotations, positions = frames(chain, q)
        _, _, z = posed_sphere_planes(spheres, jnp.stack(positions), jnp.stack(rotations))
        return (config.floor_height + spheres.radii - z).max()

    return jax.vmap(jax.vmap(depth))(paths).max(-1)


def _path_self_distance(chain: KinematicChain, config: IKConfig, paths) -> jnp.ndarray:
    """[seeds] the largest self-distance on each path [seeds, samples, dof] (`_path_points`)."""
    from storm_jax.costs.collision import chain_self_distance  # it imports this module's neighbours
    from storm_jax.robot.collision_model import robot_collision_model

    return chain_self_distance(chain, robot_collision_model(chain, config.spheres_file), paths).max(-1)


def shrunk_limits(chain: KinematicChain, margin_fraction: float) -> tuple[jnp.ndarray, jnp.ndarray]:
    lower, upper = chain.lower_limits, chain.upper_limits
    bounded = jnp.isfinite(lower) & jnp.isfinite(upper)
    margin = jnp.where(bounded, margin_fraction * (upper - lower), 0.0)
    # continuous joints: one turn either way is enough to reach any angle
    return jnp.where(bounded, lower + margin, -jnp.pi), jnp.where(bounded, upper - margin, jnp.pi)


def _nearest_turn(chain: KinematicChain, solutions, reference, lower, upper):
    """Solutions [seeds, dof] with each revolute joint moved by whole turns to the angle nearest
    the reference within the (shrunk) limits: the same pose with less joint motion. Only joints
    whose range holds more than one turn change (the UR arms' +-2 pi); a mimicked joint is left as
    it is (its followers would turn by another angle)."""
    counts = np.bincount([i for i in chain.dof_indices if i >= 0], minlength=chain.dof)
    revolute = np.zeros(chain.dof, bool)
    for kind, index in zip(chain.joint_kinds, chain.dof_indices):
        if index >= 0 and kind == REVOLUTE and counts[index] == 1:
            revolute[index] = True
    turn = jnp.float32(2 * np.pi)
    shifted = solutions - turn * jnp.round((solutions - reference) / turn)
    return jnp.where(revolute & (shifted >= lower) & (shifted <= upper), shifted, solutions)


def pose_error(chain: KinematicChain, config: IKConfig, goal_position, goal_rotation, q):
    """(error [6]: position [m] then config.orientation_scale x rotation, the Jacobian [6, dof],
    the end-effector position [3] and rotation [3, 3]) at q [dof]."""
    position, rotation, jac = pose_and_jacobian(chain, q)
    # half the sum of column cross products: the rotation vector for small errors, smooth everywhere
    orientation = 0.5 * jnp.cross(rotation, goal_rotation, axisa=0, axisb=0).sum(0)
    error = jnp.concatenate([goal_position - position, config.orientation_scale * orientation])
    return error, jac, position, rotation


def damped_least_squares_step(chain: KinematicChain, config: IKConfig, goal_position, goal_rotation, lower, upper, q):
    """One Levenberg-Marquardt step [dof] -> [dof] toward the pose, its norm capped at
    config.max_step and the result clamped to [lower, upper]."""
    scale = jnp.float32(config.orientation_scale)
    damping = jnp.float32(config.damping) ** 2 * jnp.eye(6, dtype=jnp.float32)
    error, jac, _, _ = pose_error(chain, config, goal_position, goal_rotation, q)
    weighted = jac * jnp.concatenate([jnp.ones(3), jnp.full(3, scale)])[:, None].astype(jnp.float32)
    dq = weighted.T @ jnp.linalg.solve(weighted @ weighted.T + damping, error)
    norm = jnp.linalg.norm(dq)
    dq = dq * jnp.minimum(1.0, config.max_step / jnp.maximum(norm, 1e-9))
    return jnp.clip(q + dq, lower, upper)


def _refine(chain: KinematicChain, config: IKConfig, goal_position, goal_rotation, lower, upper, seed):
    """Damped least-squares iterations from one seed [dof] -> (q [dof], position error, angle)."""
    step = lambda q, _: (damped_least_squares_step(chain, config, goal_position, goal_rotation, lower, upper, q),  # noqa: E731
                         None)
    q, _ = jax.lax.scan(step, seed, None, length=config.iterations)
    _, jac, position, rotation = pose_error(chain, config, goal_position, goal_rotation, q)
    angle = rotation_angle(jnp.swapaxes(goal_rotation, -1, -2) @ rotation)
    rows = jac if jac.shape[-1] >= 6 else jac.T  # as ManipulabilityCost: J^T J for fewer than 6 joints
    manipulability = jnp.sqrt(gram_determinant(rows @ rows.T))
    return q, jnp.linalg.norm(goal_position - position), angle, manipulability


def _manipulability_penalty(config: IKConfig, manipulability) -> jnp.ndarray:
    """0 at or above config.min_manipulability, else 100 plus up to 10 for the shortfall: of solutions
    that all fall short, the least short comes first unless it needs much more joint motion (on the
    UR5e one goal's nearest had 0.0225 against a floor of 0.027 and the cost's own threshold of
    0.0245, which pushed the arm 1.6 cm off the goal; another at 0.0263 needed no more motion)."""
    floor = jnp.float32(max(config.min_manipulability, 1e-12))
    shortfall = jnp.clip(1.0 - manipulability / floor, 0.0, 1.0)
    return jnp.where(manipulability >= config.min_manipulability, 0.0, 100.0 + 10.0 * shortfall)


@functools.partial(jax.jit, static_argnums=1)  # the chain is a pytree (its structure is static)
def _solve(chain: KinematicChain, config: IKConfig, goal_position, goal_quaternion, reference, key):
    lower, upper = shrunk_limits(chain, config.margin_fraction)
    uniform = jax.random.uniform(key, (config.num_seeds - 1, chain.dof), jnp.float32)
    seeds = jnp.concatenate([jnp.clip(reference, lower, upper)[None], lower + uniform * (upper - lower)])
    goal_rotation = quaternion_to_matrix(goal_quaternion)
    solutions, position_errors, angles, manipulability = jax.vmap(
        lambda seed: _refine(chain, config, goal_position, goal_rotation, lower, upper, seed))(seeds)
    solutions = _nearest_turn(chain, solutions, reference, lower, upper)
    converged = (position_errors < config.position_tolerance) & (angles < config.orientation_tolerance)
    distance = jnp.abs(solutions - reference).max(-1)  # the largest joint motion to get there
    unchecked = jnp.full(config.num_seeds, -jnp.inf, jnp.float32)
    paths = _path_points(config, reference, solutions) if config.path_samples else None
    path_distance = _path_self_distance(chain, config, paths) if config.path_samples else unchecked
    floor_distance = (_path_floor_distance(chain, config, paths)
                      if config.path_samples and config.floor_height is not None else unchecked)
    # each check its own step (a link that is below the floor in every configuration keeps the self check)
    path_penalty = jnp.where(path_distance > 0.0, 10.0, 0.0) + jnp.where(floor_distance > 0.0, 10.0, 0.0)
    # converged seeds above the manipulability floor with a free path first, then those whose path
    # penetrates the arm itself or the floor, then both, then the converged ones below the
    # manipulability floor, each nearest to the reference first (distances < 10 rad; below the
    # floor, 10 % more manipulability counts as 1 rad less motion); if none converged, the
    # smallest pose error
    score = jnp.where(converged, distance + path_penalty + _manipulability_penalty(config, manipulability),
                      1e3 + position_errors / config.position_tolerance + angles / config.orientation_tolerance)
    best = jnp.argmin(score)
    return IKSolution(solutions[best], position_errors[best], angles[best], manipulability[best], converged[best],
                      converged.sum(), path_distance[best], floor_distance[best])


def solve_ik(chain: KinematicChain, position, quaternion, reference, key, config: IKConfig = IKConfig()) -> IKSolution:
    """A joint configuration [dof] whose end-effector pose is (position [3], quaternion (w, x, y, z)
    [4]) in the base frame, within the joint limits shrunk by config.margin_fraction, and of the
    converged seeds the one with the smallest largest-joint distance to `reference` [dof].

    Check `solution.converged`: a pose out of reach returns the closest configuration found, not
    converged. Inputs are checked here (shapes, finite values, unit quaternion) before tracing.
    """
    if not isinstance(config, IKConfig):
        raise TypeError(f"config must be an IKConfig, got {type(config).__name__}")
    position = np.asarray(position, np.float64)
    quaternion = np.asarray(quaternion, np.float64)
    if position.shape != (3,) or not np.isfinite(position).all():
        raise ValueError(f"position must be 3 finite numbers, got {position.tolist()}")
    if quaternion.shape != (4,) or not np.isfinite(quaternion).all() or abs(np.linalg.norm(quaternion) - 1) > 1e-3:
        raise ValueError(f"quaternion must be a unit (w, x, y, z) quaternion, got {quaternion.tolist()}")
    reference = check_joint_vector(chain, reference, "reference")
    return _solve(chain, config, jnp.asarray(position, jnp.float32), jnp.asarray(quaternion, jnp.float32),
                  reference, key)


__all__ = ["IKConfig", "IKSolution", "damped_least_squares_step", "pose_error", "shrunk_limits", "solve_ik"]
