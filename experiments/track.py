"""Tracking a moving target seen through noisy, delayed perception, on the MJX plant.

For each target path (storm_jax.tasks.track: a 0.15 m circle at 10 s and 4 s per lap, a figure
eight, a random walk, 20-40 cm jumps every 3 s) and each mode ({with, without} prediction x {with,
without} perception noise), runs the same episodes through the one closed loop, the task parameters
replaced every control step by what perception reports (a schedule). The task is
`storm_jax.tasks.track.tracking_task()`: the reacher's terms with a stiffer position weight. Writes DIR/results.json (one
row per path and mode), DIR/tracking.png (tracking error over time on the first path) and, with
--rerun, DIR/episodes.rrd (the first episode of each mode on the first path: true target in red,
the perceived one in yellow).

    python experiments/track.py           # all paths x 4 modes (with --episodes 2: 324 s, 2-core CPU, 2026-12-15)
    python experiments/track.py --paths circle --episodes 1 --duration 2 --particles 64 --horizon 10

Perception (storm_jax.tasks.track.Perception): 30 Hz samples, 30 ms latency, Gaussian position noise
(5 mm, `--noise`), an alpha-beta filter. "prediction": the controller gets the filtered position
extrapolated over the latency and the filter's velocity (the pose cost predicts the target over the
horizon); "no prediction": the latest raw sample and zero velocity. Tracking error: the distance
of the end-effector to the TRUE target, after the first second (the start transient).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common import TARGET_PATH_NAMES, add_episode_arguments, record_rerun, time_series_plot

MODES = {  # name: (prediction, noise)
    "prediction, noise": (True, True),
    "prediction, no noise": (True, False),
    "no prediction, noise": (False, True),
    "no prediction, no noise": (False, False),
}
SKIP_S = 1.0  # the start transient left out of the tracking statistics
JUMP_EVERY = 3.0


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--paths", nargs="+", default=list(TARGET_PATH_NAMES), choices=TARGET_PATH_NAMES)
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    parser.add_argument("--episodes", type=int, default=4, help="episodes (perception / path seeds) per path and mode")
    parser.add_argument("--duration", type=float, default=12.0, help="simulated seconds per episode")
    parser.add_argument("--noise", type=float, default=0.005, help="perceived position noise std [m]")
    add_episode_arguments(parser, "track")
    args = parser.parse_args(argv)
    for name in ("episodes", "particles", "horizon", "iterations"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1")
    if not (args.duration > SKIP_S and args.noise >= 0):
        parser.error(f"--duration must exceed {SKIP_S} s and --noise be >= 0")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.runner import config_record, panda_controller, run_metadata, run_reporting  # noqa: E402
from storm_jax.tasks.track import (  # noqa: E402
    Perception,
    perceive,
    reacquire_times,
    target_path,
    tracking_errors,
    tracking_schedule,
    tracking_task,
)


def main(argv=None) -> int:
    args = parse_args(argv)
    started = time.perf_counter()
    from storm_jax import sim

    robot, chain, start, config, controller = panda_controller(args, tracking_task())
    dt = config.control_dt
    steps = int(round(args.duration / dt))
    plant = sim.make_plant(robot, dt)
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=steps, log_top_paths=args.rerun))
    position, rotation = (np.asarray(x, np.float64) for x in sj.link_pose(chain, start))
    quaternion = np.asarray(sj.matrix_to_quaternion(np.asarray(rotation, np.float32)), np.float64)
    quaternion /= np.linalg.norm(quaternion)
    skip = int(round(SKIP_S / dt))

    rows, curves, recorded = [], {}, []
    for path_name in args.paths:
        paths = [target_path(path_name, args.duration, dt, position, seed=args.seed + i, jump_every=JUMP_EVERY)
                 for i in range(args.episodes)]
        for mode in args.modes:
            predict, noisy = MODES[mode]
            perception = Perception(position_noise=args.noise if noisy else 0.0)
            seen = [perceive(path, dt, perception, seed=args.seed + 100 + i) for i, path in enumerate(paths)]
            schedules = [tracking_schedule(chain, estimate[:steps], quaternion, velocity[:steps]) if predict
                         else tracking_schedule(chain, raw[:steps], quaternion) for raw, estimate, velocity in seen]
            schedule = jax.tree.map(lambda *xs: np.stack(xs), *schedules)
            first = [jax.tree.map(lambda x: x[0], s) for s in schedules]
            log = run_reporting(loop, f"{path_name}, {mode} ({args.episodes} episodes)",
                                np.repeat(start[None], args.episodes, 0), first, args.seed, schedule=schedule)
            errors = tracking_errors(log, np.stack(paths))  # [E, steps]
            _, orientation = sim.pose_errors(log)
            metrics = sim.episode_metrics(log, chain, torque_limits=plant.torque_limits)
            tracked = errors[:, skip:]
            row = dict(path=path_name, mode=mode, episodes=args.episodes,
                       median_error_cm=100 * float(np.median(tracked)),
                       p95_error_cm=100 * float(np.percentile(tracked, 95)),
                       median_orientation_error_rad=float(np.median(orientation[:, skip:])),
                       median_jerk_rms=float(np.median(metrics["jerk_rms"])),
                       max_joint_limit_violation_rad=float(metrics["joint_limit_violation"].max()),
                       max_velocity_limit_violation=float(metrics["velocity_limit_violation"].max()))
            if path_name == "steps":
                times = np.concatenate([reacquire_times(e, dt, JUMP_EVERY) for e in errors])
                row["median_reacquire_s"] = float(np.median(times))
                row["reacquired"] = f"{int(np.isfinite(times).sum())}/{times.size}"
            rows.append(row)
            print(f"{path_name:13s} {mode:24s} median {row['median_error_cm']:5.2f} cm, p95 "
                  f"{row['p95_error_cm']:5.2f} cm" + (f", re-acquire {row['median_reacquire_s']:.2f} s"
                                                     if "median_reacquire_s" in row else ""), flush=True)
            if path_name == args.paths[0]:
                curves[mode] = errors[0]
                if args.rerun:
                    recorded.append(dict(joint_positions=log.joint_positions[0], goal_position=paths[0][0],
                                         goal_quaternion=quaternion, top_ee_paths=log.top_ee_paths[0],
                                         target_positions=paths[0][1:steps + 1],
                                         perceived_positions=np.asarray(schedules[0].position)))

    args.output.mkdir(parents=True, exist_ok=True)
    results = dict(rows=rows, wall_time_s=time.perf_counter() - started, skip_s=SKIP_S, metadata=run_metadata(),
                   config=dict(args={k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                               mpc=config_record(config), task=config_record(controller.task),
                               perception=config_record(Perception(position_noise=args.noise))))
    (args.output / "results.json").write_text(json.dumps(results, indent=1))
    time_series_plot(args.output / "tracking.png", curves, dt, "distance to the true target [cm]", scale=100.0,
                     title=f"tracking: {args.paths[0]} (episode 0)")
    if args.rerun:
        record_rerun(args.output / "episodes.rrd", robot, recorded, dt)
    print(f"wrote {args.output / 'results.json'}, {args.output / 'tracking.png'}"
          + (f", {args.output / 'episodes.rrd'}" if args.rerun else "") + f" ({results['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
