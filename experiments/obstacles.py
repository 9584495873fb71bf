"""Obstacle scenes on the MJX plant (paper §3.2.4 set-ups): reaching past obstacles, with and
without the collision costs.

Scenes (robot base frame, the floor z = 0 is the table the robot stands on):
  blocks: two blocks standing on the table between the start pose and the goals;
  wall:   one thin wall across the workspace between the start pose and the goals.
The start is robot.json's "start" (end effector at y ~ +0.47); the goals lie beyond the
obstacles (y < -0.3), gripper pointing down, with a few cm of random offset per goal.

Per scene and cost set: success (episode_metrics': reached and held to the end), minimum clearance (exact
signed distance of the link spheres to the obstacles and the table over the episode, base link
excluded; < 0: penetration), control steps with MJX scene contact (floor included) and with self
contact, and time to reach. Writes DIR/results.json, DIR/clearance.png (the closest approach at
every step, per scene and cost set) and, with --rerun, DIR/episodes.rrd (open it with `rerun FILE`).

    python experiments/obstacles.py                          # 2 scenes x 2 cost sets x 4 goals
    python experiments/obstacles.py --moving-target          # the target moves into a block and out again
    python experiments/obstacles.py --episodes 2 --duration 2 --particles 200 --horizon 20   # quick
    python experiments/obstacles.py --controller resolved_rate   # a baseline (storm_jax.baselines) in the same scenes

--controller resolved_rate / osc runs an operational-space baseline with its default gains instead
of the MPC, once per scene (it has no cost terms, so no collision cost: the table's contacts and
minimum clearance say what that costs); its row is named after the controller, not a cost set.

Run time of the default run, 2-core CPU: 2 min 8 s measured 2026-12-13 on an idle machine, when the
controller ran 1 MPPI iteration per step without refinement; 14.6 min measured 2026-12-15 with 3
iterations while other jobs shared the machine. Each scene and cost set compiles its own loop first.

--moving-target (an unreachable region, paper §4's reactive reaching): in the blocks scene the
target starts 20 cm in front of the first block, moves into the block's centre (where no pose of
the hand is free of contact), stays there, and comes back out (MOVING_TARGET's timeline; a few cm
of random offset per episode). The controller gets the true target and its velocity every step (a
schedule of goals). Reported per cost set: contact steps and min clearance over the episode, the
hand's closest approach to the hidden target (against the best any collision-free hand could do:
the target's depth inside the block), and whether the hand is back within 1 cm / 0.05 rad of the
target once it is reachable again (time to re-acquire from the moment it left the block).

One description per scene: a `storm_jax.world.World` of boxes, the `obstacles` of the
`storm_jax.sim.SceneConfig` that builds the MJX plant; the scene's `obstacle_world()` (the boxes +
the floor as a half-space) is what the collision cost and the clearance measure see.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from common import OBSTACLE_SCENE_NAMES, add_mpc_arguments, time_series_plot

COST_SETS = ("reacher", "reacher+collision")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=list(OBSTACLE_SCENE_NAMES), choices=OBSTACLE_SCENE_NAMES)
    parser.add_argument("--episodes", type=int, default=4, help="goals per scene")
    parser.add_argument("--duration", type=float, default=6.0, help="simulated seconds per episode")
    add_mpc_arguments(parser)
    parser.add_argument("--self-collision", choices=("learned", "exact"), default="learned",
                        help="self-collision term of the collision cost set: the jointNERF net (STORM's "
                             "choice) or the exact sphere check (~7x slower per step)")
    parser.add_argument("--cost-sets", nargs="+", default=list(COST_SETS), choices=list(COST_SETS))
    parser.add_argument("--controller", choices=("mpc", "resolved_rate", "osc"), default="mpc",
                        help="mpc (default; one run per cost set) or a baseline of storm_jax.baselines (one run "
                             "per scene, no collision cost)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=Path("results/obstacles"))
    parser.add_argument("--rerun", action="store_true",
                        help="also write DIR/episodes.rrd: episode 0 of every scene and cost set (open: rerun FILE)")
    parser.add_argument("--no-progress", action="store_true", help="no compile report and progress bar")
    parser.add_argument("--moving-target", action="store_true",
                        help="the blocks scene with a target that moves into a block and out again (see above); "
                             "--duration defaults to 8 s")
    args = parser.parse_args(argv)
    if args.moving_target and "--duration" not in (argv if argv is not None else sys.argv[1:]):
        args.duration = 8.0
    if args.moving_target:
        from storm_jax.bench.scenes import MOVING_TARGET  # (imports jax: --help has answered by now)

        if args.duration < MOVING_TARGET["out"] + 0.5:
            parser.error(f"--moving-target needs --duration >= {MOVING_TARGET['out'] + 0.5} s (the target is back "
                         f"at {MOVING_TARGET['out']} s)")
    if min(v for v in (args.episodes, args.particles, args.horizon, args.iterations) if v is not None) < 1 or \
            not args.duration > 0:
        parser.error("--episodes, --particles, --horizon, --iterations and --duration must be positive")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.runner import mpc_overrides  # noqa: E402
from storm_jax.bench.scenes import (  # noqa: E402
    GOAL_CENTRE,
    GOAL_SPREAD,
    MOVING_TARGET,
    SCENES,
    moving_target_path,
    scene_config,
    start_quaternion,
)
from storm_jax.costs.collision import SelfCollisionCost, WorldCollisionCost, world_clearance  # noqa: E402
from storm_jax.learned import LearnedSelfCollisionCost  # noqa: E402
from storm_jax.world import world_signed_distance  # noqa: E402


def scene_variants(args) -> list[str]:
    """What runs in each scene: the MPC once per cost set, a baseline once (its name)."""
    return list(args.cost_sets) if args.controller == "mpc" else [args.controller]


def controller_size(args) -> str:
    """What the runs print about the controller: the MPC's size, or the baseline's name."""
    if args.controller != "mpc":
        return args.controller
    import storm_jax as sj

    config = sj.MPCConfig(**mpc_overrides(args))
    return f"{config.num_particles} particles x {config.horizon} steps, {config.refine.steps} L-BFGS steps"


def scene_controller(args, robot, variant: str, obstacle_world, config, plant):
    """The controller of one variant: the MPC with the variant's cost set, or a baseline (the OSC
    reads M(q) from the scene plant's MJX model)."""
    if args.controller == "resolved_rate":
        return sj.make_resolved_rate(robot, sj.ResolvedRateConfig(control_dt=config.control_dt))
    if args.controller == "osc":
        from storm_jax import sim

        return sj.make_osc(robot, sim.mass_matrix_function(plant), sj.OSCConfig(control_dt=config.control_dt))
    costs = scene_costs(variant, obstacle_world, args.self_collision)
    return sj.make_mpc(robot, config, sj.ReachTask(costs=costs))


