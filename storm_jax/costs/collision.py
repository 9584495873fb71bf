"""Collision costs on the robot's link spheres: exact self-collision and world primitives.

    model = robot_collision_model(chain)              # spheres + static self-collision pairs (cached)
    centres = posed_spheres(model.spheres, rollout.link_positions, rollout.link_rotations)  # [H, S, 3]
    d = self_distance(model, centres)                 # [H] largest penetration (STORM's sign)
    SelfCollisionCost(weight=5000, margin=0.02)       # weight * max(0, d + margin)
    WorldCollisionCost(weight=5000, margin=0.02, world=World(boxes=(Box(...),), table_height=0.0))

Sign convention (STORM's): a *self-distance* is positive when two spheres penetrate (by how much)
and negative otherwise (minus the smallest gap). World signed distances (storm_jax.world) use the
usual SDF sign (negative inside); the costs turn them into penetration depth.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from pathlib import Path
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from storm_jax.costs.base import CostTerm, Rollout
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.spheres import (
    LinkSpheres,
    load_skip_pairs,
    load_spheres,
    posed_sphere_groups,
    posed_sphere_planes,
    posed_spheres,
)

__all__ = [
    "RobotCollisionModel", "SelfCollisionCost", "StaticData", "VoxelCollisionCost", "WorldCollisionCost",
    "moving_spheres", "configuration_self_distance", "world_clearance",
    "default_spheres_file",
    "robot_collision_model", "self_collision_pairs", "self_distance", "self_distance_xyz",
]


_FAR = 1.0e3  # "no pair" offset: large and finite (no inf in gradients)


class RobotCollisionModel(NamedTuple):
    """The robot's spheres and the static list of sphere pairs checked for self-collision."""

    spheres: LinkSpheres
    pair_first: np.ndarray  # [pairs] sphere index
    pair_second: np.ndarray  # [pairs] sphere index
    pair_radii: np.ndarray  # [pairs] r_i + r_j (numpy: safe to cache, a constant under jit)
    # The same pairs as rows: sphere i against the contiguous slice lo:hi of spheres, with
    # offsets[i, lo:hi] = r_i + r_j for a pair and -FAR for a non-pair inside the slice.
    # Slices are faster than a gather of every pair on the CPU (docs/decisions.md).
    rows: tuple  # ((i, lo, hi), ...)
    offsets: np.ndarray  # [spheres, spheres]


def default_spheres_file(chain: KinematicChain) -> Path:
    """The collision spheres of the shipped robot `chain` was loaded from (`Robot.spheres_file`)."""
    from storm_jax.robot.robot import shipped_robot_for

    robot = shipped_robot_for(chain)
    if robot is None or robot.spheres_file is None:
        raise ValueError(f"no collision spheres known for chain {chain.name!r}: pass spheres_file "
                         "(e.g. robot.spheres_file of a Robot with a collision_spheres entry)")
    return Path(robot.spheres_file)


def default_static_links(chain: KinematicChain) -> tuple[str, ...]:
    """The links whose spheres never move (`Robot.static_links`) of the shipped robot of `chain`, or ()."""
    from storm_jax.robot.robot import shipped_robot_for

    robot = shipped_robot_for(chain)
    return () if robot is None else tuple(robot.static_links)


def self_collision_pairs(chain: KinematicChain, link_indices, skip_pairs=()) -> tuple[np.ndarray, np.ndarray]:
    """Sphere index pairs (i < j) [pairs] that may self-collide.

    Links are grouped into rigid bodies first (a link joined to its parent by a fixed or frozen
    joint moves with it, e.g. the Panda's link7, link8, hand and fingers). Excluded, as MuJoCo's
    contact filter does: spheres of the same rigid body (their distances never change), of a body
    and its parent body (joint-adjacent bodies always overlap at the joint), and of the link pairs
    in `skip_pairs` (names, either order).
    """
    links = np.asarray(link_indices)
    body = []  # per link: the nearest ancestor (itself included) moved by a joint, or the base
    for link in range(len(chain.parents)):
        while chain.parents[link] >= 0 and chain.dof_indices[link] < 0:
            link = chain.parents[link]
        body.append(link)
    parent_body = [body[chain.parents[b]] if chain.parents[b] >= 0 else -1 for b in body]
    skipped = set()
    for a, b in skip_pairs:
        if a in chain.link_names and b in chain.link_names:
            ia, ib = chain.link_index(a), chain.link_index(b)
            skipped |= {(ia, ib), (ib, ia)}

    def may_collide(a: int, b: int) -> bool:
        return (body[a] != body[b] and parent_body[a] != body[b] and parent_body[b] != body[a]
                and (a, b) not in skipped)

    first, second = np.triu_indices(len(links), k=1)
    keep = np.array([may_collide(int(a), int(b)) for a, b in zip(links[first], links[second])], bool)
    return first[keep], second[keep]


