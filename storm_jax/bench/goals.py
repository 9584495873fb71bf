"""Reaching goals for experiments and tests: poses the robot can reach, by construction.

    goals, q = sample_reaching_goals(chain, 8, seed, start)       # near the start (the original sampler)
    goal_set = sample_goal_set(robot, "global", 32, seed, start)   # a named, versioned, collision-free set

Every goal is the forward kinematics (position + orientation of the end-effector) of a sampled
joint configuration, so an exact solution exists. The named sets (`GOAL_SETS`) also reject
configurations that penetrate the robot itself or the scene (checked in plain MuJoCo on the
plant's own scene, `storm_jax.sim.checks.ConfigurationChecker`):

- "local": the start plus U[-1, 1] rad per joint, clipped to the limits shrunk by 0.15 rad; the
  end-effector >= 0.1 m from the start's;
- "global": uniform over the middle 90 % of every joint's range; the end-effector >= 0.2 m from
  the start's;
- "hard": "global" goals with one difficulty each, a third of each kind (`HARD_KINDS`, goal i is
  of kind i mod 3): "near_limit" (one joint within 10 % of its range of a limit, at least
  0.05 rad inside it), "low_manipulability" (manipulability in [0.02, min_manipulability)),
  "large_rotation" (end-effector orientation > 120 degrees from the start's).

All sets keep the end-effector >= 0.05 m above the floor (above the table top where it lies over
the table) and, except the "low_manipulability" goals, at a manipulability sqrt(det(J J^T)) of at
least `min_manipulability`. Each candidate is rejected for the first check it fails, in the order
of `REJECTION_REASONS`; `GoalSet.rejected` counts them.

Importing this module does not import MuJoCo (the collision check imports it when first used).
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Callable

import jax
import numpy as np

from storm_jax.tasks.reach import Goal, make_goal
from storm_jax.geometry import matrix_to_quaternion, quaternion_to_matrix, rotation_angle
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.kinematics import link_pose, pose_and_jacobian

if TYPE_CHECKING:
    from storm_jax.sim.checks import ConfigurationChecker
    from storm_jax.sim.scene import SceneConfig

GOAL_SETS = ("local", "global", "hard")
HARD_KINDS = ("near_limit", "low_manipulability", "large_rotation")

# Bump GOAL_SET_VERSION whenever a change makes sample_goal_set return different goals for the same
# arguments (a constant below, a proposal, the order of the checks or of the random draws, the
# collision model): results recorded under another version were measured on other goals.
GOAL_SET_VERSION = 1

MIN_HEIGHT = 0.05  # [m] end-effector above the floor, or above the table top over the table
LOCAL_SPREAD = 1.0  # [rad] "local": start + U[-spread, spread] per joint
LOCAL_LIMIT_MARGIN = 0.15  # [rad] "local": clipped to the limits shrunk by this
LOCAL_MIN_DISTANCE = 0.1  # [m] "local": end-effector distance from the start's
GLOBAL_RANGE_FRACTION = 0.9  # "global" / "hard": q uniform in centre +- 0.45 range
GLOBAL_MIN_DISTANCE = 0.2  # [m]
NEAR_LIMIT_FRACTION = 0.1  # "near_limit": one joint within this fraction of its range of a limit
NEAR_LIMIT_MARGIN = 0.05  # [rad] ... but at least this far inside it (a legal goal)
LOW_MANIPULABILITY_FLOOR = 0.02  # "low_manipulability": manipulability in [floor, min_manipulability)
LARGE_ROTATION = 2.0 * math.pi / 3.0  # [rad] "large_rotation": > 120 degrees from the start's orientation
UNBOUNDED_JOINT_RANGE = (-math.pi, math.pi)  # used for joints without finite limits

REJECTION_REASONS = ("too_close", "too_low", "low_manipulability", "high_manipulability", "small_rotation",
                     "self_collision", "scene_collision")


@dataclasses.dataclass(frozen=True, eq=False)
class GoalSet:
    """A named set of reaching goals and how it was drawn (see `sample_goal_set`).

    name: one of GOAL_SETS; seed: the numpy seed; version: GOAL_SET_VERSION when drawn.
    goals: tuple of `count` Goals; configurations [count, dof] float32: the joint configuration
    each goal is the end-effector pose of; kinds: per goal, its kind (HARD_KINDS for "hard", the
    set's name otherwise). rejected: {reason: count} over REJECTION_REASONS, the candidates
    discarded for that (first failing) check; tries: candidates drawn in all
    (= count + sum(rejected.values())).
    """

    name: str
    seed: int
    version: int
    goals: tuple[Goal, ...]
    configurations: np.ndarray
    kinds: tuple[str, ...]
    rejected: dict
    tries: int

    def __len__(self) -> int:
        return len(self.goals)


@dataclasses.dataclass(frozen=True)
class _GoalRule:
    """How one goal is drawn and when it is kept (thresholds of 0 / inf are not checked)."""

    kind: str
    propose: Callable[[np.random.Generator], np.ndarray]  # rng -> candidate q, float32 [dof]
    min_distance: float  # [m] end-effector from the start's
    min_height: float  # [m] above the surface below the end-effector
    min_manipulability: float = 0.0
    max_manipulability: float = math.inf  # exclusive
    min_rotation: float = 0.0  # [rad] exclusive: orientation change from the start's


def _manipulability(jac: np.ndarray, dof: int) -> float:
    """sqrt(det(J J^T)) of a Jacobian [6, dof] (J^T J for arms of fewer than 6 joints)."""
    gram = jac @ jac.T if dof >= 6 else jac.T @ jac
    return float(np.sqrt(max(np.linalg.det(gram), 0.0)))


def _joint_ranges(chain: KinematicChain) -> tuple[np.ndarray, np.ndarray]:
    """(lower [dof], upper [dof]) float64 limits, UNBOUNDED_JOINT_RANGE where a limit is not finite."""
    lower = np.asarray(chain.lower_limits, np.float64)
    upper = np.asarray(chain.upper_limits, np.float64)
    return (np.where(np.isfinite(lower), lower, UNBOUNDED_JOINT_RANGE[0]),
            np.where(np.isfinite(upper), upper, UNBOUNDED_JOINT_RANGE[1]))


def _check_start(chain: KinematicChain, start) -> np.ndarray:
    start = np.asarray(start)
    if start.shape != (chain.dof,):
        raise ValueError(f"start must have shape ({chain.dof},) (joints {', '.join(chain.joint_names)}), "
                         f"got {start.shape}")
    if not np.issubdtype(start.dtype, np.number) or not np.all(np.isfinite(start.astype(np.float64))):
        raise ValueError(f"start must be finite numbers, got {start}")
    return start.astype(np.float32)


def _check_count(count) -> int:
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    return int(count)


def _floor_height(position: np.ndarray) -> float:
    return 0.0


def _sample_goals(chain: KinematicChain, count: int, rng: np.random.Generator, start: np.ndarray,
                  rules: tuple[_GoalRule, ...], max_tries: int, checker=None,
                  surface_height: Callable[[np.ndarray], float] | None = None):
    """The one sampling loop behind every goal sampler.

    Draws candidates for goal i = 0, 1, ... by rules[i % len(rules)] until one is kept, checking
    in the order of REJECTION_REASONS (collisions last: `checker`, a ConfigurationChecker or None).
    surface_height: end-effector position [3] -> height [m] of what lies below it (default: the floor, 0).
    Returns (goals list, configurations [count, dof], kinds list, rejected dict, tries).
    """
    surface_height = _floor_height if surface_height is None else surface_height
    pose = jax.jit(lambda q: pose_and_jacobian(chain, q))
    start_position, start_rotation = (np.asarray(x, np.float64) for x in link_pose(chain, start))
    rejected = dict.fromkeys(REJECTION_REASONS, 0)
    goals, configurations, kinds = [], [], []
    for tries in range(1, max_tries + 1):
        rule = rules[len(goals) % len(rules)]
        q = rule.propose(rng)
        position, rotation, jac = (np.asarray(x, np.float64) for x in pose(q))
        reason = None
        if np.linalg.norm(position - start_position) < rule.min_distance:
            reason = "too_close"
        elif position[2] < surface_height(position) + rule.min_height:
            reason = "too_low"
        elif rule.min_manipulability > 0 or math.isfinite(rule.max_manipulability):
            manipulability = _manipulability(jac, chain.dof)
            if manipulability < rule.min_manipulability:
                reason = "low_manipulability"
            elif manipulability >= rule.max_manipulability:
                reason = "high_manipulability"
        if reason is None and rule.min_rotation > 0:
            relative = (start_rotation.T @ rotation).astype(np.float32)
            if not float(rotation_angle(relative)) > rule.min_rotation:
                reason = "small_rotation"
        if reason is None and checker is not None:
            depths = checker.penetrations(q)
            if depths.self_penetration > checker.tolerance:
                reason = "self_collision"
            elif depths.scene_penetration > checker.tolerance:
                reason = "scene_collision"
        if reason is not None:
            rejected[reason] += 1
            continue
        quaternion = np.asarray(matrix_to_quaternion(rotation.astype(np.float32)), np.float64)
        goals.append(make_goal(chain, position, quaternion / np.linalg.norm(quaternion)))
        configurations.append(q)
        kinds.append(rule.kind)
        if len(goals) == count:
            return goals, np.stack(configurations), kinds, rejected, tries
    counts = ", ".join(f"{reason} {n}" for reason, n in rejected.items() if n)
    raise RuntimeError(f"found only {len(goals)} of {count} goals in {max_tries} tries (rejected: {counts or 'none'}): "
                       "relax the constraints or raise max_tries")


def sample_reaching_goals(chain: KinematicChain, count: int, seed: int, start, *, spread: float = 1.0,
                          limit_margin: float = 0.15, min_distance: float = 0.1, min_height: float = 0.05,
                          min_manipulability: float = 0.0, max_tries: int = 100_000,
                          checker: ConfigurationChecker | None = None):
    """`count` goal poses from FK of random in-limit configurations (numpy rng `seed`).

    Each configuration is the start plus a uniform offset in [-spread, spread] per joint, clipped
    to the joint limits shrunk by `limit_margin` [rad]; it is kept when its end-effector lies at
    least `min_distance` [m] from the start's, above `min_height` [m], (optionally) the
    manipulability sqrt(det(J J^T)) there is at least `min_manipulability`, and (when `checker`, a
    `storm_jax.sim.checks.ConfigurationChecker` of the same joints, is given) it is collision
    free. The collision check draws no random numbers: with a checker the goals are the ones drawn
    without it, the colliding ones left out (further draws make up the count).
    Returns (goals: list[Goal], configurations [count, dof]).
    """
    count = _check_count(count)
    start = _check_start(chain, start)
    if checker is not None:
        from storm_jax.sim.checks import ConfigurationChecker

        if not isinstance(checker, ConfigurationChecker):
            raise TypeError(f"checker must be a storm_jax.sim.checks.ConfigurationChecker, "
                            f"got {type(checker).__name__}")
        if tuple(checker.chain.joint_names) != tuple(chain.joint_names):
            raise ValueError(f"the checker's joints {checker.chain.joint_names} are not the chain's "
                             f"{chain.joint_names}")
    lower = np.asarray(chain.lower_limits, np.float64)
    upper = np.asarray(chain.upper_limits, np.float64)
    lower = np.where(np.isfinite(lower), lower + limit_margin, -np.pi)
    upper = np.where(np.isfinite(upper), upper - limit_margin, np.pi)
    if np.any(lower > upper):
        raise ValueError(f"limit_margin {limit_margin} leaves no range for joints "
                         f"{[chain.joint_names[i] for i in np.flatnonzero(lower > upper)]}")

    def propose(rng):
        return np.clip(start + rng.uniform(-spread, spread, chain.dof), lower, upper).astype(np.float32)

    rule = _GoalRule("local", propose, min_distance, min_height, min_manipulability)
    goals, configurations, _, _, _ = _sample_goals(chain, count, np.random.default_rng(seed), start, (rule,),
                                                   max_tries, checker)
    return goals, configurations


def _surface_height_function(scene) -> Callable[[np.ndarray], float]:
    """position [3] -> height [m] of what lies below it: the table top over the table's footprint
    (its axis-aligned extent in x and y), else the floor (z = 0)."""
    if scene.table is None:
        return _floor_height
    table = scene.table
    rotation = np.asarray(quaternion_to_matrix(np.asarray(table.quaternion, np.float32)), np.float64)
    extent = np.abs(rotation) @ np.asarray(table.half_size)  # half sizes of the world-aligned box around it
    centre = np.asarray(table.center)
    top = float(centre[2] + extent[2])

    def height(position):
        over = np.all(np.abs(position[:2] - centre[:2]) <= extent[:2])
        return top if over else 0.0

    return height


def _hard_rules(chain: KinematicChain, lower: np.ndarray, upper: np.ndarray, propose_global, min_manipulability: float):
    """The three "hard" rules (HARD_KINDS order)."""
    span = upper - lower
    band = NEAR_LIMIT_FRACTION * span  # near a limit: within band of it ...
    limited = np.flatnonzero(np.isfinite(np.asarray(chain.lower_limits)) & np.isfinite(np.asarray(chain.upper_limits))
                             & (band > NEAR_LIMIT_MARGIN))  # ... and NEAR_LIMIT_MARGIN inside it
    if limited.size == 0:
        raise ValueError("the 'hard' set needs a joint with finite limits more than "
                         f"{NEAR_LIMIT_MARGIN / NEAR_LIMIT_FRACTION:.2f} rad apart (for its near-limit goals)")

    def propose_near_limit(rng):
        q = propose_global(rng).astype(np.float64)
        joint = int(limited[rng.integers(limited.size)])
        depth = rng.uniform(NEAR_LIMIT_MARGIN, band[joint])  # how far inside the limit
        q[joint] = lower[joint] + depth if rng.random() < 0.5 else upper[joint] - depth
        return q.astype(np.float32)

    common = dict(min_distance=GLOBAL_MIN_DISTANCE, min_height=MIN_HEIGHT)
    return (
        _GoalRule("near_limit", propose_near_limit, min_manipulability=min_manipulability, **common),
        _GoalRule("low_manipulability", propose_global, min_manipulability=LOW_MANIPULABILITY_FLOOR,
                  max_manipulability=min_manipulability, **common),
        _GoalRule("large_rotation", propose_global, min_manipulability=min_manipulability,
                  min_rotation=LARGE_ROTATION, **common),
    )


def sample_goal_set(robot, name: str, count: int, seed: int, start, *,
                    scene: SceneConfig | None = None, min_manipulability: float = 0.05,
                    collision_tolerance: float | None = None, max_tries: int = 100_000) -> GoalSet:
    """The named goal set `name` (one of GOAL_SETS, see the module docstring) of `count` goals of
    `robot` (a storm_jax Robot: its chain, and its URDF for the collision checks).

    Deterministic in (name, count, seed, start, scene, min_manipulability, GOAL_SET_VERSION): one
    numpy default_rng(seed), nothing global. start [dof]: the episodes' start configuration
    (distances and rotations are measured from its end-effector pose). scene: the SceneConfig
    whose floor, table and obstacles the configurations must not penetrate (default
    SceneConfig(): the floor), nor the robot itself when its self_collision is on.
    min_manipulability: the manipulability threshold of the goals (e.g.
    `storm_jax.costs.terms.default_min_manipulability(costs)`); the "hard" set's low-manipulability goals lie below it
    (it must exceed LOW_MANIPULABILITY_FLOOR there). collision_tolerance [m]: the penetration depth
    that counts as a collision (default: the checker's, 1 mm). Raises RuntimeError when
    `max_tries` candidates do not give `count` goals.
    """
    from storm_jax.robot.robot import Robot

    if not isinstance(robot, Robot):
        raise TypeError(f"robot must be a Robot (storm_jax.load_robot), got {type(robot).__name__}")
    chain = robot.chain
    if name not in GOAL_SETS:
        raise ValueError(f"unknown goal set {name!r}: choose one of {', '.join(GOAL_SETS)}")
    count = _check_count(count)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    start = _check_start(chain, start)
    if isinstance(min_manipulability, bool) or not isinstance(min_manipulability, (int, float)) \
            or not math.isfinite(min_manipulability) or min_manipulability < 0:
        raise ValueError(f"min_manipulability must be a finite number >= 0, got {min_manipulability!r}")
    if name == "hard" and not min_manipulability > LOW_MANIPULABILITY_FLOOR:
        raise ValueError(f"the 'hard' set needs min_manipulability > {LOW_MANIPULABILITY_FLOOR} (its "
                         f"low-manipulability goals lie in [{LOW_MANIPULABILITY_FLOOR}, min_manipulability)), "
                         f"got {min_manipulability}")
    if isinstance(max_tries, bool) or not isinstance(max_tries, (int, np.integer)) or max_tries < 1:
        raise ValueError(f"max_tries must be a positive integer, got {max_tries!r}")
    from storm_jax.sim.checks import ConfigurationChecker  # imports MuJoCo: only when a set is drawn
    from storm_jax.sim.scene import SceneConfig

    scene = SceneConfig() if scene is None else scene
    if not isinstance(scene, SceneConfig):
        raise TypeError(f"scene must be a SceneConfig, got {type(scene).__name__}")
    tolerance = {} if collision_tolerance is None else dict(tolerance=collision_tolerance)
    checker = ConfigurationChecker(robot, scene, **tolerance)

    lower, upper = _joint_ranges(chain)
    if name == "local":
        local_lower, local_upper = lower + LOCAL_LIMIT_MARGIN, upper - LOCAL_LIMIT_MARGIN

        def propose_local(rng):
            offset = rng.uniform(-LOCAL_SPREAD, LOCAL_SPREAD, chain.dof)
            return np.clip(start + offset, local_lower, local_upper).astype(np.float32)

        rules = (_GoalRule("local", propose_local, LOCAL_MIN_DISTANCE, MIN_HEIGHT, min_manipulability),)
    else:
        centre, half_width = 0.5 * (lower + upper), 0.5 * GLOBAL_RANGE_FRACTION * (upper - lower)

        def propose_global(rng):
            return rng.uniform(centre - half_width, centre + half_width).astype(np.float32)

        if name == "global":
            rules = (_GoalRule("global", propose_global, GLOBAL_MIN_DISTANCE, MIN_HEIGHT, min_manipulability),)
        else:
            rules = _hard_rules(chain, lower, upper, propose_global, min_manipulability)

    goals, configurations, kinds, rejected, tries = _sample_goals(
        chain, count, np.random.default_rng(seed), start, rules, max_tries, checker, _surface_height_function(scene))
    configurations.setflags(write=False)
    return GoalSet(name=name, seed=int(seed), version=GOAL_SET_VERSION, goals=tuple(goals),
                   configurations=configurations, kinds=tuple(kinds), rejected=rejected, tries=tries)
