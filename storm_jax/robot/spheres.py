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


def posed_spheres(spheres: LinkSpheres, link_positions: jnp.ndarray, link_rotations: jnp.ndarray) -> jnp.ndarray:
    """World centres [..., spheres, 3] from batched link poses ([..., links, 3], [..., links, 3, 3]).

    centre = p_link + R_link c, computed per link (a static loop over the links that have spheres)
    with the link-frame centres as constants: ~5x faster on the CPU than gathering a rotation per
    sphere. Spheres keep their order in `spheres`.
    """
    links = np.asarray(spheres.link_indices)
    local = np.asarray(spheres.centres, np.float32)
    order = np.argsort(links, kind="stable")
    parts = []
    for link in np.unique(links):
        where = np.flatnonzero(links == link)
        rotation = link_rotations[..., link, :, :]  # [..., 3, 3]
        parts.append(link_positions[..., link, None, :] + jnp.einsum("...ij,kj->...ki", rotation, local[where]))
    centres = jnp.concatenate(parts, -2)  # spheres sorted by link
    if np.any(order != np.arange(len(links))):
        centres = centres[..., np.argsort(order), :]  # back to the given order
    return centres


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