class _HashById:
    """Carries an unhashable value (the chain holds arrays) through lru_cache; all holders compare
    equal, so the cache key is the rest of the arguments (the chain's static structure)."""

    def __init__(self, value):
        self.value = value

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, _HashById)


@functools.lru_cache(maxsize=16)
def _model_cache(chain_key, spheres_file: str, holder: _HashById) -> RobotCollisionModel:
    chain = holder.value
    # Built on the host even when first called inside a jit trace, and kept as numpy: a cached
    # value must never be a tracer (numpy constants are embedded in whatever trace uses them).
    with jax.ensure_compile_time_eval():
        loaded = load_spheres(chain, spheres_file)
    spheres = LinkSpheres(np.asarray(loaded.link_indices), np.asarray(loaded.centres, np.float32),
                          np.asarray(loaded.radii, np.float32))
    first, second = self_collision_pairs(chain, spheres.link_indices, load_skip_pairs(spheres_file))
    radii = spheres.radii[first] + spheres.radii[second]
    count = len(spheres.radii)
    offsets = np.full((count, count), -_FAR, np.float32)
    offsets[first, second] = radii
    rows = tuple((int(i), int(second[first == i].min()), int(second[first == i].max()) + 1)
                 for i in np.unique(first))
    return RobotCollisionModel(spheres, first, second, radii, rows, offsets)


def robot_collision_model(chain: KinematicChain, spheres_file: str | Path | None = None) -> RobotCollisionModel:
    """Spheres of `chain` and its self-collision pairs, built once per (links, file) and cached."""
    if not isinstance(chain, KinematicChain):
        raise TypeError(f"chain must be a KinematicChain, got {type(chain).__name__}")
    path = str(Path(spheres_file) if spheres_file is not None else default_spheres_file(chain))
    # Everything static that decides the pairs: which links move with which joint (dof_indices)
    # changes the rigid bodies, so a chain that also drives a finger has more pairs.
    key = (chain.name, chain.link_names, chain.parents, chain.joint_kinds, chain.dof_indices)
    return _model_cache(key, path, _HashById(chain))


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


def configuration_self_distance(chain: KinematicChain, joint_positions: jnp.ndarray,
                                spheres_file: str | Path | None = None) -> jnp.ndarray:
    """Self-distance [...] of joint configurations [..., dof] (FK + `self_distance`); jit/vmap-able."""
    from storm_jax.robot.kinematics import frames

    model = robot_collision_model(chain, spheres_file)

    def one(q):
        rotations, positions = frames(chain, q)
        return self_distance(model, posed_spheres(model.spheres, jnp.stack(positions), jnp.stack(rotations)))

    q = jnp.asarray(joint_positions, jnp.float32)
    flat = q.reshape(-1, q.shape[-1])
    return jax.vmap(one)(flat).reshape(q.shape[:-1])


def world_clearance(chain: KinematicChain, world, joint_positions: jnp.ndarray, spheres_file: str | Path | None = None,
                    ignore_links=None) -> jnp.ndarray:
    """Closest approach [...] of the link spheres to a PrimitiveWorld for configurations [..., dof]:
    min over the spheres (those of `ignore_links` left out; None: the robot's static links) of
    sd(centre) - r; < 0 is penetration.
    jit/vmap-able (the measure WorldCollisionCost's hinge is built on)."""
    from storm_jax.robot.kinematics import frames
    from storm_jax.world import world_signed_distance_xyz

    spheres = moving_spheres(chain, spheres_file, default_static_links(chain) if ignore_links is None else ignore_links)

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


