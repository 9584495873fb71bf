"""The one description of an obstacle world: frozen (static, hashable) primitives in the robot base frame.

    world = World(boxes=(Box((0.45, 0.05, 0.2), (0.07, 0.07, 0.2)),), spheres=(Sphere((0.5, 0, 0.6), 0.1),),
                  table_height=0.0)
    world.arrays()                      # -> PrimitiveWorld: the data the collision costs read per call
    SceneConfig(world=world)            # -> the same obstacles as MuJoCo / MJX geoms (storm_jax.sim)
    WorldCollisionCost(world=world)     # -> the same obstacles baked into the compiled step

A `World` is what users write; `PrimitiveWorld` (storm_jax.world.primitives) is its array form, padded
to fixed counts so that a new world every call is new data for the jitted step, not a recompile
(put it in the controller's world model: `make_world_model(primitives=world.arrays())`).
"""

from __future__ import annotations

import dataclasses
import math

from storm_jax.validation import check_finite


def _positive(owner: str, name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{owner}.{name} must be a finite number > 0, got {value!r}")
    return float(value)


@dataclasses.dataclass(frozen=True)
class Box:
    """A box: centre [3], half sizes [3] (metres), and orientation as a unit quaternion (w, x, y, z)
    from the box frame to the world (default: axis-aligned)."""

    center: tuple[float, float, float]
    half_size: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        object.__setattr__(self, "center", check_finite("Box.center", self.center, 3))
        object.__setattr__(self, "half_size", check_finite("Box.half_size", self.half_size, 3))
        quaternion = check_finite("Box.quaternion", self.quaternion, 4)
        norm = math.sqrt(sum(v * v for v in quaternion))
        if not all(v > 0 for v in self.half_size):
            raise ValueError(f"Box.half_size must be positive, got {self.half_size}")
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"Box.quaternion must be a unit quaternion (w, x, y, z), got {quaternion} (norm {norm:.4f})")
        object.__setattr__(self, "quaternion", tuple(v / norm for v in quaternion))


@dataclasses.dataclass(frozen=True)
class Sphere:
    """A sphere: centre [3] and radius, metres."""

    center: tuple[float, float, float]
    radius: float

    def __post_init__(self):
        object.__setattr__(self, "center", check_finite("Sphere.center", self.center, 3))
        object.__setattr__(self, "radius", _positive("Sphere", "radius", self.radius))


@dataclasses.dataclass(frozen=True)
class Capsule:
    """A capsule: the points within `radius` of the segment start [3] - end [3], metres."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    radius: float

    def __post_init__(self):
        object.__setattr__(self, "start", check_finite("Capsule.start", self.start, 3))
        object.__setattr__(self, "end", check_finite("Capsule.end", self.end, 3))
        object.__setattr__(self, "radius", _positive("Capsule", "radius", self.radius))


@dataclasses.dataclass(frozen=True)
class World:
    """Obstacles: boxes, spheres, capsules, and optionally a table top (the half-space z < table_height)."""

    boxes: tuple[Box, ...] = ()
    spheres: tuple[Sphere, ...] = ()
    capsules: tuple[Capsule, ...] = ()
    table_height: float | None = None

    def __post_init__(self):
        for name, kind in (("boxes", Box), ("spheres", Sphere), ("capsules", Capsule)):
            value = getattr(self, name)
            if isinstance(value, (Box, Sphere, Capsule)):
                raise TypeError(f"World.{name} must be a tuple of {kind.__name__}, got a single shape: "
                                f"write {name}=(shape,)")
            shapes = tuple(value)
            for index, shape in enumerate(shapes):
                if not isinstance(shape, kind):
                    raise TypeError(f"World.{name}[{index}] must be a {kind.__name__}, got {type(shape).__name__}")
            object.__setattr__(self, name, shapes)
        if self.table_height is not None:
            height = self.table_height
            if isinstance(height, bool) or not isinstance(height, (int, float)) or not math.isfinite(height):
                raise ValueError(f"World.table_height must be a finite number or None, got {height!r}")
            object.__setattr__(self, "table_height", float(height))

    @property
    def empty(self) -> bool:
        return not (self.boxes or self.spheres or self.capsules) and self.table_height is None

    def arrays(self, *, max_spheres: int | None = None, max_boxes: int | None = None,
               max_capsules: int | None = None):
        """This world as a padded `PrimitiveWorld` (float32 arrays). max_*: the padded counts
        (default: exactly this world's); keep them equal across the worlds one jitted step sees."""
        from storm_jax.world.primitives import make_world

        boxes = [dict(center=b.center, half_size=b.half_size, quaternion=b.quaternion) for b in self.boxes]
        return make_world(
            spheres=[s.center + (s.radius,) for s in self.spheres], boxes=boxes,
            capsules=[c.start + c.end + (c.radius,) for c in self.capsules], table_height=self.table_height,
            max_spheres=len(self.spheres) if max_spheres is None else max_spheres,
            max_boxes=len(self.boxes) if max_boxes is None else max_boxes,
            max_capsules=len(self.capsules) if max_capsules is None else max_capsules)
