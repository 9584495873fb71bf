"""jointNERF: an MLP from joint angles to the signed self-distance (paper §3.2.3), and its cost.

    net = load_self_collision_net(load_robot("franka_panda").self_collision_net)   # a Robot's learned weights
    d = net(q)                                         # [...] for q [..., dof]; > 0: in self-collision
    LearnedSelfCollisionCost(weight=5000, margin=0.02) # weight * max(0, net(q) + margin) per step

The input encoding is [sin q, cos q] (the paper's positional encoding) or, for the ablation,
q scaled to [-1, 1] by the joint limits. The net is trained by experiments/train_self_collision.py
on the exact sphere self-distance (`storm_jax.costs.collision.configuration_self_distance`).
Weights are stored as a flat npz ("Dense_<i>/kernel", "Dense_<i>/bias") with the metadata needed
to rebuild the net ("features", "encoding", "target_scale", "lower", "upper").
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import ClassVar, NamedTuple

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from storm_jax.costs.base import CostTerm, Rollout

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


class SelfCollisionNet(NamedTuple):
    """A loaded net: call it on joint positions [..., dof] -> signed self-distance [...] (metres)."""

    params: dict
    features: tuple[int, ...]
    encoding: str
    target_scale: float
    lower: np.ndarray
    upper: np.ndarray

    def __call__(self, q):
        x = encode(jnp.asarray(q, jnp.float32), self.encoding, self.lower, self.upper)
        return SelfCollisionMLP(self.features).apply({"params": self.params}, x) / self.target_scale


def save_self_collision_net(path: str | Path, net: SelfCollisionNet, **extra) -> None:
    """Writes the net's weights and metadata as an npz (see the module docstring)."""
    arrays = {f"{layer}/{name}": np.asarray(value, np.float32)
              for layer, values in net.params.items() for name, value in values.items()}
    np.savez(path, features=np.asarray(net.features), encoding=np.asarray(net.encoding),
             target_scale=np.asarray(net.target_scale), lower=np.asarray(net.lower, np.float32),
             upper=np.asarray(net.upper, np.float32), **arrays, **extra)


@functools.lru_cache(maxsize=8)
def load_self_collision_net(path: str | Path) -> SelfCollisionNet:
    """Loads (and caches) a net written by `save_self_collision_net` (e.g. `Robot.self_collision_net`)."""
    if path is None:
        raise ValueError("load_self_collision_net needs a path (e.g. load_robot(name).self_collision_net)")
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


@dataclasses.dataclass(frozen=True)
class LearnedSelfCollisionCost(CostTerm):
    """jointNERF cost (paper §3.2.3): weight * max(0, net(q_t) + margin) per step, [H].

    weights_file: None = the learned weights of the robot the chain was loaded from
    (`Robot.self_collision_net`, e.g. robots/franka_panda/self_collision_net.npz).
    """

    name: ClassVar[str] = "learned_self_collision"
    weight: float = 5000.0
    margin: float = 0.02
    weights_file: str | None = None

    def __post_init__(self):
        super().__post_init__()
        from storm_jax.costs.collision import _check_margin

        object.__setattr__(self, "margin", _check_margin(type(self).__name__, self.margin))
        if self.weights_file is not None:
            object.__setattr__(self, "weights_file", str(self.weights_file))
        if self.weights_file is not None:
            load_self_collision_net(self.weights_file)  # fail now (missing file), not inside a trace

    def weights_for(self, chain) -> str:
        """The weights file this term uses on `chain`."""
        if self.weights_file is not None:
            return self.weights_file
        from storm_jax.robot.robot import shipped_robot_for

        robot = shipped_robot_for(chain)
        if robot is None or robot.self_collision_net is None:
            raise ValueError(f"no learned self-collision net known for chain {chain.name!r}: pass weights_file")
        return robot.self_collision_net

    def __call__(self, rollout: Rollout, goal, chain) -> jnp.ndarray:
        net = load_self_collision_net(self.weights_for(chain))
        if rollout.joint_positions.shape[-1] != len(net.lower):
            raise ValueError(f"the net takes {len(net.lower)} joints, the rollout has {rollout.joint_positions.shape[-1]}")
        return self.weight * jnp.maximum(net(rollout.joint_positions) + self.margin, 0.0)
