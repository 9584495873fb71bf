"""Rotations and pose errors shared by the costs and the evaluation metrics.

Quaternions are (w, x, y, z), MuJoCo's order.
"""

from __future__ import annotations

import jax.numpy as jnp

from storm_jax.robot.kinematics import matmul3


def quaternion_to_matrix(quaternion: jnp.ndarray) -> jnp.ndarray:
    """[..., 4] unit quaternions (w, x, y, z) -> [..., 3, 3] rotation matrices."""
    w, x, y, z = (quaternion[..., i] for i in range(4))
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def matrix_to_quaternion(rotation: jnp.ndarray) -> jnp.ndarray:
    """[..., 3, 3] rotation matrices -> [..., 4] unit quaternions (w, x, y, z), w >= 0.

    Picks, per matrix, the best-conditioned of the four standard formulas.
    """
    m = rotation
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    candidates = jnp.stack([
        jnp.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        jnp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        jnp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        jnp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
    ], axis=-2)  # [..., 4, 4]; row i is 4 * q_i * q
    pivots = jnp.stack([1 + trace, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    best = jnp.argmax(pivots, axis=-1)
    quaternion = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    quaternion = quaternion / jnp.linalg.norm(quaternion, axis=-1, keepdims=True)
    return jnp.where(quaternion[..., :1] < 0, -quaternion, quaternion)


def relative_rotation(goal_rotation: jnp.ndarray, rotation: jnp.ndarray) -> jnp.ndarray:
    """R_goal^T R: the rotation expressed in the goal frame."""
    return matmul3(jnp.swapaxes(goal_rotation, -1, -2), rotation)


def rotation_angle(relative: jnp.ndarray) -> jnp.ndarray:
    """Geodesic angle [rad] of rotation matrices [..., 3, 3], accurate near 0 and pi (atan2 form)."""
    trace = relative[..., 0, 0] + relative[..., 1, 1] + relative[..., 2, 2]
    skew = jnp.stack([relative[..., 2, 1] - relative[..., 1, 2], relative[..., 0, 2] - relative[..., 2, 0],
                      relative[..., 1, 0] - relative[..., 0, 1]], -1)
    return jnp.arctan2(0.5 * jnp.linalg.norm(skew, axis=-1), 0.5 * (trace - 1.0))


def storm_orientation_error(relative: jnp.ndarray) -> jnp.ndarray:
    """STORM's orientation error: the norm of the row norms of (I - R_goal^T R), [...]."""
    difference = jnp.eye(3, dtype=relative.dtype) - relative
    return jnp.linalg.norm(jnp.linalg.norm(difference, axis=-1), axis=-1)


def axis_angle_from(rotation: jnp.ndarray, axis, direction) -> jnp.ndarray:
    """[...] angle [rad] between a body axis [3] (in the frame of `rotation` [..., 3, 3]) turned into
    the world, R axis, and a world direction [3]; both unit vectors."""
    world_axis = (rotation * jnp.asarray(axis, rotation.dtype)).sum(-1)  # R @ axis
    cosine = (world_axis * jnp.asarray(direction, rotation.dtype)).sum(-1)
    return jnp.arccos(jnp.clip(cosine, -1.0, 1.0))


def quaternion_distance(first: jnp.ndarray, second: jnp.ndarray) -> jnp.ndarray:
    """[...] min(||q1 - q2||, ||q1 + q2||) of unit quaternions [..., 4] (q and -q are one rotation):
    ~ half the rotation angle between them for small angles; 1 = 100 % is a half turn."""
    return jnp.minimum(jnp.linalg.norm(first - second, axis=-1), jnp.linalg.norm(first + second, axis=-1))
