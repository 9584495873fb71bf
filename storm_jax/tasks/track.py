"""Tracking a moving target seen through noisy, delayed perception (the paper's reactive reaching).

    path = target_path("circle", duration=12.0, control_dt=0.02, start=p0)       # [steps + 1, 3] true target
    seen = perceive(path, control_dt=0.02, perception=Perception(), seed=0)        # what the controller gets
    goals = tracking_schedule(chain, seen, quaternion, predict=True)               # Goal per step: a schedule
    log = loop.run(starts, [first_goal], keys, schedule=goals)                     # storm_jax.sim closed loop
    errors = tracking_errors(log, path)                                            # vs the TRUE target

The controller is unchanged: the task is ReachTask's pose cost with a `Goal.velocity` (the target
predicted at constant velocity over the horizon), and what this module adds is the *perception* of
the target, computed on the host before the episode (the target's motion does not depend on the
robot): samples at `rate_hz`, each `latency` old when it arrives, with Gaussian position noise; a
constant-velocity (alpha-beta) filter over the samples estimates position and velocity, and the
estimate is extrapolated over the latency to the control instant. Without prediction the
controller gets the latest raw sample and a zero velocity (a target it believes is standing still).

Time convention (as the closed loop's): control step k plans at t_k = k control_dt; the log's row
k is the plant at t_{k+1}; `path[k]` is the true target at t_k.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from storm_jax.costs.terms import GoalPoseCost, JointBoundsCost, ManipulabilityCost, StopCost
from storm_jax.robot.chain import KinematicChain
from storm_jax.tasks.reach import Goal, ReachTask

PATHS = ("circle", "circle_fast", "figure_eight", "random_walk", "steps")


@dataclasses.dataclass(frozen=True)
class Perception:
    """The perception model: sample rate [Hz], latency [s], position noise std [m], filter gains.

    filter_alpha / filter_beta: the alpha-beta (constant-velocity) filter's position and velocity
    gains per sample (alpha 0.5, beta 0.1 let the velocity estimate settle within ~0.5 s at 30 Hz
    while averaging the 5 mm noise).
    """

    rate_hz: float = 30.0
    latency: float = 0.03
    position_noise: float = 0.005
    filter_alpha: float = 0.5
    filter_beta: float = 0.1

    def __post_init__(self):
        for name in ("rate_hz",):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"Perception.{name} must be a finite number > 0, got {getattr(self, name)!r}")
        for name in ("latency", "position_noise"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"Perception.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if not (0 < self.filter_alpha <= 1 and 0 <= self.filter_beta <= 1):
            raise ValueError("Perception needs 0 < filter_alpha <= 1 and 0 <= filter_beta <= 1")


def tracking_task() -> ReachTask:
    """The reacher's terms with the position weight raised from 100 to 1000 per metre.

    The pose cost is linear in the distance: at 100 / m a 1 cm lag costs 1 per step, within the
    MPPI temperature (1), so the sampled plans cannot tell 1 cm from 3 cm behind a moving target.
    Holding the start orientation while the hand moves costs position, so the orientation weight
    stays the reacher's 25; raise it (a runtime weight) where the orientation matters more. The
    weights measured: docs/decisions.md.
    """
    return ReachTask(costs=(GoalPoseCost(position_weight=1000.0), StopCost(), JointBoundsCost(), ManipulabilityCost()))


def target_path(kind: str, duration: float, control_dt: float, start, *, seed: int = 0, radius: float = 0.15,
                period: float = 10.0, jump_every: float = 3.0, jump_range=(0.2, 0.4), box=(0.25, 0.25, 0.15)
                ) -> np.ndarray:
    """The true target position at t_k = k control_dt, k = 0..steps: [steps + 1, 3] (float64).

    Every path starts at `start` [3] (e.g. the end-effector position of the start configuration):
    "circle" (radius, `period` s per lap, horizontal), "circle_fast" (4 s per lap),
    "figure_eight" (a lemniscate of half-width `radius`, `period`), "random_walk" (a smoothed random
    velocity, kept inside `box` half-extents around the start), "steps" (jumps of `jump_range` m
    every `jump_every` s to points inside `box`). `seed` draws the random paths.
    """
    if kind not in PATHS:
        raise ValueError(f"unknown target path {kind!r}: choose one of {', '.join(PATHS)}")
    if not (duration > 0 and control_dt > 0):
        raise ValueError("duration and control_dt must be > 0")
    start = np.asarray(start, np.float64)
    if start.shape != (3,) or not np.all(np.isfinite(start)):
        raise ValueError(f"start must be a finite position [3], got {start}")
    steps = int(round(duration / control_dt))
    t = np.arange(steps + 1) * control_dt
    rng = np.random.default_rng(seed)
    box = np.asarray(box, np.float64)
    if kind in ("circle", "circle_fast"):
        omega = 2 * np.pi / (4.0 if kind == "circle_fast" else period)
        offset = radius * np.stack([np.cos(omega * t) - 1.0, np.sin(omega * t), np.zeros_like(t)], -1)
    elif kind == "figure_eight":
        omega = 2 * np.pi / period
        offset = radius * np.stack([np.sin(omega * t), 0.5 * np.sin(2 * omega * t), np.zeros_like(t)], -1)
    elif kind == "random_walk":
        velocity, position, offset = np.zeros(3), np.zeros(3), []
        for _ in t:  # Ornstein-Uhlenbeck velocity (time constant 1 s, ~0.08 m/s), reflected at the box
            offset.append(position.copy())
            velocity += -velocity * control_dt + 0.08 * math.sqrt(2 * control_dt) * rng.standard_normal(3)
            position = position + velocity * control_dt
            outside = np.abs(position) > box
            velocity[outside] *= -1
            position = np.clip(position, -box, box)
        offset = np.asarray(offset)
    else:
        offset, current, next_jump = [], np.zeros(3), jump_every
        for time in t:
            if time >= next_jump - 1e-9:
                for _ in range(10_000):
                    direction = rng.standard_normal(3)
                    candidate = current + rng.uniform(*jump_range) * direction / np.linalg.norm(direction)
                    if np.all(np.abs(candidate) <= box):
                        current = candidate
                        break
                next_jump += jump_every
            offset.append(current.copy())
        offset = np.asarray(offset)
    return start + offset


def perceive(path, control_dt: float, perception: Perception = Perception(), seed: int = 0):
    """What perception gives the controller at each control step k (t_k = k control_dt).

    Returns (raw [steps + 1, 3]: the latest noisy sample that has arrived by t_k, estimate [steps +
    1, 3]: the alpha-beta filter's position extrapolated to t_k, velocity [steps + 1, 3]: its
    velocity). Before the first sample arrives, the first sample (at t = 0) is assumed known.
    """
    path = np.asarray(path, np.float64)
    t = np.arange(path.shape[0]) * control_dt
    period = 1.0 / perception.rate_hz
    rng = np.random.default_rng(seed)
    sample_times = np.arange(0.0, t[-1] + period, period)
    # the true target at each sample time (linear interpolation of the path)
    samples = np.stack([np.interp(sample_times, t, path[:, i]) for i in range(3)], -1)
    samples = samples + perception.position_noise * rng.standard_normal(samples.shape)
    filtered, velocities = np.empty_like(samples), np.zeros_like(samples)
    position, velocity = samples[0].copy(), np.zeros(3)
    for j, sample in enumerate(samples):
        if j:
            position = position + velocity * period
            residual = sample - position
            position = position + perception.filter_alpha * residual
            velocity = velocity + perception.filter_beta * residual / period
        filtered[j], velocities[j] = position, velocity
    arrived = np.searchsorted(sample_times + perception.latency, t + 1e-9, side="right") - 1
    arrived = np.maximum(arrived, 0)
    raw = samples[arrived]
    age = t - sample_times[arrived]  # >= latency once samples flow
    estimate = filtered[arrived] + velocities[arrived] * age[:, None]
    return raw, estimate, velocities[arrived]


def tracking_schedule(chain: KinematicChain, positions, quaternion, velocities=None, posture=None) -> Goal:
    """A per-step Goal schedule for one world: position [steps, 3], the fixed orientation (w, x, y,
    z), velocities [steps, 3] (None: zero, a target believed to stand still). Arrays [steps, ...]."""
    from storm_jax.tasks.reach import make_goal

    positions = np.asarray(positions, np.float32)
    steps = positions.shape[0]
    first = make_goal(chain, positions[0], quaternion, posture, velocity=np.zeros(3))  # checks and posture
    velocities = np.zeros_like(positions) if velocities is None else np.asarray(velocities, np.float32)
    if velocities.shape != positions.shape:
        raise ValueError(f"velocities must be [steps, 3] like positions, got {velocities.shape}")
    tile = lambda x: np.broadcast_to(np.asarray(x, np.float32), (steps,) + np.shape(x)).copy()  # noqa: E731
    return Goal(position=positions, quaternion=tile(first.quaternion), posture=tile(first.posture),
                velocity=velocities, posture_weight=tile(first.posture_weight))


def tracking_errors(log, path) -> np.ndarray:
    """[worlds, steps] distance [m] of the end-effector at t_{k+1} (log row k) to the true target
    path [worlds, steps + 1, 3] (or one path [steps + 1, 3] for every world) at t_{k+1}."""
    path = np.asarray(path, np.float64)
    if path.ndim == 2:
        path = np.broadcast_to(path, (log.num_worlds,) + path.shape)
    return np.linalg.norm(np.asarray(log.ee_positions, np.float64) - path[:, 1:log.num_steps + 1], axis=-1)


def reacquire_times(errors, control_dt: float, jump_every: float, tolerance: float = 0.02) -> np.ndarray:
    """For a "steps" path: per jump, the time [s] from the jump until the error [steps] first falls
    below `tolerance` (inf if it does not before the next jump)."""
    errors = np.asarray(errors)
    per_jump = int(round(jump_every / control_dt))
    times = []
    for first in range(per_jump - 1, errors.shape[-1], per_jump):  # row k is t_{k+1}: the jump lands at row per_jump - 1
        window = errors[first:first + per_jump]
        inside = np.flatnonzero(window < tolerance)
        times.append((inside[0] + 1) * control_dt if inside.size else np.inf)
    return np.asarray(times)
