"""Collision spheres fixed in the links (robots/<name>/collision_spheres.json): loading them and
posing them by FK (jax), and fitting them to a URDF's collision geometry, primitives or meshes
(numpy, the bottom half; experiments/add_robot.py runs it)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import NamedTuple, Sequence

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
    loop (faster on the CPU than a [..., spheres, 3] layout: docs/decisions.md).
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


# --- fitting spheres to a URDF's primitive collision geometry (numpy, on the host) -------------
#
#     primitives = read_collision_primitives("arm.urdf")          # {link: (CollisionPrimitive, ...)}
#     fit = fit_link_spheres(primitives["forearm"], SphereFitConfig())
#     fit.spheres                                                  # [k, 4] x, y, z, r in the link frame
#
# A sphere centred at c inside a convex primitive with signed distance sd(c) <= 0 and radius
# r = excess - sd(c) pokes out of that primitive by at most `excess` (exact for boxes, cylinders and
# spheres: the farthest point of the sphere beyond each face or the side is r + that face's
# distance). So every candidate sphere honours the over-approximation bound by construction, and
# the fit is a set cover: candidates (a lattice inside each primitive) against surface points.
#
# A mesh is covered as its convex hull (the spheres over-approximate the mesh): the hull's face
# planes give the signed distance of an inside point exactly (the largest plane distance), and
# the same bound holds face by face; beyond an edge or a corner a sphere may reach a little
# further from the hull than `excess`, as it may beyond a box's edge.

PRIMITIVE_KINDS = ("box", "cylinder", "sphere")
MESH_KIND = "mesh"


class CollisionPrimitive(NamedTuple):
    """One URDF <collision> primitive in its link's frame.

    kind: "box" (size = half extents x, y, z), "cylinder" (size = radius, half length; axis its
    own z), "sphere" (size = radius,) or "mesh" (size = the half extents of its bounding box;
    `hull` holds its convex hull); rotation [3, 3] and translation [3] place its frame in the link
    frame (the <origin>).
    hull: for a mesh, (vertices [v, 3], triangles [f, 3] int, outward face planes [f, 4] as
        (normal, offset) with normal . x = offset on the face), in the primitive's frame (the
        URDF's scale applied); None otherwise.
    """

    link: str
    kind: str
    rotation: np.ndarray
    translation: np.ndarray
    size: tuple[float, ...]
    hull: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """Link-frame points [n, 3] -> the primitive's frame [n, 3]."""
        return (np.asarray(points, np.float64) - self.translation) @ self.rotation

    def to_link(self, points: np.ndarray) -> np.ndarray:
        """The primitive's frame [n, 3] -> link-frame points [n, 3]."""
        return np.asarray(points, np.float64) @ self.rotation.T + self.translation


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF's fixed-axis rpy: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _floats(text: str | None, count: int, what: str) -> tuple[float, ...]:
    values = tuple(float(v) for v in (text or "").split()) if text is not None else (0.0,) * count
    if len(values) != count or not all(np.isfinite(values)):
        raise ValueError(f"{what} must be {count} finite numbers, got {text!r}")
    return values


def _mesh_file(urdf: Path, filename: str) -> Path:
    """The file a URDF <mesh filename> names: relative to the URDF, file://, or
    package://<package>/<path> (looked up in the URDF's folder and the folders above it, with and
    without the package folder)."""
    if filename.startswith("file://"):
        filename = filename[len("file://"):]
    tried = []
    if filename.startswith("package://"):
        package, _, rest = filename[len("package://"):].partition("/")
        for folder in [urdf.parent, *urdf.parent.parents][:4]:
            tried += [folder / package / rest, folder / rest]
    else:
        tried.append(urdf.parent / filename)
    for path in tried:
        if path.is_file():
            return path
    raise FileNotFoundError(f"URDF {urdf}: mesh {filename!r} not found; looked at: {', '.join(map(str, tried))}")


