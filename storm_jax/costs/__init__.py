"""Cost terms: pure functions of a rollout, weighted by their (static) config."""

from storm_jax.costs.base import CostTerm, Rollout, check_cost_terms, evaluate_terms
from storm_jax.costs.terms import (
    BUILTIN_COSTS,
    EndEffectorVelocityCost,
    JointVelocityCost,
    GoalPoseCost,
    JointBoundsCost,
    ManipulabilityCost,
    PostureCost,
    SmoothnessCost,
    StopCost,
    ToolAxisCost,
    costs_from_dict,
    storm_reacher_costs,
)
from storm_jax.costs.obstacles import EndEffectorObstacleCost
from storm_jax.costs.collision import (
    MovingObstacleCost,
    SelfCollisionCost,
    VoxelCollisionCost,
    WorldCollisionCost,
    configuration_self_distance,
    self_distance,
)
