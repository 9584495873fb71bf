"""Reaching: drive the end-effector to a pose (and keep clear of obstacles, when the task's costs say so).

    task = ReachTask()                                           # STORM's reacher terms
    task = ReachTask(costs=storm_reacher_costs() + (WorldCollisionCost(),))   # a collision scene
    goal = make_goal(chain, position=[0.5, 0.0, 0.4], quaternion=[0, 1, 0, 0])
    params = make_mpc(robot, config, task).init(state, goal, key, world=make_world_model(primitives=make_world(...)))

The task parameters are a `Goal` (storm_jax.types): the target pose and a posture (for the posture
cost). The obstacles the collision terms read are not part of it: they are the controller's
`WorldModel` (`MPCParams.world`). The planar reacher of the paper's Fig. 3 is this task with the
point robot and an `EndEffectorObstacleCost` (storm_jax.ablations.planar).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from flax import struct

from storm_jax.costs.base import CostTerm
from storm_jax.costs.terms import PostureCost, default_min_manipulability, storm_reacher_costs
from storm_jax.geometry import quaternion_to_matrix, rotation_angle
from storm_jax.ik import IKConfig, damped_least_squares_step, pose_error, shrunk_limits, solve_ik
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.robot import as_robot
from storm_jax.sampling import halton
from storm_jax.tasks.base import Task, concrete
from storm_jax.tasks.metrics import episode_metrics
from storm_jax.types import Goal
from storm_jax.validation import check_int, finite_in_float32


# a tracked posture whose pose error shrinks by less than this factor per step is stuck
STUCK_PROGRESS = 0.95


@struct.dataclass
class TrackedPostures:
    """ReachTask's carried IK candidates (MPCParams.task_state): postures [seeds, dof], active []
    int32 (the one the posture term pulls toward)."""

    postures: jnp.ndarray
    active: jnp.ndarray


def make_goal(robot, position, quaternion=None, posture=None, velocity=None, *, posture_near=None, ik_key=None,
              ik_config=None) -> Goal:
    """A checked Goal: finite position [3], unit quaternion (w, x, y, z) [4], posture [dof],
    optionally a target velocity [3] (m/s).
    robot: a Robot or a bare KinematicChain (its collision spheres, if any, check the IK posture's path).

    posture_near [dof] (e.g. the robot's current joint positions): the posture becomes the inverse
    kinematics solution of the pose nearest to it (storm_jax.ik.solve_ik, with `ik_key` (default
    key 0) and `ik_config` (default: IKConfig with the default ReachTask's manipulability floor,
    see `ik_posture`)), and the reaching task's PostureCost pulls toward it. Without a posture or
    posture_near the posture is the middle of the joint ranges and counts nothing
    (posture_weight 0).
    """
    chain = as_robot(robot, "make_goal").chain
    position = np.asarray(position, dtype=np.float64) if concrete(position) else position
    quaternion = np.array([1.0, 0.0, 0.0, 0.0]) if quaternion is None else quaternion
    quaternion = np.asarray(quaternion, dtype=np.float64) if concrete(quaternion) else quaternion
    posture_weight = 1.0
    if posture is not None and posture_near is not None:
        raise ValueError("give either posture or posture_near (an IK posture near those joints), not both")
    if posture is None:
        lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
        posture = np.where(np.isfinite(lower) & np.isfinite(upper), 0.5 * (lower + upper), 0.0)
        posture_weight = 0.0
    goal = check_goal(chain, Goal(position=position, quaternion=quaternion, posture=posture, velocity=velocity,
                                  posture_weight=posture_weight))
    if posture_near is not None:
        goal = ik_posture(robot, goal, posture_near, ik_key, ik_config)
    return goal


def ik_posture(robot, goal: Goal, near, key=None, config=None) -> Goal:
    """`goal` with its posture set to the IK solution of its pose nearest to `near` [dof] and
    posture_weight 1 (the solution's errors: `storm_jax.ik.solve_ik`). robot: a Robot or a bare
    KinematicChain.

    config: an IKConfig; default IKConfig(min_manipulability=IK_MANIPULABILITY_MARGIN x the default
    ManipulabilityCost threshold, path_samples=IK_PATH_SAMPLES where the robot has collision
    spheres, robot.spheres_file, the floor at z = 0 below the base, robot.static_links): of the
    solutions, those the manipulability cost would push away from come last, and before them those
    whose straight joint path from `near` runs through the arm itself or dips a link below the
    floor. A pose out of reach gets the closest configuration found.
    """
    import jax

    robot = as_robot(robot, "ik_posture")
    chain = robot.chain
    if config is None:
        # a robot without collision spheres: no path check
        path_samples = 0 if robot.spheres_file is None else IK_PATH_SAMPLES
        config = IKConfig(min_manipulability=IK_MANIPULABILITY_MARGIN * default_min_manipulability(storm_reacher_costs(), robot),
                          path_samples=path_samples, spheres_file=robot.spheres_file,
                          floor_height=IK_FLOOR_HEIGHT, static_links=tuple(robot.static_links))
    key = jax.random.key(0) if key is None else key
    solution = solve_ik(chain, np.asarray(goal.position), np.asarray(goal.quaternion), near, key, config)
    return goal.replace(posture=solution.joint_positions, posture_weight=jnp.float32(1.0))


def reach_costs() -> tuple[CostTerm, ...]:
    """ReachTask's default terms: `storm_reacher_costs()` and PostureCost(weight=300).

    The posture term pulls toward the goal's IK posture (make_goal(..., posture_near=q)): a strong
    pull to one IK branch keeps the arm out of the local minima where the position is reached with
    the wrist on the wrong side (docs/decisions.md has the weights measured). Goals without a
    posture (posture_weight 0) are unaffected.
    """
    return storm_reacher_costs() + (PostureCost(weight=300.0),)


def ik_postures(robot, goals, near, seed: int = 0, config=None) -> list[Goal]:
    """`ik_posture` of each goal of a list, all near the same joints [dof] (or one row of
    `near` [len(goals), dof] each), goal i with key fold_in(key(seed), i); robot: a Robot or a
    bare KinematicChain."""
    import jax

    near = np.asarray(near, np.float32)
    rows = near if near.ndim == 2 else np.broadcast_to(near, (len(goals),) + near.shape)
    if len(rows) != len(goals):
        raise ValueError(f"near must be [dof] or [{len(goals)}, dof], got {near.shape}")
    base = jax.random.key(seed)
    robot = as_robot(robot, "ik_postures")
    return [ik_posture(robot, goal, row, jax.random.fold_in(base, i), config)
            for i, (goal, row) in enumerate(zip(goals, rows))]


# the IK posture keeps this factor above the manipulability cost's threshold: a posture right at
# the threshold would sit on that cost's step (docs/decisions.md)
IK_MANIPULABILITY_MARGIN = 1.1
# points checked on the straight joint path from the current joints to each IK solution: on the
# global goal set (seed 0) one goal's nearest solution lay across the arm's own links (2.5 cm deep
# at the worst of 21 points); on MJX the links touched and the arm stopped 3.9 cm short
IK_PATH_SAMPLES = 16
# the plane the arm stands on (the base frame's z = 0, the plants' floor): the UR5e reaches below
# its base, and on seed 0's hard goals 5 of 16 nearest solutions lay 2.5-21 cm inside the floor;
# the kinematic plant let the arm through, the MJX floor stopped it 11-18 cm short
IK_FLOOR_HEIGHT = 0.0


def check_goal(chain: KinematicChain, goal) -> Goal:
    """Shapes, dtypes, finite values and a unit quaternion; returns the goal as float32."""
    if not isinstance(goal, Goal):
        raise TypeError(f"the reaching task's parameters must be a storm_jax Goal (see make_goal), "
                        f"got {type(goal).__name__}")
    checked = [("position", (3,)), ("quaternion", (4,)), ("posture", (chain.dof,))]
    if goal.velocity is not None:
        checked.append(("velocity", (3,)))
    weight = goal.posture_weight
    if concrete(weight):
        weight = np.asarray(weight)
        if weight.shape != () or not np.isfinite(weight) or weight < 0:
            raise ValueError(f"goal.posture_weight must be a finite scalar >= 0, got {weight!r}")
    for name, shape in checked:
        value = getattr(goal, name)
        if tuple(np.shape(value)) != shape:
            raise ValueError(f"goal.{name} must have shape {shape}, got {tuple(np.shape(value))}")
        if concrete(value):
            array = np.asarray(value)
            if not np.issubdtype(array.dtype, np.floating):
                raise TypeError(f"goal.{name} must be floating point, got dtype {array.dtype}")
            if not finite_in_float32(array):  # as the task stores it (1e39 is inf)
                raise ValueError(f"goal.{name} contains NaN or inf (in float32): {array}")
    if concrete(goal.quaternion):
        norm = float(np.linalg.norm(np.asarray(goal.quaternion)))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"goal.quaternion must be a unit quaternion (w, x, y, z), its norm is {norm:.6f}")
    return goal.replace(**{n: jnp.asarray(getattr(goal, n), jnp.float32) for n, _ in checked},
                        posture_weight=jnp.asarray(goal.posture_weight, jnp.float32))


@dataclasses.dataclass(frozen=True)
class ReachTask(Task):
    """Reach a `Goal` pose; success is judged by storm_jax.tasks.metrics.episode_metrics (held to the end).

    costs: default `reach_costs()`: STORM's reacher set (pose 100 / 25, stop, joint bounds,
    manipulability) and a posture term (weight 300) that pulls toward the goal's posture.

    tracked_posture_steps: a goal without a posture (posture_weight 0: make_goal without
    `posture` or `posture_near`) gets one inside the step. The task carries
    `tracked_posture_seeds` candidate postures (`MPCParams.task_state`, a `TrackedPostures`: the
    start joints and fixed Halton points of the joint ranges) and moves every one this many damped
    least-squares IK iterations toward the goal's pose each step; the posture term (with
    posture_weight 1) pulls toward the active candidate, which changes only when it has not
    converged and another has (then to the converged one nearest the current joints): the local
    solution from where the arm is when there is one, a far branch when the near one is stuck at a
    joint limit. So the posture converges within a few steps, follows a moving target, and
    needs no IK solve per goal. 0: such goals get no posture term (the joint-range middle is no
    target). Goals with a posture are unaffected (their posture becomes the active candidate).
    tracked_posture_ik: the settings of those iterations (damping, max_step, orientation_scale,
    margin_fraction, position_tolerance / orientation_tolerance for "converged"; not num_seeds or
    iterations).
    """

    costs: tuple[CostTerm, ...] = dataclasses.field(default_factory=lambda: reach_costs())
    tracked_posture_steps: int = 2
    tracked_posture_seeds: int = 8
    tracked_posture_ik: IKConfig = IKConfig()

    def __post_init__(self):
        super().__post_init__()
        check_int("ReachTask.tracked_posture_steps", self.tracked_posture_steps, 0)
        check_int("ReachTask.tracked_posture_seeds", self.tracked_posture_seeds, 1)
        if not isinstance(self.tracked_posture_ik, IKConfig):
            raise TypeError(f"ReachTask.tracked_posture_ik must be an IKConfig, got {type(self.tracked_posture_ik).__name__}")

    def init_state(self, params: Goal, joint_positions, chain: KinematicChain):
        """The tracked postures (None without tracked_posture_steps): candidate 0 the goal's posture
        if it has one, else the start joints [dof]; the others Halton points of the shrunk joint
        ranges (fixed: the same for every problem)."""
        if not self.tracked_posture_steps:
            return None
        lower, upper = shrunk_limits(chain, self.tracked_posture_ik.margin_fraction)
        start = jnp.where(params.posture_weight > 0, params.posture, jnp.asarray(joint_positions, jnp.float32))
        postures = [start[None]]
        if self.tracked_posture_seeds > 1:
            fractions = halton(self.tracked_posture_seeds - 1, chain.dof, skip=1)
            postures.append(lower + jnp.asarray(fractions, jnp.float32) * (upper - lower))
        return TrackedPostures(postures=jnp.concatenate(postures, 0), active=jnp.int32(0))

    def step_params(self, params: Goal, task_state, joint_positions, chain: KinematicChain):
        if not self.tracked_posture_steps:
            return params, task_state
        config = self.tracked_posture_ik
        lower, upper = shrunk_limits(chain, config.margin_fraction)
        rotation = quaternion_to_matrix(params.quaternion)
        postures = jnp.clip(task_state.postures, lower, upper)

        def track(posture):
            before = jnp.linalg.norm(pose_error(chain, config, params.position, rotation, posture)[0])
            for _ in range(self.tracked_posture_steps):  # a few steps: straight-line code
                posture = damped_least_squares_step(chain, config, params.position, rotation, lower, upper, posture)
            error, _, position, rotation_now = pose_error(chain, config, params.position, rotation, posture)
            converged = (jnp.linalg.norm(params.position - position) < config.position_tolerance) & \
                (rotation_angle(rotation.T @ rotation_now) < config.orientation_tolerance)
            # stuck: not converged and (almost) no progress, e.g. pressed against a joint limit
            stuck = ~converged & (jnp.linalg.norm(error) > STUCK_PROGRESS * before)
            return posture, converged, stuck

        postures, converged, stuck = jax.vmap(track)(postures)
        distance = jnp.abs(postures - joint_positions).max(-1)  # the largest joint motion to get there
        nearest_converged = jnp.argmin(jnp.where(converged, distance, jnp.inf))
        # the active candidate gives way only when it is stuck and another one has converged
        active = jnp.where(stuck[task_state.active] & converged.any(), nearest_converged, task_state.active)
        given = params.posture_weight > 0
        postures = jnp.where(given, postures.at[0].set(params.posture), postures)
        active = jnp.where(given, 0, active)
        state = TrackedPostures(postures=postures, active=active.astype(jnp.int32))
        return params.replace(posture=postures[active], posture_weight=jnp.where(given, params.posture_weight,
                                                                                  jnp.float32(1.0))), state

    def check_params(self, chain: KinematicChain, params) -> Goal:
        return check_goal(chain, params)

    def target_position(self, params: Goal):
        return params.position

    def log(self, params: Goal) -> dict:
        return {"goal_position": params.position, "goal_quaternion": params.quaternion}

    def metrics(self, log, chain: KinematicChain) -> dict:
        return episode_metrics(log, chain)