def convex_hull_of_mesh(path: Path, scale: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices [v, 3], triangles [f, 3], face planes [f, 4]) of the convex hull of a mesh file
    (STL, OBJ, PLY, ...; trimesh reads it) with the URDF's scale applied."""
    try:
        import trimesh
    except ImportError as error:  # an extra: storm_jax[experiments]
        raise ImportError("fitting spheres to mesh collision geometry needs trimesh and scipy "
                          "(pip install 'storm_jax[experiments]')") from error
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as error:  # trimesh raises many kinds for unreadable files
        raise ValueError(f"could not read the mesh {path}: {error}") from error
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"the mesh {path} has no triangles")
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64) * np.asarray(scale), mesh.faces, process=True)
    if np.ptp(mesh.vertices, 0).min() <= 0:
        raise ValueError(f"the mesh {path} is flat (no volume): sphere fitting needs a solid")
    hull = mesh.convex_hull
    vertices, triangles, normals = (np.asarray(hull.vertices, np.float64), np.asarray(hull.faces),
                                    np.asarray(hull.face_normals, np.float64))
    offsets = np.einsum("fi,fi->f", normals, vertices[triangles[:, 0]])
    return vertices, triangles, np.concatenate([normals, offsets[:, None]], -1)


def _mesh_primitive(urdf: Path, link: str, shape, rotation: np.ndarray, translation: np.ndarray) -> CollisionPrimitive:
    filename = shape.get("filename")
    if not filename:
        raise ValueError(f"URDF {urdf}: link {link!r} has a <mesh> without a filename")
    scale = _floats(shape.get("scale"), 3, f"{link}: mesh scale") if shape.get("scale") is not None else (1.0,) * 3
    if not all(v > 0 for v in scale):
        raise ValueError(f"URDF {urdf}: link {link!r} has a mesh of non-positive scale {scale}")
    hull = convex_hull_of_mesh(_mesh_file(urdf, filename), scale)
    half = tuple(float(v) for v in np.ptp(hull[0], 0) / 2)
    return CollisionPrimitive(link, MESH_KIND, rotation, translation, half, hull)


def read_collision_primitives(urdf_path: str | Path) -> dict[str, tuple[CollisionPrimitive, ...]]:
    """The <collision> geometry of every link of a URDF, {link: (CollisionPrimitive, ...)}, in
    file order; links without collision geometry are left out. Boxes, cylinders and spheres are
    kept exactly; a mesh (any format trimesh reads: STL, OBJ, PLY, ...) becomes its convex hull.

    Raises FileNotFoundError for a missing URDF or mesh file, ValueError for malformed XML, an
    unknown geometry, a non-positive size, an unreadable or flat mesh, or a URDF with no collision
    geometry; ImportError when a mesh needs trimesh and it is not installed.
    """
    import xml.etree.ElementTree as ElementTree

    path = Path(urdf_path)
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as error:
        raise ValueError(f"could not parse URDF {path}: malformed XML: {error}") from error
    out: dict[str, tuple[CollisionPrimitive, ...]] = {}
    for link in root.iter("link"):
        name = link.get("name")
        found = []
        for collision in link.findall("collision"):
            origin = collision.find("origin")
            xyz = _floats(None if origin is None else origin.get("xyz"), 3, f"{name}: collision origin xyz")
            rpy = _floats(None if origin is None else origin.get("rpy"), 3, f"{name}: collision origin rpy")
            geometry = collision.find("geometry")
            shapes = [] if geometry is None else list(geometry)
            if len(shapes) != 1 or shapes[0].tag not in PRIMITIVE_KINDS + (MESH_KIND,):
                tags = ", ".join(s.tag for s in shapes) or "nothing"
                raise ValueError(f"URDF {path}: link {name!r} has a collision geometry of {tags}; sphere fitting "
                                 f"takes one of {', '.join(PRIMITIVE_KINDS + (MESH_KIND,))}")
            shape = shapes[0]
            if shape.tag == MESH_KIND:
                found.append(_mesh_primitive(path, name, shape, _rpy_matrix(*rpy), np.asarray(xyz, np.float64)))
                continue
            if shape.tag == "box":
                size = tuple(0.5 * v for v in _floats(shape.get("size"), 3, f"{name}: box size"))
            elif shape.tag == "cylinder":
                radius = _floats(shape.get("radius"), 1, f"{name}: cylinder radius")[0]
                size = (radius, 0.5 * _floats(shape.get("length"), 1, f"{name}: cylinder length")[0])
            else:
                size = _floats(shape.get("radius"), 1, f"{name}: sphere radius")
            if not all(v > 0 for v in size):
                raise ValueError(f"URDF {path}: link {name!r} has a {shape.tag} of non-positive size {size}")
            found.append(CollisionPrimitive(name, shape.tag, _rpy_matrix(*rpy), np.asarray(xyz, np.float64), size))
        if found:
            out[name] = tuple(found)
    if not out:
        raise ValueError(f"URDF {path} has no collision geometry (<collision> with a box, cylinder, sphere or "
                         "mesh): nothing to fit spheres to")
    return out


