"""A real sensor's point cloud into the world model, and moving obstacles tracked and predicted.

The user's path (`make_cloud_update`: an (N, 3) array in the base frame, as a RealSense driver
gives it, recorded to a file by the test) must give the world the camera path gives from the same
frame (one update: `world_from_cloud`); bad clouds are refused with clear errors. The tracker
follows a ball moving at a known velocity across analytic camera frames (floor, static box, the
arm) and finds nothing moving in a static scene; `MovingObstacleCost` judges each rollout step
against where the obstacle will be then. Analytic casts and a 16^3 grid: a few seconds of compile.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import storm_jax as sj
from storm_jax.costs import MovingObstacleCost
from storm_jax.costs.base import Rollout
from storm_jax.perception import (DepthCamera, ObstacleTracking, PointCloud, cloud_from_points, cloud_from_ranges,
                                  empty_track_memory, world_from_cloud)
from storm_jax.robot.kinematics import frames as frames_of
from storm_jax.robot.spheres import posed_spheres
from storm_jax.world import MovingSpheres, VoxelGrid, moving_signed_distance

from test_perception import sphere_hits

GRID = VoxelGrid(origin=(-0.1, -0.6, 0.0), shape=(24, 24, 16), voxel_size=0.05)
CAMERA = DepthCamera.looking_at((1.5, 0.2, 0.9), target=(0.4, 0.0, 0.35), width=48, height=36, fov_y_deg=70.0,
                                depth_noise_std=0.004, dropout=0.05)
BOX_CENTRE = np.array([0.55, -0.35, 0.1])  # a static obstacle, as a sphere of 8 cm
BALL_RADIUS = 0.06


@pytest.fixture(scope="module")
def robot():
    return sj.load_robot("franka_panda")


@pytest.fixture(scope="module")
def frame(robot):
    """jit (joints [dof], ball centre [3], key) -> the camera's cloud of the floor, a static
    sphere, the ball and the arm (its collision spheres), cast analytically."""
    chain, model = robot.chain, robot.collision_model
    origin, directions = (jnp.asarray(a) for a in CAMERA.rays())

    @jax.jit
    def cast(q, ball, key):
        rotations, positions = frames_of(chain, q)
        arm = posed_spheres(model.spheres, jnp.stack(positions), jnp.stack(rotations))
        centres = jnp.concatenate([arm, jnp.asarray(BOX_CENTRE, jnp.float32)[None], ball[None]], 0)
        radii = jnp.concatenate([jnp.asarray(model.spheres.radii, jnp.float32), jnp.asarray([0.08, BALL_RADIUS])])
        return cloud_from_ranges(CAMERA, sphere_hits(origin, directions, centres, radii), key)

    return cast


def tracked_world():
    return sj.make_world_model(voxel_sdf=GRID.empty_sdf(), moving=MovingSpheres.empty(1),
                               tracking=empty_track_memory(GRID))


def test_a_recorded_point_cloud_gives_the_camera_paths_world(robot, frame, tmp_path):
    """A frame recorded as a driver would give it (finite rows only, shuffled, NaN rows where
    pixels had no depth) and read back from disk: `make_cloud_update` builds the same SDF as
    `world_from_cloud` on the camera's masked cloud, the ball is in it and the arm is not."""
    q = jnp.asarray(robot.configuration("start"), jnp.float32)
    ball = jnp.asarray([0.5, 0.2, 0.5], jnp.float32)
    camera_cloud = frame(q, ball, jax.random.key(3))
    points, valid = np.asarray(camera_cloud.points), np.asarray(camera_cloud.valid)
    recorded = points[valid][np.random.default_rng(0).permutation(int(valid.sum()))]
    recorded = np.insert(recorded, [0, 10, 500], np.nan, axis=0)  # pixels without depth
    np.save(tmp_path / "frame.npy", recorded.astype(np.float32))
    loaded = np.load(tmp_path / "frame.npy")
    update = sj.make_cloud_update(robot, GRID, capacity=CAMERA.num_pixels)
    world = update(sj.make_world_model(voxel_sdf=GRID.empty_sdf()), loaded, np.asarray(q))
    reference = jax.jit(lambda w, c: world_from_cloud(robot, GRID, w, c, q))(
        sj.make_world_model(voxel_sdf=GRID.empty_sdf()), camera_cloud)
    np.testing.assert_array_equal(np.asarray(world.voxel_sdf.values), np.asarray(reference.voxel_sdf.values))
    field = jax.jit(sj.world.query_sdf)
    # the ball's camera-facing side lies on the zero level (within a voxel)
    toward_camera = np.asarray(CAMERA.position) - np.asarray(ball)
    surface = np.asarray(ball) + BALL_RADIUS * toward_camera / np.linalg.norm(toward_camera)
    assert abs(float(field(world.voxel_sdf, jnp.asarray(surface)))) < GRID.voxel_size
    hand = np.asarray(sj.link_pose(robot.chain, q)[0])  # seen by the camera, filtered out
    assert float(field(world.voxel_sdf, jnp.asarray(hand))) > GRID.voxel_size
    # a larger cloud than the capacity: an evenly spaced subset, the same compiled update
    update(world, np.concatenate([loaded, loaded]), np.asarray(q))


