"""Reach / hold / settle metrics (storm_jax.tasks.metrics) on synthetic error traces: numpy only.

dt = 0.02 s and hold_time = 0.2 s throughout unless noted: a hold is 10 intervals, 11 samples.
Sample k is at t = (k + 1) dt (an EpisodeLog's rows).
"""

import math
import types

import numpy as np
import pytest

import storm_jax
from storm_jax.tasks.metrics import episode_metrics, reach_metrics, summarize, time_to_reach

DT = 0.02
STEPS = 40
INSIDE, OUTSIDE = 0.005, 0.05  # position errors [m] (tolerance 0.01)


def trace(*inside_ranges, steps=STEPS, outside=OUTSIDE):
    """Position errors [steps]: INSIDE on the given [start, stop) ranges, `outside` elsewhere."""
    errors = np.full(steps, outside)
    for start, stop in inside_ranges:
        errors[start:stop] = INSIDE
    return errors


def metrics_of(position, orientation=None, **kwargs):
    position = np.asarray(position, np.float64)
    orientation = np.zeros_like(position) if orientation is None else orientation
    return reach_metrics(position, orientation, DT, **kwargs)


def test_reach_and_hold():
    result = metrics_of(trace((10, STEPS)))
    assert result["reached"] and result["held_to_end"] and not result["left_after_reach"]
    assert result["time_to_reach"] == pytest.approx(11 * DT)
    assert result["settling_time"] == pytest.approx(result["time_to_reach"])
    assert result["overshoot"] == 0.0


def test_reach_then_drift_away():
    errors = trace((5, 25))  # in from sample 5 (t = 6 dt) for 20 samples: reached
    errors[25:] = np.linspace(0.011, 0.04, STEPS - 25)  # then drifts out, slowly
    result = metrics_of(errors)
    assert result["reached"] and not result["held_to_end"] and result["left_after_reach"]
    assert result["time_to_reach"] == pytest.approx(6 * DT)
    assert result["overshoot"] == pytest.approx(0.04)
    assert result["settling_time"] == math.inf  # out at the end: never settled


def test_never_reached():
    errors = np.linspace(0.3, 0.011, STEPS)  # approaches, never within 1 cm
    result = metrics_of(errors)
    assert not result["reached"] and not result["held_to_end"] and not result["left_after_reach"]
    assert result["time_to_reach"] == math.inf and result["settling_time"] == math.inf
    assert math.isnan(result["overshoot"])


def test_reached_late_needs_the_whole_hold_before_the_end():
    short = metrics_of(trace((STEPS - 10, STEPS)))  # 10 samples < 11: not a hold
    assert not short["reached"] and not short["held_to_end"]
    assert short["settling_time"] == math.inf and math.isnan(short["overshoot"])
    exact = metrics_of(trace((STEPS - 11, STEPS)))  # exactly 11 samples: reached and held
    assert exact["reached"] and exact["held_to_end"]
    assert exact["time_to_reach"] == pytest.approx((STEPS - 10) * DT) == exact["settling_time"]


def test_settling_after_a_transient_excursion():
    errors = trace((5, 21), (25, STEPS))
    errors[21:25] = [0.015, 0.03, 0.02, 0.012]  # out for 4 samples, back at sample 25, then stays
    result = metrics_of(errors)
    assert result["reached"] and not result["held_to_end"] and result["left_after_reach"]
    assert result["time_to_reach"] == pytest.approx(6 * DT)
    assert result["settling_time"] == pytest.approx(26 * DT)  # the time of sample 25, the return
    assert result["overshoot"] == pytest.approx(0.03)
    # Back for less than a hold before the end: reached, never settled.
    late = trace((5, 21), (STEPS - 5, STEPS))
    assert metrics_of(late)["settling_time"] == math.inf and metrics_of(late)["reached"]


def test_orientation_breaks_the_hold_and_nan_is_outside():
    orientation = np.zeros(STEPS)
    orientation[30] = 0.06  # one sample past 0.05 rad, position inside all along
    result = metrics_of(trace((0, STEPS)), orientation)
    assert result["reached"] and result["left_after_reach"] and result["overshoot"] == pytest.approx(INSIDE)
    assert result["settling_time"] == math.inf  # back at sample 31 with 9 samples left (< 11)
    errors = trace((0, STEPS))
    errors[20] = np.nan
    result = metrics_of(errors)
    assert result["reached"] and result["left_after_reach"] and math.isnan(result["overshoot"])
    assert result["settling_time"] == pytest.approx(22 * DT)


