"""Forward kinematics, geometric Jacobians and end-effector velocity/acceleration (eq. 8).

Every function is written for one joint vector `q [dof]`; batch with `jax.vmap`. Input checks
(shape, dtype, finite values) run in Python before anything is traced.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from storm_jax.robot.chain import FIXED, PRISMATIC, REVOLUTE, KinematicChain


class LinkPoses(NamedTuple):
    """World (base-frame) poses of every link of a chain, in the chain's link order."""

    positions: jnp.ndarray  # [links, 3]
    rotations: jnp.ndarray  # [links, 3, 3]


def matmul3(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """[..., 3, 3] @ [..., 3, 3] as broadcast-multiply-and-sum.

    Faster than `@` on the CPU at the controller's sizes (docs/decisions.md).
    """
    return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


def matvec3(a: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """[..., 3, 3] @ [..., 3]."""
    return (a * v[..., None, :]).sum(-1)


def check_joint_vector(chain: KinematicChain, q, name: str = "joint_positions") -> jnp.ndarray:
    """Returns `q` as float32 [dof] after checking shape, dtype and (when concrete) finiteness."""
    shape = getattr(q, "shape", None)
    if shape is None:
        q = np.asarray(q)
        shape = q.shape
    dtype = getattr(q, "dtype", None)
    if dtype is not None and not jnp.issubdtype(dtype, jnp.floating):
        raise TypeError(f"{name} must be floating point, got dtype {dtype}")
    if tuple(shape) != (chain.dof,):
        raise ValueError(
            f"{name} must have shape ({chain.dof},) for {chain.name} "
            f"(joints {', '.join(chain.joint_names)}), got {tuple(shape)}; use jax.vmap for batches"
        )
    if not isinstance(q, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(q))):
        raise ValueError(f"{name} contains NaN or inf: {np.asarray(q)}")
    return jnp.asarray(q, dtype=jnp.float32)


def _joint_values(chain: KinematicChain, q: jnp.ndarray) -> list:
    return [
        None if kind == FIXED else chain.joint_multiplier[i] * q[chain.dof_indices[i]] + chain.joint_offset[i]
        for i, kind in enumerate(chain.joint_kinds)
    ]


def _trivial_origins(chain: KinematicChain) -> tuple[tuple[bool, ...], tuple[bool, ...]]:
    """Per link: (fixed joint whose origin rotation is exactly the identity, origin translation
    exactly zero), read from the chain's arrays when they are concrete (all False when the chain
    itself is traced, e.g. passed into a jitted function as an argument)."""
    try:
        rotation = np.asarray(chain.origin_rotation)
        translation = np.asarray(chain.origin_translation)
    except Exception:  # a traced chain: its values are not known while tracing
        return (False,) * chain.num_links, (False,) * chain.num_links
    identity = tuple(bool(chain.joint_kinds[i] == FIXED and np.array_equal(rotation[i], np.eye(3)))
                     for i in range(chain.num_links))
    no_offset = tuple(bool(not np.any(translation[i])) for i in range(chain.num_links))
    return identity, no_offset


def frames(chain: KinematicChain, q: jnp.ndarray) -> tuple[list, list]:
    """Per-link world rotations and positions, as Python lists (unrolled over the static tree).

    A fixed joint with the identity origin rotation passes its parent's rotation on, and a joint
    origin at zero offset (revolute or fixed) its parent's position: the products with I and 0 are
    not formed (exact: they would reproduce the parent's values; XLA does not fold products with
    constant matrices). The Panda has 4 such rotations and 3 such offsets of 12 joints.
    """
    values = _joint_values(chain, q)
    identity, no_offset = _trivial_origins(chain)
    rotations = [jnp.eye(3, dtype=jnp.float32)]
    positions = [jnp.zeros(3, dtype=jnp.float32)]
    for i in range(1, chain.num_links):
        kind, parent = chain.joint_kinds[i], chain.parents[i]
        local_rotation = chain.origin_rotation[i]
        local_translation = chain.origin_translation[i]
        if kind == REVOLUTE:
            angle = values[i]
            local_rotation = (local_rotation + jnp.sin(angle) * chain.origin_rotation_k[i]
                              + (1.0 - jnp.cos(angle)) * chain.origin_rotation_k2[i])
        elif kind == PRISMATIC:
            local_translation = local_translation + chain.axis_in_parent[i] * values[i]
        rotations.append(rotations[parent] if identity[i] else matmul3(rotations[parent], local_rotation))
        if no_offset[i] and kind != PRISMATIC:
            positions.append(positions[parent])
        else:
            positions.append(positions[parent] + matvec3(rotations[parent], local_translation))
    return rotations, positions


def forward_kinematics(chain: KinematicChain, joint_positions) -> LinkPoses:
    """Poses of all links for one joint vector: positions [links, 3], rotations [links, 3, 3]."""
    q = check_joint_vector(chain, joint_positions)
    rotations, positions = frames(chain, q)
    return LinkPoses(jnp.stack(positions), jnp.stack(rotations))


def link_pose(chain: KinematicChain, joint_positions, link: str | int | None = None):
    """(position [3], rotation [3, 3]) of one link (default: the end-effector)."""
    index = chain.end_effector if link is None else chain.link_index(link)
    q = check_joint_vector(chain, joint_positions)
    rotations, positions = frames(chain, q)
    return positions[index], rotations[index]


def jacobian_from_frames(chain: KinematicChain, rotations, positions, index: int) -> jnp.ndarray:
    columns = [jnp.zeros(6, dtype=jnp.float32) for _ in range(chain.dof)]
    target = positions[index]
    for i in chain.ancestors(index):
        kind = chain.joint_kinds[i]
        if kind == FIXED:
            continue
        parent = chain.parents[i]
        axis = matvec3(rotations[parent], chain.axis_in_parent[i]) * chain.joint_multiplier[i]
        if kind == REVOLUTE:  # the joint turns about its origin: the child link's position
            column = jnp.concatenate([jnp.cross(axis, target - positions[i]), axis])
        else:
            column = jnp.concatenate([axis, jnp.zeros(3, dtype=jnp.float32)])
        columns[chain.dof_indices[i]] = columns[chain.dof_indices[i]] + column
    return jnp.stack(columns, axis=-1)


def jacobian(chain: KinematicChain, joint_positions, link: str | int | None = None) -> jnp.ndarray:
    """Geometric Jacobian [6, dof] of a link's origin (default: the end-effector), base frame.

    Rows 0-2 map joint velocities to the linear velocity of the link origin, rows 3-5 to the
    angular velocity (the convention of MuJoCo's mj_jacBody).
    """
    index = chain.end_effector if link is None else chain.link_index(link)
    q = check_joint_vector(chain, joint_positions)
    rotations, positions = frames(chain, q)
    return jacobian_from_frames(chain, rotations, positions, index)


def pose_and_jacobian(chain: KinematicChain, joint_positions, link: str | int | None = None):
    """(position [3], rotation [3, 3], Jacobian [6, dof]) of one link from one FK pass."""
    index = chain.end_effector if link is None else chain.link_index(link)
    q = check_joint_vector(chain, joint_positions)
    rotations, positions = frames(chain, q)
    return positions[index], rotations[index], jacobian_from_frames(chain, rotations, positions, index)


def link_velocity(chain: KinematicChain, joint_positions, joint_velocities, link=None) -> jnp.ndarray:
    """Spatial velocity [6] = J(q) qd: linear velocity of the link origin, then angular velocity."""
    qd = check_joint_vector(chain, joint_velocities, "joint_velocities")
    return jacobian(chain, joint_positions, link) @ qd


def link_acceleration(chain: KinematicChain, joint_positions, joint_velocities, joint_accelerations,
                      link=None) -> jnp.ndarray:
    """Acceleration [6] = J'(q, qd) qd + J(q) qdd (eq. 8): the time derivative of `link_velocity`.

    J' is the directional derivative of q -> J(q) along qd, taken with one `jax.jvp` that also
    returns J itself.
    """
    index = chain.end_effector if link is None else chain.link_index(link)
    q = check_joint_vector(chain, joint_positions)
    qd = check_joint_vector(chain, joint_velocities, "joint_velocities")
    qdd = check_joint_vector(chain, joint_accelerations, "joint_accelerations")

    def jacobian_at(configuration):
        rotations, positions = frames(chain, configuration)
        return jacobian_from_frames(chain, rotations, positions, index)

    jac, jac_rate = jax.jvp(jacobian_at, (q,), (qd,))
    return jac_rate @ qd + jac @ qdd


def reach_sphere(chain: KinematicChain, link: str | int | None = None) -> tuple[np.ndarray, float]:
    """(centre [3] in the base frame, radius [m]): a sphere the link (default: the end-effector)
    never leaves, whatever the joint positions (numpy, computed once on the host).

    The centre is the first link on the path from the base whose joint moves (a revolute joint
    turns about its own origin, so that origin stays put); the radius adds up the fixed offsets
    between the joint origins after it, plus the travel of prismatic joints. An upper bound on the
    reach: a point outside is certainly out of reach, a point inside may still be.
    """
    path = chain.ancestors(chain.end_effector if link is None else link)[::-1]  # base first
    translation = np.asarray(chain.origin_translation, np.float64)
    lower = np.abs(np.asarray(chain.lower_limits, np.float64))
    upper = np.abs(np.asarray(chain.upper_limits, np.float64))
    moving = [i for i in path if chain.joint_kinds[i] != FIXED]
    if not moving:
        position, _ = link_pose(chain, jnp.zeros(chain.dof, jnp.float32), path[-1])
        return np.asarray(position, np.float64), 0.0
    first = moving[0]
    pivot = chain.parents[first] if chain.joint_kinds[first] == PRISMATIC else first
    centre, _ = link_pose(chain, jnp.zeros(chain.dof, jnp.float32), pivot)
    radius = 0.0
    for i in path[path.index(pivot) + 1:]:
        radius += float(np.linalg.norm(translation[i]))
        if chain.joint_kinds[i] == PRISMATIC:
            dof = chain.dof_indices[i]
            radius += abs(float(chain.joint_multiplier[i])) * max(lower[dof], upper[dof]) + abs(float(chain.joint_offset[i]))
    return np.asarray(centre, np.float64), radius


def transform_points(positions: jnp.ndarray, rotations: jnp.ndarray, link_indices, local_points) -> jnp.ndarray:
    """World positions [points, 3] of points fixed in links: p_link + R_link @ local.

    link_indices: [points] static ints; local_points: [points, 3] in each link's frame.
    """
    link_indices = np.asarray(link_indices)
    return positions[link_indices] + matvec3(rotations[link_indices], local_points)


# The median manipulability of the Panda (`typical_manipulability(load_robot("franka_panda").chain)`):
# the reference the manipulability cost's threshold was set on (storm_jax.costs.terms).
PANDA_TYPICAL_MANIPULABILITY = 0.0301


def typical_manipulability(chain: KinematicChain, samples: int = 1024, seed: int = 0) -> float:
    """The median end-effector manipulability sqrt(det(J J^T)) (J^T J for fewer than 6 joints) over
    `samples` configurations uniform in the joint limits (+-pi where a joint has none): numpy on
    the host, float64, deterministic for a seed.

    Manipulability carries units (m^3 rad^-3 for six joints) and grows with the number of
    joints, so one fixed threshold means "near a singularity" on one arm and "almost everywhere"
    on another; `manipulability_scale` relates an arm to the Panda.
    """
    lower = np.where(np.isfinite(chain.lower_limits), chain.lower_limits, -np.pi)
    upper = np.where(np.isfinite(chain.upper_limits), chain.upper_limits, np.pi)
    q = np.random.default_rng(seed).uniform(lower, upper, (samples, chain.dof)).astype(np.float32)
    jac = np.asarray(jax.jit(jax.vmap(lambda x: jacobian(chain, x)))(q), np.float64)  # [samples, 6, dof]
    rows = jac if chain.dof >= 6 else np.swapaxes(jac, -1, -2)
    gram = rows @ np.swapaxes(rows, -1, -2)
    return float(np.median(np.sqrt(np.maximum(np.linalg.det(gram), 0.0))))


def manipulability_scale(chain: KinematicChain) -> float:
    """The arm's typical manipulability relative to the Panda's, to 2 significant digits (the
    Panda: 1.0): what `ManipulabilityCost` multiplies its threshold by for this arm
    (experiments/add_robot.py writes it into robot.json as "manipulability_scale")."""
    return float(f"{typical_manipulability(chain) / PANDA_TYPICAL_MANIPULABILITY:.2g}")
