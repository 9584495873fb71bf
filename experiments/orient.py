"""An orientation constraint while the position target moves (the paper's cup held upright), MJX plant.

Each episode visits 4 waypoints 10-20 cm around the start (a new one every `--dwell` s). Seven cost
settings (`--settings`), one compiled loop (runtime weights): the goal orientation (the start's) on
or off, at the reacher's weight 25 or raised to 100 / 250, and `ToolAxisCost` (the tool axis kept
within a 5 degree cone around its start direction over the whole horizon) off, at weight 300 or at
its default 3000; the position term is `tracking_task()`'s (1000 per metre). Writes DIR/results.json, DIR/
orientation.png (the tool axis angle over time, episode 0) and, with --rerun, DIR/episodes.rrd.

    python experiments/orient.py          # 8 episodes x 7 settings: 880 s on a 2-core CPU, 2026-12-15
    python experiments/orient.py --episodes 1 --particles 32 --horizon 8 --dwell 0.5

Metrics: the median quaternion error in % (100 min(|q - q_goal|, |q + q_goal|), ~ 100 x half the
rotation angle: the paper reports 1.2485 % without saying how it is computed), the tool-axis
angle to its start direction (median, max) and the largest cone violation, and how many waypoints
were within 1 cm at the end of their dwell.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common import add_episode_arguments, record_rerun, time_series_plot


SETTINGS = {  # runtime weights per cost setting (the rest: the task's)
    "goal orientation": {"tool_axis": {"weight": 0.0}},
    "goal orientation + cone 300": {"tool_axis": {"weight": 300.0}},
    "goal orientation + cone 3000": {},
    "goal orientation 100 + cone 3000": {"goal_pose": {"orientation_weight": 100.0}},
    "goal orientation 250 + cone 3000": {"goal_pose": {"orientation_weight": 250.0}},
    "position only": {"goal_pose": {"orientation_weight": 0.0}, "tool_axis": {"weight": 0.0}},
    "position only + cone 3000": {"goal_pose": {"orientation_weight": 0.0}, "tool_axis": {"weight": 3000.0}},
}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS),
                        help="cost settings to run (one compiled loop; default: all seven)")
    parser.add_argument("--dwell", type=float, default=2.5, help="seconds per waypoint")
    add_episode_arguments(parser, "orient")
    args = parser.parse_args(argv)
    if args.episodes < 1 or not args.dwell > 0:
        parser.error("--episodes must be >= 1 and --dwell > 0")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.runner import config_record, panda_controller, random_waypoints, run_metadata, run_reporting  # noqa: E402
from storm_jax.geometry import axis_angle_from, quaternion_distance  # noqa: E402
from storm_jax.tasks.track import tracking_schedule, tracking_task  # noqa: E402

CONE = np.deg2rad(5.0)
WAYPOINTS = 4
TOOL_AXIS = (0.0, 0.0, 1.0)  # the Panda TCP's z: out of the gripper


def main(argv=None) -> int:
    args = parse_args(argv)
    started = time.perf_counter()
    from storm_jax import sim

    rng = np.random.default_rng(args.seed)
    robot, chain, start, config, _ = panda_controller(args, sj.ReachTask())
    dt = config.control_dt
    per_point = int(round(args.dwell / dt))
    steps = per_point * WAYPOINTS
    position, rotation = (np.asarray(x, np.float64) for x in sj.link_pose(chain, start))
    quaternion = np.asarray(sj.matrix_to_quaternion(np.asarray(rotation, np.float32)), np.float64)
    quaternion /= np.linalg.norm(quaternion)
    direction = tuple(rotation @ np.asarray(TOOL_AXIS))  # the tool axis at the start, in the world
    points = [random_waypoints(position, WAYPOINTS, rng) for _ in range(args.episodes)]  # 10-20 cm away
    schedules = [tracking_schedule(chain, np.repeat(p, per_point, 0), quaternion) for p in points]
    schedule = jax.tree.map(lambda *xs: np.stack(xs), *schedules)
    first = [jax.tree.map(lambda x: x[0], s) for s in schedules]
    plant = sim.make_plant(robot, dt)
    # One task: tracking_task's terms (position weight 1000) + the cone term. The modes switch the
    # goal's orientation term and the cone off at runtime (weight 0), so all of them run as one batch
    # of worlds through one compiled loop.
    task = sj.ReachTask(costs=tracking_task().costs + (sj.ToolAxisCost(axis=TOOL_AXIS, direction=direction,
                                                                       max_angle=CONE),))
    modes = {name: SETTINGS[name] for name in args.settings}
    loop = sim.make_closed_loop(sj.make_mpc(robot, config, task), plant,
                                sim.LoopConfig(num_steps=steps, log_top_paths=args.rerun))
    episodes = args.episodes
    keys = list(jax.random.split(jax.random.key(args.seed), episodes)) * len(modes)
    log = run_reporting(loop, f"{episodes} episodes x {len(modes)} settings",
                        np.repeat(start[None], episodes * len(modes), 0), first * len(modes), keys,
                        weights=[w for w in modes.values() for _ in range(episodes)],
                        schedule=jax.tree.map(lambda x: np.concatenate([x] * len(modes)), schedule))
    rows, curves, recorded = [], {}, []
    for index, name in enumerate(modes):
        part = jax.tree.map(lambda x, i=index: x[i * episodes:(i + 1) * episodes], log)
        ee_quaternions = np.asarray(sj.matrix_to_quaternion(np.asarray(part.ee_rotations, np.float32)))
        quaternion_error = 100 * np.asarray(quaternion_distance(ee_quaternions, quaternion.astype(np.float32)))
        angle = np.asarray(axis_angle_from(np.asarray(part.ee_rotations, np.float32), TOOL_AXIS, direction))
        distance = np.linalg.norm(part.ee_positions - np.asarray(schedule.position), axis=-1)  # [E, steps]
        at_end = distance[:, per_point - 1::per_point]  # the end of each dwell
        metrics = sim.episode_metrics(part, chain, torque_limits=plant.torque_limits)
        rows.append(dict(costs=name, episodes=episodes,
                         median_quaternion_error_percent=float(np.median(quaternion_error)),
                         median_tool_axis_angle_deg=float(np.rad2deg(np.median(angle))),
                         max_tool_axis_angle_deg=float(np.rad2deg(angle.max())),
                         max_cone_violation_deg=float(np.rad2deg(max(angle.max() - CONE, 0.0))),
                         steps_outside_cone_percent=float(100 * np.mean(angle > CONE)),
                         waypoints_within_1cm=f"{int((at_end < 0.01).sum())}/{at_end.size}",
                         median_waypoint_error_cm=float(100 * np.median(at_end)),
                         max_joint_limit_violation_rad=float(metrics["joint_limit_violation"].max())))
        print(", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in rows[-1].items()), flush=True)
        curves[name] = angle[0]
        if args.rerun:
            recorded.append(dict(joint_positions=part.joint_positions[0], goal_position=points[0][0],
                                 goal_quaternion=quaternion, top_ee_paths=part.top_ee_paths[0],
                                 target_positions=np.asarray(schedules[0].position)))
    args.output.mkdir(parents=True, exist_ok=True)
    results = dict(rows=rows, wall_time_s=time.perf_counter() - started, cone_deg=float(np.rad2deg(CONE)),
                   metadata=run_metadata(), config=dict(args={k: str(v) if isinstance(v, Path) else v
                                                              for k, v in vars(args).items()},
                                                        mpc=config_record(config), task=config_record(task),
                                                        runtime_weights=modes))
    (args.output / "results.json").write_text(json.dumps(results, indent=1))
    time_series_plot(args.output / "orientation.png", curves, dt, "tool axis to its start direction [deg]",
                     scale=float(np.rad2deg(1.0)), line=(CONE, "5 degree cone"))
    if args.rerun:
        record_rerun(args.output / "episodes.rrd", robot, recorded, dt)
    print(f"wrote {args.output / 'results.json'}, {args.output / 'orientation.png'} ({results['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
