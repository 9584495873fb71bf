"""Learned cost components: jointNERF, the self-collision distance net (paper §3.2.3), and the
scene-collision checker from point clouds (paper §3.5)."""

from storm_jax.learned.scene_collision import (
    LearnedSceneCollisionCost,
    SceneCode,
    SceneCollisionConfig,
    SceneCollisionNet,
    default_scene_collision_weights,
    init_scene_collision_net,
    load_scene_collision_net,
    save_scene_collision_net,
)
from storm_jax.learned.self_collision import LearnedSelfCollisionCost
from storm_jax.robot.self_collision_net import (
    SelfCollisionMLP,
    SelfCollisionNet,
    encode,
    load_self_collision_net,
    save_self_collision_net,
)

__all__ = ["LearnedSceneCollisionCost", "LearnedSelfCollisionCost", "SceneCode", "SceneCollisionConfig",
           "SceneCollisionNet", "SelfCollisionMLP", "SelfCollisionNet", "default_scene_collision_weights", "encode",
           "init_scene_collision_net", "load_scene_collision_net", "load_self_collision_net",
           "save_scene_collision_net", "save_self_collision_net"]
