"""A learned scene-collision checker (paper §3.5, after SceneCollisionNet): a point-cloud encoder of
the environment and a cheap query of the clearance at points (the robot's collision spheres).

    net = load_scene_collision_net()                    # the shipped weights (robots/franka_panda/)
    code = net.encode(cloud.points, cloud.valid)        # SceneCode: once per perception update
    d = net.distance(code, centres)                     # [...] for centres [..., 3]: signed distance (m)
    LearnedSceneCollisionCost(weight=5000, margin=0.02) # reads MPCParams.world.scene_code, hinge on radius - d

Two parts, both in the robot base frame:

- `PointCloudEncoder`: a PointNet-style shared MLP over the points of a fixed-size masked cloud
  [N, 3], a max-pool over the valid ones (invalid points and points below `crop_below`, the floor,
  are left out; an empty cloud gives the zero code) and a dense layer to the scene code, which is
  turned at once into a per-layer scale and shift (FiLM) for the query head: the `SceneCode`.
- `ClearanceHead`: a small MLP on a Fourier encoding of the query point whose hidden layers are
  modulated by the SceneCode. Its output is the signed distance from the point to the obstacles
  (< 0 inside), clipped to `clearance_range`. A sphere's clearance is that minus its radius.

The encoder runs once per perception update; the head is all the cost evaluates per particle,
horizon step and sphere (a few thousand multiply-adds per query, no gathers). The net knows the
obstacles the cloud shows, not the floor (cropped: a known table or floor is better as a primitive).

Weights: a flat npz ("encoder/<layer>/<name>", "head/<layer>/<name>") with the config as JSON
("config"), written by `save_scene_collision_net`; experiments/train_scene_collision.py trains them
on random primitive scenes (`random_primitive_scene`, `surface_cloud`, `query_points`, here so
that the tests can draw fresh scenes from the same distribution).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import ClassVar, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.costs.collision import LinkSphereCost
from storm_jax.costs.base import Rollout
from storm_jax.world.primitives import PrimitiveWorld, world_signed_distance


def _positive_ints(owner: str, name: str, values, allow_empty: bool = False) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in values) if not isinstance(values, int) else (values,)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be positive integers, got {values!r}") from None
    if (not values and not allow_empty) or any(v < 1 for v in values):
        raise ValueError(f"{owner}.{name} must be positive integers, got {values!r}")
    return values


@dataclasses.dataclass(frozen=True)
class SceneCollisionConfig:
    """The architecture and the frame conventions of a scene-collision net.

    point_features: widths of the shared per-point MLP; code_size: the scene code's width;
    query_width x query_layers: the FiLM-modulated hidden layers of the query head;
    frequencies: octaves of the query's Fourier encoding (sin, cos of 2^k pi x, k < frequencies);
    workspace_centre [3], workspace_scale [m]: points enter the nets as (p - centre) / scale;
    crop_below [m]: cloud points with z below it are ignored (the floor; None keeps all);
    clearance_range (low, high) [m]: the predicted signed distance is clipped to it.
    """

    point_features: tuple[int, ...] = (64, 128)
    code_size: int = 128
    query_width: int = 32
    query_layers: int = 2
    frequencies: int = 2
    workspace_centre: tuple[float, float, float] = (0.4, 0.0, 0.4)
    workspace_scale: float = 0.6
    crop_below: float | None = 0.02
    clearance_range: tuple[float, float] = (-0.05, 0.3)

    def __post_init__(self):
        owner = "SceneCollisionConfig"
        object.__setattr__(self, "point_features", _positive_ints(owner, "point_features", self.point_features))
        for name in ("code_size", "query_width", "query_layers"):
            object.__setattr__(self, name, _positive_ints(owner, name, getattr(self, name))[0])
        if not (isinstance(self.frequencies, int) and not isinstance(self.frequencies, bool) and self.frequencies >= 0):
            raise ValueError(f"{owner}.frequencies must be an integer >= 0, got {self.frequencies!r}")
        centre = tuple(float(v) for v in self.workspace_centre)
        if len(centre) != 3 or not all(math.isfinite(v) for v in centre):
            raise ValueError(f"{owner}.workspace_centre must be 3 finite numbers, got {self.workspace_centre!r}")
        object.__setattr__(self, "workspace_centre", centre)
        if not (math.isfinite(float(self.workspace_scale)) and float(self.workspace_scale) > 0):
            raise ValueError(f"{owner}.workspace_scale must be > 0, got {self.workspace_scale!r}")
        object.__setattr__(self, "workspace_scale", float(self.workspace_scale))
        if self.crop_below is not None:
            object.__setattr__(self, "crop_below", float(self.crop_below))
        low, high = (float(v) for v in self.clearance_range)
        if not (math.isfinite(low) and math.isfinite(high) and low < 0 < high):
            raise ValueError(f"{owner}.clearance_range must be (low < 0, high > 0) metres, got {self.clearance_range!r}")
        object.__setattr__(self, "clearance_range", (low, high))


@struct.dataclass
class SceneCode:
    """The encoded scene: a FiLM scale and shift per query layer, [L, W] each (L = query_layers,
    W = query_width), and whether the cloud had any valid point ([] bool; an empty scene is free)."""

    scale: jnp.ndarray  # [L, W]
    shift: jnp.ndarray  # [L, W]
    occupied: jnp.ndarray  # [] bool


class PointCloudEncoder(nn.Module):
    """points [N, 3] (normalised), valid [N] bool -> (scale [L, W], shift [L, W])."""

    config: SceneCollisionConfig

    @nn.compact
    def __call__(self, points, valid):
        features = points
        for width in self.config.point_features:
            features = nn.relu(nn.Dense(width)(features))
        # features are >= 0 after the ReLU: zeroing the invalid rows leaves them out of the max
        pooled = jnp.where(valid[:, None], features, 0.0).max(0)
        code = nn.relu(nn.Dense(self.config.code_size)(pooled))
        layers, width = self.config.query_layers, self.config.query_width
        film = nn.Dense(2 * layers * width, kernel_init=nn.initializers.normal(0.01))(code)
        scale, shift = jnp.split(film.reshape(layers, 2 * width), 2, axis=-1)
        return scale, shift


def fourier_features(x: jnp.ndarray, frequencies: int) -> jnp.ndarray:
    """[..., 3 (1 + 2 frequencies)]: x and sin, cos of 2^k pi x for k < frequencies."""
    parts = [x]
    for k in range(frequencies):
        parts += [jnp.sin((2.0 ** k) * jnp.pi * x), jnp.cos((2.0 ** k) * jnp.pi * x)]
    return jnp.concatenate(parts, -1)


class ClearanceHead(nn.Module):
    """queries [..., 3] (normalised), scale / shift [L, W] -> raw output [...] (decimetres)."""

    config: SceneCollisionConfig

    @nn.compact
    def __call__(self, queries, scale, shift):
        hidden = fourier_features(queries, self.config.frequencies)
        for layer in range(self.config.query_layers):
            hidden = nn.Dense(self.config.query_width)(hidden)
            hidden = nn.relu(hidden * (1.0 + scale[layer]) + shift[layer])
        return nn.Dense(1)(hidden)[..., 0]


TARGET_SCALE = 10.0  # the head predicts decimetres: unit-scale targets for Adam


class SceneCollisionNet(NamedTuple):
    """A loaded net: `encode` a cloud once, then `distance` at as many points as needed.

    params: {"encoder": ..., "head": ...} (flax parameter pytrees of the two modules)."""

    params: dict
    config: SceneCollisionConfig

    def normalise(self, points):
        centre = jnp.asarray(self.config.workspace_centre, jnp.float32)
        return (jnp.asarray(points, jnp.float32) - centre) / self.config.workspace_scale

    def encode(self, points, valid) -> SceneCode:
        """The SceneCode of a cloud: points [N, 3] (base frame, m), valid [N] bool; jittable."""
        if jnp.ndim(points) != 2 or jnp.shape(points)[-1] != 3:
            raise ValueError(f"points must be [N, 3], got shape {tuple(jnp.shape(points))}")
        if tuple(jnp.shape(valid)) != tuple(jnp.shape(points)[:1]):
            raise ValueError(f"valid must be [N] = [{jnp.shape(points)[0]}] bool, got shape {tuple(jnp.shape(valid))}")
        if not jnp.issubdtype(jnp.result_type(valid), jnp.bool_):
            raise TypeError(f"valid must be boolean, got dtype {jnp.result_type(valid)}")
        points = jnp.asarray(points, jnp.float32)
        valid = jnp.asarray(valid) & jnp.all(jnp.isfinite(points), -1)
        if self.config.crop_below is not None:
            valid = valid & (points[:, 2] >= self.config.crop_below)
        safe = jnp.where(valid[:, None], points, 0.0)  # NaN / inf placeholders never reach the MLP
        scale, shift = PointCloudEncoder(self.config).apply({"params": self.params["encoder"]}, self.normalise(safe),
                                                            valid)
        return SceneCode(scale=scale, shift=shift, occupied=jnp.any(valid))

    def empty_code(self) -> SceneCode:
        """The SceneCode of an empty cloud (everything free): a placeholder of the right shapes, e.g.
        for the world model the closed loop's perception update fills in."""
        shape = (self.config.query_layers, self.config.query_width)
        return SceneCode(scale=jnp.zeros(shape, jnp.float32), shift=jnp.zeros(shape, jnp.float32),
                         occupied=jnp.asarray(False))

    def distance(self, code: SceneCode, points) -> jnp.ndarray:
        """Predicted signed distance [...] (m, clipped to clearance_range; the high end where the
        cloud was empty) from points [..., 3] to the encoded scene's obstacles; jittable."""
        if not isinstance(code, SceneCode):
            raise TypeError(f"code must be a SceneCode (net.encode(points, valid)), got {type(code).__name__}")
        expected = (self.config.query_layers, self.config.query_width)
        if tuple(jnp.shape(code.scale)) != expected or tuple(jnp.shape(code.shift)) != expected:
            raise ValueError(f"the SceneCode's scale / shift must be {expected} for this net, got "
                             f"{tuple(jnp.shape(code.scale))} / {tuple(jnp.shape(code.shift))}")
        if jnp.shape(points)[-1:] != (3,):
            raise ValueError(f"points must be [..., 3], got shape {tuple(jnp.shape(points))}")
        raw = ClearanceHead(self.config).apply({"params": self.params["head"]}, self.normalise(points), code.scale,
                                               code.shift)
        low, high = self.config.clearance_range
        return jnp.where(code.occupied, jnp.clip(raw / TARGET_SCALE, low, high), high)


