"""A voxel signed distance field from a point cloud, queried with trilinear interpolation in JAX.

    sdf = voxel_sdf_from_points(points [N, 3], origin=(x0, y0, z0), shape=(nx, ny, nz), voxel_size=0.02)
    grid = VoxelGrid(origin=(x0, y0, z0), shape=(nx, ny, nz), voxel_size=0.02)
    sdf = voxel_sdf_from_cloud(points [N, 3], valid [N], grid)    # the same field, jittable
    d = query_sdf(sdf, query_points [..., 3])      # [...] metres, < 0 inside occupied space
    d = query_sdf(sdf, query_points, cell_corners(sdf))   # the same, one gather per point (many queries)

Two builders of the same field. `voxel_sdf_from_points` (host, numpy/scipy, once per cloud):
voxels holding a point are occupied; optionally the enclosed cavities are filled (a surface scan
of a closed object becomes solid). `voxel_sdf_from_cloud` (JAX, jit/vmap-able): the same occupancy
from a fixed-size masked cloud, so a new cloud every perception update is new data, never a
recompile; it does not fill cavities (a flood fill has no fixed-cost form). Both: the Euclidean
distance transform of the free space (distance to the nearest occupied voxel centre) and of the
occupied space give the signed field, shifted by half a voxel so that its zero level lies on the
occupied voxels' boundary. Query (JAX): trilinear interpolation of the grid; outside the grid,
the value at the clamped point plus the distance to the grid box (an upper bound that keeps far
points far).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.validation import check_finite, check_int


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


def cell_corners(sdf: VoxelSDF) -> jnp.ndarray:
    """[(nx-1)(ny-1)(nz-1), 8]: for every grid cell (flat index (i * (ny-1) + j) * (nz-1) + k) the
    values at its 8 corners, corner c at offset ((c >> 2) & 1, (c >> 1) & 1, c & 1). Lets
    `query_sdf` read a cell with one gather of 8 adjacent floats instead of 8 scattered ones;
    build it once per SDF (it is 8x the grid) and pass it to every query of that SDF."""
    v = sdf.values
    nx, ny, nz = v.shape
    corners = [v[a:a + nx - 1, b:b + ny - 1, c:c + nz - 1] for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    return jnp.stack(corners, -1).reshape(-1, 8)


def query_sdf(sdf: VoxelSDF, points: jnp.ndarray, corners: jnp.ndarray | None = None) -> jnp.ndarray:
    """Trilinearly interpolated signed distance [...] at points [..., 3].

    corners: `cell_corners(sdf)`, or None to read the 8 corners from the grid (8 gathers per
    point, each from a flat index). With the table, one gather per point, which makes the
    controller's voxel cost faster (docs/decisions.md).
    """
    points = jnp.asarray(points, jnp.float32)
    nx, ny, nz = sdf.values.shape
    shape = jnp.asarray(sdf.values.shape, jnp.float32)
    grid = (points - sdf.origin) / sdf.voxel_size
    clamped = jnp.clip(grid, 0.0, shape - 1.0)
    beyond = jnp.sqrt((((grid - clamped) * sdf.voxel_size) ** 2).sum(-1) + 1e-12) * jnp.any(grid != clamped, -1)
    low = jnp.clip(jnp.floor(clamped), 0.0, shape - 2.0)
    frac = clamped - low
    i = low.astype(jnp.int32)
    if corners is None:
        base = (i[..., 0] * ny + i[..., 1]) * nz + i[..., 2]
        flat = sdf.values.reshape(-1)
        offsets = [a * ny * nz + b * nz + c for a in (0, 1) for b in (0, 1) for c in (0, 1)]
        value = [jnp.take(flat, base + o, mode="clip") for o in offsets]
    else:
        if tuple(jnp.shape(corners)) != ((nx - 1) * (ny - 1) * (nz - 1), 8):
            raise ValueError(f"corners must be cell_corners(sdf) [{(nx - 1) * (ny - 1) * (nz - 1)}, 8], got shape "
                             f"{tuple(jnp.shape(corners))}")
        cell = (i[..., 0] * (ny - 1) + i[..., 1]) * (nz - 1) + i[..., 2]
        table = jnp.take(corners, cell, axis=0, mode="clip")  # [..., 8]
        value = [table[..., c] for c in range(8)]
    fx, fy, fz = frac[..., 0], frac[..., 1], frac[..., 2]
    along_z = [value[2 * k] + fz * (value[2 * k + 1] - value[2 * k]) for k in range(4)]  # (x, y) = 00, 01, 10, 11
    along_y = [along_z[0] + fy * (along_z[1] - along_z[0]), along_z[2] + fy * (along_z[3] - along_z[2])]
    return along_y[0] + fx * (along_y[1] - along_y[0]) + beyond


@dataclasses.dataclass(frozen=True)
class VoxelGrid:
    """A fixed voxel grid (static: its shape sets the array shapes of every SDF built on it).

    origin [3]: the centre of voxel (0, 0, 0) in the robot base frame [m]; shape (nx, ny, nz), each
    >= 2; voxel_size [m].
    """

    origin: tuple[float, float, float]
    shape: tuple[int, int, int]
    voxel_size: float

    def __post_init__(self):
        origin = check_finite("VoxelGrid.origin", self.origin, 3)
        shape = tuple(self.shape) if isinstance(self.shape, (tuple, list)) else ()
        if len(shape) != 3:
            raise ValueError(f"VoxelGrid.shape must be 3 integers >= 2, got {self.shape!r}")
        shape = tuple(check_int("VoxelGrid.shape entries", n, 2) for n in shape)
        size = self.voxel_size
        if isinstance(size, bool) or not isinstance(size, (int, float)) or not (math.isfinite(size) and size > 0):
            raise ValueError(f"VoxelGrid.voxel_size must be a finite number > 0, got {size!r}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "voxel_size", float(size))

    @property
    def upper(self) -> tuple[float, float, float]:
        """The centre of the last voxel [3] (the grid spans origin..upper, plus half a voxel around)."""
        return tuple(o + (n - 1) * self.voxel_size for o, n in zip(self.origin, self.shape))

    def empty_sdf(self) -> VoxelSDF:
        """The SDF of a grid with nothing in it (every value `voxel_sdf_from_cloud` gives an empty
        cloud): the placeholder a task's parameters start with before the first perception update."""
        return VoxelSDF(values=jnp.full(self.shape, _empty_distance(self), jnp.float32),
                        origin=jnp.asarray(self.origin, jnp.float32),
                        voxel_size=jnp.asarray(self.voxel_size, jnp.float32))


