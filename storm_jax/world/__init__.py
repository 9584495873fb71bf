"""Obstacle worlds: `World` of frozen primitives (the description users write, shared by the collision
costs and the simulated scene), its padded array form `PrimitiveWorld` with exact signed distances,
and voxel SDFs of point clouds."""

from storm_jax.world.primitives import (
    FAR,
    PrimitiveWorld,
    make_world,
    world_signed_distance,
    world_signed_distance_xyz,
)
from storm_jax.world.shapes import Box, Capsule, Sphere, World
from storm_jax.world.voxel import VoxelSDF, query_sdf, voxel_sdf_from_points

__all__ = [
    "FAR", "Box", "Capsule", "PrimitiveWorld", "Sphere", "VoxelSDF", "World", "make_world", "query_sdf",
    "voxel_sdf_from_points", "world_signed_distance", "world_signed_distance_xyz",
]