def primitive_signed_distance(primitive: CollisionPrimitive, points: np.ndarray) -> np.ndarray:
    """Signed distance [n] (negative inside) of link-frame points [n, 3] to the primitive: exact
    for boxes, cylinders and spheres; for a mesh's hull exact inside and, outside, the largest face
    plane distance (a lower bound, positive: the sign is exact)."""
    local = primitive.to_local(points)
    if primitive.kind == MESH_KIND:
        planes = primitive.hull[2]
        return (local @ planes[:, :3].T - planes[:, 3]).max(-1)
    if primitive.kind == "sphere":
        return np.linalg.norm(local, axis=-1) - primitive.size[0]
    if primitive.kind == "box":
        excess = np.abs(local) - np.asarray(primitive.size)
    else:
        radius, half_length = primitive.size
        excess = np.stack([np.linalg.norm(local[:, :2], axis=-1) - radius, np.abs(local[:, 2]) - half_length], -1)
    outside = np.linalg.norm(np.maximum(excess, 0.0), axis=-1)
    return outside + np.minimum(excess.max(-1), 0.0)


def primitive_volume(primitive: CollisionPrimitive) -> float:
    if primitive.kind == MESH_KIND:
        vertices, triangles, _ = primitive.hull  # outward triangles: the divergence theorem
        a, b, c = (vertices[triangles[:, i]] for i in range(3))
        return float(np.einsum("fi,fi->f", a, np.cross(b, c)).sum() / 6)
    if primitive.kind == "box":
        return float(8 * np.prod(primitive.size))
    if primitive.kind == "cylinder":
        return float(2 * np.pi * primitive.size[0] ** 2 * primitive.size[1])
    return float(4 / 3 * np.pi * primitive.size[0] ** 3)


def _grid(half: float, spacing: float) -> np.ndarray:
    """Evenly spaced values over [-half, half], both ends included, at most `spacing` apart."""
    return np.linspace(-half, half, max(int(np.ceil(2 * half / spacing)), 1) + 1)


def _disc(radius: float, spacing: float) -> np.ndarray:
    """Points [n, 2] of concentric rings (the centre included) covering a disc of `radius`."""
    rings = [np.zeros((1, 2))]
    for rho in np.linspace(0.0, radius, max(int(np.ceil(radius / spacing)), 1) + 1)[1:]:
        angles = np.linspace(0.0, 2 * np.pi, max(int(np.ceil(2 * np.pi * rho / spacing)), 3), endpoint=False)
        rings.append(rho * np.stack([np.cos(angles), np.sin(angles)], -1))
    return np.concatenate(rings)


