"""Moving obstacles predicted over the horizon: spheres with a velocity, read at each rollout step's time.

    moving = MovingSpheres.empty(1)                       # K = 1 slot, inactive
    moving = moving.replace(centres=..., velocities=..., radii=..., active=...)   # data: no recompile
    d = moving_signed_distance(moving, x, y, z, times)    # [H, k] at centre + velocity * times[h]
    moving = advance_moving(moving, 0.02)                  # the estimate carried 20 ms on

A tracker (storm_jax.perception.track_moving) fills these from successive camera frames; the
collision term `MovingObstacleCost` reads them from `WorldModel.moving`. The centres are those of
"now" (the time of the controller step that reads them): `advance_moving` carries them from the
time of the last frame to the time of the step (the closed loop's update does it every step).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from storm_jax.world.primitives import FAR


@struct.dataclass
class MovingSpheres:
    """K tracked obstacles as spheres moving at constant velocity, robot base frame.

    centres [K, 3] m (now), velocities [K, 3] m/s, radii [K] m, active [K] bool (False: a free
    slot, which no distance sees).
    """

    centres: jnp.ndarray
    velocities: jnp.ndarray
    radii: jnp.ndarray
    active: jnp.ndarray

    @classmethod
    def empty(cls, count: int = 1) -> "MovingSpheres":
        """`count` inactive slots (what a world model starts with before the first frame)."""
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"MovingSpheres.empty needs a count >= 1, got {count!r}")
        return cls(centres=jnp.zeros((count, 3), jnp.float32), velocities=jnp.zeros((count, 3), jnp.float32),
                   radii=jnp.zeros(count, jnp.float32), active=jnp.zeros(count, bool))


def advance_moving(moving: MovingSpheres, dt) -> MovingSpheres:
    """The spheres `dt` seconds later (centres moved along their velocities); jittable."""
    return moving.replace(centres=moving.centres + moving.velocities * jnp.asarray(dt, jnp.float32))


def moving_signed_distance(moving: MovingSpheres, x, y, z, times) -> jnp.ndarray:
    """[H, k] signed distance of points given as coordinate planes x, y, z [H, k] to the nearest
    active sphere where it will be at times [H] s from now (centre + velocity * time); FAR where
    no sphere is active."""
    times = jnp.asarray(times, jnp.float32)[:, None, None, None]  # [H, 1, 1, 1]
    centres = moving.centres[None, None] + moving.velocities[None, None] * times  # [H, 1, K, 3]
    squared = ((x[..., None] - centres[..., 0]) ** 2 + (y[..., None] - centres[..., 1]) ** 2
               + (z[..., None] - centres[..., 2]) ** 2)  # [H, k, K]
    distance = jnp.sqrt(squared + 1e-12) - moving.radii
    return jnp.where(moving.active, distance, FAR).min(-1)


__all__ = ["MovingSpheres", "advance_moving", "moving_signed_distance"]
