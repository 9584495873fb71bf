"""Obstacle worlds as data (pytrees): primitives with exact signed distances, and voxel SDFs."""

from storm_jax.world.primitives import (
    FAR,
    PrimitiveWorld,
    box_signed_distance,
    capsule_signed_distance,
    make_world,
    sphere_signed_distance,
    world_signed_distance,
    world_signed_distance_xyz,
)
from storm_jax.world.voxel import VoxelSDF, query_sdf, voxel_sdf_from_points

__all__ = [
    "FAR", "PrimitiveWorld", "VoxelSDF", "box_signed_distance", "capsule_signed_distance", "make_world",
    "query_sdf", "sphere_signed_distance", "voxel_sdf_from_points", "world_signed_distance",
    "world_signed_distance_xyz",
]