def primitive_surface_points(primitive: CollisionPrimitive, spacing: float) -> np.ndarray:
    """A deterministic grid [n, 3] (link frame) on the primitive's surface, edges included, every
    surface point within ~spacing / sqrt(2) of one of them (a mesh: its hull's triangles, each a
    barycentric grid with neighbours at most `spacing` apart)."""
    if primitive.kind == MESH_KIND:
        vertices, triangles, _ = primitive.hull
        parts = []
        for a, b, c in vertices[triangles]:
            n = max(int(np.ceil(max(np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c)) / spacing)), 1)
            i, j = np.triu_indices(n + 1)  # i <= j: weights (n - j, j - i, i) / n, all >= 0
            parts.append(((n - j)[:, None] * a + (j - i)[:, None] * b + i[:, None] * c) / n)
        return primitive.to_link(np.concatenate(parts))
    if primitive.kind == "sphere":
        radius = primitive.size[0]
        count = max(int(np.ceil(4 * np.pi * radius**2 / spacing**2)), 8)
        # Fibonacci lattice: near-uniform directions
        k = np.arange(count) + 0.5
        polar, azimuth = np.arccos(1 - 2 * k / count), np.pi * (1 + 5**0.5) * k
        local = radius * np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], -1)
    elif primitive.kind == "box":
        half = np.asarray(primitive.size)
        faces = []
        for axis in range(3):
            u, v = [a for a in range(3) if a != axis]
            gu, gv = np.meshgrid(_grid(half[u], spacing), _grid(half[v], spacing), indexing="ij")
            for sign in (-1.0, 1.0):
                face = np.zeros((gu.size, 3))
                face[:, u], face[:, v], face[:, axis] = gu.ravel(), gv.ravel(), sign * half[axis]
                faces.append(face)
        local = np.concatenate(faces)
    else:
        radius, half_length = primitive.size
        angles = np.linspace(0.0, 2 * np.pi, max(int(np.ceil(2 * np.pi * radius / spacing)), 6), endpoint=False)
        ga, gz = np.meshgrid(angles, _grid(half_length, spacing), indexing="ij")
        side = np.stack([radius * np.cos(ga.ravel()), radius * np.sin(ga.ravel()), gz.ravel()], -1)
        disc = _disc(radius, spacing)
        caps = [np.concatenate([disc, np.full((len(disc), 1), sign * half_length)], -1) for sign in (-1.0, 1.0)]
        local = np.concatenate([side] + caps)
    return primitive.to_link(local)


def _interior_lattice(primitive: CollisionPrimitive, spacing: float) -> np.ndarray:
    """Candidate centres [n, 3] (link frame): a lattice inside the primitive plus its centre line."""
    if primitive.kind == "sphere":
        return primitive.to_link(np.zeros((1, 3)))
    centre = np.zeros(3)
    if primitive.kind == MESH_KIND:
        vertices = primitive.hull[0]
        centre, half = (vertices.max(0) + vertices.min(0)) / 2, np.asarray(primitive.size)
    elif primitive.kind == "box":
        half = np.asarray(primitive.size)
    else:
        half = np.array([primitive.size[0], primitive.size[0], primitive.size[1]])
    spacing = min(spacing, half.min() / 2)  # at least 5 values across the thinnest side
    axes = [centre[i] + _grid(h, spacing) for i, h in enumerate(half)]
    lattice = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    # the centre line along the longest axis: where a long primitive's best spheres sit
    line = np.tile(centre, (len(axes[int(np.argmax(half))]), 1))
    line[:, int(np.argmax(half))] = axes[int(np.argmax(half))]
    local = np.concatenate([lattice, line])
    points = primitive.to_link(local)
    # a mesh file's float32 vertices leave its face planes ~1e-8 off the lattice's boundary points
    tolerance = 1e-7 if primitive.kind == MESH_KIND else 1e-12
    return points[primitive_signed_distance(primitive, points) <= tolerance]


@dataclasses.dataclass(frozen=True)
class SphereFitConfig:
    """How `fit_link_spheres` covers a link.

    max_spheres: the most spheres per link (a hard bound); the fit uses the smallest
        over-approximation (from `excess_steps` values up to `max_excess`) whose greedy cover
        needs no more spheres. When even `max_excess` needs more, the over-approximation grows
        past it (x1.5 a step) until the cover fits, and the fit reports the excess it used
        (`LinkSphereFit.excess` > max_excess: add_robot.py warns).
    max_excess: [m] how far a sphere may poke out of the primitive its centre lies in, unless
        `max_spheres` cannot be met within it.
    coverage_margin: [m] each surface point is covered this far inside a sphere, so the surface
        between the points is covered too; None: 0.75 resolution (a point of a face is at most
        resolution / sqrt(2) from the grid).
    resolution: [m] spacing of the surface points to cover.
    candidate_spacing: [m] spacing of the lattice of candidate centres inside each primitive
        (finer across primitives thinner than 4 spacings).
    """

    max_spheres: int = 8
    excess_steps: int = 6
    max_excess: float = 0.03
    coverage_margin: float | None = None
    # The fit holds a [candidates, points] distance matrix: halving both spacings costs ~32x.
    resolution: float = 0.005
    candidate_spacing: float = 0.015

    def __post_init__(self):
        for name in ("max_spheres", "excess_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"SphereFitConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("max_excess", "resolution", "candidate_spacing", "coverage_margin"):
            value = getattr(self, name)
            if value is None and name == "coverage_margin":
                continue
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"SphereFitConfig.{name} must be a number > 0, got {value!r}")
        if self.max_excess <= self.margin:
            raise ValueError(f"SphereFitConfig.max_excess ({self.max_excess}) must exceed the coverage margin "
                             f"({self.margin:.4g} m): lower the resolution or the margin")

    @property
    def margin(self) -> float:
        return 0.75 * self.resolution if self.coverage_margin is None else self.coverage_margin


