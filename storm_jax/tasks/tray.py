"""Balancing a ball on a tray held by the hand, while the tray moves between targets (paper, §4).

    tray = Tray()                                                   # one description, plant and task
    plant = make_plant(robot, 0.02, SceneConfig(tray=tray))         # MJX: tray on the hand + a free ball
    task = TrayTask(tray=tray)
    schedule = tray_schedule(robot.chain, tray, targets, quaternion, steps_per_target, control_dt)
    loop = make_closed_loop(make_mpc(robot, config, task), plant, LoopConfig(num_steps=...),
                            task_update=ball_observer(robot.chain, tray))

The plant simulates the real thing: a box fixed to the end-effector link and a free ball with
contact and friction (MuJoCo rolls it). Inside the MPC the ball is a much simpler model: the
paper's rolls it on the tray plane with acceleration (5/7) g_t, g_t the in-plane component of
gravity in the tray frame (a solid sphere rolling without slipping), no friction, no tray
acceleration or rotation effects; the default (`BallOnTrayCost.tray_acceleration`) adds the
tray's own in-plane acceleration, which the ball lags: (5/7) (g_t - a_t). With the paper's model
alone the ball wandered farther on the MJX plant (up to 6.7 cm vs 0.8-1.7 cm: see
BallOnTrayCost). The ball's state (position and velocity in the tray frame) is part of the task
parameters, read from the plant by `ball_observer` before every control step; the
`BallOnTrayCost` rolls it forward over each particle's horizon (the same cumulative-sum
integrator as the joints) and charges its distance from the centre, its speed, and any approach
to the edge. The controller is unchanged.

Tray frame: origin at the centre of the tray's top surface, z its upward normal; it is the
end-effector link frame turned half a turn about its x axis and moved `offset` along the link's z
axis (the hand points down, the tray faces up below it).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.costs.base import CostTerm, Rollout
from storm_jax.costs.terms import GoalPoseCost, JointBoundsCost, ManipulabilityCost, StopCost
from storm_jax.integrate import integrate
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.kinematics import link_pose, link_velocity
from storm_jax.tasks.base import Task, concrete
from storm_jax.tasks.reach import check_goal, make_goal
from storm_jax.types import Goal

GRAVITY = 9.81
ROLLING = 5.0 / 7.0  # a solid sphere rolling without slipping: a = (5/7) g sin(tilt)
# the end-effector frame -> tray frame rotation: half a turn about x (tray z = -link z)
LINK_TO_TRAY = np.diag([1.0, -1.0, -1.0])


@dataclasses.dataclass(frozen=True)
class Tray:
    """The tray on the hand and the ball on it; shared by the scene (SceneConfig.tray) and the task.

    offset [m]: from the end-effector link origin to the tray's top surface, along the link's z.
    half_size [m]: the tray's half extent in its x and y; thickness [m]; tray_mass [kg].
    ball_radius [m], ball_mass [kg] (a 4 cm rubber ball); friction: MuJoCo's sliding, torsional and
    rolling friction of the ball (the tray's too). ball_start [m]: where the ball is put on the tray
    at reset, in tray x, y.
    """

    offset: float = 0.08
    half_size: tuple[float, float] = (0.15, 0.15)
    thickness: float = 0.01
    tray_mass: float = 0.3
    ball_radius: float = 0.02
    ball_mass: float = 0.05
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    ball_start: tuple[float, float] = (0.04, 0.0)

    def __post_init__(self):
        for name in ("half_size", "friction", "ball_start"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if len(self.half_size) != 2 or len(self.friction) != 3 or len(self.ball_start) != 2:
            raise ValueError("Tray.half_size and ball_start need 2 values, Tray.friction 3")
        positive = ("thickness", "tray_mass", "ball_radius", "ball_mass")
        if not all(math.isfinite(getattr(self, n)) and getattr(self, n) > 0 for n in positive) or \
                not all(math.isfinite(v) and v > 0 for v in self.half_size):
            raise ValueError(f"Tray.{', '.join(positive)} and half_size must be finite and > 0")
        if not all(math.isfinite(v) and v >= 0 for v in self.friction) or not math.isfinite(self.offset):
            raise ValueError("Tray.friction must be >= 0 and Tray.offset finite")
        if any(abs(s) >= h - self.ball_radius for s, h in zip(self.ball_start, self.half_size)):
            raise ValueError(f"Tray.ball_start {self.ball_start} must lie on the tray, inside half_size minus the "
                             f"ball radius ({self.half_size}, {self.ball_radius})")

    def pose(self, link_position, link_rotation):
        """(centre [..., 3], rotation [..., 3, 3]) of the tray frame from the end-effector link pose."""
        # numpy in, numpy out (the scripts' float64 poses); jax arrays stay float32
        rotation = link_rotation @ np.asarray(LINK_TO_TRAY, getattr(link_rotation, "dtype", np.float64))
        return link_position + self.offset * link_rotation[..., :, 2], rotation


@struct.dataclass
class TrayParams:
    """The task parameters: the hand's target `goal` (a Goal, read by GoalPoseCost / PostureCost
    through `goal_of`) and the observed ball, in the tray frame: ball_position [2] and
    ball_velocity [2] (x, y), and ball_height [] (its centre above the tray surface; about the
    radius while it lies on it)."""

    goal: Goal
    ball_position: jnp.ndarray
    ball_velocity: jnp.ndarray
    ball_height: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class BallOnTrayCost(CostTerm):
    """The ball rolled forward over the horizon with the approximate model (module docstring).

    Per step: centre_weight * |p| + velocity_weight * |v| + edge_weight * (max(|p_x| / (h_x - r),
    |p_y| / (h_y - r)) - edge_fraction)_+ ; p, v the ball's predicted position and velocity in the
    tray frame [m, m/s], h the half size, r the radius. Only the steps within `prediction_time` [s]
    count: the model ignores friction and (unless `tray_acceleration`) the tray's own motion, so
    its far predictions are the least trustworthy; too short a window, though, and the speed a
    corrective tilt gives costs more than the distance it gains (see the defaults).
    """

    name: ClassVar[str] = "ball_on_tray"
    weight: float = 1.0
    # a short prediction is dominated by its first steps, where the speed a tilt gives costs more
    # than the distance it gains; these weights and 1.5 s kept the ball centred (docs/decisions.md)
    centre_weight: float = 1000.0
    velocity_weight: float = 100.0
    edge_weight: float = 3000.0
    edge_fraction: float = 0.6
    prediction_time: float = 1.5
    tray: Tray = Tray()
    # True: the ball also lags the tray's own in-plane acceleration, (5/7) (g_t - a_t), a_t from
    # the planned joint accelerations (J q'' at the tray centre; the velocity-product term J' q' is
    # left out). False: the paper's model, gravity alone, which lets the ball wander farther
    # (docs/decisions.md)
    tray_acceleration: bool = True

    def ball_accelerations(self, rollout: Rollout) -> jnp.ndarray:
        """[horizon, 2] the model's ball acceleration in the tray frame at every step."""
        centres, rotations = self.tray.pose(rollout.ee_positions, rollout.ee_rotations)  # [H, 3], [H, 3, 3]
        in_plane = -GRAVITY * rotations[:, 2, :]  # R^T (0, 0, -g): the world z row of R
        if self.tray_acceleration:
            twist_rate = jnp.einsum("hij,hj->hi", rollout.ee_jacobians, rollout.joint_accelerations)  # [H, 6]
            centre_acceleration = twist_rate[:, :3] + jnp.cross(twist_rate[:, 3:], centres - rollout.ee_positions)
            in_plane = in_plane - jnp.einsum("hji,hj->hi", rotations, centre_acceleration)  # - R^T a
        return ROLLING * in_plane[:, :2]

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        ball = integrate(params.ball_position, params.ball_velocity, self.ball_accelerations(rollout), rollout.dt)
        cost = self.centre_weight * jnp.sqrt((ball.joint_positions**2).sum(-1) + 1e-12)
        cost = cost + self.velocity_weight * jnp.sqrt((ball.joint_velocities**2).sum(-1) + 1e-12)
        usable = jnp.asarray(self.tray.half_size, jnp.float32) - self.tray.ball_radius
        reach = jnp.max(jnp.abs(ball.joint_positions) / usable, axis=-1)
        cost = cost + self.edge_weight * jnp.maximum(reach - self.edge_fraction, 0.0)
        trusted = jnp.cumsum(rollout.dt) <= self.prediction_time
        return self.weight * jnp.where(trusted, cost, 0.0)


