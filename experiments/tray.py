"""A ball on a tray held by the hand while the tray moves between targets (the paper's §4 task), MJX plant.

The MJX scene has a tray fixed to the Panda's hand and a free ball on it (contact, friction,
rolling); the controller's task (`storm_jax.tasks.tray`) rolls an approximate ball model forward
over each sampled trajectory ((5/7) (g sin(tilt) - the tray's in-plane acceleration), no friction;
`--paper-model`: the paper's, gravity alone) from the ball state read off the plant every control
step. Each episode moves the tray centre to `--targets` random points 10-20 cm apart (a new one
every `--dwell` s); the ball starts `--ball-start` (default 4 cm) off the centre. Four settings
(`--settings`), one compiled loop (runtime weights): the task as shipped (hand position weight
300), the same with the position weight at 100 and at 1000, and the ball term off (weight 0: the
tray carried level by the pose term alone). Writes DIR/results.json, DIR/ball.png (the ball's
distance from the tray centre over time, episode 0, each curve ending where its ball leaves the
tray) and, with --rerun, DIR/episodes.rrd (arm, tray, ball, targets).

    python experiments/tray.py --ball-start 0                   # 20 episodes x 4 settings
    python experiments/tray.py --episodes 1 --particles 32 --horizon 8 --dwell 0.3 --targets 1

Success per episode: the ball never leaves the tray. Reported: the ball's distance from the tray
centre (median / p95 / max over all steps of all episodes; the paper: "less than 4 cm"), the share
of steps within 2 cm, per episode the largest distance once the ball was first within 2 cm (from
the start when it starts there), falls, and the tray's distance from its target at the end of
each dwell.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common import add_episode_arguments, record_rerun, time_series_plot


SETTINGS = {  # name: runtime weights (the rest: TrayTask's, hand position weight 300)
    "ball term (TrayTask)": {},
    "ball term, position weight 100": {"goal_pose": {"position_weight": 100.0}},
    "ball term, position weight 1000": {"goal_pose": {"position_weight": 1000.0}},
    "ball term off": {"ball_on_tray": {"weight": 0.0}},
}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--targets", type=int, default=3, help="tray targets per episode")
    parser.add_argument("--dwell", type=float, default=2.5, help="seconds per target")
    parser.add_argument("--noise", type=float, default=0.0, help="ball position noise std [m] (a camera)")
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS),
                        help="cost settings to run (one compiled loop; default: all four)")
    parser.add_argument("--paper-model", action="store_true",
                        help="the MPC's ball model as the paper's, gravity alone (BallOnTrayCost("
                             "tray_acceleration=False)); default: the ball also lags the tray's own acceleration")
    parser.add_argument("--ball-start", dest="ball_start", type=float, default=0.04,
                        help="where the ball is put, along the tray's x axis from its centre [m] (0: at the centre)")
    add_episode_arguments(parser, "tray")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.targets < 1 or not args.dwell > 0 or not args.noise >= 0:
        parser.error("--episodes and --targets must be >= 1, --dwell > 0, --noise >= 0")
    if not abs(args.ball_start) < 0.13:  # Tray(): half size 0.15 m minus the ball's radius 0.02 m
        parser.error("--ball-start must lie on the tray: |x| < 0.13 m")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.runner import config_record, mpc_overrides, random_waypoints, run_metadata, run_reporting  # noqa: E402
from storm_jax.tasks.tray import (  # noqa: E402
    Tray, TrayTask, ball_observer, ball_off_tray, level_link_rotation, tray_costs, tray_schedule)


def tray_outline(tray: Tray, centres, rotations) -> np.ndarray:
    """[steps, 5, 3] the closed outline of the tray's top surface."""
    hx, hy = tray.half_size
    corners = np.array([[hx, hy, 0], [-hx, hy, 0], [-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0]])
    return centres[:, None, :] + np.einsum("sij,cj->sci", rotations, corners)


