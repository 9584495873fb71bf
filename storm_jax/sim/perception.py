"""The closed-loop updates that turn what the plant observes (the MJX plant's depth cameras and
moving obstacle: `storm_jax.sim.plant.plant_sensors`) into the controller's world model
(`MPCParams.world`, a storm_jax.world.WorldModel: perception in the loop).

    scene = SceneConfig(cameras=(DepthCamera.looking_at(...),), moving_obstacle=MovingObstacle(...))
    plant = make_plant(robot, control_dt, scene)        # observes: "points", "point_valid", "obstacle_position"
    update = perception_update(robot.chain, grid, plant)   # the loop's world_update: cloud -> world.voxel_sdf
    update = perception_update(robot.chain, grid, plant, tracking=ObstacleTracking())   # + world.moving
    update = learned_perception_update(robot.chain, net, plant)   # cloud -> world.scene_code (learned net)
    loop = make_closed_loop(controller, plant, config, world_update=update)
    log = loop.run(starts, goals, keys, world=make_world_model(voxel_sdf=grid.empty_sdf()))

Each update is `(step, state, world, observation) -> world`; `compose_updates` chains them.

"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from storm_jax.perception import (ObstacleTracking, PointCloud, advance_tracks, check_tracked_world,
                                  filter_robot_points, frame_ratio, is_frame_step, world_from_cloud)
from storm_jax.sim.plant import MjxPlant
from storm_jax.sim.scene import SceneConfig
from storm_jax.world.shapes import Box
from storm_jax.world.model import WorldModel
from storm_jax.world.voxel import VoxelGrid


def _cloud_update(owner: str, plant, margin, check_world, on_frame, between=None, rate_hz=None):
    """A world_update that, on camera frames, calls on_frame(world, cloud, joint_positions, time)
    -> world with the observed cloud (unfiltered) and keeps the world otherwise (or calls
    between(world, time) -> world); check_world(world) raises when the world model lacks what
    on_frame replaces. plant: the MJX plant of a scene with cameras (the frame rate is theirs),
    or a `KinematicPlant` with `sensors` that deliver a cloud at `rate_hz` (needed then: the plant
    cannot know it)."""
    from storm_jax.sim.kinematic import KinematicPlant

    if isinstance(plant, KinematicPlant) and plant.sensors is not None:
        if rate_hz is None:
            raise ValueError(f"{owner} with a KinematicPlant needs rate_hz: the rate its sensors deliver frames at")
        rate = float(rate_hz)
        frame_ratio(rate, plant.control_dt)  # raises for a rate faster than the loop
    elif isinstance(plant, MjxPlant) and plant.scene.cameras:
        rate = plant.scene.cameras[0].rate_hz
        if rate_hz is not None and float(rate_hz) != rate:
            raise ValueError(f"rate_hz {rate_hz!r} differs from the plant's cameras' {rate} Hz (leave it None)")
    else:
        raise ValueError(f"{owner} needs the MJX plant of a scene with cameras (SceneConfig(cameras=...)) "
                         "or a KinematicPlant with sensors (make_kinematic_plant(..., sensors=...))")
    if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
    control_dt = plant.control_dt
    between = between or (lambda world, time: world)

    def update(step, state, world: WorldModel, observation) -> WorldModel:
        if observation is None or "points" not in observation:
            raise ValueError(f"{owner} needs a plant whose observation carries a cloud (SceneConfig.cameras)")
        if not isinstance(world, WorldModel):
            raise TypeError(f"{owner} updates the controller's WorldModel, got {type(world).__name__}")
        check_world(world)
        time = jnp.asarray(step, jnp.float32) * control_dt

        def frame(world):
            cloud = PointCloud(observation["points"], observation["point_valid"])
            return on_frame(world, cloud, state.joint_positions, time)

        return jax.lax.cond(is_frame_step(step, rate, control_dt), frame, lambda world: between(world, time), world)

    return update


def perception_update(chain, grid: VoxelGrid, plant, margin: float = 0.02, spheres_file=None, *,
                      rate_hz: float | None = None, tracking: ObstacleTracking | None = None):
    """The closed loop's world_update for perception: on every camera frame, the observed cloud
    becomes the world model by `storm_jax.perception.world_from_cloud` (the one update a real
    sensor's points take too): minus the robot's own points (spheres inflated by `margin` m at the
    measured joints), the world model's `voxel_sdf` on `grid`; between frames the last one stays.
    With `tracking` (an ObstacleTracking), the moving obstacle is also followed into
    `world.moving` (a velocity from successive frames) and carried on along it every control step.
    The world model must start with a `voxel_sdf` of that grid (`make_world_model(voxel_sdf=
    grid.empty_sdf())`; with tracking also `moving=MovingSpheres.empty(), tracking=
    empty_track_memory(grid)`). Same shapes every step: the loop compiles once.

    plant: the MJX plant of a scene with cameras (the frame rate is theirs), or a `KinematicPlant`
    with `sensors` that deliver a cloud at `rate_hz` (needed then: the plant cannot know it)."""
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    if tracking is not None and not isinstance(tracking, ObstacleTracking):
        raise TypeError(f"tracking must be an ObstacleTracking or None, got {type(tracking).__name__}")

    def check(world: WorldModel):
        if world.voxel_sdf is None or world.voxel_sdf.values.shape != grid.shape:
            raise ValueError(f"the world model needs a voxel_sdf of the grid's shape {grid.shape} to replace "
                             "(make_world_model(voxel_sdf=grid.empty_sdf()))")
        if tracking is not None:
            check_tracked_world(world, grid)

    def on_frame(world, cloud, joint_positions, time):
        return world_from_cloud(chain, grid, world, cloud, joint_positions, time, margin=margin,
                                spheres_file=spheres_file, tracking=tracking)

    return _cloud_update("perception_update", plant, margin, check, on_frame,
                         advance_tracks if tracking is not None else None, rate_hz)


def learned_perception_update(chain, net, plant, margin: float = 0.02, spheres_file=None, *,
                              rate_hz: float | None = None):
    """The closed loop's world_update for the learned scene-collision checker: on every camera
    frame the observed cloud minus the robot's own points (as `perception_update`) is encoded by
    `net` (a storm_jax.learned.SceneCollisionNet) into the world model's `scene_code`; between
    frames the last one stays. The world model must start with a scene code of that net
    (`make_world_model(scene_code=net.empty_code())`). Same shapes every step: the loop compiles
    once. plant and rate_hz as for `perception_update`."""
    from storm_jax.learned.scene_collision import SceneCode, SceneCollisionNet

    if not isinstance(net, SceneCollisionNet):
        raise TypeError(f"net must be a SceneCollisionNet (load_scene_collision_net()), got {type(net).__name__}")
    expected = (net.config.query_layers, net.config.query_width)

    def check(world: WorldModel):
        code = world.scene_code
        if not isinstance(code, SceneCode) or tuple(code.scale.shape) != expected:
            raise ValueError(f"the world model needs a scene_code of this net ({expected}) to replace "
                             "(make_world_model(scene_code=net.empty_code()))")

    def on_frame(world, cloud, joint_positions, time):
        filtered = filter_robot_points(chain, joint_positions, cloud, margin, spheres_file)
        return world.replace(scene_code=net.encode(filtered.points, filtered.valid))

    return _cloud_update("learned_perception_update", plant, margin, check, on_frame, rate_hz=rate_hz)


def tracked_obstacle_update(scene: SceneConfig):
    """The ground-truth world_update of a scene with a moving obstacle: every control step the
    world model's `primitives` (the arrays of `scene.obstacle_world(moving=True)`) get the obstacle
    where the plant observes it, with no delay and no noise (the reference perception is compared
    with)."""
    obstacle = scene.moving_obstacle
    if obstacle is None:
        raise ValueError("tracked_obstacle_update needs a scene with a moving_obstacle")
    world = scene.obstacle_world(moving=True)
    is_box = isinstance(obstacle.shape, Box)
    index = (len(world.boxes) if is_box else len(world.spheres)) - 1  # last of its kind

    def update(step, state, world: WorldModel, observation) -> WorldModel:
        if observation is None or "obstacle_position" not in observation:
            raise ValueError("tracked_obstacle_update needs the plant of the scene with the moving obstacle")
        if not isinstance(world, WorldModel) or world.primitives is None:
            raise ValueError("the world model needs primitives to update: "
                             "make_world_model(primitives=scene.obstacle_world(moving=True).arrays())")
        position, current = observation["obstacle_position"], world.primitives
        if is_box:
            current = current.replace(box_centres=current.box_centres.at[index].set(position))
        else:
            current = current.replace(sphere_centres=current.sphere_centres.at[index].set(position))
        return world.replace(primitives=current)

    return update


def compose_updates(*updates):
    """One update (step, state, value, observation) -> value that applies `updates` in order (e.g.
    world_updates: `tracked_obstacle_update`, then `perception_update`)."""
    if not updates or not all(callable(u) for u in updates):
        raise TypeError("compose_updates takes one or more update functions (world_update or task_update)")

    def update(step, state, value, observation):
        for each in updates:
            value = each(step, state, value, observation)
        return value

    return update


def moving_obstacle_path(scene: SceneConfig, times) -> np.ndarray:
    """[..., 3] numpy: the moving obstacle's centre at times [...] s (for metrics and plots)."""
    if scene.moving_obstacle is None:
        raise ValueError("the scene has no moving_obstacle")
    return np.asarray(scene.moving_obstacle.position(np.asarray(times, np.float32)), np.float64)


__all__ = ["compose_updates", "learned_perception_update", "moving_obstacle_path", "perception_update",
           "tracked_obstacle_update"]