@dataclasses.dataclass(frozen=True)
class SelfCollisionCost(CostTerm):
    """Exact sphere self-collision (the function jointNERF learns): weight * max(0, d + margin) [H].

    d is `self_distance` of each step's configuration; `margin` [m] starts the cost before contact.
    spheres_file: None = the spheres of the robot the chain was loaded from (`Robot.spheres_file`;
    its "skip_pairs" are honoured).
    """

    name: ClassVar[str] = "self_collision"
    # left out of the refinement's gradient, still judged: its unrolled reverse mode compiles for
    # minutes on the CPU (docs/decisions.md)
    differentiable: ClassVar[bool] = False
    weight: float = 5000.0
    margin: float = 0.02
    spheres_file: str | None = None

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "margin", _check_margin(type(self).__name__, self.margin))
        if self.spheres_file is not None:
            object.__setattr__(self, "spheres_file", str(self.spheres_file))

    def __call__(self, rollout: Rollout, goal, chain) -> jnp.ndarray:
        model = robot_collision_model(chain, self.spheres_file)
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
    # robot's static links (Robot.static_links, e.g. the Panda's link0).
    ignore_links: tuple[str, ...] | None = None
    spheres_file: str | None = None

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "margin", _check_margin(type(self).__name__, self.margin))
        if self.ignore_links is not None:
            object.__setattr__(self, "ignore_links", tuple(str(n) for n in self.ignore_links))
        if self.spheres_file is not None:
            object.__setattr__(self, "spheres_file", str(self.spheres_file))

    def sphere_cost(self, rollout: Rollout, chain, penetration_of) -> jnp.ndarray:
        """penetration_of(x, y, z, radii) -> [H, k]: penetration (positive inside an obstacle) of k
        spheres given as coordinate planes [H, k] and radii [k]; called once per link."""
        ignored = default_static_links(chain) if self.ignore_links is None else self.ignore_links
        spheres = moving_spheres(chain, self.spheres_file, ignored)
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
    than one. The world comes from the task parameters when they carry one (`params.world`, a
    `storm_jax.world.PrimitiveWorld`: data, so a new world every call does not recompile), else from
    this term's static `world` (a `storm_jax.world.World`, baked into the compiled step).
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

    def __call__(self, rollout: Rollout, params, chain) -> jnp.ndarray:
        from storm_jax.world import world_signed_distance_xyz

        world = getattr(params, "world", None)
        if world is None:
            world = self.static_world()
        if world is None:
            return jnp.zeros(rollout.link_positions.shape[0], jnp.float32)
        return self.sphere_cost(rollout, chain, lambda x, y, z, radii: radii - world_signed_distance_xyz(world, x, y, z))


def moving_spheres(chain: KinematicChain, spheres_file=None, ignore_links=()) -> LinkSpheres:
    """The chain's spheres without those of `ignore_links` (names; unknown names are ignored)."""
    spheres = robot_collision_model(chain, spheres_file).spheres
    ignored = [chain.link_index(n) for n in ignore_links if n in chain.link_names]
    keep = ~np.isin(np.asarray(spheres.link_indices), ignored)
    if not keep.any():
        raise ValueError("ignore_links removes every collision sphere")
    return LinkSpheres(np.asarray(spheres.link_indices)[keep], spheres.centres[keep], spheres.radii[keep])


class StaticData:
    """Wraps an array pytree (e.g. a VoxelSDF) as static cost config: hashed and compared by
    identity, so a different object is a different config (a recompile, never a stale constant)."""

    def __init__(self, value):
        self.value = value

    def __hash__(self):
        return id(self.value)

    def __eq__(self, other):
        return isinstance(other, StaticData) and other.value is self.value

    def __repr__(self):
        return f"StaticData({type(self.value).__name__})"


@dataclasses.dataclass(frozen=True)
class VoxelCollisionCost(LinkSphereCost):
    """Link spheres against a voxel SDF (e.g. of a point cloud): same form as WorldCollisionCost.

    The SDF comes from `goal.voxel_sdf` when the goal carries one (data: no recompile), else from
    `sdf` (a `storm_jax.world.VoxelSDF`; wrapped as StaticData, baked into the compiled step).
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

    def __call__(self, rollout: Rollout, goal, chain) -> jnp.ndarray:
        from storm_jax.world import cell_corners, query_sdf

        sdf = getattr(goal, "voxel_sdf", None)
        if sdf is None and self.sdf is not None:
            sdf = self.sdf.value
        if sdf is None:
            return jnp.zeros(rollout.link_positions.shape[0], jnp.float32)
        # one gather of 8 floats per sphere and step instead of 8 (the table is built once per
        # call: under the particles' vmap it does not depend on the particle, so it is not batched)
        corners = cell_corners(sdf)
        return self.sphere_cost(rollout, chain,
                                lambda x, y, z, radii: radii - query_sdf(sdf, jnp.stack([x, y, z], -1), corners))
