"""The plants the controller is judged on (an MJX / C MuJoCo scene of the robot, or the
controller's own kinematic model), batched closed loops with the controller, and (re-exported from
storm_jax.tasks.metrics, where the reaching task's success is defined) the evaluation metrics.

    plant = make_plant(robot, controller.config.control_dt)      # or make_kinematic_plant(robot.chain, dt)
    loop = make_closed_loop(controller, plant, LoopConfig(num_steps=100))
    log = loop.run(start_positions, goals, keys)                # or MujocoPlant(plant): C MuJoCo
    summary = summarize(episode_metrics(log, chain))

Every plant has one interface (`Plant`: reset / step / observe for one world, reset_batch /
step_batch / observe_batch for a leading world axis); the loop above is this, step by step:

    plant = make_plant(robot, controller.config.control_dt)
    state = plant.reset(q0)                                     # q0 [dof]
    params = controller.init(storm_jax.make_state(q0), goal, jax.random.key(0))
    for _ in range(100):
        seen = plant.observe(state)                             # Observation: joints, torques, contacts, sensors
        measured = JointState(seen.joint_positions, seen.joint_velocities, seen.joint_accelerations)
        command, params, info = controller.step(measured, params)
        state = plant.step(state, command)                      # one control period
    # jit the two calls (jax.jit(plant.step)) for speed; PerturbedPlant(plant, errors) adds latency / noise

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
from storm_jax.sim.closed_loop import ClosedLoop, EpisodeLog, LoopConfig, make_closed_loop, stack_goals
from storm_jax.sim.interface import ContactSummary, Observation, Plant, simulate_commands
from storm_jax.sim.kinematic import KinematicPlant, KinematicState, make_kinematic_plant
from storm_jax.sim.mujoco_plant import MujocoPlant, MujocoState, advance_mujoco, reset_mujoco
from storm_jax.sim.perturbed import PERTURBATION_FIELDS, Perturbations, PerturbedPlant, PerturbedState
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
    MjxPlant,
    MjxState,
    TrackingConfig,
    ball_observation,
    camera_cloud,
    joint_reference,
    make_plant,
    mass_matrix_function,
    plant_sensors,
    ray_cast,
)
from storm_jax.sim.perception import (
    compose_updates,
    learned_perception_update,
    moving_obstacle_path,
    perception_update,
    tracked_obstacle_update,
)
from storm_jax.sim.scene import (
    MovingObstacle,
    SceneConfig,
    build_model,
    build_spec,
    scene_xml,
)

__all__ = [
    "ClosedLoop", "CollisionDepths", "ConfigurationChecker", "ContactSummary", "EpisodeLog",
    "KinematicPlant", "KinematicState", "LoopConfig", "MjxPlant", "MjxState", "MovingObstacle", "MujocoPlant",
    "MujocoState", "Observation", "PERTURBATION_FIELDS", "Perturbations", "PerturbedPlant", "PerturbedState", "Plant",
    "SceneConfig", "TrackingConfig", "advance_mujoco", "ball_observation", "build_model", "build_spec",
    "camera_cloud", "compose_updates", "episode_metrics", "finite_difference_jerk", "joint_reference",
    "learned_perception_update", "limit_violation", "make_closed_loop", "make_kinematic_plant", "make_plant",
    "mass_matrix_function", "moving_obstacle_path", "path_length", "perception_update", "plant_sensors",
    "pose_errors", "ray_cast",
    "reach_metrics", "reset_mujoco", "scene_xml", "simulate_commands", "stack_goals", "summarize", "time_to_reach",
    "tracked_obstacle_update", "velocity_violation",
]
