"""Reaching goals for experiments and tests: poses the robot can reach, by construction."""

from __future__ import annotations

import jax
import numpy as np

from storm_jax.controller import Goal, make_goal
from storm_jax.geometry import matrix_to_quaternion
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.kinematics import link_pose, pose_and_jacobian


def sample_reaching_goals(chain: KinematicChain, count: int, seed: int, start, *, spread: float = 1.0,
                          limit_margin: float = 0.15, min_distance: float = 0.1, min_height: float = 0.05,
                          min_manipulability: float = 0.0, max_tries: int = 100_000):
    """`count` goal poses from FK of random in-limit configurations (numpy rng `seed`).

    Each configuration is the start plus a uniform offset in [-spread, spread] per joint, clipped
    to the joint limits shrunk by `limit_margin` [rad]; it is kept when its end-effector lies at
    least `min_distance` [m] from the start's, above `min_height` [m], and (optionally) the
    manipulability sqrt(det(J J^T)) there is at least `min_manipulability`.
    Returns (goals: list[Goal], configurations [count, dof]).
    """
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    start = np.asarray(start, np.float32)
    if start.shape != (chain.dof,):
        raise ValueError(f"start must have shape ({chain.dof},), got {start.shape}")
    lower = np.asarray(chain.lower_limits, np.float64)
    upper = np.asarray(chain.upper_limits, np.float64)
    lower = np.where(np.isfinite(lower), lower + limit_margin, -np.pi)
    upper = np.where(np.isfinite(upper), upper - limit_margin, np.pi)
    pose = jax.jit(lambda q: pose_and_jacobian(chain, q))
    start_position = np.asarray(link_pose(chain, start)[0])
    rng = np.random.default_rng(seed)
    goals, configurations = [], []
    for _ in range(max_tries):
        q = np.clip(start + rng.uniform(-spread, spread, chain.dof), lower, upper).astype(np.float32)
        position, rotation, jac = (np.asarray(x, np.float64) for x in pose(q))
        if np.linalg.norm(position - start_position) < min_distance or position[2] < min_height:
            continue
        if min_manipulability > 0:
            gram = jac @ jac.T if chain.dof >= 6 else jac.T @ jac
            if np.sqrt(max(np.linalg.det(gram), 0.0)) < min_manipulability:
                continue
        quaternion = np.asarray(matrix_to_quaternion(rotation.astype(np.float32)), np.float64)
        goals.append(make_goal(chain, position, quaternion / np.linalg.norm(quaternion)))
        configurations.append(q)
        if len(goals) == count:
            return goals, np.stack(configurations)
    raise RuntimeError(f"found only {len(goals)} of {count} goals in {max_tries} tries: relax the constraints")


def default_min_manipulability(costs) -> float:
    """The threshold of the active manipulability cost in `costs` (0 if none).

    Below it that cost pulls the arm away from the goal configuration, so benchmarks sample goals
    above it.
    """
    from storm_jax.costs.terms import ManipulabilityCost

    thresholds = [term.threshold for term in costs if isinstance(term, ManipulabilityCost) and term.active]
    return thresholds[0] if thresholds else 0.0


def goal_list(goals: Goal | list) -> list:
    return goals if isinstance(goals, list) else [jax.tree.map(lambda x, i=i: x[i], goals)
                                                  for i in range(np.shape(goals.position)[0])]
