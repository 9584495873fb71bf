"""`WorldModel`: what the controller knows of the obstacles, one pytree carried in `MPCParams.world`.

    world = make_world_model(primitives=make_world(spheres=[(0.5, 0.0, 0.4, 0.1)]))   # checked
    params = controller.init(state, goal, key, world=world)
    params = params.replace(world=world.replace(voxel_sdf=new_sdf))   # data: no recompile

Each field is optional; the collision terms read the one they need (`WorldCollisionCost`:
`primitives`, `VoxelCollisionCost`: `voxel_sdf`, `LearnedSceneCollisionCost`: `scene_code`,
`MovingObstacleCost`: `moving`) and cost nothing where it is None; `tracking` is the obstacle
tracker's memory (storm_jax.perception.track_moving), which no term reads. Which fields are
present, and their shapes, are the pytree's structure: keep them fixed across the calls of one compiled step (a perception update replaces
the values only).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.world.moving import MovingSpheres
from storm_jax.world.primitives import PrimitiveWorld
from storm_jax.validation import finite_in_float32
from storm_jax.world.voxel import VoxelSDF


@struct.dataclass
class WorldModel:
    """The obstacles the cost terms read, all in the robot base frame; every field may be None.

    primitives: a PrimitiveWorld (padded primitive shapes, `make_world` / `World.arrays()`);
    voxel_sdf: a VoxelSDF (e.g. of a camera cloud, `voxel_sdf_from_cloud`); scene_code: a
    storm_jax.learned.SceneCode (a cloud encoded by the learned scene-collision net; typed loosely
    here because the nets sit above this layer); moving: MovingSpheres (tracked obstacles with a
    velocity, predicted over the horizon); tracking: a storm_jax.perception.TrackMemory (the
    tracker's state between frames; typed loosely for the same reason).
    """

    primitives: PrimitiveWorld | None = None
    voxel_sdf: VoxelSDF | None = None
    scene_code: Any = None
    moving: MovingSpheres | None = None
    tracking: Any = None


_FIELDS = ("primitives", "voxel_sdf", "scene_code", "moving", "tracking")


def make_world_model(primitives=None, voxel_sdf=None, scene_code=None, moving=None, tracking=None) -> WorldModel:
    """A checked WorldModel (see `check_world_model`)."""
    return check_world_model(WorldModel(primitives=primitives, voxel_sdf=voxel_sdf, scene_code=scene_code,
                                        moving=moving, tracking=tracking))


def _checked_leaves(name: str, tree):
    """`tree` with its floating arrays as float32, after checking every leaf is a finite float or
    bool array (values only outside a trace)."""
    def leaf(value):
        if isinstance(value, jax.core.Tracer):
            return value
        array = np.asarray(value)
        if array.dtype == np.bool_:
            return jnp.asarray(array)
        if not np.issubdtype(array.dtype, np.floating):
            raise TypeError(f"world.{name} must hold floating point or boolean arrays, got dtype {array.dtype}")
        if not finite_in_float32(array):
            raise ValueError(f"world.{name} contains NaN or inf (in float32)")
        return jnp.asarray(array, jnp.float32)

    return jax.tree.map(leaf, tree)


def check_world_model(world) -> WorldModel:
    """Checks a WorldModel before tracing (the field types, finite float / bool arrays) and returns
    it with float32 arrays; None is the empty WorldModel()."""
    if world is None:
        return WorldModel()
    if not isinstance(world, WorldModel):
        raise TypeError(f"world must be a storm_jax WorldModel (make_world_model(...)), got {type(world).__name__}")
    for name, kind, hint in (("primitives", PrimitiveWorld, "make_world(...) or World(...).arrays()"),
                             ("voxel_sdf", VoxelSDF, "voxel_sdf_from_cloud(...) or grid.empty_sdf()"),
                             ("moving", MovingSpheres, "MovingSpheres.empty(count)")):
        value = getattr(world, name)
        if value is not None and not isinstance(value, kind):
            raise TypeError(f"world.{name} must be a {kind.__name__} ({hint}), got {type(value).__name__}")
    code = world.scene_code
    if code is not None and (not jax.tree.leaves(code) or isinstance(code, (np.ndarray, jax.Array))):
        raise TypeError(f"world.scene_code must be a SceneCode (net.encode(points, valid) or net.empty_code()), "
                        f"got {type(code).__name__}")
    memory = world.tracking
    if memory is not None and (not jax.tree.leaves(memory) or isinstance(memory, (np.ndarray, jax.Array))):
        raise TypeError(f"world.tracking must be a TrackMemory (storm_jax.perception.empty_track_memory(grid)), "
                        f"got {type(memory).__name__}")
    return WorldModel(**{name: None if getattr(world, name) is None else _checked_leaves(name, getattr(world, name))
                         for name in _FIELDS})
