"""Reaching benchmark on the MJX plant: the README's main demo.

Samples N reachable goal poses (the "local" goal set: FK of random collision-free, in-limit
configurations near the start, seeded, away from the start), runs them all through the MPC + MJX
closed loop, prints a summary table and writes DIR/results.json, DIR/errors.png and, with --rerun,
DIR/episodes.rrd. Success is "held to the end": within 1 cm / 0.05 rad from the first time the goal
is reached (and held 0.2 s) to the end of the episode.

    python experiments/reach.py                       # 32 goals, the default controller
    python experiments/reach.py --episodes 4 --particles 64 --horizon 15 --duration 1 --rerun

Run time of the default run on a 2-core CPU (compile included): 107 s measured 2026-12-15 in a
fresh-clone CI run, 206 s with a benchmark running beside it. The compile is reported while it runs
("compiling ... N s"), then a bar over the episodes. In errors.png green is held to the end, orange
reached and then left again, red never reached.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common import GOAL_SET_NAMES, add_mpc_arguments


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=32, help="number of goals, one episode each (default 32)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the goals and of the controllers' PRNG keys")
    parser.add_argument("--output", type=Path, default=Path("results/reach"), help="folder for the result files")
    parser.add_argument("--duration", type=float, default=4.0, help="simulated seconds per episode (default 4)")
    add_mpc_arguments(parser)
    parser.add_argument("--no-ik-posture", action="store_true",
                        help="goals without the IK posture (make_goal's posture_near): the posture term is then off")
    parser.add_argument("--goal-set", default="local", choices=GOAL_SET_NAMES,
                        help="which goal set (storm_jax.bench.goals.sample_goal_set; default local: the start plus "
                             "U[-1, 1] rad per joint)")
    parser.add_argument("--min-manipulability", type=float, default=None,
                        help="keep goals whose configuration has sqrt(det(J J^T)) at least this (default: the "
                             "manipulability cost's threshold, 0.05: below it that cost pulls away from the goal)")
    parser.add_argument("--chunk-size", type=int, default=8,
                        help="worlds per call of the compiled loop (the progress bar advances per chunk)")
    parser.add_argument("--rerun", action="store_true", help="also write DIR/episodes.rrd (rerun recording)")
    parser.add_argument("--rerun-episodes", type=int, nargs="+", default=[0, 1],
                        help="which episodes the recording shows (default 0 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    for name in ("episodes", "particles", "horizon", "iterations", "chunk_size"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if not args.duration > 0:
        parser.error("--duration must be > 0")
    bad = [i for i in args.rerun_episodes if not 0 <= i < args.episodes]
    if bad:
        parser.error(f"--rerun-episodes {bad} out of range for {args.episodes} episodes")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.goals import sample_goal_set  # noqa: E402
from storm_jax.bench.runner import config_record, panda_controller  # noqa: E402
from storm_jax.costs.terms import default_min_manipulability  # noqa: E402


# Held to the end is the success; a goal reached and then left again (drifted out of tolerance) is not.
OUTCOME_COLOURS = {"held to the end": "tab:green", "reached, then left": "tab:orange", "never reached": "tab:red"}


def outcome_of(metrics: dict, episode: int) -> str:
    if metrics["success"][episode]:
        return "held to the end"
    return "reached, then left" if metrics["reached"][episode] else "never reached"


def plot_errors(path: Path, metrics: dict, control_dt: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    position = metrics["position_error"]
    orientation = metrics["orientation_error"]
    time_axis = (np.arange(position.shape[1]) + 1) * control_dt
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i in range(position.shape[0]):
        colour = OUTCOME_COLOURS[outcome_of(metrics, i)]
        top.plot(time_axis, 100 * position[i], color=colour, alpha=0.5, lw=1)
        bottom.plot(time_axis, orientation[i], color=colour, alpha=0.5, lw=1)
    top.axhline(1.0, color="k", ls="--", lw=0.8, label="tolerance (1 cm, 0.05 rad)")
    bottom.axhline(0.05, color="k", ls="--", lw=0.8)
    outcomes = [outcome_of(metrics, i) for i in range(position.shape[0])]
    for outcome, colour in OUTCOME_COLOURS.items():  # a legend entry for every outcome, with its count
        top.plot([], [], color=colour, label=f"{outcome} ({outcomes.count(outcome)})")
    top.legend(fontsize=7, loc="upper right")
    top.set(yscale="log", ylabel="position error [cm]", title="MPC on the MJX plant, one line per episode")
    bottom.set(yscale="log", ylabel="orientation error [rad]", xlabel="time [s]")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> int:
    args = parse_args(argv)
    started = time.perf_counter()
    robot, chain, start, config, controller = panda_controller(args, sj.ReachTask())
    if args.min_manipulability is None:
        args.min_manipulability = default_min_manipulability(controller.task.costs)
    goal_set = sample_goal_set(robot, args.goal_set, args.episodes, args.seed, start,
                               min_manipulability=args.min_manipulability)
    goals, goal_configurations = list(goal_set.goals), goal_set.configurations
    if not args.no_ik_posture:  # what a user's make_goal(..., posture_near=current joints) does
        goals = sj.ik_postures(robot, goals, start, args.seed)

    from storm_jax.sim import LoopConfig, episode_metrics, make_closed_loop, make_plant, summarize
    from storm_jax.sim.episodes import run_episodes

    plant = make_plant(robot, config.control_dt)
    steps = int(round(args.duration / config.control_dt))
    loop = make_closed_loop(controller, plant, LoopConfig(num_steps=steps, log_top_paths=args.rerun))
    starts = np.repeat(start[None], args.episodes, axis=0)
    print(f"{args.episodes} episodes of {args.duration:g} s ({steps} control steps at {config.control_dt} s), "
          f"{config.num_particles} particles x {config.horizon} steps, {config.iterations} iteration(s), "
          f"devices: {', '.join(str(d) for d in jax.devices())}", flush=True)
    log = run_episodes(loop, starts, goals, args.seed, chunk_size=args.chunk_size, progress=not args.no_progress)
    metrics = episode_metrics(log, chain, torque_limits=plant.torque_limits)
    summary = summarize(metrics)
    elapsed = time.perf_counter() - started

    args.output.mkdir(parents=True, exist_ok=True)
    results = {
        "success_rate": summary["success_rate"],  # held to the end of the episode
        "reach_rate": summary["reach_rate"],  # reached (and held 0.2 s) at some point
        "num_left_after_reach": summary["num_left_after_reach"],
        "median_settling_time_s": summary["median_settling_time"],
        "median_final_position_error_m": summary["median_final_position_error"],
        "p95_final_position_error_m": summary["p95_final_position_error"],
        "median_final_orientation_error_rad": summary["median_final_orientation_error"],
        "median_time_to_reach_s": summary["median_time_to_reach"],
        "max_joint_limit_violation_rad": summary["max_joint_limit_violation"],
        "max_velocity_limit_violation_rad_s": summary["max_velocity_limit_violation"],
        "max_penetration_m": max(summary["max_self_penetration"], summary["max_scene_penetration"]),
        "max_self_penetration_m": summary["max_self_penetration"],  # robot sphere into robot sphere
        "max_floor_penetration_m": summary["max_scene_penetration"],  # robot into the floor (no obstacles here)
        "max_tracking_error_rad": summary["max_tracking_error"],
        "median_jerk_rms_rad_s3": summary["median_jerk_rms"],
        "wall_time_s": elapsed,
        "config": {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                   "mpc": config_record(config), "task": config_record(controller.task),
                   "loop": config_record(loop.config),
                   "scene": config_record(plant.scene), "tracking": config_record(plant.tracking),
                   "start_configuration": start.tolist(), "jax_version": jax.__version__,
                   "goal_set": {"name": goal_set.name, "version": goal_set.version, "tries": goal_set.tries,
                                "rejected": goal_set.rejected},
                   "devices": [str(d) for d in jax.devices()]},
        "episodes": [
            {
                "goal_position": np.asarray(goal.position).tolist(),
                "goal_quaternion": np.asarray(goal.quaternion).tolist(),
                "goal_configuration": goal_configurations[i].tolist(),
                "success": bool(metrics["success"][i]),
                "reached": bool(metrics["reached"][i]),
                "time_to_reach_s": float(metrics["time_to_reach"][i]) if metrics["reached"][i] else None,
                "settling_time_s": float(metrics["settling_time"][i]) if metrics["success"][i] else None,
                "final_position_error_m": float(metrics["final_position_error"][i]),
                "final_orientation_error_rad": float(metrics["final_orientation_error"][i]),
                "joint_limit_violation_rad": float(metrics["joint_limit_violation"][i]),
                "velocity_limit_violation_rad_s": float(metrics["velocity_limit_violation"][i]),
                "max_penetration_m": float(max(metrics["max_self_penetration"][i], metrics["max_scene_penetration"][i])),
                "contact_steps": int(metrics["contact_steps"][i]),
                "jerk_rms_rad_s3": float(metrics["jerk_rms"][i]),
                "tracking_error_max_rad": float(metrics["tracking_error_max"][i]),
            }
            for i, goal in enumerate(goals)
        ],
    }
    (args.output / "results.json").write_text(json.dumps(results, indent=1))
    plot_errors(args.output / "errors.png", metrics, config.control_dt)
    if args.rerun:
        from storm_jax.robot.spheres import load_spheres
        from storm_jax.viz.rerun_log import record_episodes

        spheres = load_spheres(chain, sj.robot_file("franka_panda", "collision_spheres.json"))
        chosen = [dict(joint_positions=log.joint_positions[i], goal_position=log.goal_positions[i, -1],
                       goal_quaternion=log.goal_quaternions[i, -1], top_ee_paths=log.top_ee_paths[i])
                  for i in args.rerun_episodes]
        record_episodes(args.output / "episodes.rrd", chain, spheres, chosen, config.control_dt)

    rows = [
        ("held to the end (success)", f"{100 * results['success_rate']:.0f} % of {args.episodes}"),
        ("reached at some point", f"{100 * results['reach_rate']:.0f} % ({results['num_left_after_reach']} left again)"),
        ("final position error, median / p95", f"{100 * results['median_final_position_error_m']:.2f} / "
                                               f"{100 * results['p95_final_position_error_m']:.2f} cm"),
        ("final orientation error, median", f"{results['median_final_orientation_error_rad']:.3f} rad"),
        ("time to reach, median (reached)", f"{results['median_time_to_reach_s']:.2f} s"),
        ("joint limit violation, max", f"{results['max_joint_limit_violation_rad']:.4f} rad"),
        ("velocity limit violation, max", f"{results['max_velocity_limit_violation_rad_s']:.4f} rad/s"),
        ("self-contact penetration, max (robot into itself)", f"{1000 * results['max_self_penetration_m']:.1f} mm"),
        ("floor penetration, max (the scene has no obstacles)", f"{1000 * results['max_floor_penetration_m']:.1f} mm"),
        ("joint tracking error, max |commanded - measured q|", f"{results['max_tracking_error_rad']:.4f} rad"),
        ("wall time (compile included)", f"{elapsed:.0f} s"),
    ]
    width = max(len(name) for name, _ in rows)
    print("\n".join(f"{name:<{width}}  {value}" for name, value in rows))
    print(f"wrote {args.output / 'results.json'}, {args.output / 'errors.png'} (green: held to the end, orange: "
          "reached then left, red: never reached)"
          + (f", {args.output / 'episodes.rrd'} (open it with: rerun {args.output / 'episodes.rrd'})" if args.rerun else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
