"""Collision spheres fixed in the links (robots/<name>/collision_spheres.json), posed by FK."""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.kinematics import transform_points


class LinkSpheres(NamedTuple):
    """Spheres of a chain: link index per sphere (static numpy), centres in the link frame, radii."""

    link_indices: np.ndarray  # [spheres] int
    centres: jnp.ndarray  # [spheres, 3] link frame
    radii: jnp.ndarray  # [spheres]


def load_spheres(chain: KinematicChain, path: str | Path) -> LinkSpheres:
    """Reads a spheres file ({"spheres": {link: [[x, y, z, r], ...]}}) for the links of `chain`.

    Links of the file that are not in the chain (above its base) are skipped; an unknown link
    that is in neither is an error.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"collision spheres file not found: {path}")
    try:
        document = json.loads(path.read_text())
        spheres = document["spheres"]
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        raise ValueError(f"malformed spheres file {path}: {error}") from error
    indices, centres, radii = [], [], []
    for link, rows in spheres.items():
        if link not in chain.link_names:
            continue
        index = chain.link_index(link)
        for row in rows:
            if len(row) != 4 or not row[3] > 0:
                raise ValueError(f"{path}: sphere {row} of {link!r} must be [x, y, z, radius > 0]")
            indices.append(index)
            centres.append(row[:3])
            radii.append(row[3])
    if not indices:
        raise ValueError(f"{path}: no spheres for any link of {chain.name}")
    return LinkSpheres(np.asarray(indices), jnp.asarray(centres, jnp.float32), jnp.asarray(radii, jnp.float32))


def sphere_centres(spheres: LinkSpheres, link_positions: jnp.ndarray, link_rotations: jnp.ndarray) -> jnp.ndarray:
    """World centres [spheres, 3] from link poses ([links, 3], [links, 3, 3]) of one configuration."""
    return transform_points(link_positions, link_rotations, spheres.link_indices, spheres.centres)


class PosedSphereGroup(NamedTuple):
    """The spheres of one link, posed: indices into the LinkSpheres (static) and world coordinate
    planes x, y, z, each [..., spheres of the link]."""

    link: int
    indices: np.ndarray
    x: jnp.ndarray
    y: jnp.ndarray
    z: jnp.ndarray


def posed_sphere_groups(spheres: LinkSpheres, link_positions: jnp.ndarray,
                        link_rotations: jnp.ndarray) -> list[PosedSphereGroup]:
    """World sphere centres per link, from batched link poses ([..., links, 3], [..., links, 3, 3]).

    centre = p_link + R_link c with the link-frame centres c as constants, one group per link that
    has spheres (static loop), as coordinate planes. Per-link planes let a cost reduce each link
    without concatenating or gathering: XLA then fuses pose -> distance -> per-link max into one
    loop (on the CPU ~4x faster than the [..., spheres, 3] layout for the world cost).
    """
    links = np.asarray(spheres.link_indices)
    local = np.asarray(spheres.centres, np.float32)
    groups = []
    for link in np.unique(links):
        where = np.flatnonzero(links == link)
        c = local[where]  # [k, 3]
        rotation = link_rotations[..., link, :, :]
        position = link_positions[..., link, :]
        x, y, z = (position[..., i, None] + rotation[..., i, 0, None] * c[:, 0] + rotation[..., i, 1, None] * c[:, 1]
                   + rotation[..., i, 2, None] * c[:, 2] for i in range(3))
        groups.append(PosedSphereGroup(int(link), where, x, y, z))
    return groups


def posed_sphere_planes(spheres: LinkSpheres, link_positions: jnp.ndarray,
                        link_rotations: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """World sphere centres as coordinate planes x, y, z, each [..., spheres] in the order of
    `spheres`: the groups of `posed_sphere_groups`, joined."""
    groups = posed_sphere_groups(spheres, link_positions, link_rotations)
    planes = [jnp.concatenate([getattr(g, axis) for g in groups], -1) for axis in "xyz"]  # sorted by link
    order = np.argsort(np.concatenate([g.indices for g in groups]))
    if np.any(order != np.arange(len(order))):
        planes = [plane[..., order] for plane in planes]  # back to the given order
    return tuple(planes)


def posed_spheres(spheres: LinkSpheres, link_positions: jnp.ndarray, link_rotations: jnp.ndarray) -> jnp.ndarray:
    """World centres [..., spheres, 3] from batched link poses ([..., links, 3], [..., links, 3, 3]).

    `posed_sphere_planes` stacked; spheres keep their order in `spheres`.
    """
    return jnp.stack(posed_sphere_planes(spheres, link_positions, link_rotations), -1)


def load_skip_pairs(path: str | Path) -> tuple[tuple[str, str], ...]:
    """The "skip_pairs" (link name pairs never checked for self-collision) of a spheres file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"collision spheres file not found: {path}")
    try:
        pairs = json.loads(path.read_text()).get("skip_pairs", [])
        pairs = tuple((str(a), str(b)) for a, b in pairs)
    except (json.JSONDecodeError, TypeError, ValueError) as error:
        raise ValueError(f"malformed skip_pairs in {path}: {error}") from error
    return pairs