def init_scene_collision_net(config: SceneCollisionConfig, key, cloud_size: int = 16) -> SceneCollisionNet:
    """A net with fresh (untrained) parameters."""
    encoder_key, head_key = jax.random.split(key)
    encoder = PointCloudEncoder(config).init(encoder_key, jnp.zeros((cloud_size, 3)), jnp.ones(cloud_size, bool))
    layers, width = config.query_layers, config.query_width
    head = ClearanceHead(config).init(head_key, jnp.zeros((1, 3)), jnp.zeros((layers, width)), jnp.zeros((layers, width)))
    return SceneCollisionNet({"encoder": encoder["params"], "head": head["params"]}, config)


def _flatten(tree, prefix=""):
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from _flatten(value, f"{prefix}{key}/")
        else:
            yield f"{prefix}{key}", value


def save_scene_collision_net(path: str | Path, net: SceneCollisionNet) -> None:
    """Writes the net's weights (float32) and its config (JSON) as an npz (module docstring)."""
    arrays = {name: np.asarray(value, np.float32) for name, value in _flatten(jax.device_get(net.params))}
    np.savez(path, config=np.asarray(json.dumps(dataclasses.asdict(net.config))), **arrays)


def default_scene_collision_weights() -> Path:
    """The shipped net: robots/franka_panda/scene_collision_net.npz (trained in the Panda's workspace)."""
    from storm_jax.robot.assets import robots_dir

    return robots_dir() / "franka_panda" / "scene_collision_net.npz"


