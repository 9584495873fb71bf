"""The learned scene-collision checker: encoder / query shapes, masking, gradients, the committed
weights against a trivial baseline on fresh scenes, the cost's single compile across scene updates."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import storm_jax as sj
from storm_jax.costs.base import Rollout
from storm_jax.learned import (LearnedSceneCollisionCost, SceneCode, SceneCollisionConfig, default_scene_collision_weights,
                               init_scene_collision_net, load_scene_collision_net, save_scene_collision_net)

TINY = SceneCollisionConfig(point_features=(8, 16), code_size=16, query_width=8, query_layers=2, frequencies=1)


@pytest.fixture(scope="module")
def tiny_net():
    return init_scene_collision_net(TINY, jax.random.key(0))


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(0)
    return jnp.asarray(rng.uniform(0.1, 0.8, (64, 3)), jnp.float32), jnp.asarray(rng.random(64) > 0.2)


def test_shapes_and_range(tiny_net, cloud):
    code = tiny_net.encode(*cloud)
    assert code.scale.shape == code.shift.shape == (TINY.query_layers, TINY.query_width)
    assert code.scale.dtype == jnp.float32 and bool(code.occupied)
    points = jax.random.uniform(jax.random.key(1), (4, 5, 6, 3))
    distance = tiny_net.distance(code, points)
    low, high = TINY.clearance_range
    assert distance.shape == (4, 5, 6) and distance.dtype == jnp.float32
    assert np.all((np.asarray(distance) >= low) & (np.asarray(distance) <= high))


def test_invalid_and_floor_points_do_not_change_the_code(tiny_net, cloud):
    points, valid = cloud
    code = tiny_net.encode(points, valid)
    rng = np.random.default_rng(1)
    junk = jnp.asarray(rng.uniform(-5, 5, (40, 3)), jnp.float32).at[0].set(jnp.nan)
    floor = jnp.asarray(np.c_[rng.uniform(0, 1, (10, 2)), np.full(10, 0.5 * TINY.crop_below)], jnp.float32)
    more = tiny_net.encode(jnp.concatenate([points, junk, floor]),
                           jnp.concatenate([valid, jnp.zeros(40, bool), jnp.ones(10, bool)]))
    np.testing.assert_array_equal(np.asarray(more.scale), np.asarray(code.scale))
    np.testing.assert_array_equal(np.asarray(more.shift), np.asarray(code.shift))
    # ...while a valid point does (the mask is what leaves the others out)
    moved = tiny_net.encode(points, valid.at[jnp.argmin(valid)].set(True))
    assert not np.array_equal(np.asarray(moved.shift), np.asarray(code.shift))


def test_an_empty_cloud_is_free_space(tiny_net, cloud):
    code = tiny_net.encode(cloud[0], jnp.zeros_like(cloud[1]))
    assert not bool(code.occupied)
    np.testing.assert_array_equal(np.asarray(tiny_net.distance(code, cloud[0])), np.float32(TINY.clearance_range[1]))
    assert tiny_net.empty_code().scale.shape == code.scale.shape


def test_gradients_are_finite(tiny_net, cloud):
    def loss(params, points):
        net = tiny_net._replace(params=params)
        return (net.distance(net.encode(*cloud), points) ** 2).sum()

    queries = jnp.asarray(np.random.default_rng(2).uniform(0, 0.8, (32, 3)), jnp.float32)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1)))(tiny_net.params, queries)
    leaves = jax.tree.leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in leaves)
    assert any(np.any(np.asarray(g) != 0) for g in jax.tree.leaves(grads[0]["encoder"]))  # the code is trained too


def test_bad_input_fails_before_tracing(tiny_net, cloud):
    points, valid = cloud
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        tiny_net.encode(points[:, :2], valid)
    with pytest.raises(ValueError, match="valid"):
        tiny_net.encode(points, valid[:-1])
    with pytest.raises(TypeError, match="boolean"):
        tiny_net.encode(points, valid.astype(jnp.float32))
    with pytest.raises(TypeError, match="SceneCode"):
        tiny_net.distance((1, 2), points)
    wrong = SceneCode(scale=jnp.zeros((3, 3)), shift=jnp.zeros((3, 3)), occupied=jnp.asarray(True))
    with pytest.raises(ValueError, match="scale / shift"):
        tiny_net.distance(wrong, points)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        tiny_net.distance(tiny_net.encode(points, valid), points[:, :2])
    with pytest.raises(ValueError, match="clearance_range"):
        SceneCollisionConfig(clearance_range=(0.1, 0.3))
    with pytest.raises(ValueError, match="point_features"):
        SceneCollisionConfig(point_features=(8, 0))
    with pytest.raises(FileNotFoundError, match="train_scene_collision"):
        LearnedSceneCollisionCost(weights_file="/nonexistent/net.npz")
    with pytest.raises(dataclasses.FrozenInstanceError):
        TINY.code_size = 3


def test_save_load_round_trip_and_mismatch(tiny_net, cloud, tmp_path):
    path = tmp_path / "net.npz"
    save_scene_collision_net(path, tiny_net)
    loaded = load_scene_collision_net(path)
    assert loaded.config == TINY
    code = tiny_net.encode(*cloud)
    np.testing.assert_allclose(np.asarray(loaded.distance(loaded.encode(*cloud), cloud[0])),
                               np.asarray(tiny_net.distance(code, cloud[0])), atol=1e-6)
    other = init_scene_collision_net(dataclasses.replace(TINY, query_width=4), jax.random.key(1))
    with np.load(path) as data:
        arrays = dict(data)
    arrays["head/Dense_0/kernel"] = np.asarray(other.params["head"]["Dense_0"]["kernel"])
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match="do not match"):
        load_scene_collision_net(tmp_path / "bad.npz")


def fixed_scene(rng):
    """(cloud points [N, 3], valid [N], queries [Q, 3], exact signed distance [Q]) of one random scene
    of 2 spheres and 2 axis-aligned boxes, in numpy: the surface points facing one of experiment
    perceive.py's two cameras, 3 mm noise; queries uniform in the workspace and near the surfaces."""
    spheres = np.c_[rng.uniform((0.2, -0.6, 0.1), (0.8, 0.6, 0.7), (2, 3)), rng.uniform(0.05, 0.14, 2)]
    boxes = np.c_[rng.uniform((0.2, -0.6, 0.1), (0.8, 0.6, 0.7), (2, 3)), rng.uniform(0.04, 0.18, (2, 3))]

    def distance(p):
        d = [np.linalg.norm(p - s[:3], axis=-1) - s[3] for s in spheres]
        for b in boxes:
            q = np.abs(p - b[:3]) - b[3:]
            d.append(np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0))
        return np.min(d, axis=0)

    # surface samples: sphere directions, and box faces (axis k, side +-1)
    u = rng.normal(size=(2, 400, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    points = [spheres[i, :3] + spheres[i, 3] * u[i] for i in range(2)]
    normals = list(u)
    for b in boxes:
        local = rng.uniform(-1, 1, (600, 3))
        axis, side = rng.integers(0, 3, 600), rng.choice((-1.0, 1.0), 600)
        local[np.arange(600), axis] = side
        points.append(b[:3] + local * b[3:])
        normals.append(np.eye(3)[axis] * side[:, None])
    points, normals = np.concatenate(points), np.concatenate(normals)
    cameras = np.array([(1.5, -0.3, 1.0), (0.3, 1.5, 1.0)])
    facing = np.einsum("nk,cnk->cn", normals, cameras[:, None] - points[None]).max(0) > 0
    valid = facing & (distance(points) > -2e-3) & (points[:, 2] > 0)
    points = points + 0.003 * rng.normal(size=points.shape)
    near = points[rng.integers(0, len(points), 100)] + rng.normal(0, 0.04, (100, 3))
    queries = np.concatenate([rng.uniform((-0.2, -0.8, 0.0), (1.0, 0.8, 1.0), (100, 3)), near])
    return points.astype(np.float32), valid, queries.astype(np.float32), distance(queries)


def test_committed_weights_beat_the_mean_on_fresh_scenes():
    """On scenes made here (not by the training's sampler), the shipped net's clearance error is
    well below that of predicting the test set's own mean clearance, and with the cost's default
    2 cm margin it flags most queries inside an obstacle and few of those more than 10 cm away."""
    path = default_scene_collision_weights()
    assert path.stat().st_size < 1_000_000
    net = load_scene_collision_net()
    low, high = net.config.clearance_range
    rng = np.random.default_rng(12345)
    predict = jax.jit(lambda points, valid, queries: net.distance(net.encode(points, valid), queries))
    predicted, truth = [], []
    for _ in range(4):
        points, valid, queries, distances = fixed_scene(rng)
        predicted.append(np.asarray(predict(points, valid, queries)))
        truth.append(np.clip(distances, low, high))
    predicted, truth = np.concatenate(predicted), np.concatenate(truth)
    assert np.abs(predicted - truth).mean() < 0.6 * np.abs(truth - truth.mean()).mean()
    flagged = predicted < 0.02
    assert (truth <= 0).sum() > 20 and flagged[truth <= 0].mean() > 0.7 and flagged[truth > 0.1].mean() < 0.2


def test_cost_compiles_once_across_scene_updates():
    robot = sj.load_robot("franka_panda")
    chain = robot.chain
    cost = LearnedSceneCollisionCost(margin=0.02).bind(robot)
    net = load_scene_collision_net()
    horizon, q = 3, np.asarray(robot.configuration("start"), np.float32)
    poses = jax.vmap(lambda q: sj.forward_kinematics(chain, q))(jnp.asarray(np.repeat(q[None], horizon, 0)))
    rollout = Rollout(joint_positions=jnp.zeros((horizon, chain.dof)), joint_velocities=jnp.zeros((horizon, chain.dof)),
                      joint_accelerations=jnp.zeros((horizon, chain.dof)), dt=jnp.full(horizon, 0.02),
                      ee_positions=jnp.zeros((horizon, 3)), ee_rotations=jnp.tile(jnp.eye(3), (horizon, 1, 1)),
                      ee_jacobians=jnp.zeros((horizon, 6, chain.dof)), link_positions=poses.positions,
                      link_rotations=poses.rotations, start_accelerations=jnp.zeros(chain.dof))
    goal = sj.make_goal(chain, [0.5, 0.0, 0.4])
    world = sj.make_world_model(scene_code=net.empty_code())
    evaluate = jax.jit(lambda rollout, world: cost(rollout, goal, world, chain))
    free = np.asarray(evaluate(rollout, world))
    hand = np.asarray(sj.link_pose(chain, q)[0])
    ball = hand + 0.06 * np.random.default_rng(0).normal(size=(400, 3)) / 1.0
    near = np.asarray(evaluate(rollout, world.replace(scene_code=net.encode(jnp.asarray(ball, jnp.float32),
                                                                               jnp.ones(400, bool)))))
    assert evaluate._cache_size() == 1
    assert free.shape == near.shape == (horizon,)
    np.testing.assert_array_equal(free, 0.0)  # an empty scene costs nothing
    assert np.all(near > 0)  # points all around the hand: the hand's spheres are in collision
    assert np.all(np.asarray(cost(rollout, goal, world.replace(scene_code=None), chain)) == 0)


def test_learned_perception_update_checks_its_arguments():
    from storm_jax import sim

    with pytest.raises(TypeError, match="SceneCollisionNet"):
        sim.learned_perception_update(None, "not a net", None)