def tray_costs(tray: Tray = Tray(), tray_acceleration: bool = True) -> tuple[CostTerm, ...]:
    """TrayTask's default terms: the hand's pose (position 300 / m; orientation 5, low, so the ball
    term can tilt the tray), stop, joint bounds, manipulability, and the ball (`tray_acceleration`:
    see BallOnTrayCost). The position weight trades the ball's stillness against the tray's
    progress to its targets (docs/decisions.md)."""
    return (GoalPoseCost(position_weight=300.0, orientation_weight=5.0), StopCost(), JointBoundsCost(),
            ManipulabilityCost(), BallOnTrayCost(tray=tray, tray_acceleration=tray_acceleration))


@dataclasses.dataclass(frozen=True)
class TrayTask(Task):
    """Carry the tray to the targets with the ball kept at its centre (module docstring)."""

    tray: Tray = Tray()
    costs: tuple[CostTerm, ...] = None

    def __post_init__(self):
        if self.costs is None:
            object.__setattr__(self, "costs", tray_costs(self.tray))
        for term in self.costs:
            if isinstance(term, BallOnTrayCost) and term.tray != self.tray:
                raise ValueError("TrayTask: its BallOnTrayCost describes a different Tray than the task's")
        super().__post_init__()

    def check_params(self, chain: KinematicChain, params) -> TrayParams:
        if not isinstance(params, TrayParams):
            raise TypeError(f"TrayTask's parameters must be TrayParams (see tray_params), got {type(params).__name__}")
        checked = {"goal": check_goal(chain, params.goal)}
        for name, shape in (("ball_position", (2,)), ("ball_velocity", (2,)), ("ball_height", ())):
            value = getattr(params, name)
            if tuple(np.shape(value)) != shape:
                raise ValueError(f"TrayParams.{name} must have shape {shape}, got {tuple(np.shape(value))}")
            if concrete(value) and not np.all(np.isfinite(np.asarray(value, np.float64))):
                raise ValueError(f"TrayParams.{name} contains NaN or inf")
            checked[name] = jnp.asarray(value, jnp.float32)
        return params.replace(**checked)

    def log(self, params: TrayParams) -> dict:
        return {"goal_position": params.goal.position, "goal_quaternion": params.goal.quaternion,
                "ball_position": params.ball_position, "ball_velocity": params.ball_velocity,
                "ball_height": params.ball_height}

    def metrics(self, log, chain: KinematicChain) -> dict:
        return tray_metrics(log, self.tray)


