"""jointNERF's cost (paper §3.2.3): the learned self-distance of each step's joints, hinged.

    LearnedSelfCollisionCost(weight=5000, margin=0.02)   # weight * max(0, net(q) + margin) per step
    term.bind(robot)                                     # the robot's net (make_mpc binds every term)

The net itself (`SelfCollisionNet`, its loading and saving) lives in storm_jax.robot.self_collision_net:
`load_robot` loads it with the robot.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from storm_jax.costs.base import CostTerm, Rollout
from storm_jax.robot.robot import Robot
from storm_jax.robot.self_collision_net import SelfCollisionNet, load_self_collision_net


@dataclasses.dataclass(frozen=True)
class LearnedSelfCollisionCost(CostTerm):
    """jointNERF cost (paper §3.2.3): weight * max(0, net(q_t) + margin) per step, [H].

    weights_file: None = the learned net of the robot the term is bound to (`bind`, which
    make_mpc calls: `Robot.self_collision_net`, e.g. robots/franka_panda/self_collision_net.npz);
    a file: that net, loaded when the term is built.
    net: the net in use (set by `weights_file` or `bind`; compared by content).
    """

    name: ClassVar[str] = "learned_self_collision"
    weight: float = 5000.0
    margin: float = 0.02
    weights_file: str | None = None
    net: SelfCollisionNet | None = dataclasses.field(default=None, repr=False)

    def __post_init__(self):
        super().__post_init__()
        from storm_jax.costs.collision import _check_margin

        object.__setattr__(self, "margin", _check_margin(type(self).__name__, self.margin))
        if self.net is not None and not isinstance(self.net, SelfCollisionNet):
            raise TypeError(f"LearnedSelfCollisionCost.net must be a SelfCollisionNet, got {type(self.net).__name__}")
        if self.weights_file is not None:
            object.__setattr__(self, "weights_file", str(self.weights_file))
            if self.net is None:  # loaded now: a missing file fails here, not inside a trace
                object.__setattr__(self, "net", load_self_collision_net(self.weights_file))

    def bind(self, robot: Robot) -> "LearnedSelfCollisionCost":
        """This term with `robot`'s net (itself when it has a net already, e.g. from weights_file)."""
        if self.net is not None:
            return self
        if robot.self_collision_net is None:
            raise ValueError(f"{type(self).__name__} needs a learned self-collision net, and robot {robot.name!r} "
                             "has none: give the robot one (robot.json's \"self_collision_net\") or the term a "
                             "weights_file")
        return dataclasses.replace(self, net=robot.self_collision_net)

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        if self.net is None:
            raise ValueError(f"{type(self).__name__} has no net: bind it to a robot (term.bind(robot); make_mpc "
                             "does) or give it a weights_file")
        if rollout.joint_positions.shape[-1] != len(self.net.lower):
            raise ValueError(f"the net takes {len(self.net.lower)} joints, the rollout has "
                             f"{rollout.joint_positions.shape[-1]}")
        return self.weight * jnp.maximum(self.net(rollout.joint_positions) + self.margin, 0.0)
