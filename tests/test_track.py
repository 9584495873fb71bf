"""The moving-target task: target paths, the perception model (latency, noise, the constant-velocity
filter) against hand-made signals, and prediction closing the lag in the closed loop."""

import numpy as np
import pytest

import storm_jax as sj
from storm_jax import sim
from storm_jax.controller import rollout as stage_rollout
from storm_jax.tasks.track import (
    PATHS,
    Perception,
    perceive,
    reacquire_times,
    target_path,
    tracking_errors,
    tracking_schedule,
    tracking_task,
)

DT = 0.02
START = np.array([0.4, 0.3, 0.5])


def test_paths_start_at_the_start_and_have_their_shape():
    for kind in PATHS:
        path = target_path(kind, 6.0, DT, START, seed=1)
        assert path.shape == (301, 3) and np.allclose(path[0], START)
    circle = target_path("circle", 10.0, DT, START)
    centre = START - [0.15, 0.0, 0.0]
    np.testing.assert_allclose(np.linalg.norm(circle - centre, axis=-1), 0.15, atol=1e-12)
    np.testing.assert_allclose(circle[-1], START, atol=1e-9)  # one lap in 10 s
    fast = target_path("circle_fast", 4.0, DT, START)
    np.testing.assert_allclose(fast[-1], START, atol=1e-9)  # one lap in 4 s
    steps = target_path("steps", 9.0, DT, START, seed=3)
    jumps = np.linalg.norm(np.diff(steps, axis=0), axis=-1)
    moved = np.flatnonzero(jumps > 0)
    assert list(moved + 1) == [150, 300, 450]  # at 3, 6 and 9 s
    assert np.all((jumps[moved] >= 0.2 - 1e-9) & (jumps[moved] <= 0.4 + 1e-9))
    walk = target_path("random_walk", 20.0, DT, START, seed=2)
    assert np.all(np.abs(walk - START) <= np.array([0.25, 0.25, 0.15]) + 1e-9)
    with pytest.raises(ValueError, match="unknown target path"):
        target_path("spiral", 1.0, DT, START)


def test_perception_latency_noise_and_filter():
    t = np.arange(301) * DT
    line = START + np.outer(t, [0.1, -0.05, 0.0])  # constant velocity
    raw, estimate, velocity = perceive(line, DT, Perception(position_noise=0.0, latency=0.03, rate_hz=30.0))
    # a raw sample is the target as it was when sampled: 30-63 ms old at 30 Hz with 30 ms latency
    lag = np.linalg.norm(line - raw, axis=-1) / np.linalg.norm([0.1, -0.05, 0.0])
    assert lag[10:].min() >= 0.03 - 1e-9 and lag[10:].max() <= 0.03 + 1 / 30 + 1e-9
    # the filter locks onto a constant velocity and extrapolates over the age of the sample
    np.testing.assert_allclose(velocity[-50:], np.broadcast_to([0.1, -0.05, 0.0], (50, 3)), atol=1e-4)
    np.testing.assert_allclose(estimate[-50:], line[-50:], atol=1e-5)
    noisy_raw, noisy_estimate, _ = perceive(line, DT, Perception(position_noise=0.005), seed=4)
    assert 0.003 < np.std(noisy_raw[50:] - raw[50:]) < 0.007  # the configured 5 mm
    assert np.std(noisy_estimate[50:] - line[50:]) < np.std(noisy_raw[50:] - line[50:])  # the filter averages
    with pytest.raises(ValueError, match="rate_hz"):
        Perception(rate_hz=0.0)


def test_reacquire_times_and_errors_by_hand():
    errors = np.full(300, 0.1)
    errors[149 + 20:299] = 0.0  # the first jump (row 149) is re-acquired after 21 rows, the second (299) never
    times = reacquire_times(errors, DT, 3.0)
    assert times.shape == (2,) and times[0] == pytest.approx(21 * DT) and np.isinf(times[1])


@pytest.fixture(scope="module")
def panda():
    return sj.load_robot("franka_panda")


def test_prediction_closes_the_lag_on_a_moving_target(panda):
    """A 0.15 m circle at 10 s per lap on the kinematic plant: the target predicted at constant
    velocity is followed more closely than the same (noise-free) perception without prediction."""
    chain, start = panda.chain, panda.configuration("start")
    # horizon 30 (1.95 s): at horizon 15 (1 s) this small controller did not leave the start for a
    # target 27 cm away (measured 2026-12-15; at 30 it gets within 2 cm of a static one in 1.5 s)
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=64, horizon=30, iterations=1), tracking_task())
    steps = 150
    position, rotation = (np.asarray(x, np.float64) for x in sj.link_pose(chain, start))
    quaternion = np.asarray(sj.matrix_to_quaternion(np.asarray(rotation, np.float32)), np.float64)
    path = target_path("circle", steps * DT, DT, position)
    raw, estimate, velocity = perceive(path, DT, Perception(position_noise=0.0))
    loop = sim.make_closed_loop(controller, sim.make_kinematic_plant(chain, DT), sim.LoopConfig(num_steps=steps))
    lag = {}
    for name, schedule in (("prediction", tracking_schedule(chain, estimate[:steps], quaternion, velocity[:steps])),
                           ("none", tracking_schedule(chain, raw[:steps], quaternion))):
        batched = sj.stack_problems([schedule])
        first = sj.make_goal(chain, schedule.position[0], quaternion, velocity=schedule.velocity[0])
        log = loop.run(start[None], [first], 0, schedule=batched)
        lag[name] = float(np.median(tracking_errors(log, path)[0, 50:]))
    assert loop.simulate._cache_size() == 1  # both modes: one compiled loop
    print("median distance to the target:", lag)
    assert lag["prediction"] < 0.7 * lag["none"], lag


def test_pose_cost_predicts_a_moving_goal_at_constant_velocity(panda):
    chain = panda.chain
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=16, horizon=10, iterations=1))
    rollout = stage_rollout(controller.setup, sj.make_state(panda.configuration("start")),
                                 np.random.default_rng(0).normal(0, 1, (10, 7)).astype(np.float32))
    velocity = np.array([0.1, -0.2, 0.05])
    moving = sj.make_goal(chain, [0.4, 0.3, 0.5], velocity=velocity)
    term = sj.GoalPoseCost(orientation_weight=0.0)
    times = np.cumsum(np.asarray(controller.setup.dt, np.float64))  # row h is the state at the end of step h
    expected = 100.0 * np.linalg.norm(np.asarray(rollout.ee_positions, np.float64)
                                      - (np.array([0.4, 0.3, 0.5]) + times[:, None] * velocity), axis=-1)
    np.testing.assert_allclose(term(rollout, moving, None, chain), expected, rtol=1e-5)
    standing = sj.make_goal(chain, [0.4, 0.3, 0.5])
    np.testing.assert_allclose(term(rollout, standing, None, chain), 100.0 * np.linalg.norm(
        np.asarray(rollout.ee_positions, np.float64) - [0.4, 0.3, 0.5], axis=-1), rtol=1e-5)
    with pytest.raises(ValueError, match="velocity"):
        sj.make_goal(chain, [0.4, 0.3, 0.5], velocity=[0.1, np.nan, 0.0])
