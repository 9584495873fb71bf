"""Depth cameras, point clouds and robot self-filtering: the sensor side of a world model.

    camera = DepthCamera.looking_at((1.4, 0.0, 0.9), target=(0.4, 0.0, 0.3), width=64, height=48)
    origin, directions = camera.rays()                          # [3], [P, 3] unit, robot base frame
    cloud = cloud_from_ranges(camera, ranges [P], key)          # PointCloud: points [P, 3], valid [P]
    cloud = filter_robot_points(chain, joint_positions, cloud, spheres_file=robot.spheres_file)  # own points -> invalid
    sdf = voxel_sdf_from_cloud(cloud.points, cloud.valid, grid) # storm_jax.world: the world model

Nothing here needs MuJoCo: the ranges may come from a real depth camera (its z-depth image turned
into ranges along `camera.rays()`) or from MJX ray casting (`storm_jax.sim.perception`, the
simulated camera). Every cloud has the fixed size P = width x height (times the cameras) and a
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


__all__ = ["DepthCamera", "PointCloud", "cloud_from_ranges", "filter_robot_points", "frame_ratio", "is_frame_step",
           "join_clouds", "robot_point_mask"]