class LinkSphereFit(NamedTuple):
    """The spheres fitted to one link and what they cost.

    spheres: [k, 4] x, y, z, radius in the link frame, k <= max_spheres. excess: [m] the
    over-approximation bound used (above the config's max_excess when max_spheres needed it).
    surface_points: how many points were covered (all of them, by construction).
    """

    link: str
    spheres: np.ndarray
    excess: float
    surface_points: int


def _greedy_cover(covers: np.ndarray, preselected: np.ndarray) -> list[int] | None:
    """Indices of candidates (rows of covers [candidates, points]) covering every point, greedily
    (most newly covered points first); None if some point is covered by no candidate."""
    uncovered = ~preselected
    covers = covers[:, uncovered]  # only the points still to cover
    if not covers.any(0).all():
        return None
    weights = covers.astype(np.float32)
    remaining = np.ones(covers.shape[1], np.float32)
    chosen = []
    while remaining.any():
        best = int(np.argmax(weights @ remaining))
        chosen.append(best)
        remaining[covers[best]] = 0.0
    return chosen


def _shrink(centres: np.ndarray, radii: np.ndarray, points: np.ndarray, margin: float) -> np.ndarray:
    """Each radius cut, in turn, to what the points only that sphere covers need (plus the margin)."""
    radii = radii.copy()
    distances = np.linalg.norm(points[None] - centres[:, None], axis=-1)  # [k, n]
    for i in range(len(radii)):
        others = np.delete(np.arange(len(radii)), i)
        covered_elsewhere = (distances[others] + margin <= radii[others, None]).any(0)
        own = ~covered_elsewhere
        if own.any():
            radii[i] = min(radii[i], distances[i, own].max() + margin)
    return radii


def fit_link_spheres(primitives: Sequence[CollisionPrimitive], config: SphereFitConfig = SphereFitConfig()) -> LinkSphereFit:
    """Spheres [k, 4] covering every surface point of every primitive of one link.

    Sphere primitives are kept as they are (exact). The others are covered greedily by candidate
    spheres centred on a lattice inside them, each no more than the chosen excess outside its
    primitive (see the note above `CollisionPrimitive`); radii are then shrunk to what the cover
    needs. Raises ValueError for an empty list or primitives of several links.
    """
    primitives = tuple(primitives)
    if not primitives:
        raise ValueError("fit_link_spheres needs at least one primitive")
    links = {p.link for p in primitives}
    if len(links) != 1:
        raise ValueError(f"fit_link_spheres fits one link at a time, got primitives of {sorted(links)}")
    exact = [p for p in primitives if p.kind == "sphere"]
    exact_spheres = np.array([np.append(p.translation, p.size[0]) for p in exact]).reshape(-1, 4)
    points = np.concatenate([primitive_surface_points(p, config.resolution) for p in primitives])
    # points already inside a kept sphere need no candidate (tolerance: float round-off only)
    preselected = np.zeros(len(points), bool)
    for x, y, z, r in exact_spheres:
        preselected |= np.linalg.norm(points - (x, y, z), axis=-1) <= r + 1e-9
    if len(exact_spheres) > config.max_spheres:
        raise ValueError(f"link {primitives[0].link!r} has {len(exact_spheres)} sphere primitives, more than "
                         f"max_spheres {config.max_spheres}: raise max_spheres")
    others = [p for p in primitives if p.kind != "sphere"]
    if not others:
        return LinkSphereFit(primitives[0].link, exact_spheres, 0.0, len(points))
    lattices = [_interior_lattice(p, config.candidate_spacing) for p in others]
    centres = np.concatenate(lattices)
    depth = np.concatenate([-primitive_signed_distance(p, c) for p, c in zip(others, lattices)])  # >= 0
    margin = config.margin
    # [candidates, points] float32, plus the margin: a point is covered when this is <= the radius
    # (|c|^2 + |p|^2 - 2 c.p: one matrix product instead of a [candidates, points, 3] temporary)
    c32, p32 = centres.astype(np.float32), points.astype(np.float32)
    squared = (c32**2).sum(-1)[:, None] + (p32**2).sum(-1)[None] - 2 * c32 @ p32.T
    reach = np.sqrt(np.maximum(squared, 0)) + np.float32(margin + 1e-6)  # 1 um: float32 round-off
    low = min(2 * margin, config.max_excess)
    # past max_excess x1.5 a step, up to the points' extent (where the deepest candidate alone covers all)
    extent = float(np.linalg.norm(np.ptp(points, 0))) + margin
    beyond = config.max_excess * 1.5 ** np.arange(1, max(int(np.ceil(np.log(extent / config.max_excess)
                                                                      / np.log(1.5))), 0) + 2)
    best = None
    for excess in np.concatenate([np.geomspace(low, config.max_excess, config.excess_steps), beyond]):
        radii = excess + depth
        chosen = _greedy_cover(reach <= radii[:, None].astype(np.float32), preselected)
        if chosen is None:
            continue
        best = (excess, chosen, radii)
        if len(chosen) + len(exact_spheres) <= config.max_spheres:
            break
    if best is None or len(best[1]) + len(exact_spheres) > config.max_spheres:
        raise ValueError(f"link {primitives[0].link!r}: no cover with at most {config.max_spheres} spheres at "
                         f"resolution {config.resolution} m; raise max_spheres or the resolution")
    excess, chosen, radii = best
    kept = ~preselected
    shrunk = _shrink(centres[chosen], radii[chosen], points[kept], margin)
    fitted = np.concatenate([centres[chosen], shrunk[:, None]], -1)
    return LinkSphereFit(primitives[0].link, np.concatenate([exact_spheres, fitted]), float(excess), len(points))


