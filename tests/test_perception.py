"""Perception in the loop: simulated depth cameras (mjx.ray against MuJoCo's C mj_ray), noise and
dropout, robot self-filtering, the jitted voxel SDF against the scipy builder, the moving
obstacle, the MJX plant's camera observation, and one tiny closed loop (a kinematic plant with a
scripted camera: no MJX step to compile) whose world model is rebuilt from the cloud at its rate.

Tiny sizes throughout (16 x 12 pixels, a 16^3 grid, 16 particles x 5 steps): the file's budget is
~30 s on the 2-core CPU.
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import storm_jax as sj
from storm_jax import sim
from storm_jax.robot.kinematics import frames as frames_of
from storm_jax.robot.spheres import posed_spheres
from storm_jax.sim.plant import _import_mjx
from storm_jax.perception import DepthCamera, cloud_from_ranges, filter_robot_points, is_frame_step, robot_point_mask
from storm_jax.world import Box, Sphere, VoxelGrid, VoxelSDF, World, query_sdf, voxel_sdf_from_cloud, voxel_sdf_from_points

BALL = Sphere(center=(0.55, 0.45, 0.45), radius=0.07)
MOVING = sim.MovingObstacle(shape=BALL, end=(0.55, -0.45, 0.45), speed=1.5)
CAMERA = DepthCamera.looking_at((1.5, 0.2, 0.9), target=(0.35, 0.0, 0.35), width=16, height=12, fov_y_deg=70.0)
STATIC = World(boxes=(Box(center=(0.5, -0.25, 0.12), half_size=(0.06, 0.06, 0.12)),))
GRID = VoxelGrid(origin=(-0.1, -0.6, 0.0), shape=(16, 16, 16), voxel_size=0.08)


@pytest.fixture(scope="module")
def robot():
    return sj.load_robot("franka_panda")


@pytest.fixture(scope="module")
def plant(robot):
    scene = sim.SceneConfig(obstacles=STATIC, moving_obstacle=MOVING, cameras=(CAMERA,))
    return sim.make_plant(robot, 0.02, scene)


@pytest.fixture(scope="module")
def pose(robot):
    """A configuration away from the start, so that the cast sees the arm bent (not its home pose)."""
    return np.asarray(robot.configuration("start"), np.float32) + np.array([0.3, 0.2, 0.0, 0.2, 0.0, -0.1, 0.0],
                                                                           np.float32)


@pytest.fixture(scope="module")
def data(plant, pose):
    """MJX data of the C MuJoCo reset (put_data: no MJX compile for the fixture)."""
    return _import_mjx().put_data(plant.model, sim.reset_mujoco(plant, pose))


@pytest.fixture(scope="module")
def cast(plant, data):
    """(ranges [P], geoms [P]) of CAMERA on `data`: one jitted cast shared by the tests."""
    return jax.jit(lambda d: sim.ray_cast(plant, d, CAMERA))(data)


@pytest.fixture(scope="module")
def cloud(plant, data):
    """The noise-free camera_cloud of `data` (jitted once for the tests)."""
    return jax.jit(lambda d: sim.camera_cloud(plant, d, jax.random.key(0)))(data)


def mujoco_data(plant, mjx_data):
    """C MuJoCo data with the same joints and mocap pose as one world of MJX data."""
    data = mujoco.MjData(plant.model)
    data.qpos[:] = np.asarray(mjx_data.qpos, np.float64)
    data.mocap_pos[:] = np.asarray(mjx_data.mocap_pos, np.float64)
    mujoco.mj_forward(plant.model, data)
    return data


def test_ray_cast_matches_mujocos_mj_ray(plant, data, cast):
    """mjx.ray over the 192 pixels against C mj_ray (float64) on the same pose: the same geom
    hit in every pixel and ranges within 1e-4 m (measured: 3e-6 m, float32 vs float64)."""
    ranges, geoms = cast
    reference = mujoco_data(plant, data)
    origin, directions = CAMERA.rays()
    expected_ranges, expected_geoms = [], []
    for direction in directions.astype(np.float64):
        geom = np.array([-1], np.int32)
        expected_ranges.append(mujoco.mj_ray(plant.model, reference, origin.astype(np.float64), direction, None, 1, -1,
                                             geom))
        expected_geoms.append(int(geom[0]))
    np.testing.assert_array_equal(np.asarray(geoms), expected_geoms)
    hit = np.asarray(geoms) >= 0
    np.testing.assert_allclose(np.asarray(ranges)[hit], np.asarray(expected_ranges)[hit], atol=1e-4)
    assert np.all(np.asarray(ranges)[~hit] == -1)
    # the view is not trivial: floor, robot, the static box and the ball are all in it
    seen = {mujoco.mj_id2name(plant.model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in set(expected_geoms) if g >= 0}
    assert {"floor", "obstacle_0", "moving_obstacle"} <= seen
    assert np.asarray(plant.robot_geoms)[np.asarray(geoms)[hit]].any()


def test_cloud_points_lie_on_the_surfaces_they_hit(plant, data, cast, cloud):
    """Noise-free cloud: points on the floor have z = 0, points on the ball lie on its sphere."""
    points, valid, geoms = np.asarray(cloud.points), np.asarray(cloud.valid), np.asarray(cast[1])
    ranges = np.asarray(cast[0])
    within = (geoms >= 0) & (ranges >= CAMERA.min_range) & (ranges <= CAMERA.max_range)
    assert within.sum() < (geoms >= 0).sum()  # the far floor lies beyond max_range
    np.testing.assert_array_equal(valid, within)  # every hit within range is valid, nothing else
    name = lambda g: mujoco.mj_id2name(plant.model, mujoco.mjtObj.mjOBJ_GEOM, int(g))  # noqa: E731
    floor = np.array([valid[i] and name(g) == "floor" for i, g in enumerate(geoms)])
    ball = np.array([valid[i] and name(g) == "moving_obstacle" for i, g in enumerate(geoms)])
    assert floor.sum() > 10 and ball.sum() > 0
    np.testing.assert_allclose(points[floor, 2], 0.0, atol=1e-4)
    centre = np.asarray(data.mocap_pos[plant.moving_mocap])
    np.testing.assert_allclose(np.linalg.norm(points[ball] - centre, axis=-1), BALL.radius, atol=1e-4)


def test_noise_and_dropout_follow_the_camera_config():
    camera = DepthCamera(width=80, height=60, depth_noise_std=0.01, dropout=0.2)
    ranges = jnp.full(camera.num_pixels, 1.0)
    key = jax.random.key(3)
    cloud = cloud_from_ranges(camera, ranges, key)
    origin, directions = camera.rays()
    distance = np.asarray(((cloud.points - origin) * directions).sum(-1))
    valid = np.asarray(cloud.valid)
    # 4,800 pixels: the dropout share within 3 sigma of 0.2, the range error's std within 10 %
    assert abs((~valid).mean() - 0.2) < 3 * np.sqrt(0.2 * 0.8 / valid.size)
    assert abs(np.std(distance[valid] - 1.0) - 0.01) < 0.001
    same = cloud_from_ranges(camera, ranges, key)  # the key decides everything: the same key, the same cloud
    np.testing.assert_array_equal(np.asarray(same.points), np.asarray(cloud.points))
    other = cloud_from_ranges(camera, ranges, jax.random.key(4))
    assert not np.array_equal(np.asarray(other.valid), valid)
    # out of range and misses are invalid
    ranges = jnp.asarray(np.r_[[0.01, 5.0, np.inf, -1.0], np.ones(camera.num_pixels - 4)], jnp.float32)
    exact = cloud_from_ranges(DepthCamera(width=80, height=60), ranges)
    assert not np.asarray(exact.valid)[:4].any() and np.asarray(exact.valid)[4:].all()


def test_self_filter_removes_the_robot_and_keeps_the_rest(robot, plant, pose, cast, cloud):
    geoms = np.asarray(cast[1])
    on_robot = (geoms >= 0) & np.asarray(plant.robot_geoms)[np.maximum(geoms, 0)]
    margin = 0.02
    filtered = jax.jit(lambda q, c: filter_robot_points(robot.chain, q, c, margin=margin,
                                                                         spheres_file=robot.spheres_file))(pose, cloud)
    valid = np.asarray(filtered.valid)
    assert on_robot.sum() >= 5 and not valid[on_robot].any()  # every point on the arm is gone
    # everything else farther than the margin from every sphere stays
    model = robot.collision_model
    poses = sj.forward_kinematics(robot.chain, pose)
    centres = np.asarray(posed_spheres(model.spheres, poses.positions, poses.rotations))
    points = np.asarray(cloud.points)
    clearance = (np.linalg.norm(points[:, None] - centres[None], axis=-1) - np.asarray(model.spheres.radii)).min(-1)
    others = np.asarray(cloud.valid) & ~on_robot
    np.testing.assert_array_equal(valid[others], clearance[others] > margin)
    assert valid[others].sum() > 50
    # the mask alone is "within the margin of a sphere", for every point; jitted, new joints are new data
    mask = jax.jit(lambda q, p: robot_point_mask(robot.chain, q, p, margin, robot.spheres_file))
    np.testing.assert_array_equal(np.asarray(mask(pose, cloud.points)), clearance <= margin)
    mask(np.asarray(robot.configuration("start"), np.float32), cloud.points)
    assert mask._cache_size() == 1


@pytest.mark.parametrize("shape, points, keep", [((12, 10, 8), 300, 0.7), ((9, 14, 6), 60, 0.3), ((8, 8, 8), 2000, 1.0)])
def test_jitted_sdf_equals_the_scipy_builder(shape, points, keep):
    """voxel_sdf_from_cloud vs voxel_sdf_from_points (scipy's exact EDT, float64, no cavity filling):
    equal to 1e-6 m. Both compute the same integer squared distances; ours is float32, whose
    square root and scaling by the voxel size are good to ~1e-7 relative (distances < 1 m here)."""
    rng = np.random.default_rng(points)
    grid = VoxelGrid(origin=(0.1, -0.3, 0.0), shape=shape, voxel_size=0.05)
    cloud = rng.uniform(np.asarray(grid.origin) - 0.1, np.asarray(grid.upper) + 0.1, (points, 3)).astype(np.float32)
    valid = rng.random(points) < keep
    ours = voxel_sdf_from_cloud(cloud, valid, grid)
    reference = voxel_sdf_from_points(cloud[valid], grid.origin, grid.shape, grid.voxel_size, fill_interior=False)
    np.testing.assert_allclose(np.asarray(ours.values), np.asarray(reference.values), atol=1e-6)
    assert np.asarray(ours.values).min() < 0 < np.asarray(ours.values).max()


def test_sdf_rebuilds_without_recompiling_and_handles_an_empty_cloud():
    build = jax.jit(lambda p, v: voxel_sdf_from_cloud(p, v, GRID))
    rng = np.random.default_rng(0)
    clouds = [rng.uniform(-0.1, 1.0, (500, 3)).astype(np.float32) for _ in range(3)]
    sdfs = [build(c, jnp.asarray(rng.random(500) < 0.5)) for c in clouds]
    assert build._cache_size() == 1
    assert not np.array_equal(np.asarray(sdfs[0].values), np.asarray(sdfs[1].values))
    empty = build(clouds[0], jnp.zeros(500, bool))
    np.testing.assert_array_equal(np.asarray(empty.values), np.asarray(GRID.empty_sdf().values))
    assert np.all(np.asarray(empty.values) > 1.0)  # far: nothing to avoid
    outside = build(np.full((500, 3), 5.0, np.float32), jnp.ones(500, bool))  # every point beyond the grid
    np.testing.assert_array_equal(np.asarray(outside.values), np.asarray(empty.values))


def test_perception_pipeline_is_one_compile_across_updates(robot, plant, data, pose):
    """Ray cast -> self-filter -> SDF, jitted: new joints, a new key and a moved ball are new data."""
    @jax.jit
    def perceive(data, q, key):
        cloud = filter_robot_points(robot.chain, q, sim.camera_cloud(plant, data, key), spheres_file=robot.spheres_file)
        return voxel_sdf_from_cloud(cloud.points, cloud.valid, GRID)

    first = perceive(data, pose, jax.random.key(0))
    moved = sim.reset_mujoco(plant, pose + 0.05)
    moved.mocap_pos[plant.moving_mocap] = (0.55, -0.2, 0.45)
    mujoco.mj_forward(plant.model, moved)
    second = perceive(_import_mjx().put_data(plant.model, moved), pose + 0.05, jax.random.key(1))
    assert perceive._cache_size() == 1
    # the ball's near surface is near zero in the first SDF (where the ball was) and not in the second
    near_ball = np.array([0.55 + BALL.radius, 0.45, 0.45])
    d_first, d_second = float(query_sdf(first, near_ball)), float(query_sdf(second, near_ball))
    assert d_first < GRID.voxel_size < d_second


def test_moving_obstacle_follows_its_path(plant, pose):
    """The mocap ball is where MovingObstacle.position says at the start of each simulator step
    (C MuJoCo here; the closed-loop test below checks the MJX plant's observation)."""
    data = sim.reset_mujoco(plant, pose)
    command = sj.JointState(pose, np.zeros(7), np.zeros(7))
    times, positions = [], []
    for _ in range(10):
        sim.advance_mujoco(plant, data, command, command)
        times.append(data.time)
        positions.append(data.mocap_pos[plant.moving_mocap].copy())
    # set before each 2 ms step: the period's last step put it where it is at time - timestep
    expected = sim.moving_obstacle_path(plant.scene, np.asarray(times) - plant.timestep)
    np.testing.assert_allclose(np.asarray(positions), expected, atol=1e-5)
    assert np.ptp(expected[:, 1]) > 0.2  # it moved (1.5 m/s for 0.2 s)
    path = sim.MovingObstacle(shape=BALL, end=(0.55, -0.45, 0.45), speed=0.9, back_and_forth=True)
    np.testing.assert_allclose(np.asarray(path.position(np.array([0.0, 1.0, 2.0]))),
                               [BALL.center, path.end, BALL.center], atol=1e-5)


def test_frames_arrive_at_the_camera_rate():
    frames = np.asarray(jax.vmap(lambda k: is_frame_step(k, 30.0, 0.02))(jnp.arange(500)))
    assert frames.sum() == 300  # 10 s at 30 Hz
    gaps = np.diff(np.flatnonzero(frames))
    assert set(gaps.tolist()) == {1, 2}  # never two steps without a frame at 30 Hz / 50 Hz
    assert np.asarray(jax.vmap(lambda k: is_frame_step(k, 50.0, 0.02))(jnp.arange(10))).all()
    with pytest.raises(ValueError, match="faster than the control loop"):
        is_frame_step(0, 100.0, 0.02)


def test_bad_input_raises_clear_errors_before_tracing(robot, plant):
    for fields, message in [(dict(width=0), "width"), (dict(dropout=1.0), "dropout"), (dict(fov_y_deg=190), "fov_y_deg"),
                            (dict(quaternion=(1.0, 1.0, 0.0, 0.0)), "unit quaternion"), (dict(min_range=5.0), "min_range"),
                            (dict(fx=-1.0), "fx"), (dict(position=(0.0, 1.0)), "position"),
                            (dict(depth_noise_std=-0.1), "depth_noise_std"), (dict(rate_hz=0), "rate_hz")]:
        with pytest.raises(ValueError, match=message):
            DepthCamera(**fields)
    with pytest.raises(ValueError, match="up"):
        DepthCamera.looking_at((0, 0, 1), target=(0, 0, 0))
    for fields, message in [(dict(shape=(4, 4)), "shape"), (dict(shape=(4, 1, 4)), "shape"), (dict(voxel_size=0), "voxel_size"),
                            (dict(origin=(0, np.nan, 0)), "origin")]:
        with pytest.raises(ValueError, match=message):
            VoxelGrid(**{**dict(origin=(0, 0, 0), shape=(4, 4, 4), voxel_size=0.1), **fields})
    points = np.zeros((10, 3), np.float32)
    with pytest.raises(ValueError, match=r"points must be \[N, 3\]"):
        voxel_sdf_from_cloud(np.zeros((10, 2), np.float32), np.ones(10, bool), GRID)
    with pytest.raises(ValueError, match="valid must be"):
        voxel_sdf_from_cloud(points, np.ones(9, bool), GRID)
    with pytest.raises(TypeError, match="valid must be bool"):
        voxel_sdf_from_cloud(points, np.ones(10), GRID)
    with pytest.raises(TypeError, match="VoxelGrid"):
        voxel_sdf_from_cloud(points, np.ones(10, bool), (0, 0, 0))
    with pytest.raises(ValueError, match="ranges must be"):
        cloud_from_ranges(CAMERA, jnp.ones(5))
    with pytest.raises(ValueError, match="PRNG key"):
        cloud_from_ranges(DepthCamera(dropout=0.1), jnp.ones(DepthCamera().num_pixels))
    with pytest.raises(ValueError, match="joint_positions"):
        robot_point_mask(robot.chain, np.zeros(6), points)
    with pytest.raises(TypeError, match="PointCloud"):
        filter_robot_points(robot.chain, np.zeros(7), points)
    with pytest.raises(TypeError, match="DepthCamera"):
        sim.SceneConfig(cameras=("camera",))
    with pytest.raises(ValueError, match="rate_hz"):
        sim.SceneConfig(cameras=(CAMERA, dataclasses.replace(CAMERA, rate_hz=15.0)))
    with pytest.raises(ValueError, match="end"):
        sim.MovingObstacle(shape=BALL, end=BALL.center)
    with pytest.raises(ValueError, match="speed"):
        sim.MovingObstacle(shape=BALL, end=(0, 0, 0), speed=0)
    with pytest.raises(ValueError, match="cameras"):
        sim.perception_update(robot.chain, GRID, sim.make_kinematic_plant(robot.chain, 0.02))
    scripted = sim.make_kinematic_plant(robot.chain, 0.02, sensors=lambda q, step, key: {})
    with pytest.raises(ValueError, match="rate_hz"):
        sim.perception_update(robot.chain, GRID, scripted)
    with pytest.raises(ValueError, match="faster than the control loop"):
        sim.perception_update(robot.chain, GRID, scripted, rate_hz=100.0)
    with pytest.raises(ValueError, match="differs"):
        sim.perception_update(robot.chain, GRID, plant, rate_hz=15.0)
    with pytest.raises(TypeError, match="sensors"):
        sim.make_kinematic_plant(robot.chain, 0.02, sensors="camera")


def test_plant_sensors_cast_on_frame_steps_only(plant, data):
    """The MJX plant's observation in the loop: on a frame step (30 Hz in the 50 Hz loop) the
    cameras' cloud with the step's noise key, on other steps an all-invalid cloud of the same size;
    the moving obstacle's position every step (its path at the data's time)."""
    observe = jax.jit(lambda d, step, key: sim.plant_sensors(plant, d, step, key))
    cast = jax.jit(lambda d, key: sim.camera_cloud(plant, d, key))
    key = jax.random.key(5)
    frames = [bool(is_frame_step(k, CAMERA.rate_hz, 0.02)) for k in range(5)]
    assert frames == [True, False, True, False, True]
    for step, frame in enumerate(frames):
        seen = observe(data, jnp.int32(step), key)
        assert seen["points"].shape == (CAMERA.num_pixels, 3)
        if frame:
            expected = cast(data, jax.random.fold_in(key, step))
            np.testing.assert_array_equal(np.asarray(seen["point_valid"]), np.asarray(expected.valid))
            np.testing.assert_allclose(np.asarray(seen["points"]), np.asarray(expected.points), atol=1e-5)
            assert np.asarray(seen["point_valid"]).sum() > 50
        else:
            assert not np.asarray(seen["point_valid"]).any()
        np.testing.assert_allclose(np.asarray(seen["obstacle_position"]),
                                   np.asarray(MOVING.position(data.time)), atol=1e-6)
    assert observe._cache_size() == 1


def sphere_hits(origin, directions, centres, radii):
    """[P] distance along unit rays [P, 3] from `origin` [3] to the first of the spheres
    (centres [S, 3], radii [S]) or the floor z = 0; inf where a ray hits nothing."""
    offset = origin - centres  # [S, 3]
    b = directions @ offset.T  # [P, S]
    c = (offset ** 2).sum(-1) - radii ** 2
    root = b * b - c
    near = -b - jnp.sqrt(jnp.maximum(root, 0.0))
    sphere = jnp.where((root >= 0) & (near > 0), near, jnp.inf).min(-1)
    floor = jnp.where(directions[:, 2] < 0, -origin[2] / jnp.minimum(directions[:, 2], -1e-9), jnp.inf)
    return jnp.minimum(sphere, floor)


def scripted_camera(robot, camera, ball: Sphere, path: sim.MovingObstacle, control_dt: float):
    """A kinematic plant's sensors: the camera's noisy cloud of the floor, the moving ball (on
    `path` at step x control_dt) and the robot (its collision spheres at the joints), cast
    analytically on frame steps (all invalid between frames), and the ball's position."""
    chain, model = robot.chain, robot.collision_model
    origin, directions = (jnp.asarray(a) for a in camera.rays())

    def sensors(q, step, key):
        centre = path.position(step * control_dt)

        def capture(_):
            rotations, positions = frames_of(chain, q)
            arm = posed_spheres(model.spheres, jnp.stack(positions), jnp.stack(rotations))
            centres = jnp.concatenate([arm, centre[None]], 0)
            radii = jnp.concatenate([jnp.asarray(model.spheres.radii, jnp.float32), jnp.full(1, ball.radius)])
            cloud = cloud_from_ranges(camera, sphere_hits(origin, directions, centres, radii),
                                      jax.random.fold_in(key, step))
            return cloud.points, cloud.valid

        def no_frame(_):
            return jnp.zeros((camera.num_pixels, 3), jnp.float32), jnp.zeros(camera.num_pixels, bool)

        points, valid = jax.lax.cond(is_frame_step(step, camera.rate_hz, control_dt), capture, no_frame, None)
        return {"points": points, "point_valid": valid, "obstacle_position": centre}

    return sensors


def test_closed_loop_rebuilds_the_world_model_at_the_camera_rate(robot):
    """Cloud -> self-filter -> SDF -> VoxelCollisionCost in one compiled closed loop (a kinematic
    plant whose sensors cast a noisy camera analytically at the moving ball, the floor and the
    arm's own spheres): the SDF the controller uses changes on frame steps only (30 Hz: 6 of 10
    steps) and on every one of them; it is the SDF of that frame's filtered cloud, so the arm is
    never an obstacle in it and the ball is, where its path has it; one compile across runs."""
    from storm_jax.costs import VoxelCollisionCost

    chain, dt, steps = robot.chain, 0.02, 10
    # finer than CAMERA (whose 16 x 12 pixels put 1-2 on the ball): the cast is analytic, cheap
    camera = dataclasses.replace(CAMERA, width=48, height=36, depth_noise_std=0.004, dropout=0.1)
    scene = sim.SceneConfig(obstacles=STATIC, moving_obstacle=MOVING)
    sensors = scripted_camera(robot, camera, BALL, MOVING, dt)
    plant = sim.make_kinematic_plant(chain, dt, sensors=sensors)
    task = sj.ReachTask(costs=(VoxelCollisionCost(),))  # the world term alone: a smaller step to compile
    controller = sj.make_mpc(robot, sj.MPCConfig(num_particles=16, horizon=5, iterations=1), task)
    update = sim.compose_updates(sim.tracked_obstacle_update(scene),
                                 sim.perception_update(chain, GRID, plant, spheres_file=robot.spheres_file,
                                                       rate_hz=camera.rate_hz, tracking=sj.ObstacleTracking()))
    # the log keeps the world model the controller used at each step
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=steps, log_world=True), world_update=update)
    start = np.asarray(robot.configuration("start"), np.float32)
    position, rotation = sj.link_pose(chain, start)
    goal = sj.make_goal(chain, np.asarray(position) + [0.0, -0.1, 0.0], np.asarray(sj.matrix_to_quaternion(rotation)))
    world = sj.make_world_model(primitives=scene.obstacle_world(moving=True).arrays(), voxel_sdf=GRID.empty_sdf(),
                                moving=sj.MovingSpheres.empty(1), tracking=sj.empty_track_memory(GRID))
    loop.run(start[None], [goal], 0, world=world)
    log = loop.run(start[None] + 0.01, [goal], 1, world=world)  # other data: the same compiled loop
    assert loop.simulate._cache_size() == 1
    sdf = log.world.voxel_sdf.values[0]  # [steps, 16, 16, 16]
    frames = np.asarray(jax.vmap(lambda k: is_frame_step(k, camera.rate_hz, dt))(jnp.arange(steps)))
    changed = np.r_[True, [not np.array_equal(sdf[k], sdf[k - 1]) for k in range(1, steps)]]
    np.testing.assert_array_equal(changed, frames)
    # the tracked obstacle: refers to each step's time, carried on along its velocity between frames
    moving, memory = log.world.moving, log.world.tracking
    np.testing.assert_allclose(np.asarray(memory.estimate_time[0]), np.arange(steps) * dt, atol=1e-6)
    for step in np.flatnonzero(~frames):
        np.testing.assert_allclose(moving.centres[0, step], moving.centres[0, step - 1]
                                   + dt * moving.velocities[0, step - 1], atol=1e-6)
        np.testing.assert_array_equal(moving.velocities[0, step], moving.velocities[0, step - 1])
    # the joints each step measured: the previous step's result (the start at step 0)
    measured = np.concatenate([start[None] + 0.01, log.joint_positions[0][:-1]], 0)
    ball = sim.moving_obstacle_path(scene, np.arange(steps) * dt)
    np.testing.assert_allclose(log.world.primitives.sphere_centres[0, :, -1], ball, atol=1e-5)
    model = robot.collision_model

    @jax.jit
    def arm_spheres(q):  # [S, 3] sphere centres at joints q
        rotations, positions = frames_of(chain, q)
        return posed_spheres(model.spheres, jnp.stack(positions), jnp.stack(rotations))

    query = jax.jit(query_sdf)
    # the camera sees the arm: without the filter its points would be obstacles
    raw = jax.jit(sensors)(jnp.asarray(measured[0]), jnp.int32(0), jax.random.key(0))
    on_arm = jax.jit(lambda q, p: robot_point_mask(chain, q, p, spheres_file=robot.spheres_file))(jnp.asarray(measured[0]), raw["points"])
    assert np.asarray(on_arm & raw["point_valid"]).sum() >= 5
    for step in np.flatnonzero(frames):
        grid_sdf = VoxelSDF(values=jnp.asarray(sdf[step]), origin=jnp.asarray(GRID.origin, jnp.float32),
                            voxel_size=jnp.asarray(GRID.voxel_size, jnp.float32))
        field = lambda p: np.asarray(query(grid_sdf, jnp.asarray(p, jnp.float32)))  # noqa: E731
        # the ball's camera side is on the zero level (within a voxel); the arm's sphere centres
        # are free space although the camera saw the arm (its points were filtered)
        near_side = ball[step] + [BALL.radius, 0.0, 0.0]
        assert abs(field(near_side)) < GRID.voxel_size
        arm = np.asarray(arm_spheres(jnp.asarray(measured[step])))
        # away from the ball and from the floor (both seen: their own distances are small there)
        clear = (np.linalg.norm(arm - ball[step], axis=-1) > BALL.radius + 3 * GRID.voxel_size) & \
            (arm[:, 2] > 3 * GRID.voxel_size)
        assert clear.sum() > 10 and np.all(field(arm[clear]) > GRID.voxel_size)
    assert np.all(np.isfinite(log.joint_positions))
