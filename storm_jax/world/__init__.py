"""Obstacle worlds: `World` of frozen primitives (the description users write, shared by the collision
costs and the simulated scene), its padded array form `PrimitiveWorld` with exact signed distances,
voxel SDFs of point clouds (scipy on the host, or jitted on a fixed grid), tracked obstacles
moving at a velocity (`MovingSpheres`), and `WorldModel`, the
pytree of whichever of these the controller's collision terms read (`MPCParams.world`)."""

from storm_jax.world.primitives import (
    FAR,
    PrimitiveWorld,
    make_world,
    world_signed_distance,
    world_signed_distance_xyz,
)
from storm_jax.world.moving import MovingSpheres, advance_moving, moving_signed_distance
from storm_jax.world.model import WorldModel, check_world_model, make_world_model
from storm_jax.world.shapes import Box, Capsule, Sphere, World
from storm_jax.world.voxel import (
    VoxelGrid,
    VoxelSDF,
    cell_corners,
    occupancy_from_cloud,
    query_sdf,
    squared_distance_transform,
    voxel_sdf_from_cloud,
    voxel_sdf_from_points,
)

__all__ = [
    "FAR", "Box", "Capsule", "MovingSpheres", "advance_moving", "moving_signed_distance", "PrimitiveWorld", "Sphere", "VoxelGrid", "VoxelSDF", "World", "WorldModel", "make_world",
    "cell_corners", "check_world_model", "make_world_model", "occupancy_from_cloud", "query_sdf", "squared_distance_transform", "voxel_sdf_from_cloud",
    "voxel_sdf_from_points", "world_signed_distance", "world_signed_distance_xyz",
]