def test_overshoot_counts_samples_outside_by_orientation_at_their_position_error():
    orientation = np.zeros(STEPS)
    orientation[25:28] = 0.1
    position = trace((0, STEPS))
    position[25:28] = [0.006, 0.008, 0.007]
    result = metrics_of(position, orientation)
    assert result["left_after_reach"] and result["overshoot"] == pytest.approx(0.008)


def oracle(position, orientation, dt, position_tolerance, orientation_tolerance, hold_time, first_time):
    """The metrics of one trace, by plain loops over the samples."""
    steps = len(position)
    window = math.ceil(hold_time / dt - 1e-9) + 1
    inside = [p <= position_tolerance and a <= orientation_tolerance for p, a in zip(position, orientation)]
    reach = next((k for k in range(steps - window + 1) if all(inside[k:k + window])), None)
    settle = steps
    while settle > 0 and inside[settle - 1]:
        settle -= 1
    held = reach is not None and all(inside[reach:])
    if reach is None:
        overshoot = math.nan
    else:
        overshoot = max([position[k] for k in range(reach, steps) if not inside[k]], default=0.0)
    return dict(
        reached=reach is not None,
        time_to_reach=math.inf if reach is None else first_time + reach * dt,
        held_to_end=held,
        settling_time=first_time + settle * dt if steps - settle >= window else math.inf,
        left_after_reach=reach is not None and not held,
        overshoot=overshoot,
    )


def random_runs(rng, worlds, steps, inside_after_outside):
    """[worlds, steps] bool: runs of random length in (True, mean 12.5 samples) and out of tolerance
    (False, mean 2); after a run out, the next is in with probability `inside_after_outside`."""
    flags = np.zeros((worlds, steps), bool)
    for world in range(worlds):
        t, inside = 0, rng.random() < 0.3
        while t < steps:
            length = int(rng.geometric(0.08 if inside else 0.5))
            flags[world, t:t + length] = inside
            t += length
            inside = rng.random() < (0.4 if inside else inside_after_outside)
    return flags


@pytest.mark.parametrize("dt, hold_time, first_time", [(0.02, 0.2, None), (0.05, 0.1, 0.0), (0.01, 0.0, 0.3)])
def test_against_a_loop_oracle_on_random_traces(dt, hold_time, first_time):
    rng = np.random.default_rng(7)
    worlds, steps = 400, 50
    # Position and orientation each go in and out of tolerance; for half the worlds the orientation
    # stays within it throughout.
    position_inside = random_runs(rng, worlds, steps, 0.9)
    orientation_inside = random_runs(rng, worlds, steps, 0.95) | (rng.random((worlds, 1)) < 0.5)
    position = np.where(position_inside, rng.uniform(0, 0.01, (worlds, steps)),
                        rng.uniform(0.0101, 0.2, (worlds, steps)))
    orientation = np.where(orientation_inside, rng.uniform(0, 0.05, (worlds, steps)),
                           rng.uniform(0.051, 1.0, (worlds, steps)))
    result = reach_metrics(position, orientation, dt, hold_time=hold_time, first_time=first_time)
    assert set(result) == {"reached", "time_to_reach", "held_to_end", "settling_time", "left_after_reach", "overshoot"}
    np.testing.assert_array_equal(result["time_to_reach"],
                                  time_to_reach(position, orientation, dt, hold_time=hold_time, first_time=first_time))
    start = dt if first_time is None else first_time
    expected = [oracle(position[w], orientation[w], dt, 0.01, 0.05, hold_time, start) for w in range(worlds)]
    for name in result:
        np.testing.assert_allclose(result[name], [row[name] for row in expected], rtol=0, atol=1e-12, err_msg=name)
    # the sample holds every kind of episode (with the default 0.2 s hold, also some never reached)
    assert result["held_to_end"].any() and result["left_after_reach"].any()
    assert np.any(result["left_after_reach"] & np.isfinite(result["settling_time"]))  # left and came back
    assert np.any(result["left_after_reach"] & np.isinf(result["settling_time"]))  # left for good
    if first_time is None:
        assert not result["reached"].all()