def tray_params(chain: KinematicChain, hand_position, quaternion, tray: Tray = Tray(), ball_position=None,
                ball_velocity=(0.0, 0.0), posture=None) -> TrayParams:
    """Checked TrayParams for a hand target (the end-effector link's position [3] and orientation
    (w, x, y, z) [4]); the ball defaults to `tray.ball_start` at rest."""
    ball_position = tray.ball_start if ball_position is None else ball_position
    return TrayTask(tray=tray).check_params(chain, TrayParams(
        goal=make_goal(chain, hand_position, quaternion, posture), ball_position=np.asarray(ball_position, np.float32),
        ball_velocity=np.asarray(ball_velocity, np.float32), ball_height=np.float32(tray.ball_radius)))


def hand_target(tray: Tray, tray_centre, link_rotation) -> np.ndarray:
    """The end-effector link position [3] that puts the tray centre at `tray_centre` [3] with the
    link at rotation [3, 3]."""
    return np.asarray(tray_centre, np.float64) - tray.offset * np.asarray(link_rotation, np.float64)[:, 2]


def level_link_rotation(link_rotation) -> np.ndarray:
    """The end-effector link rotation [3, 3] nearest in heading to `link_rotation` whose tray is
    level (tray z straight up, link z straight down)."""
    rotation = np.asarray(link_rotation, np.float64)
    heading = rotation[:, 0].copy()
    heading[2] = 0.0
    if np.linalg.norm(heading) < 1e-6:  # the link x axis points up or down: take its y instead
        heading = rotation[:, 1].copy()
        heading[2] = 0.0
    heading /= np.linalg.norm(heading)
    down = np.array([0.0, 0.0, -1.0])
    return np.stack([heading, np.cross(down, heading), down], axis=1)