def scene_costs(cost_name: str, obstacle_world, self_collision: str):
    """The cost terms of one of COST_SETS for a scene's World (floor included)."""
    if cost_name == "reacher":
        return sj.storm_reacher_costs()
    self_term = SelfCollisionCost() if self_collision == "exact" else LearnedSelfCollisionCost()
    return sj.storm_reacher_costs() + (self_term, WorldCollisionCost(world=obstacle_world))


def write_outputs(args, robot, recorded: list, control_dt: float, written: list) -> None:
    """With --rerun, DIR/episodes.rrd of the recorded episodes; then the list of what was written."""
    if args.rerun:
        from storm_jax.robot.spheres import load_spheres
        from storm_jax.viz.rerun_log import record_episodes

        record_episodes(args.output / "episodes.rrd", robot.chain, load_spheres(robot.chain, robot.spheres_file),
                        recorded, control_dt)
        written.append(args.output / "episodes.rrd")
    print(f"wrote {', '.join(str(p) for p in written)}" + (f" (open the recording with: rerun {written[-1]})"
                                                           if args.rerun else ""))


def scene_goals(robot, count: int, seed: int):
    """Goals beyond the obstacles: GOAL_CENTRE + U[-spread, spread], the start's orientation."""
    quaternion = start_quaternion(robot)
    rng = np.random.default_rng(seed)
    goals = [sj.make_goal(robot.chain, GOAL_CENTRE + rng.uniform(-1, 1, 3) * GOAL_SPREAD, quaternion)
             for _ in range(count)]
    return robot.configuration("start"), goals