def _empty_distance(grid: VoxelGrid) -> float:
    # "nothing occupied": the grid's diagonal, finite (no inf reaches a cost or a gradient) and
    # farther than any voxel of a non-empty grid is from its nearest occupied voxel
    return float(np.linalg.norm(grid.shape) * grid.voxel_size)


# Squared distance [voxels^2] that stands for "no voxel of the set in this row": larger than any
# real squared distance on a grid of up to 10^4 voxels a side, exact in float32 sums.
_NONE = 1.0e9


def _row_distance_squared(members: jnp.ndarray, axis: int) -> jnp.ndarray:
    """Squared distance [voxels^2] along `axis` from each voxel to the nearest member of its row.

    O(n) per row: the index of the nearest member on either side comes from a running max / min.
    """
    members = jnp.moveaxis(members, axis, 0)
    n = members.shape[0]
    index = jnp.arange(n, dtype=jnp.float32).reshape((n,) + (1,) * (members.ndim - 1))
    left = jax.lax.cummax(jnp.where(members, index, -_NONE), axis=0)
    right = jax.lax.cummin(jnp.where(members, index, _NONE), axis=0, reverse=True)
    gap = jnp.minimum(index - left, right - index)
    return jnp.moveaxis(jnp.minimum(gap * gap, _NONE), 0, axis)


def _lower_envelope(squared: jnp.ndarray, axis: int) -> jnp.ndarray:
    """d(x) = min_i squared(i) + (x - i)^2 along `axis`: one separable pass of the exact EDT.

    Brute force over the row's n sources, unrolled: n element-wise min-adds over the whole grid
    (n^4 work for an n^3 grid), which XLA fuses into one loop: faster on the CPU than a fori_loop
    or a [.., n, n] broadcast-and-reduce (docs/decisions.md).
    """
    squared = jnp.moveaxis(squared, axis, 0)
    n = squared.shape[0]
    x = jnp.arange(n, dtype=jnp.float32).reshape((n,) + (1,) * (squared.ndim - 1))
    best = None
    for source in range(n):  # static
        candidate = squared[source][None] + (x - source) ** 2
        best = candidate if best is None else jnp.minimum(best, candidate)
    return jnp.moveaxis(best, 0, axis)


