"""The physics plant the controller is judged on: an MJX / MuJoCo scene of the robot, batched
closed loops with the controller, and (re-exported from storm_jax.tasks.metrics, where the reaching
task's success is defined) the evaluation metrics.

    plant = make_plant(robot, controller.config.control_dt)      # or make_kinematic_plant(robot.chain, dt)
    loop = make_closed_loop(controller, plant, LoopConfig(num_steps=100))
    log = loop.run(start_positions, goals, keys)                # or MujocoPlant(plant): C MuJoCo
    summary = summarize(episode_metrics(log, chain))

Importing this package does not import `mujoco.mjx` (it prints warnings); the first plant does.
On the CPU, set XLA_FLAGS=--xla_cpu_use_fusion_emitters=false before JAX starts (MJX compiles
~20x faster): see the README, "XLA flag on the CPU".
"""

try:
    import mujoco  # noqa: F401  (every plant builds a MuJoCo model)
except ImportError as missing:  # the core install has no plants: say which extra brings them
    raise ImportError("storm_jax.sim needs MuJoCo and MJX, which the core install leaves out: "
                      "pip install 'storm_jax[sim]' (from a clone: pip install -e '.[sim]')") from missing

from storm_jax.sim.checks import CollisionDepths, ConfigurationChecker
from storm_jax.sim.closed_loop import (
    ClosedLoop,
    EpisodeLog,
    LoopConfig,
    PERTURBATION_FIELDS,
    Perturbations,
    PlantFunctions,
    make_closed_loop,
    plant_functions,
    stack_goals,
)
from storm_jax.sim.mujoco_plant import MujocoPlant, MujocoState
from storm_jax.sim.kinematic import KinematicPlant, KinematicState, kinematic_advance, kinematic_reset, make_kinematic_plant
from storm_jax.tasks.metrics import (
    episode_metrics,
    finite_difference_jerk,
    limit_violation,
    path_length,
    pose_errors,
    reach_metrics,
    summarize,
    time_to_reach,
    velocity_violation,
)
from storm_jax.sim.plant import (
    ContactSummary,
    Plant,
    TrackingConfig,
    advance_mujoco,
    joint_reference,
    make_plant,
    plant_advance,
    plant_observation,
    plant_reset,
    reset_mujoco,
    simulate_commands,
)
from storm_jax.sim.perception import (
    camera_cloud,
    compose_updates,
    learned_perception_update,
    moving_obstacle_path,
    perception_update,
    plant_sensors,
    ray_cast,
    tracked_obstacle_update,
)
from storm_jax.sim.scene import (
    Box,
    MovingObstacle,
    SceneConfig,
    Sphere,
    build_model,
    build_spec,
    scene_xml,
)

__all__ = [
    "Box", "ClosedLoop", "MovingObstacle", "camera_cloud", "compose_updates", "moving_obstacle_path",
    "learned_perception_update", "perception_update", "plant_sensors", "ray_cast", "tracked_obstacle_update", "MujocoPlant", "MujocoState", "PlantFunctions", "plant_functions", "CollisionDepths", "ConfigurationChecker", "ContactSummary", "EpisodeLog", "KinematicPlant", "KinematicState", "LoopConfig", "PERTURBATION_FIELDS", "Perturbations", "Plant",
    "SceneConfig", "Sphere", "TrackingConfig", "advance_mujoco", "build_model", "build_spec", "episode_metrics",
    "finite_difference_jerk", "joint_reference", "kinematic_advance", "kinematic_reset", "limit_violation", "make_closed_loop", "make_kinematic_plant", "make_plant", "path_length",
    "plant_advance", "plant_observation", "plant_reset", "pose_errors", "reach_metrics", "reset_mujoco", "scene_xml", "simulate_commands",
    "stack_goals", "summarize", "time_to_reach", "velocity_violation",
]