@functools.lru_cache(maxsize=8)
def _load(path: str) -> SceneCollisionNet:
    file = Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"scene-collision net weights not found: {file} "
                                "(train them with experiments/train_scene_collision.py)")
    with np.load(file) as data:
        if "config" not in data.files:
            raise ValueError(f"{file} is not a scene-collision net file: no 'config'")
        config = SceneCollisionConfig(**json.loads(str(data["config"])))
        params: dict = {}
        for key in data.files:
            if key == "config":
                continue
            node = params
            *parents, leaf = key.split("/")
            for parent in parents:
                node = node.setdefault(parent, {})
            node[leaf] = np.asarray(data[key], np.float32)
    template = init_scene_collision_net(config, jax.random.key(0)).params
    got = jax.tree.map(np.shape, params)
    if jax.tree.structure(got) != jax.tree.structure(jax.tree.map(np.shape, template)) or \
            jax.tree.leaves(got) != jax.tree.leaves(jax.tree.map(np.shape, template)):
        raise ValueError(f"{file}: its arrays do not match the architecture of its config {config}")
    return SceneCollisionNet(params, config)


def load_scene_collision_net(path: str | Path | None = None) -> SceneCollisionNet:
    """Loads (and caches) a net written by `save_scene_collision_net`; None: the shipped one."""
    return _load(str(default_scene_collision_weights() if path is None else path))


