"""The end-effector point against an obstacle world: a hinge on its exact signed distance.

    cost = EndEffectorObstacleCost(world=World(spheres=(...), boxes=(...)), weight=1000, margin=0.05)

The world is a `storm_jax.world.World` (the same description the collision costs and the simulated
scene use), baked into the compiled step, or the world model's `primitives` (`MPCParams.world`, a
storm_jax.world.WorldModel: data, no recompile). The planar reacher of the paper's Fig. 3 (storm_jax.ablations.planar) puts its discs
and rectangles in the plane z = 0 as spheres and boxes centred there: at z = 0 their 3-D signed
distance is exactly the 2-D one of the disc / rectangle.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import ClassVar

import jax.numpy as jnp

from storm_jax.costs.base import CostTerm, Rollout

__all__ = ["EndEffectorObstacleCost"]


@dataclasses.dataclass(frozen=True)
class EndEffectorObstacleCost(CostTerm):
    """Collision cost of the end-effector point (`rollout.ee_positions`) against a world.

    cost = weight * max(0, margin - sd) + collision_weight * [sd < 0] per step, sd the signed
    distance to the union of the world's shapes. The hinge grows linearly from `margin` outside a
    shape to its inside, so a particle that grazes an obstacle costs a little and one deep inside
    costs much: the ranking MPPI needs. The indicator (off by default) is the paper's discrete
    collision cost (eq. 11) on top: it makes any penetration cost at least `collision_weight`.
    """

    name: ClassVar[str] = "ee_obstacles"
    weight: float = 1000.0
    world: object = None  # storm_jax.world.World, or None: the world model's `primitives`
    margin: float = 0.05
    collision_weight: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        from storm_jax.world import World

        if self.world is not None and not isinstance(self.world, World):
            raise TypeError(f"EndEffectorObstacleCost.world must be a storm_jax.world.World, got "
                            f"{type(self.world).__name__}")
        if not (isinstance(self.margin, numbers.Real) and math.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"EndEffectorObstacleCost.margin must be a finite number >= 0, got {self.margin!r}")
        object.__setattr__(self, "margin", float(self.margin))

    def signed_distance(self, points, world=None):
        """Signed distance [...] of points [..., 3] to the obstacles: the primitives of `world` (a
        storm_jax.world.WorldModel) where it has them, else this term's static `world`."""
        from storm_jax.world import FAR, world_signed_distance

        primitives = None if world is None else world.primitives
        if primitives is None:
            if self.world is None or self.world.empty:
                return jnp.full(jnp.shape(points)[:-1], FAR, jnp.float32)
            primitives = self.world.arrays()
        return world_signed_distance(primitives, points)

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        sd = self.signed_distance(rollout.ee_positions, world)
        cost = self.weight * jnp.maximum(self.margin - sd, 0.0)
        if self.static.collision_weight > 0:
            cost = cost + self.collision_weight * (sd < 0)
        return cost
