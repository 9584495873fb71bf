"""storm_jax: fast joint-space sampling-based MPC for robot manipulators, in JAX.

Importing this package sets no JAX or XLA option and imports no plotting or logging library.
"""

from storm_jax.baselines import (BaselineController, BaselineParams, OSCConfig, OSCGains, ResolvedRateConfig,
                                 ResolvedRateGains, make_osc, make_resolved_rate)
from storm_jax.config import MPCConfig
from storm_jax.controller import (Controller, MPCParams, StepInfo, check_batch, check_state, make_mpc, make_state,
                                  stack_problems)
from storm_jax.costs import (
    BUILTIN_COSTS,
    CostTerm,
    EndEffectorVelocityCost,
    JointVelocityCost,
    GoalPoseCost,
    JointBoundsCost,
    ManipulabilityCost,
    PostureCost,
    Rollout,
    SmoothnessCost,
    StopCost,
    ToolAxisCost,
    costs_from_dict,
    storm_reacher_costs,
)
from storm_jax.bench.goals import GOAL_SETS, GoalSet, sample_goal_set, sample_reaching_goals
from storm_jax.geometry import matrix_to_quaternion, quaternion_to_matrix, rotation_angle
from storm_jax.integrate import dt_schedule, integrate
from storm_jax.policy import GaussianPolicy, mppi_weights, shift_policy, update_policy
from storm_jax.robot.chain import KinematicChain, load_chain
from storm_jax.robot.assets import robot_file, robots_dir
from storm_jax.robot.robot import SHIPPED_ROBOTS, Robot, load_robot
from storm_jax.robot.kinematics import (
    LinkPoses,
    forward_kinematics,
    jacobian,
    link_acceleration,
    link_pose,
    link_velocity,
    pose_and_jacobian,
    reach_sphere,
)
from storm_jax.refine import RefineConfig, Refined, refine_plan
from storm_jax.sampling import SamplerConfig, bspline_basis, halton, make_noise_bank, sample_noise
from storm_jax.ik import IKConfig, IKSolution, solve_ik
from storm_jax.learned.scene_collision import (LearnedSceneCollisionCost, SceneCode, SceneCollisionConfig,
                                               SceneCollisionNet, load_scene_collision_net)
from storm_jax.perception import (DepthCamera, ObstacleTracking, PointCloud, cloud_from_points, cloud_from_ranges,
                                  empty_track_memory, filter_robot_points, make_cloud_update, world_from_cloud)
from storm_jax.tasks import Goal, ReachTask, Task, check_goal, ik_posture, ik_postures, make_goal, reach_costs
from storm_jax.types import JointState
from storm_jax.world.model import WorldModel, make_world_model
from storm_jax.world.moving import MovingSpheres
from storm_jax.world.voxel import VoxelGrid, voxel_sdf_from_cloud

# The public API: one name per idea (tests/test_package.py checks every name resolves and no two
# name the same object). Everything else is reached through its module.
__all__ = [
    "BaselineController", "BaselineParams", "bspline_basis", "BUILTIN_COSTS", "check_batch", "check_goal",
    "check_state", "cloud_from_points", "cloud_from_ranges", "Controller", "costs_from_dict", "CostTerm", "DepthCamera",
    "dt_schedule", "empty_track_memory", "EndEffectorVelocityCost", "filter_robot_points", "forward_kinematics", "GaussianPolicy",
    "Goal", "GOAL_SETS", "GoalPoseCost", "GoalSet", "halton", "ik_posture", "ik_postures", "IKConfig",
    "IKSolution", "integrate", "jacobian", "JointBoundsCost", "JointState", "JointVelocityCost",
    "KinematicChain", "LearnedSceneCollisionCost", "link_acceleration", "link_pose", "link_velocity",
    "LinkPoses", "load_chain", "load_robot", "load_scene_collision_net", "make_goal", "make_mpc",
    "make_noise_bank", "make_world_model", "make_osc", "make_resolved_rate", "make_state", "ManipulabilityCost",
    "matrix_to_quaternion", "MPCConfig", "MPCParams", "mppi_weights", "OSCConfig", "OSCGains", "PointCloud",
    "pose_and_jacobian", "PostureCost", "quaternion_to_matrix", "reach_costs", "reach_sphere", "ReachTask",
    "refine_plan", "RefineConfig", "Refined", "ResolvedRateConfig", "ResolvedRateGains", "Robot",
    "robot_file", "robots_dir", "Rollout", "rotation_angle", "sample_goal_set", "sample_noise",
    "sample_reaching_goals", "SamplerConfig", "SceneCode", "SceneCollisionConfig", "SceneCollisionNet",
    "shift_policy", "SHIPPED_ROBOTS", "SmoothnessCost", "solve_ik", "stack_problems", "StepInfo", "StopCost",
    "storm_reacher_costs", "Task", "make_cloud_update", "MovingSpheres", "ObstacleTracking", "world_from_cloud", "ToolAxisCost", "update_policy", "voxel_sdf_from_cloud", "VoxelGrid",
    "WorldModel",
]

__version__ = "0.1.0"