def test_bad_clouds_are_refused_with_clear_errors(robot):
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        cloud_from_points(np.zeros((5, 2), np.float32), 10)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        cloud_from_points(np.zeros(6, np.float32), 10)
    with pytest.raises(TypeError, match="floating point"):
        cloud_from_points(np.zeros((5, 3), np.int16), 10)
    with pytest.raises(ValueError, match="empty"):
        cloud_from_points(np.zeros((0, 3), np.float32), 10)
    with pytest.raises(ValueError, match="no finite point"):
        cloud_from_points(np.full((4, 3), np.nan, np.float32), 10)
    cloud = cloud_from_points(np.array([[0.1, 0.2, 0.3], [np.nan, 0.0, 0.0], [0.4, np.inf, 0.1]], np.float32), 4)
    np.testing.assert_array_equal(np.asarray(cloud.valid), [True, False, False, False])
    np.testing.assert_allclose(np.asarray(cloud.points)[0], [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="voxel_sdf"):
        world_from_cloud(robot, GRID, sj.make_world_model(), cloud, robot.configuration("start"))
    with pytest.raises(ValueError, match="track memory"):
        world_from_cloud(robot, GRID, sj.make_world_model(voxel_sdf=GRID.empty_sdf()), cloud,
                         robot.configuration("start"), tracking=ObstacleTracking())
    with pytest.raises(ValueError, match="alpha"):
        ObstacleTracking(alpha=0.0)


def test_the_tracker_follows_a_moving_ball_and_ignores_static_things(robot, frame):
    """Frames at 30 Hz of a ball crossing at 0.4 m/s beside a static sphere, the floor and the
    arm (noise, dropout): after 0.5 s the track's velocity is within 25 % (and 25 degrees) of the
    ball's, its centre within 4 cm of the ball's; while the ball stands still (the same frames
    before it starts) nothing is tracked; one compile for every frame."""
    q = jnp.asarray(robot.configuration("start"), jnp.float32)
    tracking = ObstacleTracking()
    step = jax.jit(lambda w, c, t: world_from_cloud(robot, GRID, w, c, q, t, tracking=tracking))
    velocity = np.array([0.0, -0.4, 0.0])
    start = np.array([0.45, 0.35, 0.45])
    world, still = tracked_world(), []
    for index in range(30):  # 1 s: standing still for 0.3 s, then moving
        time = index / 30.0
        centre = start + velocity * max(time - 0.3, 0.0)
        world = step(world, frame(q, jnp.asarray(centre, jnp.float32), jax.random.key(index)), time)
        if time < 0.3:
            still.append(bool(world.moving.active[0]))
    assert not any(still)
    assert step._cache_size() == 1
    assert bool(world.moving.active[0])
    estimate = np.asarray(world.moving.velocities[0])
    assert abs(np.linalg.norm(estimate) - 0.4) < 0.1
    assert np.dot(estimate, velocity) / (np.linalg.norm(estimate) * 0.4) > np.cos(np.radians(25))
    assert np.linalg.norm(np.asarray(world.moving.centres[0]) - centre) < 0.04 + BALL_RADIUS


def test_moving_obstacle_cost_reads_each_steps_predicted_position(robot):
    """A rollout standing still with one sphere of the arm on the path of an obstacle that gets
    passes there at t = 0.1 s: only the steps around that time cost; frozen (velocity 0), none does."""
    chain = robot.chain
    q = jnp.asarray(robot.configuration("start"), jnp.float32)
    horizon, dt = 10, jnp.full(10, 0.02, jnp.float32)
    rotations, positions = frames_of(chain, q)
    links, rotations = jnp.stack(positions), jnp.stack(rotations)
    hand = np.asarray(sj.link_pose(chain, q)[0])
    rollout = Rollout(joint_positions=jnp.tile(q, (horizon, 1)), joint_velocities=jnp.zeros((horizon, 7)),
                      joint_accelerations=jnp.zeros((horizon, 7)), dt=dt, ee_positions=jnp.tile(hand, (horizon, 1)),
                      ee_rotations=jnp.tile(jnp.eye(3), (horizon, 1, 1)), ee_jacobians=jnp.zeros((horizon, 6, 7)),
                      link_positions=jnp.tile(links, (horizon, 1, 1)),
                      link_rotations=jnp.tile(rotations, (horizon, 1, 1, 1)), start_accelerations=jnp.zeros(7))
    speed = 2.0  # m/s along y: 0.2 m away now, at the hand at t = 0.1 s (end of step 4), past it at the end
    moving = MovingSpheres(centres=jnp.asarray([hand + [0.0, 0.2, 0.0]], jnp.float32),
                           velocities=jnp.asarray([[0.0, -speed, 0.0]], jnp.float32),
                           radii=jnp.asarray([0.05], jnp.float32), active=jnp.ones(1, bool))
    bound = MovingObstacleCost(margin=0.0).bind(robot)
    cost = jax.jit(lambda world: bound(rollout, None, world, chain))  # one compile for both worlds
    per_step = np.asarray(cost(sj.make_world_model(moving=moving)))
    times = np.cumsum(np.asarray(dt))
    distance = np.asarray(moving_signed_distance(moving, *(jnp.full((horizon, 1), v) for v in hand), times))[:, 0]
    assert per_step.shape == (horizon,)
    assert per_step[np.argmin(distance)] > 0 and per_step[0] == 0 and per_step[-1] == 0
    frozen = moving.replace(velocities=jnp.zeros((1, 3)))
    assert np.all(np.asarray(cost(sj.make_world_model(moving=frozen))) == 0)
    assert np.all(np.asarray(bound(rollout, None, sj.make_world_model(), chain)) == 0)
