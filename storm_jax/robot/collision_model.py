"""The robot's collision model: its link spheres and the static list of sphere pairs that may
self-collide, built once from a collision_spheres.json (`load_robot` does; the costs read it).

    model = robot_collision_model(chain, "collision_spheres.json")
    model.spheres                   # LinkSpheres: link index, centre [3] in the link frame, radius
    model.pair_first, pair_second   # [pairs] sphere indices i < j checked against each other
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.constant import ConstantData
from storm_jax.robot.spheres import LinkSpheres, load_skip_pairs, load_spheres

__all__ = ["RobotCollisionModel", "robot_collision_model", "self_collision_pairs"]

FAR = 1.0e3  # "no pair" offset: large and finite (no inf in gradients)


@dataclasses.dataclass(frozen=True, eq=False)
class RobotCollisionModel(ConstantData):
    """The robot's spheres and the static list of sphere pairs checked for self-collision.

    All numpy (constants under jit); compared and hashed by content (`ConstantData`), so a cost
    term or a Robot holding it stays hashable static config.
    """

    spheres: LinkSpheres
    pair_first: np.ndarray  # [pairs] sphere index
    pair_second: np.ndarray  # [pairs] sphere index
    pair_radii: np.ndarray  # [pairs] r_i + r_j
    # The same pairs as rows: sphere i against the contiguous slice lo:hi of spheres, with
    # offsets[i, lo:hi] = r_i + r_j for a pair and -FAR for a non-pair inside the slice.
    # Slices are faster than a gather of every pair on the CPU (docs/decisions.md).
    rows: tuple  # ((i, lo, hi), ...)
    offsets: np.ndarray  # [spheres, spheres]

    def __repr__(self) -> str:
        return f"RobotCollisionModel(spheres={len(self.spheres.radii)}, pairs={len(self.pair_first)})"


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


def robot_collision_model(chain: KinematicChain, spheres_file: str | Path) -> RobotCollisionModel:
    """The spheres of `chain` in `spheres_file` (its "skip_pairs" honoured) and its self-collision
    pairs. Which links move with which joint decides the pairs: a chain that also drives a finger
    has more of them."""
    if not isinstance(chain, KinematicChain):
        raise TypeError(f"chain must be a KinematicChain, got {type(chain).__name__}")
    if spheres_file is None:
        raise ValueError("robot_collision_model needs a spheres file (e.g. load_robot(name).spheres_file)")
    spheres_file = str(spheres_file)
    # Built on the host even when first called inside a jit trace, and kept as numpy: the model
    # must never hold a tracer (numpy constants are embedded in whatever trace uses them).
    with jax.ensure_compile_time_eval():
        loaded = load_spheres(chain, spheres_file)
    spheres = LinkSpheres(np.asarray(loaded.link_indices), np.asarray(loaded.centres, np.float32),
                          np.asarray(loaded.radii, np.float32))
    first, second = self_collision_pairs(chain, spheres.link_indices, load_skip_pairs(spheres_file))
    radii = spheres.radii[first] + spheres.radii[second]
    count = len(spheres.radii)
    offsets = np.full((count, count), -FAR, np.float32)
    offsets[first, second] = radii
    rows = tuple((int(i), int(second[first == i].min()), int(second[first == i].max()) + 1)
                 for i in np.unique(first))
    return RobotCollisionModel(spheres, first, second, radii, rows, offsets)
