"""Collision costs on the robot's link spheres: exact self-collision and world primitives.

    model = robot.collision_model                     # spheres + static self-collision pairs (load_robot)
    centres = posed_spheres(model.spheres, rollout.link_positions, rollout.link_rotations)  # [H, S, 3]
    d = self_distance(model, centres)                 # [H] largest penetration (STORM's sign)
    SelfCollisionCost(weight=5000, margin=0.02)       # weight * max(0, d + margin)
    WorldCollisionCost(weight=5000, margin=0.02, world=World(boxes=(Box(...),), table_height=0.0))   # static
    WorldCollisionCost()                              # reads MPCParams.world.primitives (a WorldModel)
    MovingObstacleCost()                              # MPCParams.world.moving, where each step's time has it
    term.bind(robot)                                  # the robot's spheres (make_mpc binds every term)

Sign convention (STORM's): a *self-distance* is positive when two spheres penetrate (by how much)
and negative otherwise (minus the smallest gap). World signed distances (storm_jax.world) use the
usual SDF sign (negative inside); the costs turn them into penetration depth.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from storm_jax.costs.base import CostTerm, Rollout
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.collision_model import RobotCollisionModel, robot_collision_model
from storm_jax.robot.constant import ConstantData
from storm_jax.robot.robot import Robot
from storm_jax.robot.spheres import LinkSpheres, posed_sphere_groups, posed_sphere_planes, posed_spheres

__all__ = [
    "MovingObstacleCost", "SelfCollisionCost", "StaticData", "VoxelCollisionCost", "WorldCollisionCost",
    "moving_spheres", "configuration_self_distance", "world_clearance",
    "self_distance", "self_distance_xyz",
]


def self_distance(model: RobotCollisionModel, centres: jnp.ndarray) -> jnp.ndarray:
    """Exact self-distance [...] of posed sphere centres [..., spheres, 3] (STORM's sign).

    max over the model's pairs of r_i + r_j - ||c_i - c_j||: the deepest penetration when positive,
    minus the smallest gap between non-adjacent spheres when negative.
    """
    return self_distance_xyz(model, centres[..., 0], centres[..., 1], centres[..., 2])


def self_distance_xyz(model: RobotCollisionModel, x, y, z) -> jnp.ndarray:
    """`self_distance` of sphere centres given as coordinate planes x, y, z, each [..., spheres]."""
    best = None
    for i, lo, hi in model.rows:  # static: one slice per first sphere, a running maximum
        squared = ((x[..., lo:hi] - x[..., i, None]) ** 2 + (y[..., lo:hi] - y[..., i, None]) ** 2
                   + (z[..., lo:hi] - z[..., i, None]) ** 2)
        row = (model.offsets[i, lo:hi] - jnp.sqrt(squared + 1e-12)).max(-1)
        best = row if best is None else jnp.maximum(best, row)
    return best


def collision_model_of(robot: Robot, owner: str) -> RobotCollisionModel:
    """`robot.collision_model`, or a ValueError naming `owner` (what needs it) when it has none."""
    if not isinstance(robot, Robot):
        raise TypeError(f"{owner} needs a Robot (load_robot(...)), got {type(robot).__name__}")
    if robot.collision_model is None:
        raise ValueError(f"{owner} needs collision spheres, and robot {robot.name!r} has none: give it a "
                         "collision_spheres.json (robot.json's \"collision_spheres\", or "
                         "Robot.from_chain(chain, spheres_file=...))" + (" or the term a spheres_file"
                                                                         if owner.endswith("Cost") else ""))
    return robot.collision_model


def configuration_self_distance(robot: Robot, joint_positions: jnp.ndarray) -> jnp.ndarray:
    """Self-distance [...] of joint configurations [..., dof] of `robot` (FK on its chain +
    `self_distance` of its collision model); jit/vmap-able."""
    return chain_self_distance(robot.chain, collision_model_of(robot, "configuration_self_distance"),
                               joint_positions)


def chain_self_distance(chain: KinematicChain, model: RobotCollisionModel, joint_positions: jnp.ndarray) -> jnp.ndarray:
    """`configuration_self_distance` of a chain and a collision model given apart (e.g. IKConfig's spheres)."""
    from storm_jax.robot.kinematics import frames

    def one(q):
        rotations, positions = frames(chain, q)
        return self_distance(model, posed_spheres(model.spheres, jnp.stack(positions), jnp.stack(rotations)))

    q = jnp.asarray(joint_positions, jnp.float32)
    flat = q.reshape(-1, q.shape[-1])
    return jax.vmap(one)(flat).reshape(q.shape[:-1])


def world_clearance(robot: Robot, world, joint_positions: jnp.ndarray, ignore_links=None) -> jnp.ndarray:
    """Closest approach [...] of `robot`'s link spheres to a PrimitiveWorld for configurations
    [..., dof]: min over the spheres (those of `ignore_links` left out; None: the robot's static
    links) of sd(centre) - r; < 0 is penetration.
    jit/vmap-able (the measure WorldCollisionCost's hinge is built on)."""
    from storm_jax.robot.kinematics import frames
    from storm_jax.world import world_signed_distance_xyz

    chain = robot.chain
    model = collision_model_of(robot, "world_clearance")
    spheres = moving_spheres(chain, model, robot.static_links if ignore_links is None else ignore_links)

    def one(q):
        rotations, positions = frames(chain, q)
        x, y, z = posed_sphere_planes(spheres, jnp.stack(positions), jnp.stack(rotations))
        return (world_signed_distance_xyz(world, x, y, z) - spheres.radii).min(-1)

    q = jnp.asarray(joint_positions, jnp.float32)
    flat = q.reshape(-1, q.shape[-1])
    return jax.vmap(one)(flat).reshape(q.shape[:-1])


def _check_margin(owner: str, margin) -> float:
    if isinstance(margin, bool) or not isinstance(margin, numbers.Real) or not math.isfinite(margin) or margin < 0:
        raise ValueError(f"{owner}.margin must be a finite number >= 0, got {margin!r}")
    return float(margin)


def check_sphere_fields(term) -> None:
    """Validates (in place) the margin, spheres_file and model fields of a sphere cost term."""
    owner = type(term).__name__
    object.__setattr__(term, "margin", _check_margin(owner, term.margin))
    if term.spheres_file is not None:
        object.__setattr__(term, "spheres_file", str(term.spheres_file))
    if term.model is not None and not isinstance(term.model, RobotCollisionModel):
        raise TypeError(f"{owner}.model must be a RobotCollisionModel, got {type(term.model).__name__}")


def bind_spheres(term, robot: Robot):
    """`term` with its collision model: built from its own spheres_file for the robot's chain,
    else the robot's; itself when it has one already."""
    if term.model is not None:
        return term
    if term.spheres_file is not None and isinstance(robot, Robot):
        return dataclasses.replace(term, model=robot_collision_model(robot.chain, term.spheres_file))
    return dataclasses.replace(term, model=collision_model_of(robot, type(term).__name__))


def bound_model(term, chain: KinematicChain) -> RobotCollisionModel:
    """The collision model of a sphere cost term: the bound one; for an unbound term with a
    spheres_file, built for `chain` now; else a ValueError."""
    if term.model is not None:
        return term.model
    if term.spheres_file is not None:
        return robot_collision_model(chain, term.spheres_file)
    raise ValueError(f"{type(term).__name__} has no collision model: bind it to a robot (term.bind(robot); "
                     "make_mpc does) or give it a spheres_file")


@dataclasses.dataclass(frozen=True)
class SelfCollisionCost(CostTerm):
    """Exact sphere self-collision (the function jointNERF learns): weight * max(0, d + margin) [H].

    d is `self_distance` of each step's configuration; `margin` [m] starts the cost before contact.
    spheres_file: None = the spheres of the robot the term is bound to (`bind`, which make_mpc
    calls: `Robot.collision_model`); a file: those spheres (its "skip_pairs" honoured), built
    into a model for the chain at `bind`.
    model: the collision model in use (set by `bind`; compared by content).
    """

    name: ClassVar[str] = "self_collision"
    # left out of the refinement's gradient, still judged: its unrolled reverse mode compiles for
    # minutes on the CPU (docs/decisions.md)
    differentiable: ClassVar[bool] = False
    weight: float = 5000.0
    margin: float = 0.02
    spheres_file: str | None = None
    model: RobotCollisionModel | None = dataclasses.field(default=None, repr=False)

    def __post_init__(self):
        super().__post_init__()
        check_sphere_fields(self)

    def bind(self, robot: Robot) -> "SelfCollisionCost":
        return bind_spheres(self, robot)

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        model = bound_model(self, chain)
        x, y, z = posed_sphere_planes(model.spheres, rollout.link_positions, rollout.link_rotations)
        return self.weight * jnp.maximum(self_distance_xyz(model, x, y, z) + self.margin, 0.0)


@dataclasses.dataclass(frozen=True)
class LinkSphereCost(CostTerm):
    """Shared by the world and voxel costs: the moving link spheres against obstacles.

    Cost per step: weight * sum over links of max(0, worst sphere penetration + margin).
    """

    # left out of the refinement's gradient, still judged: the reverse mode of the shape-by-shape
    # distances compiles too long and too large on the CPU (docs/decisions.md)
    differentiable: ClassVar[bool] = False
    weight: float = 5000.0
    margin: float = 0.02
    # The base cannot move: its spheres (on the table / floor) would only add a constant. None: the
    # bound robot's static links (Robot.static_links, e.g. the Panda's link0; unbound: none).
    ignore_links: tuple[str, ...] | None = None
    spheres_file: str | None = None  # None: the bound robot's spheres (as SelfCollisionCost's)
    model: RobotCollisionModel | None = dataclasses.field(default=None, repr=False)

    def __post_init__(self):
        super().__post_init__()
        check_sphere_fields(self)
        if self.ignore_links is not None:
            object.__setattr__(self, "ignore_links", tuple(str(n) for n in self.ignore_links))

    def bind(self, robot: Robot) -> "LinkSphereCost":
        """This term with the robot's spheres (see SelfCollisionCost.bind) and, for ignore_links
        None, the robot's static links."""
        bound = bind_spheres(self, robot)
        if bound.ignore_links is None:
            bound = dataclasses.replace(bound, ignore_links=robot.static_links)
        return bound

    def sphere_cost(self, rollout: Rollout, chain, penetration_of) -> jnp.ndarray:
        """penetration_of(x, y, z, radii) -> [H, k]: penetration (positive inside an obstacle) of k
        spheres given as coordinate planes [H, k] and radii [k]; called once per link."""
        spheres = moving_spheres(chain, bound_model(self, chain), self.ignore_links or ())
        radii = np.asarray(spheres.radii, np.float32)
        total = 0.0
        for group in posed_sphere_groups(spheres, rollout.link_positions, rollout.link_rotations):
            worst = penetration_of(group.x, group.y, group.z, radii[group.indices]).max(-1)
            total = total + jnp.maximum(worst + self.margin, 0.0)
        return self.weight * total


@dataclasses.dataclass(frozen=True)
class WorldCollisionCost(LinkSphereCost):
    """Link spheres against a primitive world: weight * sum_links max(0, max_link_spheres(pen) + margin).

    pen = r - sd(centre) is each sphere's penetration (positive inside an obstacle), reduced per link
    by its worst sphere (as STORM does) and summed over links, so two links in contact cost more
    than one. The obstacles come from the world model's `primitives` when it has them
    (`MPCParams.world.primitives`, a `storm_jax.world.PrimitiveWorld`: data, so a new world every
    call does not recompile), else from this term's static `world` (a `storm_jax.world.World`,
    baked into the compiled step).
    """

    name: ClassVar[str] = "world_collision"
    world: object = None  # storm_jax.world.World or None

    def __post_init__(self):
        super().__post_init__()
        from storm_jax.world import World

        if self.world is not None and not isinstance(self.world, World):
            raise TypeError(f"WorldCollisionCost.world must be a storm_jax.world.World, got {type(self.world).__name__}")

    def static_world(self):
        """This term's static obstacles as a PrimitiveWorld (None when it has none)."""
        if self.world is None or self.world.empty:
            return None
        return self.world.arrays()  # exact counts (no padding): nothing computed for absent shapes

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        from storm_jax.world import world_signed_distance_xyz

        primitives = None if world is None else world.primitives
        if primitives is None:
            primitives = self.static_world()
        if primitives is None:
            return jnp.zeros(rollout.link_positions.shape[0], jnp.float32)
        return self.sphere_cost(rollout, chain,
                                lambda x, y, z, radii: radii - world_signed_distance_xyz(primitives, x, y, z))


def moving_spheres(chain: KinematicChain, model: RobotCollisionModel, ignore_links=()) -> LinkSpheres:
    """The model's spheres without those of `ignore_links` (link names of `chain`; unknown names are ignored)."""
    spheres = model.spheres
    ignored = [chain.link_index(n) for n in ignore_links if n in chain.link_names]
    keep = ~np.isin(np.asarray(spheres.link_indices), ignored)
    if not keep.any():
        raise ValueError("ignore_links removes every collision sphere")
    return LinkSpheres(np.asarray(spheres.link_indices)[keep], spheres.centres[keep], spheres.radii[keep])


@dataclasses.dataclass(frozen=True, eq=False)
class StaticData(ConstantData):
    """An array pytree (e.g. a VoxelSDF) as static cost config: hashed and compared by its content
    (ConstantData), so equal arrays are one config and different arrays are never mistaken for
    the same (a recompile, never a stale constant)."""

    value: object

    def __repr__(self):
        return f"StaticData({type(self.value).__name__})"


@dataclasses.dataclass(frozen=True)
class VoxelCollisionCost(LinkSphereCost):
    """Link spheres against a voxel SDF (e.g. of a point cloud): same form as WorldCollisionCost.

    The SDF comes from the world model's `voxel_sdf` when it has one (`MPCParams.world.voxel_sdf`:
    data, no recompile), else from `sdf` (a `storm_jax.world.VoxelSDF`; wrapped as StaticData,
    baked into the compiled step).
    """

    name: ClassVar[str] = "voxel_collision"
    sdf: object = None

    def __post_init__(self):
        super().__post_init__()
        if self.sdf is not None and not isinstance(self.sdf, StaticData):
            from storm_jax.world import VoxelSDF

            if not isinstance(self.sdf, VoxelSDF):
                raise TypeError(f"VoxelCollisionCost.sdf must be a VoxelSDF, got {type(self.sdf).__name__}")
            object.__setattr__(self, "sdf", StaticData(self.sdf))

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        from storm_jax.world import cell_corners, query_sdf

        sdf = None if world is None else world.voxel_sdf
        if sdf is None and self.sdf is not None:
            sdf = self.sdf.value
        if sdf is None:
            return jnp.zeros(rollout.link_positions.shape[0], jnp.float32)
        # one gather of 8 floats per sphere and step instead of 8 (the table is built once per
        # call: under the particles' vmap it does not depend on the particle, so it is not batched)
        corners = cell_corners(sdf)
        return self.sphere_cost(rollout, chain,
                                lambda x, y, z, radii: radii - query_sdf(sdf, jnp.stack([x, y, z], -1), corners))


@dataclasses.dataclass(frozen=True)
class MovingObstacleCost(LinkSphereCost):
    """Link spheres against the world model's tracked moving obstacles (`MPCParams.world.moving`, a
    storm_jax.world.MovingSpheres), each where its velocity has it at the rollout step's time:
    step h is judged against centre + velocity * t_h, t_h = dt_0 + ... + dt_h (the time of the
    state after step h). Same hinge as WorldCollisionCost. Add it beside the term of the static
    world (voxel or primitives): those hold the obstacles where they were last seen, this one
    where they will be. Costs nothing when the world model has no `moving`."""

    name: ClassVar[str] = "moving_obstacle_collision"

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        from storm_jax.world import moving_signed_distance

        moving = None if world is None else world.moving
        if moving is None:
            return jnp.zeros(rollout.link_positions.shape[0], jnp.float32)
        times = jnp.cumsum(jnp.asarray(rollout.dt, jnp.float32))
        return self.sphere_cost(rollout, chain,
                                lambda x, y, z, radii: radii - moving_signed_distance(moving, x, y, z, times))