def run_moving_target(args, robot) -> int:
    """--moving-target: the blocks scene, the target into the first block and out (module docstring)."""
    from storm_jax.sim import LoopConfig, episode_metrics, make_closed_loop, make_plant
    from storm_jax.tasks.metrics import pose_errors, reach_metrics
    from storm_jax.tasks.track import tracking_schedule
    chain, start = robot.chain, robot.configuration("start")
    scene = scene_config("blocks")
    obstacle_world = scene.obstacle_world()
    world = obstacle_world.arrays()
    quaternion = start_quaternion(robot)
    config = sj.MPCConfig(**mpc_overrides(args))
    dt = config.control_dt
    paths, hidden = moving_target_path(args.episodes, args.seed, args.duration, dt)
    steps = paths.shape[1] - 1
    velocities = np.gradient(paths, dt, axis=1)
    schedules = [tracking_schedule(chain, path[:steps], quaternion, vel[:steps]) for path, vel in zip(paths, velocities)]
    schedule = jax.tree.map(lambda *xs: np.stack(xs), *schedules)
    first = [jax.tree.map(lambda x: x[0], goal) for goal in schedules]
    # how deep each hidden target lies inside the block: no collision-free hand gets closer than this
    depth = -np.asarray(world_signed_distance(world, jnp.asarray(paths[:, hidden].mean(1), jnp.float32)))
    starts = np.repeat(start[None], args.episodes, axis=0)
    results = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
               "controller": args.controller, "timeline_s": MOVING_TARGET, "cost_sets": {}}
    print(f"moving target into a block ({args.controller}): {len(scene_variants(args))} run(s), "
          f"{args.episodes} episode(s) of {args.duration:g} s, {controller_size(args)} on the MJX plant", flush=True)
    curves, recorded = {}, []
    returned = int(round(MOVING_TARGET["out"] / dt))  # log row of the target's return to A (row k is t_{k+1})
    for cost_name in scene_variants(args):
        began = time.perf_counter()
        plant = make_plant(robot, dt, scene)
        controller = scene_controller(args, robot, cost_name, obstacle_world, config, plant)
        loop = make_closed_loop(controller, plant, LoopConfig(num_steps=steps,
                                                              log_top_paths=args.rerun and args.controller == "mpc"))
        log = loop.run(starts, first, args.seed, schedule=schedule)
        metrics = episode_metrics(log, chain)
        clearance = np.asarray(jax.jit(lambda q: world_clearance(robot, world, q))(log.joint_positions))  # [W, T]
        distance = np.linalg.norm(np.asarray(log.ee_positions) - paths[:, 1:steps + 1], axis=-1)  # [W, T]
        approach = distance[:, hidden[1:steps + 1]].min(-1)
        # after the target is back at A: the errors against the schedule's (current) goal
        position_error, orientation_error = pose_errors(log)
        after = reach_metrics(np.asarray(position_error)[:, returned:], np.asarray(orientation_error)[:, returned:], dt)
        curves[cost_name] = distance.mean(0)
        if args.rerun:
            recorded.append(dict(joint_positions=log.joint_positions[0], goal_position=paths[0, -1],
                                 goal_quaternion=quaternion, top_ee_paths=None if log.top_ee_paths is None
                                 else log.top_ee_paths[0],
                                 boxes=np.asarray(SCENES["blocks"], np.float32)))
        record = {
            "scene_contact_steps_mean": float(metrics["scene_contact_steps"].mean()),
            "episodes_with_contact": int((metrics["scene_contact_steps"] > 0).sum()),
            "min_clearance_m": float(clearance.min()),
            "median_closest_approach_m": float(np.median(approach)),
            "median_target_depth_m": float(np.median(depth)),
            "held_after_return": int(after["held_to_end"].sum()),
            "median_reacquire_s": (float(np.median(after["time_to_reach"][after["reached"]]))
                                   if after["reached"].any() else None),
            "wall_time_s": round(time.perf_counter() - began, 1),
            "episodes": [{"scene_contact_steps": int(k), "min_clearance_m": float(c), "closest_approach_m": float(a),
                          "target_depth_m": float(d), "held_after_return": bool(h)}
                         for k, c, a, d, h in zip(metrics["scene_contact_steps"], clearance.min(-1), approach, depth,
                                                  after["held_to_end"])],
        }
        results["cost_sets"][cost_name] = record
        print(f"{cost_name:>18}: contact steps {record['scene_contact_steps_mean']:.1f} (episodes with contact "
              f"{record['episodes_with_contact']}/{args.episodes}), min clearance {100 * record['min_clearance_m']:+.1f} cm, "
              f"closest approach to the hidden target {100 * record['median_closest_approach_m']:.1f} cm (it lies "
              f"{100 * record['median_target_depth_m']:.1f} cm deep), held after its return "
              f"{record['held_after_return']}/{args.episodes} (re-acquired in {record['median_reacquire_s']} s) "
              f"({record['wall_time_s']} s)", flush=True)
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    time_series_plot(args.output / "target_distance.png", curves, dt, "hand to target [cm]", scale=100.0,
                     title="target inside the block from %.1f to %.1f s (mean over episodes)"
                     % (MOVING_TARGET["inside"], MOVING_TARGET["back"]))
    write_outputs(args, robot, recorded, dt, [args.output / "results.json", args.output / "target_distance.png"])
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    from storm_jax.sim import LoopConfig, episode_metrics, make_closed_loop, make_plant
    from storm_jax.sim.episodes import run_episodes

    robot = sj.load_robot("franka_panda")
    if args.moving_target:
        return run_moving_target(args, robot)
    chain = robot.chain
    start, goals = scene_goals(robot, args.episodes, args.seed)
    starts = np.repeat(start[None], args.episodes, axis=0)
    results = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
               "controller": args.controller, "scenes": {}}
    size = controller_size(args)
    runs = f"{len(args.cost_sets)} cost set(s)" if args.controller == "mpc" else f"1 run ({args.controller})"
    print(f"{len(args.scenes)} scene(s) x {runs}, {args.episodes} episode(s) of {args.duration:g} s each, {size} on "
          "the MJX plant: one compile per scene and run", flush=True)
    clearance_curves, recorded = {}, []
    for scene_name in args.scenes:
        scene = scene_config(scene_name)
        obstacle_world = scene.obstacle_world()  # the blocks and the floor: what the plant has
        world = obstacle_world.arrays()
        # The cost gets the same World as static config (baked into the compiled step); a
        # controller whose goals carry `world` (its arrays) would take a new scene without recompiling.
        results["scenes"][scene_name] = {}
        for cost_name in scene_variants(args):
            began = time.perf_counter()
            config = sj.MPCConfig(**mpc_overrides(args))
            control_dt = config.control_dt
            plant = make_plant(robot, config.control_dt, scene)
            controller = scene_controller(args, robot, cost_name, obstacle_world, config, plant)
            steps = int(round(args.duration / config.control_dt))
            paths = args.rerun and args.controller == "mpc"  # a baseline plans no paths to log
            loop = make_closed_loop(controller, plant, LoopConfig(num_steps=steps, log_top_paths=paths))
            log = run_episodes(loop, starts, goals, args.seed, chunk_size=args.episodes, progress=not args.no_progress)
            metrics = episode_metrics(log, chain)
            clearance = np.asarray(jax.jit(lambda q: world_clearance(robot, world, q))(log.joint_positions))  # [W, T]
            closest = clearance.min(-1)  # per episode: the closest approach over all steps
            clearance_curves[f"{scene_name}, {cost_name}"] = clearance.min(0)  # per step: the closest episode
            if args.rerun:
                recorded.append(dict(joint_positions=log.joint_positions[0], goal_position=goals[0].position,
                                     goal_quaternion=goals[0].quaternion,
                                     top_ee_paths=None if log.top_ee_paths is None else log.top_ee_paths[0],
                                     boxes=np.asarray(SCENES[scene_name], np.float32)))
            record = {
                "success_rate": float(metrics["success"].mean()),
                "median_time_to_reach_s": (float(np.median(metrics["time_to_reach"][metrics["reached"]]))
                                           if metrics["reached"].any() else None),
                "min_clearance_m": float(closest.min()),
                "median_min_clearance_m": float(np.median(closest)),
                "scene_contact_steps_mean": float(metrics["scene_contact_steps"].mean()),
                "self_contact_steps_mean": float(metrics["self_contact_steps"].mean()),
                "max_scene_penetration_m": float(metrics["max_scene_penetration"].max()),
                "median_final_position_error_m": float(np.median(metrics["final_position_error"])),
                "median_ee_path_length_m": float(np.median(metrics["ee_path_length"])),
                "median_jerk_rms": float(np.median(metrics["jerk_rms"])),
                "wall_time_s": round(time.perf_counter() - began, 1),
                "episodes": [{"success": bool(s), "min_clearance_m": float(c), "scene_contact_steps": int(k),
                              "final_position_error_m": float(e)}
                             for s, c, k, e in zip(metrics["success"], closest, metrics["scene_contact_steps"],
                                                   metrics["final_position_error"])],
            }
            results["scenes"][scene_name][cost_name] = record
            print(f"{scene_name:>7} {cost_name:>18}: success {100 * record['success_rate']:.0f} %, min clearance "
                  f"{100 * record['min_clearance_m']:+.1f} cm, scene-contact steps {record['scene_contact_steps_mean']:.1f}, "
                  f"self-contact steps {record['self_contact_steps_mean']:.1f}, final error "
                  f"{100 * record['median_final_position_error_m']:.1f} cm ({record['wall_time_s']} s)", flush=True)
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    time_series_plot(args.output / "clearance.png", clearance_curves, control_dt,
                     "clearance to the obstacles and floor [cm]", scale=100.0, line=(0.0, "contact"),
                     title="closest approach over the episodes (below 0: penetration)")
    write_outputs(args, robot, recorded, control_dt, [args.output / "results.json", args.output / "clearance.png"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
