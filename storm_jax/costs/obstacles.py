"""Planar obstacles: the exact 2-D signed distance to circles and axis-aligned boxes, and its cost.

    sd = planar_signed_distance(points [..., 2], circles=((cx, cy, r), ...), boxes=((cx, cy, hw, hh), ...))
    cost = PlanarObstacleCost(weight=..., circles=..., boxes=..., margin=0.05)   # a CostTerm

The signed distance is negative inside a shape, zero on its boundary and positive outside; for a
union of shapes it is the minimum over the shapes (exact outside the union and inside a single
shape; where shapes overlap, the depth inside is that of the shape one is deepest in, which is
all a collision cost needs). Obstacles are static config: tuples of floats, hashable.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import ClassVar

import jax.numpy as jnp

from storm_jax.costs.base import CostTerm, Rollout

__all__ = ["PlanarObstacleCost", "box_signed_distance", "circle_signed_distance", "planar_signed_distance"]


def circle_signed_distance(points, center, radius):
    """Signed distance of points [..., 2] to a disc: ||p - c|| - r. Returns [...]."""
    offset = jnp.asarray(points) - jnp.asarray(center, jnp.float32)
    return jnp.sqrt((offset**2).sum(-1) + 1e-12) - radius


def box_signed_distance(points, center, half_extents):
    """Exact signed distance of points [..., 2] to an axis-aligned box. Returns [...].

    With q = |p - c| - h (per axis): outside, ||max(q, 0)|| (the distance to the nearest edge or
    corner); inside, max(q_x, q_y) (minus the distance to the nearest edge), which is <= 0.
    """
    q = jnp.abs(jnp.asarray(points) - jnp.asarray(center, jnp.float32)) - jnp.asarray(half_extents, jnp.float32)
    outside = jnp.sqrt((jnp.maximum(q, 0.0) ** 2).sum(-1) + 1e-12) * (q.max(-1) > 0)
    inside = jnp.minimum(q.max(-1), 0.0)
    return outside + inside


def planar_signed_distance(points, circles=(), boxes=()):
    """Signed distance of points [..., 2] to the union of circles (cx, cy, r) and boxes
    (cx, cy, half_width, half_height): the minimum over the shapes; +inf without shapes. [...]"""
    points = jnp.asarray(points, jnp.float32)
    distances = [circle_signed_distance(points, (cx, cy), r) for cx, cy, r in circles]
    distances += [box_signed_distance(points, (cx, cy), (hw, hh)) for cx, cy, hw, hh in boxes]
    if not distances:
        return jnp.full(points.shape[:-1], jnp.inf, jnp.float32)
    return jnp.min(jnp.stack(distances, -1), -1)


def _shapes(name: str, value, size: int, positive: tuple[int, ...]) -> tuple[tuple[float, ...], ...]:
    shapes = []
    for shape in tuple(value):
        shape = tuple(shape) if isinstance(shape, (tuple, list)) else (shape,)
        if len(shape) != size or not all(isinstance(v, numbers.Real) and math.isfinite(v) for v in shape):
            raise ValueError(f"PlanarObstacleCost.{name} entries must be {size} finite numbers, got {shape!r}")
        if any(shape[i] <= 0 for i in positive):
            raise ValueError(f"PlanarObstacleCost.{name}: radius / half extents must be > 0, got {shape!r}")
        shapes.append(tuple(float(v) for v in shape))
    return tuple(shapes)


@dataclasses.dataclass(frozen=True)
class PlanarObstacleCost(CostTerm):
    """Collision cost of the end-effector point (x, y of `rollout.ee_positions`) against 2-D shapes.

    cost = weight * max(0, margin - sd) + collision_weight * [sd < 0] per step, sd the signed
    distance to the union of `circles` ((cx, cy, r), ...) and `boxes` ((cx, cy, half_w, half_h), ...).
    The hinge grows linearly from `margin` outside a shape to its inside, so a particle that grazes
    an obstacle costs a little and one deep inside costs much: the ranking MPPI needs. The
    indicator (off by default) is the paper's discrete collision cost (eq. 11) on top: it makes any
    penetration cost at least `collision_weight`, however shallow.
    """

    name: ClassVar[str] = "planar_obstacles"
    weight: float = 1000.0
    circles: tuple[tuple[float, float, float], ...] = ()
    boxes: tuple[tuple[float, float, float, float], ...] = ()
    margin: float = 0.05
    collision_weight: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "circles", _shapes("circles", self.circles, 3, (2,)))
        object.__setattr__(self, "boxes", _shapes("boxes", self.boxes, 4, (2, 3)))
        if not (isinstance(self.margin, numbers.Real) and math.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"PlanarObstacleCost.margin must be a finite number >= 0, got {self.margin!r}")
        object.__setattr__(self, "margin", float(self.margin))

    @property
    def active(self) -> bool:
        return (self.weight > 0 or self.collision_weight > 0) and bool(self.circles or self.boxes)

    def signed_distance(self, points):
        """Signed distance of points [..., 2] to this term's obstacles. [...]"""
        return planar_signed_distance(points, self.circles, self.boxes)

    def __call__(self, rollout: Rollout, goal, chain) -> jnp.ndarray:
        sd = self.signed_distance(rollout.ee_positions[..., :2])
        cost = self.weight * jnp.maximum(self.margin - sd, 0.0)
        if self.collision_weight > 0:
            cost = cost + self.collision_weight * (sd < 0)
        return cost