def test_reach_metrics_batch_shapes_and_bad_input():
    errors = np.stack([trace((10, STEPS)), trace((5, 25)), trace()]).reshape(3, 1, STEPS)
    result = metrics_of(errors)
    assert all(np.shape(value) == (3, 1) for value in result.values())
    assert result["reached"][:, 0].tolist() == [True, True, False]
    with pytest.raises(ValueError, match="same shape"):
        reach_metrics(np.zeros((2, 5)), np.zeros((2, 4)), DT)
    with pytest.raises(ValueError, match="dt > 0"):
        reach_metrics(np.zeros(5), np.zeros(5), 0.0)
    empty = reach_metrics(np.zeros((2, 0)), np.zeros((2, 0)), DT)
    assert not empty["reached"].any() and np.all(empty["settling_time"] == math.inf)


# --- episode_metrics and summarize ---------------------------------------------------------------


def synthetic_log(chain, position_errors):
    """A log [W, T] whose end-effector sits `position_errors` [W, T] m from the goal along x, goal
    orientation throughout (an object with the EpisodeLog fields episode_metrics reads)."""
    worlds, steps = position_errors.shape
    q = np.array([0.0, -0.7853, 0.0, -2.356, 0.0, 1.5707, 0.7853])  # "ready"
    position, rotation = (np.asarray(x, np.float64) for x in storm_jax.link_pose(chain, q.astype(np.float32)))
    quaternion = np.asarray(storm_jax.matrix_to_quaternion(rotation.astype(np.float32)), np.float64)
    zeros = np.zeros((worlds, steps, chain.dof))
    joints = np.broadcast_to(q, (worlds, steps, chain.dof))
    return types.SimpleNamespace(
        joint_positions=joints, joint_velocities=zeros, commanded_positions=joints,
        ee_positions=position + position_errors[..., None] * np.array([1.0, 0.0, 0.0]),
        ee_rotations=np.broadcast_to(rotation, (worlds, steps, 3, 3)),
        goal_positions=np.tile(position, (worlds, steps, 1)), goal_quaternions=np.tile(quaternion, (worlds, steps, 1)),
        self_penetration=np.zeros((worlds, steps)), scene_penetration=np.zeros((worlds, steps)),
        num_contacts=np.zeros((worlds, steps), int), torques=zeros, control_dt=DT)


def test_episode_metrics_success_is_held_to_the_end_and_summary():
    chain = storm_jax.load_robot("franka_panda").chain
    drift = trace((5, 25))
    drift[25:] = np.linspace(0.011, 0.04, STEPS - 25)
    excursion = trace((5, 21), (25, STEPS))
    excursion[21:25] = [0.015, 0.03, 0.02, 0.012]
    errors = np.stack([trace((10, STEPS)), drift, excursion, trace()])  # held, drifted, came back, never
    metrics = episode_metrics(synthetic_log(chain, errors), chain)
    assert metrics["reached"].tolist() == [True, True, True, False]
    assert metrics["held_to_end"].tolist() == [True, False, False, False]
    assert metrics["success"].tolist() == metrics["held_to_end"].tolist()
    assert metrics["left_after_reach"].tolist() == [False, True, True, False]
    np.testing.assert_allclose(metrics["time_to_reach"], [11 * DT, 6 * DT, 6 * DT, np.inf], atol=1e-9)
    np.testing.assert_allclose(metrics["settling_time"], [11 * DT, np.inf, 26 * DT, np.inf], atol=1e-9)
    np.testing.assert_allclose(metrics["overshoot"], [0.0, 0.04, 0.03, np.nan], atol=1e-6)
    summary = summarize(metrics)
    assert summary["num_episodes"] == 4 and summary["success_rate"] == 0.25 and summary["reach_rate"] == 0.75
    assert summary["num_left_after_reach"] == 2
    assert summary["median_time_to_reach"] == pytest.approx(6 * DT)  # over the three reached
    assert summary["median_settling_time"] == pytest.approx(11 * DT)  # over the one held
    assert summary["median_overshoot"] == pytest.approx(0.03, abs=1e-6)
    assert summary["max_overshoot"] == pytest.approx(0.04, abs=1e-6)
    assert summary["max_self_penetration"] == 0.0 and summary["max_scene_penetration"] == 0.0


def test_summary_when_nothing_is_reached():
    chain = storm_jax.load_robot("franka_panda").chain
    summary = summarize(episode_metrics(synthetic_log(chain, np.stack([trace(), trace()])), chain))
    assert summary["success_rate"] == 0.0 and summary["reach_rate"] == 0.0 and summary["num_left_after_reach"] == 0
    for name in ("median_time_to_reach", "median_settling_time", "median_overshoot", "max_overshoot"):
        assert math.isnan(summary[name]), name
    with pytest.raises(ValueError, match="lacks reached, held_to_end"):
        summarize({"success": np.array([True])})
