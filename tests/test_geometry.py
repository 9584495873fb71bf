"""Tests for storm_jax.geometry against scipy.spatial.transform.Rotation (float64) and numpy.

Ours is (w, x, y, z) and float32; scipy's quaternions are (x, y, z, w). Tolerances: 1e-6 for
matrix entries, 1e-5 for quaternion components and angles (float32 epsilon is 1.2e-7; the
branchy quaternion formula divides by sqrt of a pivot >= 1, so errors stay O(eps)). Near pi the
angle is recovered from sin (the skew part, entries of size ~1e-3) and cos, so 1e-5 rad is still
reachable there: the atan2 form is what makes that possible (arccos would lose ~sqrt(eps)).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from storm_jax.geometry import (
    axis_angle_from,
    quaternion_distance,
    matrix_to_quaternion,
    quaternion_to_matrix,
    relative_rotation,
    rotation_angle,
    storm_orientation_error,
)


def wxyz_to_xyzw(q):
    q = np.asarray(q)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


def xyzw_to_wxyz(q):
    q = np.asarray(q)
    return np.concatenate([q[..., 3:], q[..., :3]], -1)


def random_quaternions(n, seed):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def test_quaternion_to_matrix_matches_scipy():
    q = random_quaternions(200, 0)
    ours = np.asarray(quaternion_to_matrix(jnp.asarray(q, jnp.float32)))
    ref = Rotation.from_quat(wxyz_to_xyzw(q)).as_matrix()
    assert ours.shape == (200, 3, 3)
    np.testing.assert_allclose(ours, ref, atol=1e-6)
    # q and -q are the same rotation
    np.testing.assert_allclose(np.asarray(quaternion_to_matrix(jnp.asarray(-q, jnp.float32))), ref, atol=1e-6)


def test_quaternion_to_matrix_known_values():
    np.testing.assert_allclose(quaternion_to_matrix(jnp.array([1.0, 0, 0, 0])), np.eye(3), atol=0)
    # 90 degrees about z: x -> y
    c = np.sqrt(0.5)
    r = np.asarray(quaternion_to_matrix(jnp.array([c, 0, 0, c], jnp.float32)))
    np.testing.assert_allclose(r, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)


def canonical(q):
    """Sign convention w >= 0 (w = 0 ties are compared up to sign by the caller)."""
    q = np.asarray(q, np.float64)
    return np.where(q[..., :1] < 0, -q, q)


def assert_same_quaternion(ours, ref, atol):
    ours, ref = np.asarray(ours, np.float64), canonical(ref)
    # for w ~ 0 either sign is correct: compare up to sign there
    close = np.minimum(np.abs(ours - ref).max(-1), np.abs(ours + ref).max(-1))
    exact = np.abs(ours - ref).max(-1)
    tie = np.abs(ref[..., 0]) < 1e-4
    assert np.all(np.where(tie, close, exact) < atol), np.where(tie, close, exact).max()


def test_matrix_to_quaternion_random_matches_scipy():
    q = random_quaternions(500, 1)
    matrices = Rotation.from_quat(wxyz_to_xyzw(q)).as_matrix()
    ours = np.asarray(matrix_to_quaternion(jnp.asarray(matrices, jnp.float32)))
    assert ours.shape == (500, 4)
    assert np.all(ours[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=-1), 1.0, atol=1e-6)
    assert_same_quaternion(ours, q, 1e-5)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("angle", [np.pi, np.pi - 1e-3, np.pi - 0.05, -(np.pi - 1e-3), 1e-4, 0.0])
def test_matrix_to_quaternion_near_pi_each_axis(axis, angle):
    """Near pi the trace is ~ -1 and w ~ 0: the formula must pivot on x, y or z."""
    rotvec = np.zeros(3)
    rotvec[axis] = angle
    # tilt the axis slightly too, so the other components are nonzero but small
    tilted = rotvec + 1e-3 * np.roll(np.array([0.0, 1.0, -2.0]), axis) * np.sign(angle if angle else 1.0)
    for vec in (rotvec, tilted):
        rotation = Rotation.from_rotvec(vec)
        ours = np.asarray(matrix_to_quaternion(jnp.asarray(rotation.as_matrix(), jnp.float32)))
        assert ours[0] >= 0
        assert_same_quaternion(ours, xyzw_to_wxyz(rotation.as_quat()), 1e-5)
        # round trip back to the matrix
        back = np.asarray(quaternion_to_matrix(jnp.asarray(ours)))
        np.testing.assert_allclose(back, rotation.as_matrix(), atol=2e-6)


def test_matrix_to_quaternion_round_trip():
    q = canonical(random_quaternions(300, 2)).astype(np.float32)
    back = np.asarray(matrix_to_quaternion(quaternion_to_matrix(jnp.asarray(q))))
    assert_same_quaternion(back, q, 1e-5)


def test_matrix_to_quaternion_jit_batched():
    q = random_quaternions(16, 3).reshape(4, 4, 4)
    matrices = Rotation.from_quat(wxyz_to_xyzw(q.reshape(-1, 4))).as_matrix().reshape(4, 4, 3, 3)
    ours = np.asarray(jax.jit(matrix_to_quaternion)(jnp.asarray(matrices, jnp.float32)))
    assert ours.shape == (4, 4, 4)
    assert_same_quaternion(ours.reshape(-1, 4), q.reshape(-1, 4), 1e-5)


def test_rotation_angle_matches_scipy():
    rng = np.random.default_rng(4)
    rotations = Rotation.random(300, random_state=5)
    angles = [0.0, 1e-6, 1e-4, 1e-2, 0.3, 1.0, 2.0, 3.0, np.pi - 1e-2, np.pi - 1e-4, np.pi]
    axes = rng.normal(size=(len(angles), 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    special = Rotation.from_rotvec(axes * np.asarray(angles)[:, None])
    for rot, atol in ((rotations, 1e-5), (special, 1e-5)):
        ours = np.asarray(rotation_angle(jnp.asarray(rot.as_matrix(), jnp.float32)))
        np.testing.assert_allclose(ours, rot.magnitude(), atol=atol)
    ours = np.asarray(rotation_angle(jnp.asarray(special.as_matrix(), jnp.float32)))
    assert np.all(ours >= 0) and np.all(ours <= np.pi + 1e-6)
    assert ours[0] == 0.0


def test_relative_rotation_is_goal_transpose_times_rotation():
    a, b = Rotation.random(2, random_state=6)
    ours = np.asarray(relative_rotation(jnp.asarray(a.as_matrix(), jnp.float32), jnp.asarray(b.as_matrix(), jnp.float32)))
    np.testing.assert_allclose(ours, a.as_matrix().T @ b.as_matrix(), atol=1e-6)


def test_storm_orientation_error_matches_numpy():
    rotations = Rotation.random(50, random_state=7).as_matrix()
    ours = np.asarray(storm_orientation_error(jnp.asarray(rotations, jnp.float32)))
    # norm of the row norms of (I - R) == its Frobenius norm; for a rotation of angle a this is
    # sqrt(trace((I - R)^T (I - R))) = sqrt(6 - 2 trace R) = 2 sqrt(2) sin(a / 2)
    diff = np.eye(3) - rotations
    row_norms = np.sqrt((diff**2).sum(-1))
    ref = np.sqrt((row_norms**2).sum(-1))
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    angles = Rotation.from_matrix(rotations).magnitude()
    np.testing.assert_allclose(ours, 2 * np.sqrt(2) * np.sin(angles / 2), atol=1e-5)
    assert storm_orientation_error(jnp.eye(3)) == 0.0


def test_axis_angle_and_quaternion_distance_against_scipy():
    rotations = Rotation.random(50, random_state=3)
    axis, direction = np.array([0.0, 0.0, 1.0]), np.array([0.6, 0.0, -0.8])
    expected = np.arccos(np.clip(rotations.apply(axis) @ direction, -1, 1))
    np.testing.assert_allclose(axis_angle_from(jnp.asarray(rotations.as_matrix(), jnp.float32), axis, direction),
                               expected, atol=2e-3)  # float32 arccos near 0 / pi
    other = Rotation.random(50, random_state=4)
    first = np.roll(rotations.as_quat(), 1, axis=-1)  # scipy (x, y, z, w) -> (w, x, y, z)
    second = np.roll(other.as_quat(), 1, axis=-1)
    distance = np.asarray(quaternion_distance(jnp.asarray(first, jnp.float32), jnp.asarray(second, jnp.float32)))
    angle = (rotations.inv() * other).magnitude()  # the rotation angle between them
    np.testing.assert_allclose(distance, 2 * np.sin(angle / 4), atol=1e-5)  # chord of half the angle
    np.testing.assert_allclose(quaternion_distance(jnp.asarray(first), -jnp.asarray(first)), 0.0, atol=1e-6)
