"""The built-in cost terms (STORM's reacher set and a few more). Each returns [horizon]."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from storm_jax.costs.base import CostTerm, Rollout
from storm_jax.geometry import (
    axis_angle_from,
    quaternion_to_matrix,
    relative_rotation,
    rotation_angle,
    storm_orientation_error,
)
from storm_jax.types import Goal


def goal_of(params) -> Goal:
    """The pose target the pose and posture terms read: the task parameters themselves when they
    are a Goal (ReachTask's), else the Goal they are composed of, their `goal` field (e.g.
    storm_jax.tasks.tray.TrayParams)."""
    if isinstance(params, Goal):
        return params
    composed = dataclasses.is_dataclass(params) and "goal" in {field.name for field in dataclasses.fields(params)}
    goal = params.goal if composed else None
    if not isinstance(goal, Goal):
        raise TypeError(f"this cost term reads a Goal: task parameters that are one, or hold one as their `goal` "
                        f"field; got {type(params).__name__}")
    return goal


def _hinge_outside(values, lower, upper, margin_fraction):
    """Sum over joints of how far `values` [H, dof] lie outside [lower + m, upper - m].

    m is a fraction of each joint's range; infinite limits (continuous joints) never bind.
    """
    finite = jnp.isfinite(lower) & jnp.isfinite(upper)
    margin = jnp.where(finite, margin_fraction * (upper - lower), 0.0)
    low = jnp.where(jnp.isfinite(lower), lower + margin, -jnp.inf)
    high = jnp.where(jnp.isfinite(upper), upper - margin, jnp.inf)
    excess = jnp.maximum(values - high, 0.0) + jnp.maximum(low - values, 0.0)
    return excess.sum(-1)


@dataclasses.dataclass(frozen=True)
class GoalPoseCost(CostTerm):
    """End-effector position and orientation error in the goal frame (goal: position, quaternion).

    position: || diag(axis_weights) R_g^T (p - p_g(t_h)) ||; orientation: STORM's row-norm error of
    (I - R_g^T R) or, with orientation_error="geodesic", the rotation angle in radians. A goal with a
    `velocity` v [3] is a moving target predicted at constant velocity: row h (at time t_h, the end
    of step h) is compared with p_g + v t_h; without one the target stands still.
    """

    name: ClassVar[str] = "goal_pose"
    weight: float = 1.0
    position_weight: float = 100.0
    # STORM ships 15; with 25 the kinematic Panda reacher held 8/8 goals to 1 cm / 0.05 rad after
    # 3 s with 1 and 3 iterations, with 15 7/8 and 8/8 (orientation was the error left).
    orientation_weight: float = 25.0
    position_axis_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    orientation_error: str = "storm"

    def __post_init__(self):
        super().__post_init__()
        if self.orientation_error not in ("storm", "geodesic"):
            raise ValueError(f"orientation_error must be 'storm' or 'geodesic', got {self.orientation_error!r}")

    @property
    def active(self) -> bool:
        static = self.static
        return static.weight > 0 and (static.position_weight > 0 or static.orientation_weight > 0)

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        goal = goal_of(params)
        goal_rotation = quaternion_to_matrix(goal.quaternion)
        cost = 0.0
        if self.static.position_weight > 0:
            target = goal.position
            velocity = goal.velocity
            if velocity is not None:  # static: a goal without a velocity stands still
                target = target + jnp.cumsum(rollout.dt)[:, None] * velocity  # [H, 3]
            offset = (rollout.ee_positions - target) @ goal_rotation  # rows: R_g^T (p - p_g)
            offset = offset * jnp.asarray(self.position_axis_weights, jnp.float32)
            cost = cost + self.position_weight * jnp.sqrt((offset**2).sum(-1) + 1e-12)
        if self.static.orientation_weight > 0:
            relative = relative_rotation(goal_rotation, rollout.ee_rotations)
            error = storm_orientation_error(relative) if self.orientation_error == "storm" else rotation_angle(relative)
            cost = cost + self.orientation_weight * error
        return self.weight * cost


@dataclasses.dataclass(frozen=True)
class StopCost(CostTerm):
    """Stopping for contingencies (eq. 9): penalise joint speeds above max_acceleration * (time left).

    Rollout row h is the state after step h, at time sum_{k<=h} dt_k, so the time left to the end
    of the horizon is sum_{k>h} dt_k and the limit there is a_max * that: from there the robot could
    still brake to rest by the end of the horizon (the last row must be at rest). Cost:
    || max(|qd| - limit, 0) ||_2 over the joints.
    """

    name: ClassVar[str] = "stop"
    weight: float = 100.0
    # 2 rad/s^2: with the time left counted from the end of each row (the last row must be at
    # rest), 1 rad/s^2 slowed the median time to reach from 1.63 to 1.78 s (MPCConfig's docstring)
    max_acceleration: float = 2.0

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        time_left = jnp.cumsum(rollout.dt[::-1])[::-1] - rollout.dt
        limit = self.max_acceleration * time_left[:, None]
        excess = jnp.maximum(jnp.abs(rollout.joint_velocities) - limit, 0.0)
        return self.weight * jnp.sqrt((excess**2).sum(-1) + 1e-12) * (excess.max(-1) > 0)


@dataclasses.dataclass(frozen=True)
class JointBoundsCost(CostTerm):
    """Hinge on joint positions (and velocities) outside their limits shrunk by a margin.

    margin_fraction is of each joint's range (STORM uses 0.1 of the half-range per side: 0.05).
    """

    name: ClassVar[str] = "joint_bounds"
    weight: float = 1000.0
    margin_fraction: float = 0.05
    velocity_margin_fraction: float = 0.05
    include_velocities: bool = True

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        cost = _hinge_outside(rollout.joint_positions, chain.lower_limits, chain.upper_limits, self.margin_fraction)
        if self.include_velocities:
            cost = cost + _hinge_outside(rollout.joint_velocities, -chain.velocity_limits, chain.velocity_limits,
                                         self.velocity_margin_fraction)
        return self.weight * cost


@dataclasses.dataclass(frozen=True)
class ManipulabilityCost(CostTerm):
    """Avoid singular configurations (eq. 10): 1 - sqrt(det(J J^T)) where that score is < threshold.

    threshold: for an arm of the Panda's typical manipulability; `bind` multiplies it by the
    robot's `manipulability_scale` (1 for the Panda; robot.json's, which add_robot.py derives).
    """

    name: ClassVar[str] = "manipulability"
    weight: float = 30.0
    threshold: float = 0.05

    def bind(self, robot) -> "ManipulabilityCost":
        scale = getattr(robot, "manipulability_scale", 1.0)
        if scale == 1.0 or self.__dict__.get("_scaled"):  # scaled once: binding a bound task again keeps it
            return self
        bound = dataclasses.replace(self, threshold=self.threshold * scale)
        object.__setattr__(bound, "_scaled", True)
        return bound

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        jac = rollout.ee_jacobians
        # A robot with fewer than 6 joints has rank(J J^T) < 6; J^T J [dof, dof] is then the
        # meaningful Gram matrix (its determinant is the same volume for square J).
        rows = jac if jac.shape[-1] >= 6 else jnp.swapaxes(jac, -1, -2)
        gram = (rows[..., :, None, :] * rows[..., None, :, :]).sum(-1)
        score = jnp.sqrt(gram_determinant(gram))
        return self.weight * jnp.where(score < self.threshold, 1.0 - score, 0.0)


def default_min_manipulability(costs, robot=None) -> float:
    """The threshold of the active manipulability cost in `costs` (0 if none), for `robot` (times
    its `manipulability_scale`, as `ManipulabilityCost.bind` does) when one is given.

    Below it that cost pulls the arm away from the goal configuration, so benchmarks sample goals
    above it.
    """
    thresholds = [term.threshold for term in costs if isinstance(term, ManipulabilityCost) and term.active]
    return thresholds[0] * getattr(robot, "manipulability_scale", 1.0) if thresholds else 0.0


def gram_determinant(gram: jnp.ndarray) -> jnp.ndarray:
    """det of symmetric positive semi-definite matrices [..., n, n] by an unrolled LDL^T.

    Element-wise arithmetic over the static n, much cheaper on the CPU than an LU factorisation
    per matrix (docs/decisions.md has the measurement). A pivot below float32 round-off of the
    largest diagonal entry counts as 0 (a singular matrix gives 0, never NaN).
    """
    n = gram.shape[-1]
    scale = jnp.max(jnp.stack([gram[..., i, i] for i in range(n)], -1), -1)
    negligible = 1e-6 * scale
    lower = [[None] * n for _ in range(n)]
    pivots = []
    for j in range(n):
        pivot = gram[..., j, j] - sum((lower[j][k] ** 2 * pivots[k] for k in range(j)), 0.0)
        usable = pivot > negligible
        pivot = jnp.where(usable, pivot, 0.0)
        pivots.append(pivot)
        safe = jnp.where(usable, pivot, 1.0)
        for i in range(j + 1, n):
            numerator = gram[..., i, j] - sum((lower[i][k] * lower[j][k] * pivots[k] for k in range(j)), 0.0)
            lower[i][j] = jnp.where(usable, numerator / safe, 0.0)
    determinant = pivots[0]
    for pivot in pivots[1:]:
        determinant = determinant * pivot
    return determinant


def _weighted_joint_norm(values, joint_weights, chain, owner: str):
    """||diag(joint_weights) values|| over the joints of values [H, dof] (weights None: all 1)."""
    if joint_weights is not None:
        if len(joint_weights) != chain.dof:
            raise ValueError(f"{owner}.joint_weights needs {chain.dof} values, got {len(joint_weights)}")
        values = values * jnp.asarray(joint_weights, jnp.float32)
    return jnp.sqrt((values**2).sum(-1) + 1e-12)


@dataclasses.dataclass(frozen=True)
class PostureCost(CostTerm):
    """Retract / null-space posture: weighted distance of the joints to the goal's posture, times
    its `posture_weight` (0 for a Goal made without a posture); the goal: `goal_of(params)`."""

    name: ClassVar[str] = "posture"
    weight: float = 0.0
    joint_weights: tuple[float, ...] | None = None  # one per joint; None: all 1

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        goal = goal_of(params)
        scale = goal.posture_weight
        return self.weight * scale * _weighted_joint_norm(rollout.joint_positions - goal.posture, self.joint_weights,
                                                          chain, "PostureCost")


@dataclasses.dataclass(frozen=True)
class SmoothnessCost(CostTerm):
    """Finite-difference jerk (change of acceleration per second) along the horizon, squared."""

    name: ClassVar[str] = "smoothness"
    weight: float = 0.0

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        previous = jnp.concatenate([rollout.start_accelerations[None], rollout.joint_accelerations[:-1]], axis=0)
        jerk = (rollout.joint_accelerations - previous) / rollout.dt[:, None]
        return self.weight * (jerk**2).sum(-1)


@dataclasses.dataclass(frozen=True)
class EndEffectorVelocityCost(CostTerm):
    """Linear speed of the end-effector, ||J_v qd|| (eq. 8)."""

    name: ClassVar[str] = "ee_velocity"
    weight: float = 0.0

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        velocity = (rollout.ee_jacobians[:, :3, :] * rollout.joint_velocities[:, None, :]).sum(-1)
        return self.weight * jnp.sqrt((velocity**2).sum(-1) + 1e-12)


@dataclasses.dataclass(frozen=True)
class JointVelocityCost(CostTerm):
    """Joint speed, ||diag(joint_weights) qd||: damps motion the pose cost does not see.

    A 7-joint arm reaching a 6-D pose has a one-dimensional null space where the pose cost is flat;
    without a price on joint speed the sampled best particle random-walks along it after the goal is
    reached, until a joint's drift moves the end-effector out of tolerance.
    """

    name: ClassVar[str] = "joint_velocity"
    weight: float = 0.0
    joint_weights: tuple[float, ...] | None = None  # one per joint; None: all 1

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        return self.weight * _weighted_joint_norm(rollout.joint_velocities, self.joint_weights, chain,
                                                  "JointVelocityCost")


def _unit_vector(owner: str, name: str, value) -> tuple[float, float, float]:
    values = tuple(float(v) for v in value)
    norm = sum(v * v for v in values) ** 0.5
    if len(values) != 3 or not all(v == v and abs(v) != float("inf") for v in values) or not norm > 0:
        raise ValueError(f"{owner}.{name} must be 3 finite numbers, not all 0, got {value!r}")
    return tuple(v / norm for v in values)


@dataclasses.dataclass(frozen=True)
class ToolAxisCost(CostTerm):
    """An orientation constraint over the whole horizon: keep a tool axis within a cone.

    `axis` [3] is in the end-effector frame (the Panda TCP's z points out of the gripper), `direction`
    [3] in the world (default: down, the gripper of the start configuration); the cost is weight *
    max(0, angle(R axis, direction) - max_angle) per step: free inside the cone, steep outside. It is
    separate from the goal orientation: a cup held upright while the position target moves.
    """

    name: ClassVar[str] = "tool_axis"
    # 3000: next to tracking_task's position weight 1000 a weaker cone is left noticeably
    # (docs/decisions.md)
    weight: float = 3000.0
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    max_angle: float = 0.0873  # 5 degrees [rad]

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "axis", _unit_vector("ToolAxisCost", "axis", self.axis))
        object.__setattr__(self, "direction", _unit_vector("ToolAxisCost", "direction", self.direction))
        if not (isinstance(self.max_angle, (int, float)) and 0 <= self.max_angle <= 3.1416):
            raise ValueError(f"ToolAxisCost.max_angle must be in [0, pi] rad, got {self.max_angle!r}")
        object.__setattr__(self, "max_angle", float(self.max_angle))

    def __call__(self, rollout: Rollout, params, world, chain) -> jnp.ndarray:
        angle = axis_angle_from(rollout.ee_rotations, self.axis, self.direction)
        return self.weight * jnp.maximum(angle - self.max_angle, 0.0)


BUILTIN_COSTS = {cls.name: cls for cls in (GoalPoseCost, StopCost, JointBoundsCost, ManipulabilityCost,
                                           PostureCost, SmoothnessCost, EndEffectorVelocityCost, JointVelocityCost,
                                           ToolAxisCost)}


def storm_reacher_costs() -> tuple[CostTerm, ...]:
    """STORM's Franka reacher terms: pose 100 / 25 (STORM: 15), stop 100, bounds 1000, manipulability 30."""
    return (GoalPoseCost(), StopCost(), JointBoundsCost(), ManipulabilityCost())


def costs_from_dict(spec: dict, extra: dict | None = None) -> tuple[CostTerm, ...]:
    """Builds cost terms from {"name": {field: value}} (for sweeps and config files).

    Unknown names or fields are errors; `extra` maps more names to CostTerm classes.
    """
    known = dict(BUILTIN_COSTS, **(extra or {}))
    terms = []
    for name, fields in spec.items():
        if name not in known:
            raise ValueError(f"unknown cost {name!r}; known costs: {', '.join(sorted(known))}")
        cls = known[name]
        allowed = {f.name for f in dataclasses.fields(cls)}
        unknown = set(fields or {}) - allowed
        if unknown:
            raise ValueError(f"cost {name!r} has no field(s) {sorted(unknown)}; fields: {sorted(allowed)}")
        terms.append(cls(**(fields or {})))
    return tuple(terms)
