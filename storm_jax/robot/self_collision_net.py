"""jointNERF's net: an MLP from joint angles to the signed self-distance (paper §3.2.3).

    net = load_robot("franka_panda").self_collision_net   # loaded by load_robot (or load_self_collision_net)
    d = net(q)                                            # [...] for q [..., dof]; > 0: in self-collision

The input encoding is [sin q, cos q] (the paper's positional encoding) or, for the ablation,
q scaled to [-1, 1] by the joint limits. The net is trained by experiments/train_self_collision.py
on the exact sphere self-distance (`storm_jax.costs.collision.configuration_self_distance`); its
cost is `storm_jax.learned.LearnedSelfCollisionCost`. Weights are stored as a flat npz
("Dense_<i>/kernel", "Dense_<i>/bias") with the metadata needed to rebuild the net ("features",
"encoding", "target_scale", "lower", "upper").
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from storm_jax.robot.constant import ConstantData

__all__ = ["ENCODINGS", "SelfCollisionMLP", "SelfCollisionNet", "encode", "load_self_collision_net",
           "save_self_collision_net"]

ENCODINGS = ("sincos", "scaled")


def encode(q: jnp.ndarray, encoding: str, lower, upper) -> jnp.ndarray:
    """Net input [..., 2 dof] ("sincos") or [..., dof] ("scaled", q mapped to [-1, 1])."""
    if encoding == "sincos":
        return jnp.concatenate([jnp.sin(q), jnp.cos(q)], -1)
    if encoding == "scaled":
        lower, upper = jnp.asarray(lower, jnp.float32), jnp.asarray(upper, jnp.float32)
        return 2.0 * (q - lower) / (upper - lower) - 1.0
    raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")


class SelfCollisionMLP(nn.Module):
    """Dense-ReLU stack with a scalar output (in units of 1 / target_scale metres)."""

    features: tuple[int, ...] = (256, 256, 64)

    @nn.compact
    def __call__(self, x):
        for width in self.features:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(1)(x)[..., 0]


@dataclasses.dataclass(frozen=True, eq=False)
class SelfCollisionNet(ConstantData):
    """A loaded net: call it on joint positions [..., dof] -> signed self-distance [...] (metres).

    Its weights are numpy (constants under jit); compared and hashed by content (`ConstantData`),
    so a Robot or a cost term holding it stays hashable static config.
    """

    params: dict
    features: tuple[int, ...]
    encoding: str
    target_scale: float
    lower: np.ndarray
    upper: np.ndarray

    def __call__(self, q):
        x = encode(jnp.asarray(q, jnp.float32), self.encoding, self.lower, self.upper)
        return SelfCollisionMLP(self.features).apply({"params": self.params}, x) / self.target_scale

    def __repr__(self) -> str:
        return f"SelfCollisionNet(features={self.features}, encoding={self.encoding!r}, dof={len(self.lower)})"


def save_self_collision_net(path: str | Path, net: SelfCollisionNet, **extra) -> None:
    """Writes the net's weights and metadata as an npz (see the module docstring)."""
    arrays = {f"{layer}/{name}": np.asarray(value, np.float32)
              for layer, values in net.params.items() for name, value in values.items()}
    np.savez(path, features=np.asarray(net.features), encoding=np.asarray(net.encoding),
             target_scale=np.asarray(net.target_scale), lower=np.asarray(net.lower, np.float32),
             upper=np.asarray(net.upper, np.float32), **arrays, **extra)


def load_self_collision_net(path: str | Path) -> SelfCollisionNet:
    """Loads a net written by `save_self_collision_net` (`load_robot` loads the robot's own into
    `Robot.self_collision_net`)."""
    if path is None:
        raise ValueError("load_self_collision_net needs a path (e.g. load_robot(name).self_collision_net_file)")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"self-collision net weights not found: {path} "
                                "(train them with experiments/train_self_collision.py)")
    with np.load(path) as data:
        try:
            features = tuple(int(v) for v in data["features"])
            encoding = str(data["encoding"])
            scale = float(data["target_scale"])
            lower, upper = np.asarray(data["lower"]), np.asarray(data["upper"])
        except KeyError as error:
            raise ValueError(f"{path} is not a self-collision net file: missing {error}") from error
        params: dict = {}
        for key in data.files:
            if "/" in key:
                layer, name = key.split("/", 1)
                params.setdefault(layer, {})[name] = np.asarray(data[key], np.float32)
    expected = {f"Dense_{i}" for i in range(len(features) + 1)}
    if set(params) != expected:
        raise ValueError(f"{path}: layers {sorted(params)} do not match features {features}")
    if encoding not in ENCODINGS:
        raise ValueError(f"{path}: unknown encoding {encoding!r}")
    return SelfCollisionNet(params, features, encoding, scale, lower, upper)