def tray_schedule(chain: KinematicChain, tray: Tray, tray_targets, quaternion, steps_per_target: int) -> TrayParams:
    """A per-step TrayParams schedule for one world: the tray centre at each of `tray_targets`
    [targets, 3] for `steps_per_target` control steps, the hand at `quaternion` (w, x, y, z). The
    ball fields are placeholders that `ball_observer` overwrites every step."""
    from storm_jax.geometry import quaternion_to_matrix

    targets = np.asarray(tray_targets, np.float64)
    if targets.ndim != 2 or targets.shape[1] != 3 or not np.all(np.isfinite(targets)):
        raise ValueError(f"tray_targets must be finite [targets, 3], got shape {targets.shape}")
    if int(steps_per_target) < 1:
        raise ValueError(f"steps_per_target must be >= 1, got {steps_per_target!r}")
    rotation = np.asarray(quaternion_to_matrix(jnp.asarray(quaternion, jnp.float32)), np.float64)
    hands = [tray_params(chain, hand_target(tray, target, rotation), quaternion, tray) for target in targets]
    return jax.tree.map(lambda *xs: np.repeat(np.stack([np.asarray(x) for x in xs]), int(steps_per_target), 0),
                        *hands)


def ball_observer(chain: KinematicChain, tray: Tray, position_noise: float = 0.0):
    """The closed loop's task_update for the tray: (step, state, params, observation) -> params
    with the ball's position / velocity / height in the tray frame, from the plant's observation
    (world ball position and velocity) and the measured joints. position_noise [m]: Gaussian noise
    on the observed position (a camera), drawn from a key folded from the step."""
    if not (math.isfinite(position_noise) and position_noise >= 0):
        raise ValueError(f"position_noise must be a finite number >= 0, got {position_noise!r}")

    def update(step, state, params: TrayParams, observation) -> TrayParams:
        if observation is None or "ball_position" not in observation:
            raise ValueError("ball_observer needs a plant that observes the ball (make_plant with SceneConfig(tray=...))")
        link_position, link_rotation = link_pose(chain, state.joint_positions)
        centre, rotation = tray.pose(link_position, link_rotation)
        spatial = link_velocity(chain, state.joint_positions, state.joint_velocities)
        angular = spatial[3:]
        centre_velocity = spatial[:3] + jnp.cross(angular, centre - link_position)
        relative = observation["ball_position"] - centre
        if position_noise:
            key = jax.random.fold_in(jax.random.key(0x7EA7), step)
            relative = relative + position_noise * jax.random.normal(key, (3,))
        in_tray = rotation.T @ relative
        # velocity relative to the tray point under the ball, in the tray frame
        velocity = rotation.T @ (observation["ball_velocity"] - centre_velocity - jnp.cross(angular, relative))
        return params.replace(ball_position=in_tray[:2], ball_velocity=velocity[:2], ball_height=in_tray[2])

    return update


def ball_off_tray(log, tray: Tray) -> np.ndarray:
    """[worlds, steps] bool: the observed ball is off the tray (beyond its edge, or its centre below
    half a radius above the surface)."""
    positions = np.asarray(log.task_log["ball_position"], np.float64)  # [W, steps, 2]
    heights = np.asarray(log.task_log["ball_height"], np.float64)  # [W, steps]
    return np.any(np.abs(positions) > np.asarray(tray.half_size), axis=-1) | (heights < 0.5 * tray.ball_radius)


def tray_metrics(log, tray: Tray) -> dict:
    """Per episode [worlds]: ball distance from the tray centre (median, p95, max) over the steps
    while on the tray, `fell_off` (the ball left the tray: below its surface or beyond its edge),
    `within_2cm` (the share of steps with the ball within 2 cm of the centre)."""
    distance = np.linalg.norm(np.asarray(log.task_log["ball_position"], np.float64), axis=-1)  # [W, steps]
    off = ball_off_tray(log, tray)
    fell = off.any(axis=1)
    masked = np.where(off, np.nan, distance)
    return {
        "median_ball_distance": np.nanmedian(masked, axis=1),
        "p95_ball_distance": np.nanpercentile(masked, 95, axis=1),
        "max_ball_distance": np.nanmax(masked, axis=1),
        "fell_off": fell,
        "within_2cm": np.mean(np.where(off, False, distance <= 0.02), axis=1),
    }


__all__ = ["BallOnTrayCost", "Tray", "TrayParams", "TrayTask", "ball_observer", "ball_off_tray", "hand_target", "level_link_rotation",
           "tray_costs",
           "tray_metrics", "tray_params", "tray_schedule"]