@dataclasses.dataclass(frozen=True)
class LearnedSceneCollisionCost(LinkSphereCost):
    """Link spheres against the learned scene model: per step
    weight * sum over links of max(0, max over the link's spheres (radius - net.distance) + margin), [H].

    The scene comes from the world model's `scene_code` (a SceneCode in `MPCParams.world`,
    re-encoded on every perception update: data, so no recompile); without one the term is 0.
    weights_file: None = the shipped net (`default_scene_collision_weights`).
    """

    name: ClassVar[str] = "learned_scene_collision"
    weights_file: str | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.weights_file is not None:
            object.__setattr__(self, "weights_file", str(self.weights_file))
        load_scene_collision_net(self.weights_file)  # fail now (missing or bad file), not inside a trace

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        code = None if world is None else world.scene_code
        if code is None:
            return jnp.zeros(rollout.link_positions.shape[0], jnp.float32)
        net = load_scene_collision_net(self.weights_file)
        return self.sphere_cost(rollout, chain,
                                lambda x, y, z, radii: radii - net.distance(code, jnp.stack([x, y, z], -1)))


# ---- random primitive scenes: the training distribution (experiments/train_scene_collision.py) ----

OBSTACLE_REGION = ((0.15, -0.7, 0.0), (0.8, 0.7, 0.8))  # where obstacle centres are drawn, base frame [m]
QUERY_REGION = ((-0.3, -0.9, 0.0), (1.0, 0.9, 1.1))  # where uniform queries are drawn