def inside_any(points: np.ndarray, spheres: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
    """[n] bool: whether each point [n, 3] lies in (or within `tolerance` of) a sphere [k, 4]."""
    spheres = np.asarray(spheres, np.float64).reshape(-1, 4)
    distances = np.linalg.norm(np.asarray(points)[:, None] - spheres[None, :, :3], axis=-1)
    return (distances <= spheres[None, :, 3] + tolerance).any(-1)


def sphere_volume_excess(primitives: Sequence[CollisionPrimitive], spheres: np.ndarray, samples: int = 200_000,
                         seed: int = 0) -> tuple[float, float]:
    """(excess, covered) by Monte Carlo in the bounding box of spheres and primitives: the volume of
    the spheres outside every primitive, and the fraction of the primitives' volume inside some
    sphere, both relative to the primitives' (union) volume."""
    spheres = np.asarray(spheres, np.float64).reshape(-1, 4)
    corners = [p.to_link(p.hull[0] if p.kind == MESH_KIND else
                         np.array(np.meshgrid(*[(-1, 1)] * 3)).reshape(3, -1).T * _half_extent(p)) for p in primitives]
    lower = np.minimum(np.min([c.min(0) for c in corners], 0), (spheres[:, :3] - spheres[:, 3:]).min(0))
    upper = np.maximum(np.max([c.max(0) for c in corners], 0), (spheres[:, :3] + spheres[:, 3:]).max(0))
    points = np.random.default_rng(seed).uniform(lower, upper, (samples, 3))
    in_geometry = np.zeros(samples, bool)
    for primitive in primitives:
        in_geometry |= primitive_signed_distance(primitive, points) <= 0
    in_spheres = inside_any(points, spheres)
    geometry = max(int(in_geometry.sum()), 1)
    return float((in_spheres & ~in_geometry).sum() / geometry), float((in_spheres & in_geometry).sum() / geometry)


def _half_extent(primitive: CollisionPrimitive) -> np.ndarray:
    """Half extents [3] of the primitive's bounding box in its own frame."""
    if primitive.kind == "box":
        return np.asarray(primitive.size)
    if primitive.kind == "cylinder":
        return np.array([primitive.size[0], primitive.size[0], primitive.size[1]])
    return np.full(3, primitive.size[0])
