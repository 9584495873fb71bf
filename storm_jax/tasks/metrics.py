"""Evaluation metrics of closed-loop episodes, computed from the plant (numpy, after the run).

    metrics = episode_metrics(log, chain)   # {name: [worlds] or [worlds, steps] numpy array}
    summary = summarize(metrics)            # {name: float}: success rate, error percentiles, ...

Errors are measured on the plant's joint positions through the chain's forward kinematics of the
end-effector link; orientation errors are geodesic angles (`storm_jax.geometry.rotation_angle`).

A goal is *reached* when both errors come within tolerance and stay there for HOLD_TIME (once);
it is *held to the end* (`success`, the success that counts) when they also stay within
tolerance from then to the last sample. A goal that is reached and then drifted away from is a
failure; `reach_metrics` says how it failed (left_after_reach, overshoot, settling_time).
"""

from __future__ import annotations

import math

import numpy as np

from storm_jax.geometry import quaternion_to_matrix, rotation_angle
from storm_jax.robot.chain import KinematicChain

POSITION_TOLERANCE = 0.01  # [m]
ORIENTATION_TOLERANCE = 0.05  # [rad]
HOLD_TIME = 0.2  # [s]


def _hold_samples(hold_time: float, dt: float) -> int:
    """How many sample intervals span `hold_time` (0.2 s at 0.02 s: 10, i.e. 11 samples)."""
    if not (dt > 0 and hold_time >= 0):
        raise ValueError(f"need dt > 0 and hold_time >= 0, got dt={dt}, hold_time={hold_time}")
    return int(math.ceil(hold_time / dt - 1e-9))


def _within_tolerance(position_error, orientation_error, dt: float, position_tolerance: float,
                      orientation_tolerance: float, hold_time: float):
    """(position error [..., steps] float64, within [..., steps] bool, hold window in samples)."""
    position_error = np.asarray(position_error, np.float64)
    orientation_error = np.asarray(orientation_error, np.float64)
    if position_error.shape != orientation_error.shape or position_error.ndim < 1:
        raise ValueError(f"position and orientation errors need the same shape [..., steps], got "
                         f"{position_error.shape} and {orientation_error.shape}")
    window = _hold_samples(hold_time, dt) + 1
    # NaN compares False: a NaN error is outside the tolerance.
    within = (position_error <= position_tolerance) & (orientation_error <= orientation_tolerance)
    return position_error, within, window


