"""Control-quality benchmark: goal sets x plants, with "held to the end of the episode" as success.

Goal sets (`storm_jax.bench.goals.sample_goal_set`, collision-free goal configurations, versioned):
local (near the start), global (the whole workspace), hard (near joint limits, low manipulability,
> 120 degree rotations). Plants: the kinematic model itself, the kinematic model with execution
and sensing errors (velocity gain 0.95 / 1.05, one control period of latency, 0.01 rad/s velocity
noise, accelerations not measured), and the MJX physics plant. Every run prints one table row per
(set, plant) and writes DIR/results.json (summaries, the rejected-goal counts, per-episode records,
the full configuration).

    python experiments/benchmark.py                                   # every set x plant, 32 goals each
    python experiments/benchmark.py --sets local --plants kinematic mjx --episodes 16 --seed 9001
    python experiments/benchmark.py --episodes 4 --particles 64 --horizon 15 --duration 1   # smoke size
    python experiments/benchmark.py --robot ur5e --sets local global --plants kinematic mjx --episodes 16
    python experiments/benchmark.py --controller resolved_rate --sets local --plants kinematic mjx   # a baseline
    python experiments/benchmark.py --controller osc --gains position_stiffness=100 position_damping=20

--controller picks what runs the goals: the MPC (default), or one of the operational-space
baselines of storm_jax.baselines (resolved_rate: damped-least-squares velocity control; osc:
operational-space control with the MJX mass matrix), on the same goal sets, IK postures, plants and
closed loop. --gains NAME=VALUE sets a baseline's gains (ResolvedRateGains / OSCGains fields);
the MPC's size flags do not apply to them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from common import GOAL_SET_NAMES, add_mpc_arguments

PREVIOUS_DEFAULTS = dict(iterations=1, feedback_position=1.0, feedback_velocity=1.0, brake_times=(),
                         covariance_floor=0.005, noise_scales=())
DEFAULT_MIN_MANIPULABILITY = 0.05  # when the cost set has no manipulability term
CONTROLLERS = ("mpc", "resolved_rate", "osc")

# name: (velocity gain of the kinematic plant, or None for MJX; LoopConfig fields)
PLANTS = {
    "kinematic": (1.0, {}),
    "gain_0.95": (0.95, {}),
    "gain_1.05": (1.05, {}),
    "latency_1": (1.0, {"latency_steps": 1}),
    "velocity_noise_0.01": (1.0, {"velocity_noise": 0.01}),
    "no_acceleration": (1.0, {"acceleration_estimate": "zero"}),
    "mjx": (None, {}),
}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robot", default="franka_panda",
                        help="a shipped robot name or a robot folder / .json (default franka_panda); it needs a "
                             "'start' configuration, and plant gains for mjx")
    parser.add_argument("--sets", nargs="+", default=list(GOAL_SET_NAMES), choices=GOAL_SET_NAMES, help="goal sets")
    parser.add_argument("--plants", nargs="+", default=list(PLANTS), choices=list(PLANTS), help="plants")
    parser.add_argument("--episodes", type=int, default=32, help="goals per set (default 32)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the goal sets and the controllers' keys (default 0; 9001 is the held-out seed)")
    parser.add_argument("--duration", type=float, default=4.0, help="simulated seconds per episode (default 4)")
    add_mpc_arguments(parser)
    parser.add_argument("--preset", choices=("default", "previous"), default="default",
                        help="controller settings: MPCConfig's defaults, or 'previous': the defaults before the "
                             "control-quality changes (1 iteration, plan from the measured state, no brake particles, "
                             "covariance floor 0.005, one noise scale, stop cost at 1 rad/s^2)")
    parser.add_argument("--posture", choices=("ik", "none"), default=None,
                        help="goal postures: 'ik' (default; the IK solution nearest to the start, make_goal's "
                             "posture_near) or 'none' (no posture; the default with --preset previous)")
    parser.add_argument("--controller", choices=CONTROLLERS, default="mpc",
                        help="mpc (default), or a baseline of storm_jax.baselines: resolved_rate, osc")
    parser.add_argument("--gains", nargs="+", default=[], metavar="NAME=VALUE",
                        help="a baseline's gains (fields of ResolvedRateGains / OSCGains; default: its config's)")
    parser.add_argument("--chunk-size", type=int, default=16, help="worlds per call of the compiled loop")
    parser.add_argument("--output", type=Path, default=Path("results/benchmark"), help="folder for results.json")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    for name in ("episodes", "chunk_size", "particles", "horizon", "iterations"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if not args.duration > 0:
        parser.error("--duration must be > 0")
    if args.controller != "mpc":
        mpc_only = [flag for flag, value in (("--particles", args.particles), ("--horizon", args.horizon),
                                             ("--iterations", args.iterations), ("--refine-steps", args.refine_steps),
                                             ("--offset-gain", args.offset_gain))
                    if value is not None] + (["--preset previous"] if args.preset == "previous" else [])
        if mpc_only:
            parser.error(f"{', '.join(mpc_only)}: MPC settings, not for --controller {args.controller}")
    elif args.gains:
        parser.error("--gains is for the baselines (--controller resolved_rate / osc); the MPC's weights are "
                     "its task's")
    try:
        args.gains = parse_gains(args.gains)
    except ValueError as error:
        parser.error(str(error))
    return args


def parse_gains(items) -> dict:
    """{name: float} of NAME=VALUE strings (the names are checked by the baseline's config)."""
    gains = {}
    for item in items:
        name, _, value = item.partition("=")
        try:
            gains[name] = float(value)
        except ValueError:
            raise ValueError(f"--gains takes NAME=VALUE with a number, got {item!r}") from None
    return gains


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.goals import sample_goal_set  # noqa: E402
from storm_jax.bench.runner import config_record, format_table, mpc_overrides, run_metadata, write_json  # noqa: E402
from storm_jax.costs.terms import default_min_manipulability  # noqa: E402


def make_baseline_config(name: str, gains: dict):
    """The baseline's config with its default gains updated by `gains` (checked there)."""
    config = sj.ResolvedRateConfig() if name == "resolved_rate" else sj.OSCConfig()
    return config.replace(gains=config.gains.replace(**gains)) if gains else config


def make_controller(name: str, robot, mpc_config, task, baseline_config, plant):
    """The controller for one plant: the MPC (the same for every plant), or a baseline (the OSC
    reads M(q) from an MJX plant's model; on a kinematic plant from the robot's default scene)."""
    from storm_jax import sim

    if name == "mpc":
        return sj.make_mpc(robot, mpc_config, task)
    if name == "resolved_rate":
        return sj.make_resolved_rate(robot, baseline_config, task)
    model = plant if isinstance(plant, sim.MjxPlant) else sim.make_plant(robot, baseline_config.control_dt)
    return sj.make_osc(robot, sim.mass_matrix_function(model), baseline_config, task)


def make_plant(name: str, robot, control_dt: float):
    from storm_jax import sim

    gain, _ = PLANTS[name]
    return sim.make_plant(robot, control_dt) if gain is None else sim.make_kinematic_plant(robot.chain, control_dt, gain)


def episode_records(metrics: dict, goal_set) -> list[dict]:
    def number(value):
        value = float(value)
        return value if np.isfinite(value) else None

    return [
        {
            "kind": goal_set.kinds[i],
            "goal_configuration": goal_set.configurations[i].tolist(),
            "held_to_end": bool(metrics["held_to_end"][i]),
            "reached": bool(metrics["reached"][i]),
            "time_to_reach_s": number(metrics["time_to_reach"][i]),
            "settling_time_s": number(metrics["settling_time"][i]),
            "overshoot_m": number(metrics["overshoot"][i]),
            "final_position_error_m": float(metrics["final_position_error"][i]),
            "final_orientation_error_rad": float(metrics["final_orientation_error"][i]),
            "joint_limit_violation_rad": float(metrics["joint_limit_violation"][i]),
            "jerk_rms_rad_s3": number(metrics["jerk_rms"][i]),
            "ee_path_length_m": float(metrics["ee_path_length"][i]),
            "contact_steps": int(metrics["contact_steps"][i]),
            "max_self_penetration_m": float(metrics["max_self_penetration"][i]),
            "max_scene_penetration_m": float(metrics["max_scene_penetration"][i]),
        }
        for i in range(len(goal_set.goals))
    ]


def main(argv=None) -> int:
    args = parse_args(argv)
    started = time.perf_counter()
    from storm_jax import sim
    from storm_jax.sim.episodes import run_episodes

    robot = sj.load_robot(args.robot)
    chain, start = robot.chain, robot.configuration("start")
    print(f"robot {robot.name}: {robot.dof} joints, end effector {robot.end_effector_link}", flush=True)
    overrides = mpc_overrides(args)
    task = sj.ReachTask()
    if args.preset == "previous":
        task = sj.ReachTask(costs=tuple(sj.StopCost(max_acceleration=1.0) if isinstance(term, sj.StopCost) else term
                                        for term in sj.storm_reacher_costs()))
        overrides = dict(PREVIOUS_DEFAULTS, **overrides)
    config = sj.MPCConfig(**overrides)
    baseline_config = None if args.controller == "mpc" else make_baseline_config(args.controller, args.gains)
    control_dt = config.control_dt if baseline_config is None else baseline_config.control_dt
    steps = int(round(args.duration / control_dt))
    # goals above the manipulability cost's threshold (below it that cost pulls away from them); the
    # hard set's low-manipulability goals lie below it
    threshold = default_min_manipulability(task.costs, robot) or DEFAULT_MIN_MANIPULABILITY * robot.manipulability_scale
    goal_sets = {name: sample_goal_set(robot, name, args.episodes, args.seed, start, min_manipulability=threshold)
                 for name in args.sets}
    posture = args.posture or ("none" if args.preset == "previous" else "ik")
    goals = {name: list(goal_set.goals) if posture == "none" else sj.ik_postures(robot, goal_set.goals, start, args.seed)
             for name, goal_set in goal_sets.items()}
    for name, goal_set in goal_sets.items():
        rejected = ", ".join(f"{reason} {n}" for reason, n in goal_set.rejected.items() if n)
        print(f"goal set {name} (v{goal_set.version}, seed {args.seed}): {len(goal_set.goals)} goals from "
              f"{goal_set.tries} candidates; rejected: {rejected or 'none'}", flush=True)

    starts = np.repeat(start[None], args.episodes, axis=0)
    rows, runs = [], []
    print(f"controller: {args.controller}", flush=True)
    for plant_name in args.plants:
        plant = make_plant(plant_name, robot, control_dt)
        controller = make_controller(args.controller, robot, config, task, baseline_config, plant)
        loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=steps, **PLANTS[plant_name][1]))
        torque_limits = plant.torque_limits if isinstance(plant, sim.MjxPlant) else None
        for set_name, goal_set in goal_sets.items():
            began = time.perf_counter()
            log = run_episodes(loop, starts, goals[set_name], args.seed, chunk_size=args.chunk_size,
                               progress=not args.no_progress)
            metrics = sim.episode_metrics(log, chain, torque_limits=torque_limits)
            summary = sim.summarize(metrics)
            seconds = time.perf_counter() - began
            rows.append(dict(controller=args.controller, set=set_name, plant=plant_name, preset=args.preset, posture=posture, held=f"{summary['success_rate']:.1%}",
                             reached=f"{summary['reach_rate']:.1%}", ttr=summary["median_time_to_reach"],
                             settle=summary["median_settling_time"], final_mm=1000 * summary["median_final_position_error"],
                             p95_mm=1000 * summary["p95_final_position_error"],
                             overshoot_mm=1000 * summary["max_overshoot"] if np.isfinite(summary["max_overshoot"]) else np.nan,
                             limit=summary["max_joint_limit_violation"],
                             self_mm=1000 * summary["max_self_penetration"],
                             scene_mm=1000 * summary["max_scene_penetration"], jerk=summary["median_jerk_rms"],
                             path_m=summary["median_ee_path_length"],
                             contact_episodes=int((metrics["contact_steps"] > 0).sum()), wall_s=seconds))
            runs.append({"controller": args.controller, "set": set_name, "plant": plant_name, "preset": args.preset, "posture": posture, "summary": summary, "wall_time_s": seconds,
                         "episodes": episode_records(metrics, goal_set)})
            print(f"{set_name} x {plant_name}: held {summary['success_rate']:.1%}, reached "
                  f"{summary['reach_rate']:.1%}, median time to reach {summary['median_time_to_reach']:.2f} s "
                  f"({seconds:.0f} s)", flush=True)

    columns = [("controller", "controller", "s"), ("set", "set", "s"), ("plant", "plant", "s"), ("preset", "settings", "s"), ("posture", "posture", "s"), ("held", "held to end", "s"),
               ("reached", "reached", "s"), ("ttr", "median time to reach [s]", ".2f"),
               ("settle", "median settling [s]", ".2f"), ("final_mm", "median final error [mm]", ".1f"),
               ("p95_mm", "p95 final error [mm]", ".1f"), ("overshoot_mm", "max overshoot [mm]", ".1f"),
               ("limit", "max joint-limit violation [rad]", ".4f"), ("self_mm", "max self penetration [mm]", ".1f"),
               ("scene_mm", "max floor/table penetration [mm]", ".1f"), ("jerk", "median RMS jerk [rad/s^3]", ".1f"),
               ("path_m", "median EE path [m]", ".3f"), ("contact_episodes", "episodes with contact", "d")]
    print(format_table(rows, columns))

    results = {
        "metadata": run_metadata(),
        "robot": robot.name,
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "controller": args.controller,
        # the MPC's config only where it ran; a baseline's config (with its gains) otherwise
        "mpc": config_record(config) if baseline_config is None else None,
        "baseline": None if baseline_config is None else config_record(baseline_config),
        "task": config_record(task),
        "goal_sets": {name: {"version": s.version, "seed": s.seed, "count": len(s.goals), "tries": s.tries,
                             "rejected": s.rejected} for name, s in goal_sets.items()},
        "runs": runs,
        "wall_time_s": time.perf_counter() - started,
    }
    args.output.mkdir(parents=True, exist_ok=True)
    write_json(args.output / "results.json", results)
    print(f"wrote {args.output / 'results.json'} ({results['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
