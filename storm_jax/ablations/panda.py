"""The Panda reaching benchmark on the MJX plant (as experiments/reach.py), for comparing configs.

    problem = panda_reaching_problem(num_episodes=16, seed=0)
    rows, metrics = compare_panda_configs({"default": MPCConfig(), "scalar": MPCConfig(covariance_type="scalar"),
                                           "no stop": (MPCConfig(), without_cost(ReachTask(), "stop"))},
                                          problem, duration=4.0)

Every distinct (MPCConfig, task) compiles its own MJX closed loop (~20-25 s on a 2-core CPU, with
XLA_FLAGS=--xla_cpu_use_fusion_emitters=false set before JAX starts).
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import numpy as np

from storm_jax.robot.robot import Robot, load_robot
from storm_jax.controller import make_mpc
from storm_jax.tasks import ReachTask, Task

__all__ = ["PandaReachingProblem", "compare_panda_configs", "panda_reaching_problem", "without_cost"]


class PandaReachingProblem(NamedTuple):
    """The same goals for every config: the robot, start configuration [7], starts [E, 7], E goals."""

    robot: Robot
    start: np.ndarray
    starts: np.ndarray
    goals: list
    seed: int


def panda_reaching_problem(num_episodes: int = 16, seed: int = 0, spread: float = 1.0) -> PandaReachingProblem:
    """`num_episodes` reachable goals from the Panda's start configuration (storm_jax.bench.goals), each
    with its IK posture nearest to the start (what make_goal's posture_near gives a user)."""
    from storm_jax.bench.goals import sample_reaching_goals
    from storm_jax.tasks.reach import ik_postures

    robot = load_robot("franka_panda")
    start = robot.configuration("start")
    goals, _ = sample_reaching_goals(robot.chain, num_episodes, seed, start, spread=spread)
    goals = ik_postures(robot, goals, start, seed)
    return PandaReachingProblem(robot, start, np.repeat(start[None], num_episodes, 0), goals, seed)


def without_cost(task: Task, name: str) -> Task:
    """The task with the cost term called `name` removed (e.g. "stop", "manipulability")."""
    names = [term.name for term in task.costs]
    if name not in names:
        raise ValueError(f"no cost term {name!r} in the task; terms: {', '.join(names)}")
    return dataclasses.replace(task, costs=tuple(term for term in task.costs if term.name != name))


def run_problem(loop, problem: PandaReachingProblem, chunk_size: int | None = None) -> tuple[dict, dict]:
    """Runs `loop` on the problem's goals (its seed's PRNG keys) and returns (metrics, columns):
    storm_jax.sim.episode_metrics of the log and the table columns every comparison shares (success =
    held to the end, median time to reach of the episodes that reached, median RMS jerk [rad/s^3],
    the largest joint position / velocity limit violations, median final position error)."""
    from storm_jax.sim import episode_metrics, summarize
    from storm_jax.sim.episodes import run_episodes

    log = run_episodes(loop, problem.starts, problem.goals, problem.seed, chunk_size=chunk_size)
    metrics = episode_metrics(log, problem.robot.chain)
    summary = summarize(metrics)
    columns = dict(
        success_rate=summary["success_rate"],
        median_time_to_reach_s=summary["median_time_to_reach"],
        median_jerk_rms=summary["median_jerk_rms"],
        max_joint_limit_violation_rad=summary["max_joint_limit_violation"],
        max_velocity_limit_violation_rad_s=summary["max_velocity_limit_violation"],
        median_final_position_error_cm=100 * summary["median_final_position_error"],
    )
    return metrics, columns


def compare_panda_configs(variants: dict, problem: PandaReachingProblem, duration: float = 4.0,
                          chunk_size: int | None = None) -> tuple[list[dict], dict]:
    """Runs every {name: MPCConfig or (MPCConfig, Task)} on the problem's goals in the MJX closed loop
    (same PRNG seeds; the task defaults to ReachTask()).

    Returns (rows, metrics): one row per variant (success rate, median time to reach of the
    episodes that reached, median RMS jerk [rad/s^3], the largest joint position / velocity limit
    violations and how many episodes had any, median final position error, wall time including
    the compile) and {name: storm_jax.sim.episode_metrics(...)} for plots.
    """
    from storm_jax.sim import LoopConfig, make_closed_loop, make_plant

    plants, rows, all_metrics = {}, [], {}
    for name, variant in variants.items():
        config, task = variant if isinstance(variant, tuple) else (variant, ReachTask())
        started = time.perf_counter()
        if config.control_dt not in plants:
            plants[config.control_dt] = make_plant(problem.robot, config.control_dt)
        plant = plants[config.control_dt]
        steps = int(round(duration / config.control_dt))
        loop = make_closed_loop(make_mpc(problem.robot, config, task), plant, LoopConfig(num_steps=steps))
        metrics, columns = run_problem(loop, problem, chunk_size)
        all_metrics[name] = metrics
        over_limits = (metrics["joint_limit_violation"] > 0) | (metrics["velocity_limit_violation"] > 0)
        rows.append(dict(variant=name, **columns, episodes_over_limits=int(over_limits.sum()),
                         wall_time_s=time.perf_counter() - started))
    return rows, all_metrics