def random_primitive_scene(key, max_spheres: int = 3, max_boxes: int = 3) -> PrimitiveWorld:
    """A PrimitiveWorld of 1 to max_spheres + max_boxes obstacles in OBSTACLE_REGION (no floor, no
    capsules): spheres of radius 4-15 cm, boxes of half sizes 3-20 cm turned about z, half of
    them standing on the floor. Fixed shapes ([max_spheres], [max_boxes] with masks): jittable, vmappable."""
    keys = jax.random.split(key, 9)
    low, high = (jnp.asarray(v, jnp.float32) for v in OBSTACLE_REGION)
    sphere_count = jax.random.randint(keys[0], (), 0, max_spheres + 1)
    box_count = jax.random.randint(keys[1], (), 0, max_boxes + 1)
    box_count = jnp.where(sphere_count + box_count == 0, 1, box_count)
    sphere_centres = jax.random.uniform(keys[2], (max_spheres, 3), minval=low, maxval=high)
    sphere_radii = jax.random.uniform(keys[3], (max_spheres,), minval=0.04, maxval=0.15)
    box_centres = jax.random.uniform(keys[4], (max_boxes, 3), minval=low, maxval=high)
    box_half = jax.random.uniform(keys[5], (max_boxes, 3), minval=0.03, maxval=0.2)
    on_floor = jax.random.bernoulli(keys[6], 0.5, (max_boxes,))
    box_centres = box_centres.at[:, 2].set(jnp.where(on_floor, box_half[:, 2], box_centres[:, 2]))
    angle = jax.random.uniform(keys[7], (max_boxes,), minval=-jnp.pi, maxval=jnp.pi)
    cos, sin, zero, one = jnp.cos(angle), jnp.sin(angle), jnp.zeros_like(angle), jnp.ones_like(angle)
    rotations = jnp.stack([jnp.stack([cos, -sin, zero], -1), jnp.stack([sin, cos, zero], -1),
                           jnp.stack([zero, zero, one], -1)], -2)
    return PrimitiveWorld(
        sphere_centres=sphere_centres, sphere_radii=sphere_radii, sphere_mask=jnp.arange(max_spheres) < sphere_count,
        box_centres=box_centres, box_half_sizes=box_half, box_rotations=rotations,
        box_mask=jnp.arange(max_boxes) < box_count,
        capsule_starts=jnp.zeros((0, 3)), capsule_ends=jnp.zeros((0, 3)), capsule_radii=jnp.zeros(0),
        capsule_mask=jnp.zeros(0, bool), table_height=jnp.float32(0.0), table_enabled=jnp.asarray(False))


def _surface_samples(key, world: PrimitiveWorld, count: int):
    """(points [count, 3], normals [count, 3]) uniform on the union of the obstacles' surfaces
    (each shape's whole surface, by area; parts inside other shapes included)."""
    spheres, boxes = world.sphere_radii.shape[0], world.box_half_sizes.shape[0]
    half = world.box_half_sizes
    # face areas: the box's +-x faces (4 hy hz), +-y, +-z
    face_area = 4.0 * jnp.stack([half[:, 1] * half[:, 2], half[:, 0] * half[:, 2], half[:, 0] * half[:, 1]], -1)
    areas = jnp.concatenate([jnp.where(world.sphere_mask, 4 * jnp.pi * world.sphere_radii ** 2, 0.0),
                             jnp.where(world.box_mask[:, None], face_area, 0.0).repeat(2, axis=1).reshape(-1)])
    keys = jax.random.split(key, 4)
    choice = jax.random.categorical(keys[0], jnp.log(areas + 1e-12), shape=(count,))
    direction = jax.random.normal(keys[1], (count, 3))
    direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    sphere_index = jnp.clip(choice, 0, spheres - 1) if spheres else jnp.zeros(count, int)
    on_sphere = (world.sphere_centres[sphere_index] + world.sphere_radii[sphere_index, None] * direction
                 if spheres else jnp.zeros((count, 3)))
    face = jnp.clip(choice - spheres, 0, 6 * max(boxes, 1) - 1)
    box_index, side = face // 6, face % 6
    axis, sign = side // 2, jnp.where(side % 2 == 0, 1.0, -1.0)
    uniform = jax.random.uniform(keys[2], (count, 3), minval=-1.0, maxval=1.0)
    local_unit = jnp.where(jax.nn.one_hot(axis, 3, dtype=bool), sign[:, None], uniform)
    if boxes:
        local = local_unit * half[box_index]
        rotation = world.box_rotations[box_index]
        on_box = world.box_centres[box_index] + jnp.einsum("nij,nj->ni", rotation, local)
        box_normal = jnp.einsum("nij,nj->ni", rotation, jax.nn.one_hot(axis, 3) * sign[:, None])
    else:
        on_box = box_normal = jnp.zeros((count, 3))
    is_sphere = (choice < spheres)[:, None]
    return jnp.where(is_sphere, on_sphere, on_box), jnp.where(is_sphere, direction, box_normal)


