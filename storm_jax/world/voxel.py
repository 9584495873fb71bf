"""A voxel signed distance field from a point cloud, queried with trilinear interpolation in JAX.

    sdf = voxel_sdf_from_points(points [N, 3], origin=(x0, y0, z0), shape=(nx, ny, nz), voxel_size=0.02)
    d = query_sdf(sdf, query_points [..., 3])      # [...] metres, < 0 inside occupied space

Build (host, numpy/scipy, once per cloud): voxels holding a point are occupied; optionally the
enclosed cavities are filled (a surface scan of a closed object becomes solid). The Euclidean
distance transform of the free space (distance to the nearest occupied voxel centre) and of the
occupied space give the signed field, shifted by half a voxel so that its zero level lies on the
occupied voxels' boundary. Query (JAX): trilinear interpolation of the grid; outside the grid,
the value at the clamped point plus the distance to the grid box (an upper bound that keeps far
points far).
"""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class VoxelSDF:
    """Signed distances at voxel centres: values [nx, ny, nz]; centre of voxel (0,0,0) at origin [3]."""

    values: jnp.ndarray  # [nx, ny, nz] metres
    origin: jnp.ndarray  # [3]
    voxel_size: jnp.ndarray  # []


def voxel_sdf_from_points(points, origin, shape, voxel_size: float, *, fill_interior: bool = True) -> VoxelSDF:
    """The VoxelSDF of a point cloud [N, 3] (world frame) on a grid (see the module docstring).

    Points outside the grid are ignored. Raises if none lies inside.
    """
    from scipy import ndimage

    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise ValueError(f"points must be a finite [N, 3] array, got shape {points.shape}")
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or min(shape) < 2:
        raise ValueError(f"shape must be 3 sizes >= 2, got {shape}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    origin = np.asarray(origin, np.float64)
    index = np.round((points - origin) / voxel_size).astype(np.int64)
    inside = np.all((index >= 0) & (index < np.asarray(shape)), axis=1)
    if not inside.any():
        raise ValueError("no point of the cloud lies inside the grid")
    occupied = np.zeros(shape, bool)
    occupied[tuple(index[inside].T)] = True
    if fill_interior:
        occupied = ndimage.binary_fill_holes(occupied)
    free = ~occupied
    # EDT: distance (in voxels) of every nonzero voxel to the nearest zero voxel.
    outside = ndimage.distance_transform_edt(free) if occupied.any() else np.full(shape, np.inf)
    depth = ndimage.distance_transform_edt(occupied) if free.any() else np.full(shape, np.inf)
    # Half a voxel: centre-to-centre distances overestimate the distance to the voxel boundary.
    signed = np.where(free, outside - 0.5, -(depth - 0.5)) * voxel_size
    return VoxelSDF(values=jnp.asarray(signed, jnp.float32), origin=jnp.asarray(origin, jnp.float32),
                    voxel_size=jnp.asarray(voxel_size, jnp.float32))


def query_sdf(sdf: VoxelSDF, points: jnp.ndarray) -> jnp.ndarray:
    """Trilinearly interpolated signed distance [...] at points [..., 3]."""
    points = jnp.asarray(points, jnp.float32)
    shape = jnp.asarray(sdf.values.shape, jnp.float32)
    grid = (points - sdf.origin) / sdf.voxel_size
    clamped = jnp.clip(grid, 0.0, shape - 1.0)
    beyond = jnp.sqrt((((grid - clamped) * sdf.voxel_size) ** 2).sum(-1) + 1e-12) * jnp.any(grid != clamped, -1)
    low = jnp.clip(jnp.floor(clamped), 0.0, shape - 2.0)
    frac = clamped - low
    i0 = low.astype(jnp.int32)
    value = 0.0
    for corner in range(8):  # static: the 8 corners of the cell
        bits = jnp.asarray([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1], jnp.int32)
        idx = i0 + bits
        weight = jnp.prod(jnp.where(bits == 1, frac, 1.0 - frac), -1)
        value = value + weight * sdf.values[idx[..., 0], idx[..., 1], idx[..., 2]]
    return value + beyond
