"""The planar reacher of Fig. 3: signed distances in the plane vs hand-computed values, the obstacle cost,
and the closed loop from the Fig. 3 start to its goal without entering an obstacle."""

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

import storm_jax as sj
from storm_jax.costs import EndEffectorObstacleCost
from storm_jax.ablations import FIG3_TASK, markdown_table, planar_reacher_config, planar_summary, run_planar, save_table
from storm_jax.ablations.planar import PlanarTask, sample_start_goal_pairs

BOX = ((0.0, 0.0), (0.2, 0.1))  # centre, half extents: x in [-0.2, 0.2], y in [-0.1, 0.1]


def planar_sd(points, circles=(), boxes=()):
    """Signed distance of 2-D points to discs / rectangles, through the planar scene's World (z = 0)."""
    return PlanarTask(circles=circles, boxes=boxes).signed_distance(points)


@pytest.mark.parametrize("point, expected", [
    ((0.0, 0.0), -0.1),          # centre: the nearest edges are the long ones, 0.1 away
    ((0.15, 0.0), -0.05),        # inside, nearest the right edge
    ((0.0, 0.08), -0.02),        # inside, nearest the top edge
    ((0.2, 0.0), 0.0),           # on an edge
    ((0.5, 0.0), 0.3),           # outside, facing an edge
    ((0.0, -0.4), 0.3),
    ((0.5, 0.5), 0.5),           # outside a corner: hypot(0.3, 0.4)
    ((-0.23, -0.14), 0.05),      # outside the opposite corner: hypot(0.03, 0.04)
    ((0.2, 0.1), 0.0),           # on a corner
])
def test_box_signed_distance(point, expected):
    (cx, cy), (hw, hh) = BOX
    assert float(planar_sd(np.array(point), boxes=((cx, cy, hw, hh),))) == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize("point, expected", [
    ((1.0, 1.0), -0.5), ((1.3, 1.0), -0.2), ((2.0, 1.0), 0.5), ((1.3, 1.4), 0.0), ((0.0, 0.0), math.sqrt(2) - 0.5),
])
def test_circle_signed_distance(point, expected):
    assert float(planar_sd(np.array(point), circles=((1.0, 1.0, 0.5),))) == pytest.approx(expected, abs=1e-5)


def test_union_is_the_minimum_and_batches():
    circles, boxes = ((1.0, 1.0, 0.5),), ((0.0, 0.0, 0.2, 0.1),)
    points = np.array([[0.0, 0.0], [1.0, 1.0], [0.6, 0.5], [-1.0, 0.0]])
    sd = planar_sd(points, circles, boxes)
    expected = [-0.1, -0.5, min(math.hypot(0.4, 0.5) - 0.5, math.hypot(0.4, 0.4)), 0.8]
    np.testing.assert_allclose(sd, expected, atol=1e-5)
    assert planar_sd(np.zeros((4, 7, 2)), circles, boxes).shape == (4, 7)
    assert np.isinf(planar_sd(np.zeros((3, 2)))).all()  # no shapes: free space


def _rollout(xy):
    xy = jnp.asarray(xy, jnp.float32)
    horizon = xy.shape[0]
    ee = jnp.concatenate([xy, jnp.zeros((horizon, 1))], -1)
    zeros = jnp.zeros((horizon, 2))
    return sj.Rollout(zeros, zeros, zeros, jnp.full(horizon, 0.02), ee, jnp.tile(jnp.eye(3), (horizon, 1, 1)),
                      jnp.zeros((horizon, 6, 2)), ee[:, None], jnp.tile(jnp.eye(3), (horizon, 1, 1, 1)),
                      jnp.zeros(2))


def test_obstacle_cost_is_a_hinge_on_the_signed_distance_plus_an_indicator():
    chain = sj.load_robot("point_robot").chain
    world = PlanarTask(boxes=((0.0, 0.0, 0.2, 0.1),), circles=((1.0, 1.0, 0.5),)).world()
    term = EndEffectorObstacleCost(weight=10.0, world=world, margin=0.1, collision_weight=7.0)
    points = [(0.0, 0.0), (0.25, 0.0), (0.5, 0.0), (1.0, 1.0)]  # sd: -0.1, 0.05, 0.3, -0.5
    cost = np.asarray(term(_rollout(points), None, None, chain))
    np.testing.assert_allclose(cost, [10 * 0.2 + 7, 10 * 0.05, 0.0, 10 * 0.6 + 7], atol=1e-4)
    assert term.name == "ee_obstacles" and term.active
    assert hash(term) == hash(dataclasses.replace(term))  # static config
    np.testing.assert_array_equal(EndEffectorObstacleCost()(_rollout(points), None, None, chain), 0.0)  # no world: free
    for bad in (dict(margin=-0.1), dict(weight=-1.0), dict(collision_weight=float("nan"))):
        with pytest.raises(ValueError):
            EndEffectorObstacleCost(**bad)
    with pytest.raises(TypeError, match="World"):
        EndEffectorObstacleCost(world=((0.0, 0.0, 0.5),))