def main(argv=None) -> int:
    args = parse_args(argv)
    started = time.perf_counter()
    from storm_jax import sim

    rng = np.random.default_rng(args.seed)
    robot = sj.load_robot("franka_panda")
    chain, start = robot.chain, robot.configuration("start")
    config = sj.MPCConfig(**mpc_overrides(args))
    tray = Tray(ball_start=(args.ball_start, 0.0))
    task = TrayTask(tray=tray, costs=tray_costs(tray, tray_acceleration=not args.paper_model))
    dt = config.control_dt
    per_target = int(round(args.dwell / dt))
    steps = per_target * args.targets
    link_position, link_rotation = (np.asarray(x, np.float64) for x in sj.link_pose(chain, start))
    # the hand's target orientation: the start's heading with the tray level (the start's is 0.6 deg off)
    quaternion = np.asarray(sj.matrix_to_quaternion(level_link_rotation(link_rotation).astype(np.float32)), np.float64)
    quaternion /= np.linalg.norm(quaternion)
    centre = np.asarray(tray.pose(link_position, link_rotation)[0])
    targets = [random_waypoints(centre, args.targets, rng) for _ in range(args.episodes)]
    schedules = [tray_schedule(chain, tray, points, quaternion, per_target) for points in targets]
    schedule = jax.tree.map(lambda *xs: np.stack(xs), *schedules)
    first = [jax.tree.map(lambda x: x[0], s) for s in schedules]
    plant = sim.make_plant(robot, dt, sim.SceneConfig(tray=tray))
    modes = {name: SETTINGS[name] for name in args.settings}
    loop = sim.make_closed_loop(sj.make_mpc(robot, config, task), plant,
                                sim.LoopConfig(num_steps=steps, log_top_paths=args.rerun),
                                task_update=ball_observer(chain, tray, args.noise))
    episodes = args.episodes
    keys = list(jax.random.split(jax.random.key(args.seed), episodes)) * len(modes)
    log = run_reporting(loop, f"{episodes} episodes x {len(modes)} settings, {args.targets} targets x {args.dwell:g} s, "
                        f"{config.num_particles} particles x {config.horizon} steps, {config.iterations} iteration(s)",
                        np.repeat(start[None], episodes * len(modes), 0), first * len(modes), keys,
                        weights=[w for w in modes.values() for _ in range(episodes)],
                        schedule=jax.tree.map(lambda x: np.concatenate([x] * len(modes)), schedule))
    rows, curves, recorded = [], {}, []
    for index, name in enumerate(modes):
        part = jax.tree.map(lambda x, i=index: x[i * episodes:(i + 1) * episodes], log)
        metrics = task.metrics(part, chain)
        distance = np.linalg.norm(np.asarray(part.task_log["ball_position"]), axis=-1)  # [E, steps]
        on_tray = ~np.isnan(metrics["median_ball_distance"])
        centres, tray_rotations = tray.pose(np.asarray(part.ee_positions, np.float64),
                                            np.asarray(part.ee_rotations, np.float64))  # [E, steps, 3 (x 3)]
        target_centres = np.repeat(np.asarray(targets), per_target, axis=1)  # [E, steps, 3]
        at_end = np.linalg.norm(centres - target_centres, axis=-1)[:, per_target - 1::per_target]
        kept = distance[~metrics["fell_off"]] if (~metrics["fell_off"]).any() else np.full(1, np.nan)
        # once centred (first step within 2 cm), does the ball stay within 2 cm? (NaN: never centred)
        centred = distance < 0.02
        first_centred = np.where(centred.any(-1), centred.argmax(-1), distance.shape[-1])
        after = np.where(np.arange(distance.shape[-1]) >= first_centred[:, None], distance, np.nan)
        after_max = np.array([np.nanmax(row) if np.isfinite(row).any() and not fell else np.nan
                              for row, fell in zip(after, metrics["fell_off"])])
        rows.append(dict(setting=name, episodes=episodes, fell_off=int(metrics["fell_off"].sum()),
                         median_ball_distance_cm=float(100 * np.median(kept)),
                         p95_ball_distance_cm=float(100 * np.percentile(kept, 95)),
                         max_ball_distance_cm=float(100 * kept.max()),
                         steps_within_2cm_percent=float(100 * np.mean(metrics["within_2cm"])),
                         per_episode_max_cm=[round(float(100 * v), 2) for v in metrics["max_ball_distance"]],
                         episodes_within_2cm_once_centred=int(np.sum(after_max < 0.02)),
                         median_time_to_centre_s=(float(np.median(first_centred[centred.any(-1)]) * dt)
                                                  if centred.any() else None),
                         per_episode_max_once_centred_cm=[round(float(100 * v), 2) for v in after_max],
                         targets_within_2cm=f"{int((at_end < 0.02).sum())}/{at_end.size}",
                         median_target_error_cm=float(100 * np.median(at_end)),
                         episodes_on_tray=int(on_tray.sum())))
        print(", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in rows[-1].items()
                        if not k.startswith("per_episode")), flush=True)
        left = np.cumsum(ball_off_tray(part, tray)[0]) > 0
        curves[name] = np.where(left, np.nan, distance[0])  # the curve ends where the ball leaves the tray
        if args.rerun:
            balls = centres[0] + np.einsum("sij,sj->si", tray_rotations[0], np.concatenate(
                [np.asarray(part.task_log["ball_position"][0]), np.asarray(part.task_log["ball_height"][0])[:, None]], -1))
            recorded.append(dict(joint_positions=part.joint_positions[0], goal_position=targets[0][0],
                                 goal_quaternion=quaternion, top_ee_paths=part.top_ee_paths[0],
                                 target_positions=target_centres[0], ball_positions=balls, ball_radius=tray.ball_radius,
                                 tray_outlines=tray_outline(tray, centres[0], tray_rotations[0])))
    args.output.mkdir(parents=True, exist_ok=True)
    results = dict(rows=rows, wall_time_s=time.perf_counter() - started, metadata=run_metadata(),
                   config=dict(args={k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                               mpc=config_record(config), task=config_record(task), runtime_weights=modes))
    (args.output / "results.json").write_text(json.dumps(results, indent=1))
    time_series_plot(args.output / "ball.png", curves, dt, "ball from the tray centre [cm]", scale=100.0,
                     line=(0.02, "2 cm"), title="episode 0")
    if args.rerun:
        record_rerun(args.output / "episodes.rrd", robot, recorded, dt)
    print(f"wrote {args.output / 'results.json'}, {args.output / 'ball.png'} ({results['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