def _first_hold(within: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(index [...] of the first sample that starts `window` samples within tolerance (0 where
    none), whether there is one [...]) of within [..., steps]."""
    steps = within.shape[-1]
    if steps < window:
        return np.zeros(within.shape[:-1], np.int64), np.zeros(within.shape[:-1], bool)
    held = np.lib.stride_tricks.sliding_window_view(within, window, axis=-1).all(-1)  # [..., steps - window + 1]
    return np.argmax(held, axis=-1), held.any(-1)


def time_to_reach(position_error, orientation_error, dt: float, position_tolerance: float = POSITION_TOLERANCE,
                  orientation_tolerance: float = ORIENTATION_TOLERANCE, hold_time: float = HOLD_TIME,
                  first_time: float | None = None) -> np.ndarray:
    """First time both errors are within tolerance and stay there for `hold_time`; inf if never.

    position_error, orientation_error: [..., steps], sampled every `dt` from `first_time` (default
    dt: row k of an EpisodeLog is t = (k + 1) dt). A reach at sample k counts only if samples k to
    k + ceil(hold_time / dt) all lie within tolerance, so one that starts less than `hold_time`
    before the end of the episode does not count. NaN errors count as outside. Returns [...].
    """
    _, within, window = _within_tolerance(position_error, orientation_error, dt, position_tolerance,
                                          orientation_tolerance, hold_time)
    first, reached = _first_hold(within, window)
    first_time = dt if first_time is None else first_time
    return np.where(reached, first_time + first * dt, np.inf)


def reach_metrics(position_error, orientation_error, dt: float, position_tolerance: float = POSITION_TOLERANCE,
                  orientation_tolerance: float = ORIENTATION_TOLERANCE, hold_time: float = HOLD_TIME,
                  first_time: float | None = None) -> dict:
    """Whether and how the errors [..., steps] reach the tolerance and stay there; each [...].

    Sampling as in `time_to_reach` (every `dt` from `first_time`, default dt; NaN is outside).
    reached (bool): within tolerance for `hold_time` at some point; time_to_reach [s]: the first
        such time (inf if never).
    held_to_end (bool): reached, and every sample from time_to_reach to the last within tolerance.
    settling_time [s]: the start of the final run of samples within tolerance (the one ending at
        the last sample) when that run lasts at least `hold_time`, else inf; equals time_to_reach
        for the episodes held to the end, and is later for one that left and came back.
    left_after_reach (bool): reached but not held to the end.
    overshoot [m]: the largest position error at the samples after time_to_reach that lie outside
        the tolerance (position or orientation): 0 if it never left, NaN if it never reached (or
        if a position error after the reach is NaN).
    """
    position_error, within, window = _within_tolerance(position_error, orientation_error, dt, position_tolerance,
                                                       orientation_tolerance, hold_time)
    first_time = dt if first_time is None else first_time
    first, reached = _first_hold(within, window)
    steps = within.shape[-1]
    # The final in-tolerance run: every sample after the last one outside (-1: none outside).
    outside = ~within
    last_outside = np.where(outside, np.arange(steps), -1).max(-1, initial=-1)
    settle = last_outside + 1  # [...] first sample of the final run (= steps: no final run)
    settled = steps - settle >= window
    held = reached & (settle <= first)  # the final run began by the reach: never left afterwards
    after_reach = np.arange(steps) >= first[..., None]
    excursions = np.where(after_reach & outside, position_error, -np.inf).max(-1, initial=-np.inf)
    overshoot = np.where(reached, np.where(excursions == -np.inf, 0.0, excursions), np.nan)
    return dict(
        reached=reached,
        time_to_reach=np.where(reached, first_time + first * dt, np.inf),
        held_to_end=held,
        settling_time=np.where(settled, first_time + settle * dt, np.inf),
        left_after_reach=reached & ~held,
        overshoot=overshoot,
    )


def limit_violation(values, lower, upper) -> np.ndarray:
    """Largest excursion of values [..., steps, dof] outside [lower, upper] (each [dof]); 0 if none. [...]"""
    values = np.asarray(values, np.float64)
    lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    excess = np.maximum(np.maximum(values - upper, lower - values), 0.0)
    return excess.max(axis=(-2, -1))


def velocity_violation(velocities, limits) -> np.ndarray:
    """Largest |qd| - limit over [..., steps, dof] (limits [dof]); 0 if none. [...]"""
    limits = np.asarray(limits, np.float64)
    return limit_violation(velocities, -limits, limits)


def finite_difference_jerk(positions, dt: float) -> np.ndarray:
    """Third finite difference of positions [..., steps, dof] over dt^3: [..., steps - 3, dof]."""
    return np.diff(np.asarray(positions, np.float64), n=3, axis=-2) / dt**3


def path_length(positions) -> np.ndarray:
    """Length [m] of the polyline through positions [..., steps, 3] (the sum of its segment
    lengths; 0 for one sample). [...]

    For an EpisodeLog's ee_positions (rows at t = control_dt ... T) it leaves out the first
    period's motion from the start pose: under a millimetre for a command accelerating from rest
    at 5 rad/s^2.
    """
    positions = np.asarray(positions, np.float64)
    if positions.ndim < 2 or positions.shape[-1] != 3:
        raise ValueError(f"positions must be [..., steps, 3], got {positions.shape}")
    return np.linalg.norm(np.diff(positions, axis=-2), axis=-1).sum(-1)


def _rms(x, axes) -> np.ndarray:
    return np.sqrt(np.mean(np.square(x), axis=axes)) if np.size(x) else np.full(np.shape(x)[:1], np.nan)


def pose_errors(log):
    """(position error [W, T] in m, orientation error [W, T] in rad) of the logged end-effector
    against the target of each step (`log.goal_positions` / `goal_quaternions`: [W, T, 3 / 4])."""
    ee_positions = np.asarray(log.ee_positions, np.float64)
    goal_positions = np.asarray(log.goal_positions, np.float64)
    position = np.linalg.norm(ee_positions - goal_positions, axis=-1)
    goal_rotation = np.asarray(quaternion_to_matrix(np.asarray(log.goal_quaternions, np.float32)))  # [W, T, 3, 3]
    relative = np.einsum("wtji,wtjk->wtik", goal_rotation, np.asarray(log.ee_rotations))  # R_g^T R
    orientation = np.asarray(rotation_angle(relative.astype(np.float32)), np.float64)
    return position, orientation


def episode_metrics(log, chain: KinematicChain, position_tolerance: float = POSITION_TOLERANCE,
                    orientation_tolerance: float = ORIENTATION_TOLERANCE, hold_time: float = HOLD_TIME,
                    torque_limits=None) -> dict:
    """Per-episode metrics of an EpisodeLog ([worlds] arrays unless noted), all numpy.

    position_error / orientation_error [W, T]; final_position_error, final_orientation_error;
    reached, time_to_reach [s] (inf if never), held_to_end, settling_time [s], left_after_reach,
    overshoot [m] (see `reach_metrics`); success = held_to_end (reached and kept within tolerance
    to the end of the episode; a goal reached and then left is not a success); joint_limit_violation
    [rad] and velocity_limit_violation [rad/s] (0 if none); ee_path_length [m] (`path_length` of
    the logged end-effector positions); max_self_penetration,
    max_scene_penetration [m]; contact_steps, self_contact_steps, scene_contact_steps (control
    steps with any penetrating contact); jerk_rms, jerk_max [rad/s^3] (finite differences of the
    plant positions at control_dt); tracking_error_max, tracking_error_rms [rad] (command vs plant
    at the time the command was meant for); max_torque_ratio (|tau| / limit, when torque_limits
    [dof] is given, e.g. plant.torque_limits).
    """
    if not isinstance(chain, KinematicChain):
        raise TypeError(f"chain must be a KinematicChain, got {type(chain).__name__}")
    q = np.asarray(log.joint_positions, np.float64)
    if q.ndim != 3 or q.shape[-1] != chain.dof:
        raise ValueError(f"log.joint_positions must be [worlds, steps, {chain.dof}], got {q.shape}")
    dt = float(log.control_dt)
    position, orientation = pose_errors(log)
    reach = reach_metrics(position, orientation, dt, position_tolerance, orientation_tolerance, hold_time)
    jerk = finite_difference_jerk(q, dt)
    tracking = np.asarray(log.commanded_positions, np.float64) - q
    self_depth = np.asarray(log.self_penetration, np.float64)
    scene_depth = np.asarray(log.scene_penetration, np.float64)
    metrics = dict(
        position_error=position,
        orientation_error=orientation,
        final_position_error=position[:, -1],
        final_orientation_error=orientation[:, -1],
        **reach,
        success=reach["held_to_end"],
        joint_limit_violation=limit_violation(q, chain.lower_limits, chain.upper_limits),
        velocity_limit_violation=velocity_violation(log.joint_velocities, chain.velocity_limits),
        ee_path_length=path_length(log.ee_positions),
        max_self_penetration=self_depth.max(-1),
        max_scene_penetration=scene_depth.max(-1),
        contact_steps=(np.asarray(log.num_contacts) > 0).sum(-1),
        self_contact_steps=(self_depth > 0).sum(-1),
        scene_contact_steps=(scene_depth > 0).sum(-1),
        jerk_rms=_rms(jerk, (-2, -1)),
        jerk_max=np.abs(jerk).max(axis=(-2, -1)) if jerk.size else np.full(q.shape[0], np.nan),
        tracking_error_max=np.abs(tracking).max(axis=(-2, -1)),
        tracking_error_rms=_rms(tracking, (-2, -1)),
    )
    if torque_limits is not None:
        limits = np.asarray(torque_limits, np.float64)
        if limits.shape != (chain.dof,):
            raise ValueError(f"torque_limits must be [{chain.dof}], got {limits.shape}")
        metrics["max_torque_ratio"] = (np.abs(np.asarray(log.torques, np.float64)) / limits).max(axis=(-2, -1))
    return metrics


_SUMMARY_INPUTS = ("success", "reached", "held_to_end", "left_after_reach", "time_to_reach", "settling_time",
                   "overshoot", "final_position_error", "final_orientation_error", "joint_limit_violation",
                   "velocity_limit_violation", "max_self_penetration", "max_scene_penetration", "tracking_error_max",
                   "jerk_rms")


def summarize(metrics: dict) -> dict:
    """Scalars over a batch of episodes from `episode_metrics`.

    success_rate (held to the end); reach_rate (reached, held or not); num_left_after_reach;
    median / p95 final position error; median final orientation error; median time to reach over
    the episodes that reached and median settling time over those held to the end (NaN if none);
    median and max overshoot over the episodes that reached (NaN if none); maxima of the limit
    violations, penetrations and tracking error; median RMS jerk; median end-effector path length
    (when the metrics have it).
    """
    missing = [name for name in _SUMMARY_INPUTS if name not in metrics]
    if missing:
        raise ValueError(f"summarize takes the dict of episode_metrics; this one lacks {', '.join(missing)}")
    success = np.asarray(metrics["success"], bool)
    reached = np.asarray(metrics["reached"], bool)
    held = np.asarray(metrics["held_to_end"], bool)
    reach_times = np.asarray(metrics["time_to_reach"])[reached]
    settling_times = np.asarray(metrics["settling_time"])[held]
    overshoot = np.asarray(metrics["overshoot"])[reached]
    final_position = np.asarray(metrics["final_position_error"])

    def median(values) -> float:
        return float(np.median(values)) if values.size else math.nan

    summary = dict(
        num_episodes=int(success.size),
        success_rate=float(success.mean()) if success.size else math.nan,
        reach_rate=float(reached.mean()) if reached.size else math.nan,
        num_left_after_reach=int(np.sum(metrics["left_after_reach"])),
        median_final_position_error=float(np.median(final_position)),
        p95_final_position_error=float(np.percentile(final_position, 95)),
        median_final_orientation_error=float(np.median(metrics["final_orientation_error"])),
        median_time_to_reach=median(reach_times),
        median_settling_time=median(settling_times),
        median_overshoot=median(overshoot),
        max_overshoot=float(np.max(overshoot)) if overshoot.size else math.nan,
        max_joint_limit_violation=float(np.max(metrics["joint_limit_violation"])),
        max_velocity_limit_violation=float(np.max(metrics["velocity_limit_violation"])),
        max_self_penetration=float(np.max(metrics["max_self_penetration"])),
        max_scene_penetration=float(np.max(metrics["max_scene_penetration"])),
        max_tracking_error=float(np.max(metrics["tracking_error_max"])),
        median_jerk_rms=float(np.median(metrics["jerk_rms"])),
    )
    if "ee_path_length" in metrics:
        summary["median_ee_path_length"] = float(np.median(metrics["ee_path_length"]))
    if "max_torque_ratio" in metrics:
        summary["max_torque_ratio"] = float(np.max(metrics["max_torque_ratio"]))
    return summary
