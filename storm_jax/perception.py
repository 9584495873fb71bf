"""Depth cameras, point clouds and robot self-filtering: the sensor side of a world model.

    camera = DepthCamera.looking_at((1.4, 0.0, 0.9), target=(0.4, 0.0, 0.3), width=64, height=48)
    origin, directions = camera.rays()                          # [3], [P, 3] unit, robot base frame
    cloud = cloud_from_ranges(camera, ranges [P], key)          # PointCloud: points [P, 3], valid [P]
    cloud = filter_robot_points(chain, joint_positions, cloud, spheres_file=robot.spheres_file)  # own points -> invalid
    sdf = voxel_sdf_from_cloud(cloud.points, cloud.valid, grid) # storm_jax.world: the world model
    world = world_from_cloud(robot, grid, world, cloud, joint_positions, time_s, tracking=ObstacleTracking())
    update = make_cloud_update(robot, grid, capacity=20_000)    # a real sensor's (N, 3) cloud, base frame
    world = update(world, points, joint_positions, time_s)      # the same world_from_cloud, jitted once

Nothing here needs MuJoCo: the ranges may come from a real depth camera (its z-depth image turned
into ranges along `camera.rays()`) or from MJX ray casting (`storm_jax.sim.perception`, the
simulated camera), or the cloud may come as points from a driver (`cloud_from_points`). Both end in
the one update `world_from_cloud`: the robot's own points removed, the voxel SDF rebuilt and,
with `tracking`, the moving obstacle followed (`track_moving`). Every cloud has the fixed size P = width x height (times the cameras) and a
validity mask, so a new cloud is new data for a jitted loop, never a new shape.

Camera frame: OpenCV's (x right, y down, z forward along the optical axis); pixel (u, v) (column,
row) looks along ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1); pixel index = v * width + u.
"""

from __future__ import annotations

import dataclasses
import fractions
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.validation import check_finite, check_int
from storm_jax.world.model import WorldModel
from storm_jax.world.moving import MovingSpheres, advance_moving
from storm_jax.world.voxel import VoxelGrid, occupancy_from_cloud, voxel_sdf_from_cloud