def squared_distance_transform(members: jnp.ndarray) -> jnp.ndarray:
    """Exact squared Euclidean distance [voxels^2] of every voxel to the nearest True voxel of
    `members` [..., nx, ny, nz] bool (0 on members; >= 1e9 where there is none); jittable.

    Separable (Saito-Toriwaki): the 1-D distance along x, then the lower envelope of parabolas
    along y and along z. The last three axes are the grid; leading axes are batched.
    """
    squared = _row_distance_squared(members, -3)
    return _lower_envelope(_lower_envelope(squared, -2), -1)


def occupancy_from_cloud(points: jnp.ndarray, valid: jnp.ndarray, grid: VoxelGrid) -> jnp.ndarray:
    """[nx, ny, nz] bool: the voxels holding at least one valid point of `points` [N, 3] (the
    nearest voxel centre, as `voxel_sdf_from_points` rounds); points outside the grid are dropped."""
    index = jnp.round((points - jnp.asarray(grid.origin, jnp.float32)) / grid.voxel_size).astype(jnp.int32)
    shape = jnp.asarray(grid.shape, jnp.int32)
    inside = valid & jnp.all((index >= 0) & (index < shape), axis=-1)
    flat = (index[:, 0] * grid.shape[1] + index[:, 1]) * grid.shape[2] + index[:, 2]
    count = grid.shape[0] * grid.shape[1] * grid.shape[2]
    flat = jnp.where(inside, flat, count)  # out of range: dropped by the scatter
    occupied = jnp.zeros(count, bool).at[flat].set(True, mode="drop")
    return occupied.reshape(grid.shape)


def check_cloud(points, valid) -> None:
    """Shapes and dtypes of a masked cloud: points [N, 3] floating point, valid [N] bool. Checks
    shapes only (they are static), so it raises before tracing and inside a trace alike."""
    if jnp.ndim(points) != 2 or jnp.shape(points)[1] != 3:
        raise ValueError(f"points must be [N, 3], got shape {tuple(jnp.shape(points))}")
    if not jnp.issubdtype(jnp.result_type(points), jnp.floating):
        raise TypeError(f"points must be floating point, got dtype {jnp.result_type(points)}")
    if tuple(jnp.shape(valid)) != (jnp.shape(points)[0],):
        raise ValueError(f"valid must be [N] = [{jnp.shape(points)[0]}] (one flag per point), got shape "
                         f"{tuple(jnp.shape(valid))}")
    if jnp.result_type(valid) != jnp.bool_:
        raise TypeError(f"valid must be bool, got dtype {jnp.result_type(valid)}")


def voxel_sdf_from_cloud(points: jnp.ndarray, valid: jnp.ndarray, grid: VoxelGrid) -> VoxelSDF:
    """The VoxelSDF [grid.shape] of the valid points of a fixed-size cloud, jittable (see the
    module docstring): equal to `voxel_sdf_from_points(points[valid], ..., fill_interior=False)`
    to float32 rounding. An empty cloud (no valid point in the grid) gives `grid.empty_sdf()`.

    points: [N, 3] in the grid's frame (the robot base frame); valid: [N] bool (misses, dropout,
    the robot's own points are False). N, like the grid, is static: a new cloud of the same size
    is new data for a jitted caller, not a recompile.
    """
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    check_cloud(points, valid)
    occupied = occupancy_from_cloud(jnp.asarray(points, jnp.float32), valid, grid)
    squared = squared_distance_transform(jnp.stack([occupied, ~occupied]))  # one batched pass for both
    outside, depth = jnp.sqrt(squared[0]), jnp.sqrt(squared[1])
    # the half-voxel shift of voxel_sdf_from_points: its zero level on the occupied voxels' faces
    signed = jnp.where(occupied, -(depth - 0.5), outside - 0.5) * grid.voxel_size
    empty = _empty_distance(grid)
    signed = jnp.where(occupied.any(), jnp.clip(signed, -empty, empty), empty)  # (all occupied: -empty)
    return VoxelSDF(values=signed.astype(jnp.float32), origin=jnp.asarray(grid.origin, jnp.float32),
                    voxel_size=jnp.asarray(grid.voxel_size, jnp.float32))
