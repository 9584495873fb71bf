"""Learned cost components: jointNERF, the self-collision distance net (paper §3.2.3)."""

from storm_jax.learned.self_collision import (
    LearnedSelfCollisionCost,
    SelfCollisionMLP,
    SelfCollisionNet,
    encode,
    load_self_collision_net,
    save_self_collision_net,
)

__all__ = ["LearnedSelfCollisionCost", "SelfCollisionMLP", "SelfCollisionNet", "encode", "load_self_collision_net",
           "save_self_collision_net"]
