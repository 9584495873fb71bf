"""The MPC and the operational-space baselines on the same goals, plants and closed loop (the
controllers-comparison notebook).

    problem = goal_set_problem("global", num_episodes=16, seed=0)
    builders = controller_builders(problem.robot, sj.MPCConfig())
    rows, metrics = compare_controllers(builders, problem, plants=("mjx", "kinematic"), duration=4.0)

Each (controller, plant) compiles its own closed loop (on a 2-core CPU ~20-25 s for an MJX loop,
a few seconds for a kinematic one, with XLA_FLAGS=--xla_cpu_use_fusion_emitters=false set before
JAX starts).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from storm_jax.ablations.panda import PandaReachingProblem, run_problem
from storm_jax.robot.robot import Robot, load_robot

__all__ = ["PLANT_NAMES", "compare_controllers", "controller_builders", "goal_set_problem"]

PLANT_NAMES = ("mjx", "kinematic")


def goal_set_problem(name: str = "global", num_episodes: int = 16, seed: int = 0) -> PandaReachingProblem:
    """The benchmark's goal set `name` (storm_jax.bench.goals.sample_goal_set: local, global, hard) from the
    Panda's start, each goal with its IK posture nearest to the start, as experiments/benchmark.py
    builds them."""
    from storm_jax.bench.goals import sample_goal_set
    from storm_jax.costs.terms import default_min_manipulability
    from storm_jax.tasks.reach import ReachTask, ik_postures

    robot = load_robot("franka_panda")
    start = robot.configuration("start")
    goal_set = sample_goal_set(robot, name, num_episodes, seed, start,
                               min_manipulability=default_min_manipulability(ReachTask().costs))
    goals = ik_postures(robot, goal_set.goals, start, seed)
    return PandaReachingProblem(robot, start, np.repeat(start[None], num_episodes, 0), goals, seed)


def controller_builders(robot: Robot, mpc_config=None, resolved_rate_config=None, osc_config=None) -> dict:
    """{name: plant -> controller} for the MPC (MPCConfig() unless given, the default ReachTask),
    resolved rate and OSC (their default configs unless given; the OSC reads M(q) from an MJX
    plant's model, on a kinematic plant from the robot's default scene's)."""
    from storm_jax.baselines import OSCConfig, ResolvedRateConfig, make_osc, make_resolved_rate
    from storm_jax.config import MPCConfig
    from storm_jax.controller import make_mpc
    from storm_jax.tasks.reach import ReachTask

    def osc(plant):
        from storm_jax.sim import MjxPlant, make_plant, mass_matrix_function

        config = osc_config or OSCConfig()
        model = plant if isinstance(plant, MjxPlant) else make_plant(robot, config.control_dt)
        return make_osc(robot, mass_matrix_function(model), config)

    return {
        "MPC": lambda plant: make_mpc(robot, mpc_config or MPCConfig(), ReachTask()),
        "resolved rate": lambda plant: make_resolved_rate(robot, resolved_rate_config or ResolvedRateConfig()),
        "OSC": osc,
    }


def compare_controllers(builders: dict[str, Callable], problem: PandaReachingProblem,
                        plants: tuple[str, ...] = PLANT_NAMES, duration: float = 4.0, control_dt: float = 0.02,
                        chunk_size: int | None = None) -> tuple[list[dict], dict]:
    """Runs every {name: plant -> controller} on the problem's goals on each plant ("mjx": the MJX
    physics plant, "kinematic": the controllers' own model), same PRNG seeds; every controller runs
    at `control_dt` (the loop checks it).

    Returns (rows, metrics): one row per (controller, plant) (success = held to the end; median
    time to reach of the episodes that reached; median end-effector path length; median RMS jerk
    [rad/s^3]; the largest joint position / velocity limit violations; episodes with any
    penetrating contact and the deepest penetration; median final position error; wall time with
    the compile) and {(name, plant): storm_jax.sim.episode_metrics(...)} for plots.
    """
    from storm_jax.sim import LoopConfig, make_closed_loop, make_kinematic_plant, make_plant

    unknown = [name for name in plants if name not in PLANT_NAMES]
    if unknown:
        raise ValueError(f"unknown plant(s) {unknown}: choose from {PLANT_NAMES}")
    rows, all_metrics = [], {}
    for plant_name in plants:
        plant = (make_plant(problem.robot, control_dt) if plant_name == "mjx"
                 else make_kinematic_plant(problem.robot.chain, control_dt))
        for name, build in builders.items():
            started = time.perf_counter()
            controller = build(plant)
            steps = int(round(duration / controller.config.control_dt))
            loop = make_closed_loop(controller, plant, LoopConfig(num_steps=steps))
            metrics, columns = run_problem(loop, problem, chunk_size)
            all_metrics[(name, plant_name)] = metrics
            depth = np.maximum(metrics["max_self_penetration"], metrics["max_scene_penetration"])
            rows.append(dict(controller=name, plant=plant_name, **columns,
                             median_ee_path_length_m=float(np.median(metrics["ee_path_length"])),
                             episodes_with_contact=int((metrics["contact_steps"] > 0).sum()),
                             max_penetration_mm=1000 * float(depth.max()), wall_time_s=time.perf_counter() - started))
    return rows, all_metrics