@dataclasses.dataclass(frozen=True)
class DepthCamera:
    """A pinhole depth camera (static config: its resolution sets the cloud's size).

    width, height: pixels. Intrinsics: fx, fy, cx, cy in pixels, or None each: from `fov_y_deg`
    (the vertical field of view; square pixels, principal point at the image centre).
    position [3] and quaternion (w, x, y, z): the camera frame (OpenCV's, module docstring) in the
    robot base frame. max_range [m]: farther returns are misses (invalid); min_range [m]: nearer
    ones too (a real sensor's blind zone). depth_noise_std [m]: Gaussian noise on each return's
    distance along its ray. dropout: the probability that a pixel returns nothing. rate_hz: frames
    per second (the closed loop updates the world model at this rate).
    """

    width: int = 64
    height: int = 48
    position: tuple[float, float, float] = (1.5, 0.0, 1.0)
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    fov_y_deg: float = 60.0
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    max_range: float = 3.0
    min_range: float = 0.05
    depth_noise_std: float = 0.0
    dropout: float = 0.0
    rate_hz: float = 30.0

    def __post_init__(self):
        owner = "DepthCamera"
        check_int(f"{owner}.width", self.width, 1)
        check_int(f"{owner}.height", self.height, 1)
        object.__setattr__(self, "position", check_finite(f"{owner}.position", self.position, 3))
        quaternion = check_finite(f"{owner}.quaternion", self.quaternion, 4)
        norm = math.sqrt(sum(v * v for v in quaternion))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"{owner}.quaternion must be a unit quaternion (w, x, y, z), got {quaternion} "
                             f"(norm {norm:.4f})")
        object.__setattr__(self, "quaternion", tuple(v / norm for v in quaternion))
        fov = check_finite(f"{owner}.fov_y_deg", self.fov_y_deg)
        if not 0 < fov < 180:
            raise ValueError(f"{owner}.fov_y_deg must be in (0, 180) degrees, got {self.fov_y_deg!r}")
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if value is not None and not check_finite(f"{owner}.{name}", value) > 0:
                raise ValueError(f"{owner}.{name} must be > 0 pixels or None, got {value!r}")
        for name in ("cx", "cy"):
            if getattr(self, name) is not None:
                check_finite(f"{owner}.{name}", getattr(self, name))
        for name in ("max_range", "rate_hz"):
            if not check_finite(f"{owner}.{name}", getattr(self, name)) > 0:
                raise ValueError(f"{owner}.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 <= check_finite(f"{owner}.min_range", self.min_range) < self.max_range:
            raise ValueError(f"{owner}.min_range must be >= 0 and below max_range {self.max_range}, "
                             f"got {self.min_range!r}")
        if not check_finite(f"{owner}.depth_noise_std", self.depth_noise_std) >= 0:
            raise ValueError(f"{owner}.depth_noise_std must be >= 0, got {self.depth_noise_std!r}")
        if not 0 <= check_finite(f"{owner}.dropout", self.dropout) < 1:
            raise ValueError(f"{owner}.dropout must be a probability in [0, 1), got {self.dropout!r}")
        for name in ("fov_y_deg", "max_range", "min_range", "depth_noise_std", "dropout", "rate_hz"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @classmethod
    def looking_at(cls, position, target, up=(0.0, 0.0, 1.0), **fields) -> "DepthCamera":
        """A camera at `position` [3] whose optical axis points at `target` [3], image rows
        running down along -`up` (the base frame's z by default); other fields as the constructor."""
        position = np.asarray(check_finite("DepthCamera.looking_at.position", position, 3))
        forward = np.asarray(check_finite("DepthCamera.looking_at.target", target, 3)) - position
        up = np.asarray(check_finite("DepthCamera.looking_at.up", up, 3))
        right = np.cross(forward, up)
        if np.linalg.norm(forward) < 1e-9 or np.linalg.norm(right) < 1e-9 * np.linalg.norm(forward):
            raise ValueError("DepthCamera.looking_at needs a target away from the position and an `up` that "
                             "is not along the line of sight")
        forward, right = forward / np.linalg.norm(forward), right / np.linalg.norm(right)
        down = np.cross(forward, right)
        rotation = np.stack([right, down, forward], axis=1)  # columns: camera x, y, z in the base frame
        from storm_jax.geometry import matrix_to_quaternion

        with jax.ensure_compile_time_eval():
            quaternion = np.asarray(matrix_to_quaternion(jnp.asarray(rotation, jnp.float32)), np.float64)
        return cls(position=tuple(position), quaternion=tuple(quaternion / np.linalg.norm(quaternion)), **fields)

    @property
    def num_pixels(self) -> int:
        return self.width * self.height

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels, the given ones or those of `fov_y_deg`."""
        focal = 0.5 * self.height / math.tan(math.radians(0.5 * self.fov_y_deg))
        fy = focal if self.fy is None else float(self.fy)
        fx = fy if self.fx is None else float(self.fx)
        cx = 0.5 * self.width if self.cx is None else float(self.cx)
        cy = 0.5 * self.height if self.cy is None else float(self.cy)
        return fx, fy, cx, cy

    @property
    def rotation(self) -> np.ndarray:
        """[3, 3] camera frame -> robot base frame (columns: the camera's x, y, z axes)."""
        from storm_jax.geometry import quaternion_to_matrix

        with jax.ensure_compile_time_eval():  # a constant, also when first asked for inside a trace
            return np.asarray(quaternion_to_matrix(np.asarray(self.quaternion, np.float32)), np.float64)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """(origin [3], directions [P, 3]): the camera centre and each pixel's unit ray, base frame
        (float32 numpy: constants under jit)."""
        fx, fy, cx, cy = self.intrinsics
        v, u = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        local = np.stack([(u.ravel() + 0.5 - cx) / fx, (v.ravel() + 0.5 - cy) / fy, np.ones(u.size)], -1)
        local /= np.linalg.norm(local, axis=-1, keepdims=True)
        return np.asarray(self.position, np.float32), (local @ self.rotation.T).astype(np.float32)


@struct.dataclass
class PointCloud:
    """A fixed-size cloud in the robot base frame: points [P, 3] and valid [P] bool (False: a miss,
    a dropout, out of range or filtered out; such points hold a finite placeholder)."""

    points: jnp.ndarray  # [P, 3] m
    valid: jnp.ndarray  # [P] bool

    @property
    def size(self) -> int:
        return int(self.valid.shape[-1])


def cloud_from_ranges(camera: DepthCamera, ranges: jnp.ndarray, key=None) -> PointCloud:
    """The camera's cloud from per-pixel ranges [P] (distance along each unit ray of
    `camera.rays()`, m; < 0, inf or NaN: no return), with the camera's noise and dropout drawn
    from `key` (a PRNG key; needed when either is on). Invalid points sit at the camera centre."""
    if not isinstance(camera, DepthCamera):
        raise TypeError(f"camera must be a DepthCamera, got {type(camera).__name__}")
    if tuple(jnp.shape(ranges)) != (camera.num_pixels,):
        raise ValueError(f"ranges must be [P] = [{camera.num_pixels}] (width x height), got shape "
                         f"{tuple(jnp.shape(ranges))}")
    noisy = camera.depth_noise_std > 0 or camera.dropout > 0
    if noisy and key is None:
        raise ValueError("this camera has depth noise or dropout: pass a PRNG key (jax.random.key(...))")
    origin, directions = camera.rays()
    ranges = jnp.asarray(ranges, jnp.float32)
    hit = jnp.isfinite(ranges) & (ranges >= camera.min_range) & (ranges <= camera.max_range)
    if camera.depth_noise_std > 0:
        noise_key, key = jax.random.split(key)
        ranges = ranges + camera.depth_noise_std * jax.random.normal(noise_key, ranges.shape)
    if camera.dropout > 0:
        hit = hit & (jax.random.uniform(key, ranges.shape) >= camera.dropout)
    ranges = jnp.where(hit, ranges, 0.0)
    return PointCloud(points=origin + ranges[:, None] * directions, valid=hit)


def join_clouds(clouds) -> PointCloud:
    """One PointCloud [sum P] of several (e.g. one per camera), in order."""
    clouds = list(clouds)
    if not clouds:
        raise ValueError("join_clouds needs at least one cloud")
    return PointCloud(points=jnp.concatenate([c.points for c in clouds], -2),
                      valid=jnp.concatenate([c.valid for c in clouds], -1))


def robot_point_mask(chain, joint_positions, points, margin: float = 0.02, spheres_file=None) -> jnp.ndarray:
    """[P] bool: the points [P, 3] within `margin` [m] of one of the robot's collision spheres at
    `joint_positions` [dof] (every sphere, those of the static links too); jittable.
    spheres_file: the robot's collision spheres (robot.spheres_file), required."""
    from storm_jax.robot.collision_model import robot_collision_model
    from storm_jax.robot.kinematics import frames
    from storm_jax.robot.spheres import posed_spheres

    if not (isinstance(margin, (int, float)) and not isinstance(margin, bool) and math.isfinite(margin)
            and margin >= 0):
        raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
    if jnp.ndim(points) != 2 or jnp.shape(points)[1] != 3:
        raise ValueError(f"points must be [P, 3], got shape {tuple(jnp.shape(points))}")
    if tuple(jnp.shape(joint_positions)) != (chain.dof,):
        raise ValueError(f"joint_positions must be [dof] = [{chain.dof}], got shape "
                         f"{tuple(jnp.shape(joint_positions))}")
    if spheres_file is None:
        raise ValueError("robot_point_mask needs the robot's spheres_file (e.g. load_robot(name).spheres_file)")
    model = robot_collision_model(chain, spheres_file)
    rotations, positions = frames(chain, jnp.asarray(joint_positions, jnp.float32))
    centres = posed_spheres(model.spheres, jnp.stack(positions), jnp.stack(rotations))  # [S, 3]
    reach = jnp.asarray(model.spheres.radii, jnp.float32) + margin
    points = jnp.asarray(points, jnp.float32)
    # squared distances against squared reach: no square root over the P x S pairs
    squared = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(-1)
    return jnp.any(squared <= reach ** 2, axis=-1)


def filter_robot_points(chain, joint_positions, cloud: PointCloud, margin: float = 0.02,
                        spheres_file=None) -> PointCloud:
    """`cloud` with the robot's own points (`robot_point_mask`: inside its spheres inflated by
    `margin`) marked invalid, so that the world model never sees the arm as an obstacle."""
    if not isinstance(cloud, PointCloud):
        raise TypeError(f"cloud must be a PointCloud, got {type(cloud).__name__}")
    on_robot = robot_point_mask(chain, joint_positions, cloud.points, margin, spheres_file)
    return cloud.replace(valid=cloud.valid & ~on_robot)


def frame_ratio(rate_hz: float, control_dt: float) -> tuple[int, int]:
    """(frames, steps): a sensor at `rate_hz` delivers `frames` frames every `steps` control steps
    of `control_dt` (the exact ratio, rounded to a denominator <= 1000: 30 Hz at 50 Hz is 3 / 5)."""
    if not (rate_hz > 0 and control_dt > 0):
        raise ValueError(f"rate_hz and control_dt must be > 0, got {rate_hz!r}, {control_dt!r}")
    ratio = fractions.Fraction(float(rate_hz) * float(control_dt)).limit_denominator(1000)
    if ratio > 1:
        raise ValueError(f"a sensor at {rate_hz} Hz is faster than the control loop ({1 / control_dt:g} Hz): the "
                         "loop reads it once per step at most")
    return ratio.numerator, ratio.denominator


def is_frame_step(step, rate_hz: float, control_dt: float):
    """[] bool: whether a new frame has arrived at control step `step` (an int, or a traced int32):
    step 0, and every step where floor(step x rate x dt) moves on (integer arithmetic, no drift)."""
    frames, steps = frame_ratio(rate_hz, control_dt)
    step = jnp.asarray(step, jnp.int32)
    return (step == 0) | ((step * frames) // steps != ((step - 1) * frames) // steps)


def cloud_from_points(points, capacity: int) -> PointCloud:
    """A user's cloud (e.g. a RealSense driver's, transformed into the robot base frame) as the
    fixed-size PointCloud [capacity] every update takes (host side, numpy; not jittable).

    points: [N, 3] floating point, base frame, m. Rows holding a NaN or inf (what many drivers give
    for a pixel without depth) are no return: left out. More than `capacity` finite rows: an evenly
    spaced subset of `capacity` of them is kept (the cloud's size is static for the jitted update);
    fewer: the rest is padding (invalid). Raises for a shape other than [N, 3], a non-float dtype,
    or an empty cloud (N = 0, or no finite row): the caller decides what a frame without points
    means, never the world model silently."""
    check_int("cloud_from_points capacity", capacity, 1)
    if isinstance(points, jax.core.Tracer):
        raise TypeError("cloud_from_points runs on the host (it drops rows): call it outside jit")
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"points must be an [N, 3] array (x, y, z per row, robot base frame), got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.floating):
        raise TypeError(f"points must be floating point (metres), got dtype {array.dtype}")
    if array.shape[0] == 0:
        raise ValueError("the cloud is empty (0 points): nothing to update the world model from")
    finite = array[np.all(np.isfinite(array), axis=1)]
    if finite.shape[0] == 0:
        raise ValueError(f"the cloud has no finite point (all {array.shape[0]} rows hold NaN or inf)")
    if finite.shape[0] > capacity:
        finite = finite[np.linspace(0, finite.shape[0] - 1, capacity).round().astype(np.int64)]
    kept = finite.shape[0]
    padded = np.zeros((capacity, 3), np.float32)
    padded[:kept] = finite
    return PointCloud(points=jnp.asarray(padded), valid=jnp.asarray(np.arange(capacity) < kept))


@dataclasses.dataclass(frozen=True)
class ObstacleTracking:
    """How `track_moving` tells moving points from static ones and follows one moving obstacle
    (static config). A voxel's occupancy is averaged over frames (time constant `time_constant`
    s); a point is a candidate when its voxel's average is below `static_level` (what stood still
    for a while is static: the voxel SDF holds it; what was there on the first frame too), when it
    lies `min_height` m or more above the floor z = 0 and farther than `arm_margin` m from the
    robot's spheres. The candidates within `gate` m of the track's predicted sphere (before a
    track exists: of the candidates' coordinate-wise median, so that a few stray points do not
    pull it) are its measurement when there are `min_points` or more and their spread (largest
    distance to their centroid, plus half a voxel) is at most `max_radius`: the centroid corrects
    the alpha-beta filter (gains `alpha`, `beta`), the spread the radius; speeds above
    `max_speed` m/s are clipped. A track without a measurement coasts on its velocity for
    `coast_time` s (the obstacle near the arm is hidden by `arm_margin`), then is dropped."""

    time_constant: float = 0.5
    static_level: float = 0.5
    min_height: float = 0.03
    arm_margin: float = 0.04
    gate: float = 0.15
    min_points: int = 6
    alpha: float = 0.5
    beta: float = 0.1
    max_radius: float = 0.25
    max_speed: float = 2.0
    coast_time: float = 1.0

    def __post_init__(self):
        for name in ("time_constant", "static_level", "gate", "max_radius", "max_speed", "coast_time"):
            if not check_finite(f"ObstacleTracking.{name}", getattr(self, name)) > 0:
                raise ValueError(f"ObstacleTracking.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("min_height", "arm_margin"):
            if not check_finite(f"ObstacleTracking.{name}", getattr(self, name)) >= 0:
                raise ValueError(f"ObstacleTracking.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("alpha", "beta"):
            if not 0 < check_finite(f"ObstacleTracking.{name}", getattr(self, name)) <= 1:
                raise ValueError(f"ObstacleTracking.{name} must be in (0, 1], got {getattr(self, name)!r}")
        check_int("ObstacleTracking.min_points", self.min_points, 1)
        for field in dataclasses.fields(self):
            if field.name != "min_points":
                object.__setattr__(self, field.name, float(getattr(self, field.name)))


@struct.dataclass
class TrackMemory:
    """The tracker's state between frames (in `WorldModel.tracking`): occupancy [nx, ny, nz] (each
    voxel's averaged occupancy), frame_time [] (the last frame's time, s), estimate_time [] (the
    time `WorldModel.moving` refers to, s), last_seen [] (the last measurement's time, s), started
    [] bool (a frame has been seen)."""

    occupancy: jnp.ndarray
    frame_time: jnp.ndarray
    estimate_time: jnp.ndarray
    last_seen: jnp.ndarray
    started: jnp.ndarray


def empty_track_memory(grid: VoxelGrid) -> TrackMemory:
    """The memory before the first frame (the first frame's occupancy counts as static)."""
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    zero = jnp.zeros((), jnp.float32)
    return TrackMemory(occupancy=jnp.zeros(grid.shape, jnp.float32), frame_time=zero, estimate_time=zero,
                       last_seen=zero, started=jnp.zeros((), bool))


def advance_tracks(world: WorldModel, time_s) -> WorldModel:
    """`world` with its tracked obstacles carried on to time `time_s` [s] along their velocities
    (between frames: the collision term's times count from now); jittable. A world without
    tracking is returned as it is."""
    if world.moving is None or world.tracking is None:
        return world
    time_s = jnp.asarray(time_s, jnp.float32)
    memory = world.tracking
    return world.replace(moving=advance_moving(world.moving, time_s - memory.estimate_time),
                         tracking=memory.replace(estimate_time=time_s))


def track_moving(tracking: ObstacleTracking, grid: VoxelGrid, moving: MovingSpheres, memory: TrackMemory,
                 cloud: PointCloud, near_robot, time_s) -> tuple[MovingSpheres, TrackMemory]:
    """One frame of the tracker (see ObstacleTracking): (moving, memory) after the filtered `cloud`
    seen at `time_s` [s]; near_robot [P] bool: the points within `tracking.arm_margin` of the robot.
    Follows one obstacle, in slot 0 of `moving`; jittable, fixed shapes."""
    points = jnp.asarray(cloud.points, jnp.float32)
    time_s = jnp.asarray(time_s, jnp.float32)
    occupied = occupancy_from_cloud(points, cloud.valid, grid).astype(jnp.float32)
    previous = jnp.where(memory.started, memory.occupancy, occupied)  # the first frame is the static scene
    static = previous >= tracking.static_level
    index = jnp.round((points - jnp.asarray(grid.origin, jnp.float32)) / grid.voxel_size).astype(jnp.int32)
    inside = jnp.all((index >= 0) & (index < jnp.asarray(grid.shape, jnp.int32)), axis=-1)
    at = jnp.clip(index, 0, jnp.asarray(grid.shape, jnp.int32) - 1)
    candidate = (cloud.valid & inside & ~static[at[:, 0], at[:, 1], at[:, 2]] & ~near_robot
                 & (points[:, 2] >= tracking.min_height))
    active = moving.active[0] & memory.started
    predicted = moving.centres[0] + moving.velocities[0] * (time_s - memory.estimate_time)
    median = jnp.nanmedian(jnp.where(candidate[:, None], points, jnp.nan), axis=0)
    reference = jnp.where(active, predicted, jnp.nan_to_num(median))
    reach = tracking.gate + jnp.where(active, moving.radii[0], 0.0)
    gated = candidate & (((points - reference) ** 2).sum(-1) <= reach ** 2)
    count = gated.sum()
    centroid = (points * gated[:, None]).sum(0) / jnp.maximum(count, 1)
    spread = jnp.sqrt(jnp.where(gated, ((points - centroid) ** 2).sum(-1), 0.0).max()) + 0.5 * grid.voxel_size
    measured = (count >= tracking.min_points) & (spread <= tracking.max_radius)
    frame_dt = jnp.maximum(time_s - memory.estimate_time, 1e-3)
    residual = centroid - predicted
    velocity = moving.velocities[0] + tracking.beta / frame_dt * residual
    speed = jnp.linalg.norm(velocity)
    velocity = velocity * jnp.minimum(1.0, tracking.max_speed / jnp.maximum(speed, 1e-9))
    corrected = predicted + tracking.alpha * residual
    radius = jnp.where(active, 0.5 * (moving.radii[0] + spread), spread)
    kept = active & (time_s - memory.last_seen <= tracking.coast_time)
    centre = jnp.where(measured, jnp.where(active, corrected, centroid), predicted)
    velocity = jnp.where(measured, jnp.where(active, velocity, 0.0), moving.velocities[0])
    radius = jnp.where(measured, radius, moving.radii[0])
    moving = moving.replace(centres=moving.centres.at[0].set(centre), velocities=moving.velocities.at[0].set(velocity),
                            radii=moving.radii.at[0].set(radius), active=moving.active.at[0].set(measured | kept))
    decay = jnp.exp(-jnp.maximum(time_s - memory.frame_time, 0.0) / tracking.time_constant)
    memory = TrackMemory(occupancy=jnp.where(memory.started, decay * previous + (1 - decay) * occupied, occupied),
                         frame_time=time_s, estimate_time=time_s, last_seen=jnp.where(measured, time_s, memory.last_seen),
                         started=jnp.ones((), bool))
    return moving, memory


def check_tracked_world(world: WorldModel, grid: VoxelGrid) -> None:
    """Raises unless `world` has what a tracking update replaces: moving spheres and a track
    memory of `grid` (shapes only: also inside a trace)."""
    memory = world.tracking
    if (not isinstance(world.moving, MovingSpheres) or not isinstance(memory, TrackMemory)
            or tuple(memory.occupancy.shape) != grid.shape):
        raise ValueError("tracking needs a world model with moving spheres and a track memory of the grid: "
                         "make_world_model(..., moving=MovingSpheres.empty(), tracking=empty_track_memory(grid))")


def world_from_cloud(robot_or_chain, grid: VoxelGrid, world: WorldModel, cloud: PointCloud, joint_positions,
                     time_s=0.0, *, margin: float = 0.02, spheres_file=None,
                     tracking: ObstacleTracking | None = None) -> WorldModel:
    """The perception update, one implementation for every source of clouds (a simulated camera's
    ray cast, a real sensor's points through `cloud_from_points`): the cloud [P] seen at
    `time_s` [s] with the robot at `joint_positions` [dof] -> the world model. The robot's own
    points (within `margin` m of its spheres) are dropped, the rest becomes `world.voxel_sdf` on
    `grid`; with `tracking` (an ObstacleTracking), the moving obstacle is followed into
    `world.moving` (the world needs `moving` and `tracking` then: `check_tracked_world`).
    robot_or_chain: a Robot (its spheres_file used), or a chain with `spheres_file`. Jittable."""
    from storm_jax.robot.robot import Robot

    if isinstance(robot_or_chain, Robot):
        chain, spheres_file = robot_or_chain.chain, robot_or_chain.spheres_file if spheres_file is None else spheres_file
    else:
        chain = robot_or_chain
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    if not isinstance(world, WorldModel):
        raise TypeError(f"world must be a WorldModel (make_world_model(voxel_sdf=grid.empty_sdf())), got "
                        f"{type(world).__name__}")
    if world.voxel_sdf is None or tuple(world.voxel_sdf.values.shape) != grid.shape:
        raise ValueError(f"the world model needs a voxel_sdf of the grid's shape {grid.shape} to replace "
                         "(make_world_model(voxel_sdf=grid.empty_sdf()))")
    if tracking is not None:
        if not isinstance(tracking, ObstacleTracking):
            raise TypeError(f"tracking must be an ObstacleTracking or None, got {type(tracking).__name__}")
        check_tracked_world(world, grid)
    filtered = filter_robot_points(chain, joint_positions, cloud, margin, spheres_file)
    world = world.replace(voxel_sdf=voxel_sdf_from_cloud(filtered.points, filtered.valid, grid))
    if tracking is None:
        return world
    near = robot_point_mask(chain, joint_positions, cloud.points, tracking.arm_margin, spheres_file)
    moving, memory = track_moving(tracking, grid, world.moving, world.tracking, filtered, near, time_s)
    return world.replace(moving=moving, tracking=memory)


def make_cloud_update(robot, grid: VoxelGrid, *, capacity: int, margin: float = 0.02,
                      tracking: ObstacleTracking | None = None):
    """A real sensor's path into the world model: update(world, points [N, 3], joint_positions
    [dof], time_s=0.0) -> world, where `points` is what the driver gives, in the robot base frame
    (`cloud_from_points`: NaN / inf rows dropped, at most `capacity` points kept, bad shapes and
    empty clouds refused), then `world_from_cloud` jitted once (the cloud is always [capacity]).
    time_s: the frame's time [s] (needed to track moving obstacles: `tracking`)."""
    from storm_jax.robot.robot import Robot

    if not isinstance(robot, Robot):
        raise TypeError(f"robot must be a Robot (load_robot(...)), got {type(robot).__name__}")
    check_int("make_cloud_update capacity", capacity, 1)
    update = jax.jit(lambda world, cloud, q, t: world_from_cloud(robot, grid, world, cloud, q, t, margin=margin,
                                                                 tracking=tracking))

    def cloud_update(world: WorldModel, points, joint_positions, time_s: float = 0.0) -> WorldModel:
        if tuple(np.shape(joint_positions)) != (robot.chain.dof,):
            raise ValueError(f"joint_positions must be [dof] = [{robot.chain.dof}], got shape "
                             f"{tuple(np.shape(joint_positions))}")
        time_s = check_finite("time_s", time_s)
        return update(world, cloud_from_points(points, capacity), jnp.asarray(joint_positions, jnp.float32),
                      jnp.asarray(time_s, jnp.float32))

    return cloud_update


__all__ = ["DepthCamera", "ObstacleTracking", "PointCloud", "TrackMemory", "advance_tracks", "check_tracked_world",
           "cloud_from_points", "cloud_from_ranges", "empty_track_memory", "filter_robot_points", "frame_ratio",
           "is_frame_step", "join_clouds", "make_cloud_update", "robot_point_mask", "track_moving",
           "world_from_cloud"]