def test_fig3_task_start_and_goal_are_free():
    assert FIG3_TASK.signed_distance(FIG3_TASK.start) > 0.2 and FIG3_TASK.signed_distance(FIG3_TASK.goal) > 0.2
    segment = np.linspace(FIG3_TASK.start, FIG3_TASK.goal, 200)
    assert FIG3_TASK.signed_distance(segment).min() < 0  # the straight line is blocked: it must go around
    starts, goals = sample_start_goal_pairs(FIG3_TASK, 6, seed=1)
    np.testing.assert_allclose(starts[0], FIG3_TASK.start)
    np.testing.assert_allclose(goals[0], FIG3_TASK.goal)
    assert FIG3_TASK.signed_distance(np.concatenate([starts, goals])).min() >= 0.1


def test_reaches_the_fig3_goal_without_entering_an_obstacle():
    config = planar_reacher_config()  # Halton + B-spline, the default sampler
    assert config.sampler.strategy == "halton_bspline"
    episodes = run_planar(config, seeds=[0, 1], num_steps=250)  # 5 s, the Fig. 3 start and goal twice
    sd = episodes.signed_distance
    assert sd.shape == (2, 251)
    assert (sd > 0).all(), f"entered an obstacle: min signed distance {sd.min(-1)}"
    assert episodes.reached.all() and episodes.success.all(), episodes.time_to_goal
    assert (episodes.time_to_goal < 4.0).all()
    final = episodes.positions[:, -1]
    assert np.linalg.norm(final - np.asarray(FIG3_TASK.goal), axis=-1).max() < FIG3_TASK.goal_tolerance
    straight = np.linalg.norm(np.subtract(FIG3_TASK.goal, FIG3_TASK.start))
    assert (episodes.path_length > straight).all() and (episodes.path_length < 1.3 * straight).all()
    assert episodes.top_paths.shape == (2, 250, 5, 30, 2) and np.isfinite(episodes.jerk_rms).all()
    # the executed path really is what the kinematic plant did: semi-implicit Euler of the commands
    dt = episodes.control_dt
    velocities = episodes.velocities[:, :-1] + dt * episodes.accelerations
    np.testing.assert_allclose(episodes.positions[:, 1:], episodes.positions[:, :-1] + dt * velocities, atol=1e-5)
    summary = planar_summary(episodes)
    assert summary["success_rate"] == 1.0 and summary["collisions"] == 0


def test_comb_filter_run_and_tables(tmp_path, monkeypatch):
    episodes = run_planar(planar_reacher_config("halton_comb", num_particles=64), seeds=3, num_steps=40,
                          keep_paths=False)
    assert episodes.top_paths is None and episodes.positions.shape == (1, 41, 2)
    rows = [{"strategy": "halton_comb", **planar_summary(episodes)}]
    text = markdown_table(rows)
    assert text.splitlines()[0].startswith("| strategy | episodes | success_rate")
    monkeypatch.delenv("STORM_JAX_NOTEBOOK_OUTPUT", raising=False)
    assert save_table(rows, "planar") is None  # no folder named: nothing written
    monkeypatch.setenv("STORM_JAX_NOTEBOOK_OUTPUT", str(tmp_path / "out"))
    path = save_table(rows, "planar")
    assert path == tmp_path / "out" / "planar.csv"
    assert path.read_text().splitlines()[0].startswith("strategy,episodes,success_rate")


def test_rerunning_a_config_does_not_recompile():
    config = planar_reacher_config(num_particles=16, horizon=8)
    run_planar(config, seeds=[0, 1], num_steps=5, keep_paths=False)
    from storm_jax.ablations.planar import planar_loop, planar_reacher_task

    built = planar_loop.cache_info().currsize
    run_planar(config, starts=[[-0.7, -0.8], [-0.8, -0.6]], goals=[[0.7, 0.7], [0.6, 0.8]], seeds=[4, 5],
               num_steps=5, keep_paths=False)
    assert planar_loop.cache_info().currsize == built
    loop = planar_loop(config, planar_reacher_task(), 5, False)
    assert loop.simulate._cache_size() == 1
    with pytest.raises(ValueError, match="starts and goals"):
        run_planar(config, starts=np.zeros((2, 3)), seeds=[0, 1], num_steps=5)
