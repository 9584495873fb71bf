"""A world of primitive obstacles as a fixed-size pytree, and exact signed distances to it.

    world = make_world(spheres=[(x, y, z, r)], boxes=[dict(center=..., half_size=..., quaternion=...)],
                       capsules=[(ax, ay, az, bx, by, bz, r)], table_height=0.0)
    sd = world_signed_distance(world, points)    # [...] for points [..., 3]; < 0 inside

Every shape kind has a fixed maximum count (padding + a mask), so worlds with different obstacles
have the same shapes and dtypes: a new world is new *data* for a jitted function, never a
recompile. The signed distance is exact per shape; for the union it is the minimum over shapes.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.validation import check_int, finite_in_float32

# Stand-in for "no obstacle": large but finite, so hinge costs and gradients stay NaN-free.
FAR = 1.0e3


@struct.dataclass
class PrimitiveWorld:
    """Obstacles in the robot base frame. Shapes: S spheres, B boxes, C capsules (max counts)."""

    sphere_centres: jnp.ndarray  # [S, 3]
    sphere_radii: jnp.ndarray  # [S]
    sphere_mask: jnp.ndarray  # [S] bool
    box_centres: jnp.ndarray  # [B, 3]
    box_half_sizes: jnp.ndarray  # [B, 3]
    box_rotations: jnp.ndarray  # [B, 3, 3] box frame -> world
    box_mask: jnp.ndarray  # [B] bool
    capsule_starts: jnp.ndarray  # [C, 3]
    capsule_ends: jnp.ndarray  # [C, 3]
    capsule_radii: jnp.ndarray  # [C]
    capsule_mask: jnp.ndarray  # [C] bool
    table_height: jnp.ndarray  # [] z of the table top: everything below is inside
    table_enabled: jnp.ndarray  # [] bool


def _quaternion_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _rows(name: str, values, size: int, maximum: int) -> np.ndarray:
    rows = np.zeros((maximum, size))
    values = list(values)
    if len(values) > maximum:
        raise ValueError(f"{len(values)} {name} exceed the world's maximum of {maximum}: raise max_{name}")
    for i, row in enumerate(values):
        row = np.asarray(row, np.float64).reshape(-1)
        if row.shape != (size,) or not finite_in_float32(row):
            raise ValueError(f"{name}[{i}] must be {size} finite numbers, got {row.tolist()}")
        rows[i] = row
    return rows


def make_world(spheres=(), boxes=(), capsules=(), table_height: float | None = None, *,
               max_spheres: int = 8, max_boxes: int = 8, max_capsules: int = 4) -> PrimitiveWorld:
    """A checked, padded PrimitiveWorld (float32).

    spheres: (x, y, z, radius) rows; capsules: (ax, ay, az, bx, by, bz, radius) rows (segment a-b);
    boxes: dicts with center [3], half_size [3] and optional quaternion (w, x, y, z) or rotation
    [3, 3], or rows (cx, cy, cz, hx, hy, hz); table_height: a half-space z < table_height, or None.
    Keep max_* equal across the worlds one jitted function sees (they set the array shapes).
    """
    for name, value in (("max_spheres", max_spheres), ("max_boxes", max_boxes), ("max_capsules", max_capsules)):
        check_int(name, value, 0)
    sphere_rows = _rows("spheres", spheres, 4, max_spheres)
    capsule_rows = _rows("capsules", capsules, 7, max_capsules)
    boxes = list(boxes)
    if len(boxes) > max_boxes:
        raise ValueError(f"{len(boxes)} boxes exceed the world's maximum of {max_boxes}: raise max_boxes")
    box_centres, box_half, box_rot = np.zeros((max_boxes, 3)), np.ones((max_boxes, 3)), np.tile(np.eye(3), (max_boxes, 1, 1))
    for i, box in enumerate(boxes):
        if not isinstance(box, dict):
            row = np.asarray(box, np.float64).reshape(-1)
            box = dict(center=row[:3], half_size=row[3:6], quaternion=row[6:10] if row.size == 10 else None)
            if row.size not in (6, 10):
                raise ValueError(f"boxes[{i}] as a row must have 6 or 10 numbers, got {row.size}")
        centre, half = np.asarray(box["center"], np.float64), np.asarray(box["half_size"], np.float64)
        if centre.shape != (3,) or half.shape != (3,) or not (finite_in_float32([centre, half]) and np.all(half > 0)):
            raise ValueError(f"boxes[{i}] needs a finite center [3] and half_size [3] > 0, got {box}")
        rotation = np.eye(3)
        if box.get("rotation") is not None:
            rotation = np.asarray(box["rotation"], np.float64)
            if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4):
                raise ValueError(f"boxes[{i}].rotation must be a 3x3 rotation matrix")
        elif box.get("quaternion") is not None:
            q = np.asarray(box["quaternion"], np.float64)
            if q.shape != (4,) or not np.linalg.norm(q) > 0:
                raise ValueError(f"boxes[{i}].quaternion must be (w, x, y, z), got {q}")
            rotation = _quaternion_matrix(q)
        box_centres[i], box_half[i], box_rot[i] = centre, half, rotation
    if np.any(sphere_rows[: len(list(spheres)), 3] <= 0) or np.any(capsule_rows[: len(list(capsules)), 6] <= 0):
        raise ValueError("sphere and capsule radii must be > 0")
    if table_height is not None and not finite_in_float32(float(table_height)):
        raise ValueError(f"table_height must be finite or None, got {table_height!r}")

    def mask(count, maximum):
        return jnp.asarray(np.arange(maximum) < count)

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return PrimitiveWorld(
        sphere_centres=f32(sphere_rows[:, :3]), sphere_radii=f32(np.maximum(sphere_rows[:, 3], 1e-3)),
        sphere_mask=mask(len(list(spheres)), max_spheres),
        box_centres=f32(box_centres), box_half_sizes=f32(box_half), box_rotations=f32(box_rot),
        box_mask=mask(len(boxes), max_boxes),
        capsule_starts=f32(capsule_rows[:, :3]), capsule_ends=f32(capsule_rows[:, 3:6]),
        capsule_radii=f32(np.maximum(capsule_rows[:, 6], 1e-3)), capsule_mask=mask(len(list(capsules)), max_capsules),
        table_height=f32(0.0 if table_height is None else table_height),
        table_enabled=jnp.asarray(table_height is not None))


# The distance functions work on coordinate planes x, y, z (each [...]) with a static loop over
# the shapes (counts are small and static): on the CPU much faster than [..., K, 3] arrays with a
# trailing axis of 3 (docs/decisions.md). `world_signed_distance_xyz` keeps a running minimum (no stacked
# [..., K] intermediate), so XLA fuses a whole world query into one loop.


def _planes(points):
    points = jnp.asarray(points, jnp.float32)
    return points[..., 0], points[..., 1], points[..., 2]


def _sphere_distances(x, y, z, centres, radii):
    return [jnp.sqrt((x - centres[k, 0]) ** 2 + (y - centres[k, 1]) ** 2 + (z - centres[k, 2]) ** 2 + 1e-12)
            - radii[k] for k in range(centres.shape[0])]


def _box_distances(x, y, z, centres, half_sizes, rotations):
    out = []
    for k in range(centres.shape[0]):
        dx, dy, dz = x - centres[k, 0], y - centres[k, 1], z - centres[k, 2]
        r = rotations[k]
        q = [jnp.abs(dx * r[0, i] + dy * r[1, i] + dz * r[2, i]) - half_sizes[k, i] for i in range(3)]
        largest = jnp.maximum(jnp.maximum(q[0], q[1]), q[2])
        outside = jnp.sqrt(sum(jnp.maximum(v, 0.0) ** 2 for v in q) + 1e-12) * (largest > 0)
        out.append(outside + jnp.minimum(largest, 0.0))
    return out


def _capsule_distances(x, y, z, starts, ends, radii):
    out = []
    for k in range(starts.shape[0]):
        ax, ay, az = (ends[k, i] - starts[k, i] for i in range(3))
        dx, dy, dz = x - starts[k, 0], y - starts[k, 1], z - starts[k, 2]
        t = jnp.clip((dx * ax + dy * ay + dz * az) / jnp.maximum(ax * ax + ay * ay + az * az, 1e-12), 0.0, 1.0)
        out.append(jnp.sqrt((dx - t * ax) ** 2 + (dy - t * ay) ** 2 + (dz - t * az) ** 2 + 1e-12) - radii[k])
    return out


def world_signed_distance_xyz(world: PrimitiveWorld, x, y, z) -> jnp.ndarray:
    """Signed distance [...] of the points (x, y, z) (coordinate planes, each [...]) to the union
    of the world's obstacles (FAR where there are none)."""
    distance = jnp.where(world.table_enabled, z - world.table_height, FAR)
    parts = ((world.sphere_mask, _sphere_distances(x, y, z, world.sphere_centres, world.sphere_radii)),
             (world.box_mask, _box_distances(x, y, z, world.box_centres, world.box_half_sizes, world.box_rotations)),
             (world.capsule_mask, _capsule_distances(x, y, z, world.capsule_starts, world.capsule_ends,
                                                     world.capsule_radii)))
    for mask, distances in parts:
        for k, value in enumerate(distances):
            distance = jnp.minimum(distance, jnp.where(mask[k], value, FAR))
    return jnp.minimum(distance, FAR)


def world_signed_distance(world: PrimitiveWorld, points: jnp.ndarray) -> jnp.ndarray:
    """Signed distance [...] of points [..., 3] to the union of the world's obstacles (FAR if none)."""
    return world_signed_distance_xyz(world, *_planes(points))