def surface_cloud(key, world: PrimitiveWorld, count: int, noise_std: float = 0.004, cameras: int = 2):
    """(points [count, 3], valid [count]): a scan-like cloud of the obstacles without ray casting:
    surface samples kept where they face one of `cameras` random viewpoints (1.4-2.2 m from the
    workspace, 15-55 degrees up; back faces dropped, occlusion by other shapes ignored), are above
    the floor and not inside another obstacle, with isotropic Gaussian noise and a random 0-30 %
    dropout. An approximation of the camera pipeline for training; the report also checks clouds
    from `storm_jax.sim.perception`."""
    keys = jax.random.split(key, 6)
    points, normals = _surface_samples(keys[0], world, count)
    azimuth = jax.random.uniform(keys[1], (cameras,), minval=-jnp.pi, maxval=jnp.pi)
    elevation = jax.random.uniform(keys[2], (cameras,), minval=0.26, maxval=0.96)
    distance = jax.random.uniform(keys[3], (cameras,), minval=1.4, maxval=2.2)
    target = jnp.asarray([0.45, 0.0, 0.3], jnp.float32)
    viewpoints = target + distance[:, None] * jnp.stack(
        [jnp.cos(elevation) * jnp.cos(azimuth), jnp.cos(elevation) * jnp.sin(azimuth), jnp.sin(elevation)], -1)
    facing = jnp.einsum("nk,nk->n", normals[:, None, :].repeat(cameras, 1).reshape(-1, 3),
                        (viewpoints[None] - points[:, None]).reshape(-1, 3)).reshape(count, cameras) > 0
    visible = facing.any(-1) & (points[:, 2] > 0.0) & (world_signed_distance(world, points) > -2e-3)
    points = points + noise_std * jax.random.normal(keys[4], points.shape)
    dropout = jax.random.uniform(keys[5], (), maxval=0.3)
    kept = jax.random.uniform(jax.random.fold_in(keys[5], 1), (count,)) >= dropout
    return points, visible & kept


def query_points(key, world: PrimitiveWorld, count: int, near_fraction: float = 0.6):
    """(queries [count, 3], signed distance [count] m, exact): a mix of uniform points in
    QUERY_REGION and points near the surfaces (a surface sample moved along its normal by -5 to
    +12 cm, plus 1 cm isotropic jitter)."""
    keys = jax.random.split(key, 4)
    low, high = (jnp.asarray(v, jnp.float32) for v in QUERY_REGION)
    uniform = jax.random.uniform(keys[0], (count, 3), minval=low, maxval=high)
    surface, normals = _surface_samples(keys[1], world, count)
    offset = jax.random.uniform(keys[2], (count, 1), minval=-0.05, maxval=0.12)
    near = surface + offset * normals + 0.01 * jax.random.normal(keys[3], (count, 3))
    take_near = jnp.arange(count) < int(round(near_fraction * count))
    queries = jnp.where(take_near[:, None], near, uniform)
    return queries, world_signed_distance(world, queries)


__all__ = ["ClearanceHead", "LearnedSceneCollisionCost", "OBSTACLE_REGION", "PointCloudEncoder", "QUERY_REGION",
           "SceneCode", "SceneCollisionConfig", "SceneCollisionNet", "default_scene_collision_weights",
           "fourier_features", "init_scene_collision_net", "load_scene_collision_net", "query_points",
           "random_primitive_scene", "save_scene_collision_net", "surface_cloud"]
