"""Perception in the loop: the controller's world from the true primitives vs from a voxel SDF
rebuilt from simulated depth cameras (frozen, or with the moving obstacle tracked and predicted
over the horizon) vs the learned scene-collision checker, in the same closed-loop MJX scenes.

Scenes (robot base frame; the floor z = 0 is in every world model):
  static:       a 20 cm block under the hand's way from the start pose to goals at y < -0.3 and
                a ball beside it: a way over and past them exists within the horizon;
  crossing:     a 5 cm ball on a scripted path (0.15 m/s, from 0.5 s) straight through the held
                hand while the arm holds a target a few cm from its start pose (one per episode);
  box_crossing: an 8 cm cube at 0.25 m/s (from 0.3 s) the other way across the held hand, 2 cm
                lower.
The controller sees the obstacles only through the cameras (except the primitives model). The
world terms' margin is 5 cm in the moving scenes (2 cm in static; `--margin`); 8 cm was what the
frozen voxel world needed (2026-12-15: with 6 cm the ball touched the arm in 2 and 4 of 20
episodes, seeds 0 and 9001).

World models, all in one compiled loop per scene (switched per world by runtime weights):
  primitives: `WorldCollisionCost` on the exact shapes, the moving obstacle moved every control
              step to where it is (no delay, no noise: the reference; frozen over the horizon);
  voxel:      `VoxelCollisionCost` on the SDF that `world_from_cloud` rebuilds at the cameras'
              30 Hz from their cloud (5 mm depth noise, 2 % dropout) minus the robot's own points
              (perceived, frozen);
  predicted:  the same SDF plus `MovingObstacleCost` on the tracked obstacle (`ObstacleTracking`:
              a velocity from successive frames), judged where it will be at each rollout step
              (perceived, predicted);
  learned:    `LearnedSceneCollisionCost` on the scene code that the learned scene-collision net
              (storm_jax.learned, experiments/train_scene_collision.py) encodes from the same cloud.
All add the learned self-collision term to the reacher's. Per scene, seed and model: success
(static: reached and held to the end; moving scenes: no MJX scene contact (the obstacle or the
floor) in the whole episode and back within 1 cm of the target at the end), episodes with
contact, min clearance of the link spheres to the obstacles (true geometry, floor excluded; < 0:
penetration), median time to goal; without --no-timings also the controller's step time and the
perception update's time measured on their own (jitted, one world).

Writes DIR/results.json, DIR/cloud_sdf.png (the static scene's cloud and an SDF slice next to the
true distances) and, with --rerun, DIR/episodes.rrd (episode 0 of each scene and model: the cloud
re-rendered from the logged joints with the same cameras, the robot spheres, the top rollouts).

    python experiments/perceive.py                                     # 3 scenes x 4 models x 3 episodes
    python experiments/perceive.py --scenes crossing box_crossing --episodes 20 --seeds 0 9001 --refine-steps 0 --no-timings
    python experiments/perceive.py --update-bench                      # the perception update alone, timed
    python experiments/perceive.py --scenes crossing --episodes 1 --duration 1 --particles 32 --horizon 8
    python experiments/perceive.py --sdf                               # SDF rebuild / ray-cast bench only

Run time on the shared 2-core CPU (2026-12-15, load ~9 from other jobs), with the first two
models: `--scenes crossing --episodes 20` 1082 s (the loop of 40 worlds x 250 steps with its
compile: 1016 s); `--scenes static --episodes 3` 490 s.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from common import add_episode_arguments

SCENE_NAMES = ("static", "crossing", "box_crossing")
MOVING_SCENES = ("crossing", "box_crossing")
# world-term margin per scene [m] (every world model): the moving scenes' 5 cm is the issue's
# bound (8 cm was what the frozen voxel world needed, 2026-12-15)
MARGINS = {"static": 0.02, "crossing": 0.05, "box_crossing": 0.05}
HOLD_SPREAD = np.array([0.03, 0.03, 0.03])  # moving scenes: held targets within +-3 cm of the start hand
MODELS = ("primitives", "voxel", "predicted", "learned")
# the cost terms each world model switches on (the others are weighted 0 in its worlds)
MODEL_TERMS = {"primitives": ("world_collision",), "voxel": ("voxel_collision",),
               "predicted": ("voxel_collision", "moving_obstacle_collision"), "learned": ("learned_scene_collision",)}
GRID = dict(origin=(-0.3, -0.8, 0.0), shape=(64, 72, 40), voxel_size=0.025)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=list(SCENE_NAMES), choices=SCENE_NAMES)
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS, help="world models to compare")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per scene and world model")
    parser.add_argument("--duration", type=float, default=5.0, help="simulated seconds per episode")
    parser.add_argument("--width", type=int, default=48, help="pixels per camera row")
    parser.add_argument("--height", type=int, default=36, help="pixel rows per camera")
    parser.add_argument("--sdf", action="store_true",
                        help="only the bench: jitted SDF rebuild (64^3 grid, 10k / 50k points) against scipy, "
                             "and the ray cast at a few resolutions; writes DIR/sdf_bench.json")
    parser.add_argument("--margin", type=float, default=None,
                        help="the world terms' margin [m] in every scene (default: 0.02 static, 0.08 crossing)")
    parser.add_argument("--bench-calls", type=int, default=20, help="timed calls per bench row")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="seeds run side by side in one loop (goals and camera noise per seed; default: --seed)")
    parser.add_argument("--voxel-size", type=float, default=GRID["voxel_size"],
                        help="the SDF grid's voxel [m] (the grid covers the same box)")
    parser.add_argument("--cameras", type=int, default=2, choices=(1, 2), help="depth cameras in the scene")
    parser.add_argument("--no-timings", action="store_true",
                        help="the episodes only: no controller-step or perception timings, no cloud figure")
    parser.add_argument("--update-bench", action="store_true",
                        help="only time the perception update (cloud in -> world out, with tracking) and the "
                             "controller step with the predicted world; writes DIR/update_bench.json")
    parser.add_argument("--no-progress", action="store_true")
    add_episode_arguments(parser, "perceive")
    parser.set_defaults(particles=200, horizon=20, iterations=2)
    args = parser.parse_args(argv)
    if min(args.episodes, args.width, args.height, args.particles, args.horizon, args.iterations,
           args.bench_calls) < 1 or not args.duration > 0:
        parser.error("--episodes, --width, --height, --particles, --horizon, --iterations, --bench-calls and "
                     "--duration must be positive")
    if args.margin is not None and not 0 <= args.margin < 0.5:
        parser.error("--margin must be in [0, 0.5) m")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.runner import mpc_overrides  # noqa: E402
from storm_jax.bench.scenes import GOAL_CENTRE, GOAL_SPREAD  # noqa: E402
from storm_jax.costs import MovingObstacleCost, VoxelCollisionCost, WorldCollisionCost  # noqa: E402
from storm_jax.costs.collision import world_clearance  # noqa: E402
from storm_jax.learned import LearnedSceneCollisionCost, LearnedSelfCollisionCost  # noqa: E402


def grid_of(args):
    """The experiment's SDF grid (the box of GRID) at --voxel-size, and its dict for the record."""
    from storm_jax.world import VoxelGrid

    extent = np.asarray(GRID["shape"]) * GRID["voxel_size"]
    shape = tuple(int(n) for n in np.round(extent / args.voxel_size).astype(int))
    fields = dict(origin=GRID["origin"], shape=shape, voxel_size=args.voxel_size)
    return VoxelGrid(**fields), fields


def cameras(args, noisy: bool = True):
    """Two cameras 90 degrees apart looking at the workspace (30 Hz; the first alone with --cameras 1)."""
    noise = dict(depth_noise_std=0.005, dropout=0.02) if noisy else {}
    target = (0.4, 0.2, 0.3)
    return (sj.DepthCamera.looking_at((1.5, -0.3, 1.0), target, width=args.width, height=args.height, **noise),
            sj.DepthCamera.looking_at((0.3, 1.5, 1.0), target, width=args.width, height=args.height,
                                      **noise))[:args.cameras]


def scene_config(name: str, robot, args, noisy: bool = True):
    from storm_jax.sim import MovingObstacle, SceneConfig
    from storm_jax.world import Box, Sphere, World

    if name == "static":
        world = World(boxes=(Box(center=(0.5, 0.05, 0.1), half_size=(0.08, 0.08, 0.1)),),
                      spheres=(Sphere(center=(0.3, -0.1, 0.45), radius=0.06),))
        return SceneConfig(obstacles=world, cameras=cameras(args, noisy))
    hand = np.asarray(sj.link_pose(robot.chain, robot.configuration("start"))[0], np.float64)
    if name == "crossing":  # through the start pose's hand, perpendicular to the forearm, at hand height
        direction = np.array([-1.0, 1.0, 0.0]) / np.sqrt(2.0)
        start, end = hand - 0.35 * direction, hand + 0.35 * direction
        start[2] = end[2] = hand[2] + 0.03
        ball = MovingObstacle(shape=Sphere(center=tuple(start), radius=0.05), end=tuple(end), speed=0.15, start_time=0.5)
        return SceneConfig(moving_obstacle=ball, cameras=cameras(args, noisy))
    # box_crossing: an 8 cm cube, faster (0.25 m/s), the other way across and a little lower
    direction = np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0)
    start, end = hand - 0.4 * direction, hand + 0.4 * direction
    start[2] = end[2] = hand[2] - 0.02
    box = MovingObstacle(shape=Box(center=tuple(start), half_size=(0.04, 0.04, 0.04)), end=tuple(end), speed=0.25,
                         start_time=0.3)
    return SceneConfig(moving_obstacle=box, cameras=cameras(args, noisy))


def goals_for(name: str, robot, count: int, seed: int):
    chain, start = robot.chain, robot.configuration("start")
    position, rotation = sj.link_pose(chain, start)
    quaternion = np.asarray(sj.matrix_to_quaternion(rotation), np.float64)
    quaternion /= np.linalg.norm(quaternion)
    rng = np.random.default_rng(seed)
    if name in MOVING_SCENES:  # hold a target near the start hand (the obstacle's path runs through it)
        return [sj.make_goal(robot, np.asarray(position) + rng.uniform(-1, 1, 3) * HOLD_SPREAD, quaternion,
                             posture_near=start) for _ in range(count)]
    return [sj.make_goal(robot, GOAL_CENTRE + rng.uniform(-1, 1, 3) * GOAL_SPREAD, quaternion, posture_near=start)
            for _ in range(count)]


def world_for(grid, scene, scene_code):
    """The controller's starting world model: the scene's primitives (the moving obstacle at its
    start), an empty SDF of `grid`, `scene_code` and an empty track, for the world updates to fill in."""
    return sj.make_world_model(primitives=scene.obstacle_world(moving=True).arrays(), voxel_sdf=grid.empty_sdf(),
                               scene_code=scene_code, moving=sj.MovingSpheres.empty(1),
                               tracking=sj.empty_track_memory(grid))


def true_clearance(robot, scene, joint_positions, times):
    """[W, T] closest approach of the link spheres to the obstacles (floor excluded), the moving
    one where its path has it at each time [T]."""
    from storm_jax.sim import moving_obstacle_path

    base = scene.obstacle_world(floor=False, moving=True).arrays()
    if scene.moving_obstacle is None:
        return np.asarray(jax.jit(lambda q: world_clearance(robot, base, q))(joint_positions))
    centres = jnp.asarray(moving_obstacle_path(scene, times), jnp.float32)

    is_box = isinstance(scene.moving_obstacle.shape, sj.world.Box)

    def one(q, centre):  # the moving obstacle is the last of its kind
        moved = (base.replace(box_centres=base.box_centres.at[-1].set(centre)) if is_box
                 else base.replace(sphere_centres=base.sphere_centres.at[-1].set(centre)))
        return world_clearance(robot, moved, q)

    return np.asarray(jax.jit(jax.vmap(jax.vmap(one), in_axes=(0, None)))(joint_positions, centres))


def perceive_function(robot, plant, grid):
    """jit: (MJX data, joints, key) -> (filtered cloud, SDF): one perception update of one world."""
    from storm_jax.sim import camera_cloud

    @jax.jit
    def perceive(data, q, key):
        raw = camera_cloud(plant, data, key)
        cloud = sj.filter_robot_points(robot.chain, q, raw, spheres_file=robot.spheres_file)
        return raw, cloud, sj.voxel_sdf_from_cloud(cloud.points, cloud.valid, grid)

    return perceive


def mjx_data_at(plant, q, time_s=0.0):
    """MJX data of the scene at joints q and time (the moving obstacle on its path), from C MuJoCo."""
    import mujoco

    from storm_jax.sim.plant import _import_mjx, place_moving_obstacle
    from storm_jax.sim import reset_mujoco

    data = reset_mujoco(plant, q)
    data.time = float(time_s)
    mujoco.mj_forward(plant.model, place_moving_obstacle(plant, data))
    return _import_mjx().put_data(plant.model, data)


def step_times(robot, config, costs, goal, world, calls: int):
    """time_calls of the jitted controller step (one world) with `costs` added to the reacher's."""
    from storm_jax.bench.timing import time_calls

    controller = sj.make_mpc(robot, config, sj.ReachTask(costs=sj.reach_costs() + costs))
    state = sj.make_state(robot.configuration("start"))
    params = controller.init(state, goal, jax.random.key(0), world=world)
    return time_calls(controller.mpc_step, [(state, params)], calls, warmup=2)


def sdf_bench(args, robot) -> dict:
    """The SDF rebuild (jitted, 64^3 at 2 cm) at 10k / 50k points vs scipy, and the ray cast."""
    from storm_jax.bench.runner import run_metadata, write_json
    from storm_jax.bench.timing import time_calls
    from storm_jax.sim import make_plant, ray_cast
    from storm_jax.world import VoxelGrid, voxel_sdf_from_points

    grid = VoxelGrid(origin=(-0.3, -0.64, 0.0), shape=(64, 64, 64), voxel_size=0.02)
    build = jax.jit(lambda p, v: sj.voxel_sdf_from_cloud(p, v, grid))
    rng = np.random.default_rng(args.seed)
    rows = []
    for count in (10_000, 20_000, 50_000):
        # points on a few spheres' surfaces inside the grid (a scan-like cloud), 10 % invalid
        centres = rng.uniform(np.asarray(grid.origin) + 0.2, np.asarray(grid.upper) - 0.2, (8, 3))
        normals = rng.normal(size=(count, 3))
        points = (centres[rng.integers(0, 8, count)] + 0.12 * normals / np.linalg.norm(normals, axis=1, keepdims=True))
        points = points.astype(np.float32)
        valid = rng.random(count) >= 0.1
        arg_sets = [(jnp.asarray(points), jnp.asarray(valid))]
        timing = time_calls(build, arg_sets, args.bench_calls, warmup=2)
        begin = time.perf_counter()
        reference = voxel_sdf_from_points(points[valid], grid.origin, grid.shape, grid.voxel_size, fill_interior=False)
        scipy_s = time.perf_counter() - begin
        error = float(np.abs(np.asarray(build(*arg_sets[0]).values) - np.asarray(reference.values)).max())
        rows.append(dict(what="sdf", grid="64^3", points=count, jax_median_ms=timing["median_ms"],
                         jax_p90_ms=timing["p90_ms"], compile_s=timing["compile_s"], scipy_ms=1e3 * scipy_s,
                         max_abs_difference_m=error))
        print(f"SDF 64^3 from {count:>6} points: jitted {timing['median_ms']:.1f} ms median (p90 {timing['p90_ms']:.1f}), "
              f"scipy {1e3 * scipy_s:.1f} ms, max |difference| {error:.1e} m", flush=True)
    scene = scene_config("crossing", robot, args)
    plant = make_plant(robot, 0.02, scene)
    data = mjx_data_at(plant, robot.configuration("start"), 1.5)
    for width, height in ((48, 36), (96, 72), (160, 120)):
        camera = sj.DepthCamera.looking_at((1.5, -0.3, 1.0), (0.4, 0.2, 0.3), width=width, height=height)
        cast = jax.jit(lambda d, camera=camera: ray_cast(plant, d, camera))
        timing = time_calls(cast, [(data,)], args.bench_calls, warmup=2)
        rows.append(dict(what="ray_cast", pixels=width * height, resolution=f"{width}x{height}",
                         geoms=int(plant.model.ngeom), jax_median_ms=timing["median_ms"], jax_p90_ms=timing["p90_ms"],
                         compile_s=timing["compile_s"]))
        print(f"ray cast {width}x{height} ({width * height} rays, {plant.model.ngeom} geoms): "
              f"{timing['median_ms']:.2f} ms median (p90 {timing['p90_ms']:.2f})", flush=True)
    result = {"metadata": run_metadata(), "rows": rows}
    args.output.mkdir(parents=True, exist_ok=True)
    write_json(args.output / "sdf_bench.json", result)
    print(f"wrote {args.output / 'sdf_bench.json'}")
    return result


def cloud_figure(path, robot, args, grid) -> dict:
    """PNG of the static scene's cloud (start pose) and an SDF slice next to the true distances;
    returns the SDF's error against the true signed distance (floor included) in the free space
    whose nearest surface is an obstacle within 0.2 m."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from storm_jax.sim import make_plant
    from storm_jax.world import world_signed_distance

    scene = scene_config("static", robot, args)
    plant = make_plant(robot, 0.02, scene)
    q = robot.configuration("start")
    raw, cloud, sdf = perceive_function(robot, plant, grid)(mjx_data_at(plant, q), jnp.asarray(q), jax.random.key(args.seed))
    points, valid, raw_valid = np.asarray(cloud.points), np.asarray(cloud.valid), np.asarray(raw.valid)
    axes = [np.asarray(grid.origin[i]) + grid.voxel_size * np.arange(grid.shape[i]) for i in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    truth = np.asarray(world_signed_distance(scene.obstacle_world(floor=True).arrays(), jnp.asarray(centres, jnp.float32)))
    to_obstacles = np.asarray(world_signed_distance(scene.obstacle_world(floor=False).arrays(),
                                                    jnp.asarray(centres, jnp.float32)))
    values = np.asarray(sdf.values)
    # the free space whose nearest surface is an obstacle within 0.2 m (the well-seen floor left out)
    near = (to_obstacles > 0) & (to_obstacles < 0.2) & (to_obstacles < centres[..., 2])
    error = np.abs(values - truth)[near]
    figure = plt.figure(figsize=(13, 4.6))
    cloud_axis = figure.add_subplot(1, 3, 1, projection="3d")
    in_grid = np.all((points >= np.asarray(grid.origin) - 0.5 * grid.voxel_size)
                     & (points <= np.asarray(grid.upper) + 0.5 * grid.voxel_size), axis=-1)
    shown = points[valid & in_grid]
    cloud_axis.scatter(*shown.T, c=shown[:, 2], s=1, cmap="viridis")
    robot_points = np.asarray(raw.points)[raw_valid & ~valid]
    cloud_axis.scatter(*robot_points.T, c="0.6", s=1)
    cloud_axis.set_title(f"cloud in the grid: {len(shown)} points,\n{len(robot_points)} on the robot removed (grey)",
                         fontsize=9)
    cloud_axis.set_xlabel("x [m]")
    cloud_axis.set_ylabel("y [m]")
    cloud_axis.view_init(elev=35, azim=-30)
    level = int(round((0.15 - grid.origin[2]) / grid.voxel_size))  # through the block (20 cm tall)
    extent = (axes[1][0], axes[1][-1], axes[0][0], axes[0][-1])
    for column, (field, title) in enumerate(((values, "voxel SDF from the cloud"), (truth, "true signed distance"))):
        axis = figure.add_subplot(1, 3, 2 + column)
        image = axis.imshow(field[:, :, level], origin="lower", extent=extent, cmap="RdBu", vmin=-0.1, vmax=0.3)
        axis.contour(axes[1], axes[0], field[:, :, level], levels=[0.0], colors="k", linewidths=1)
        axis.set_title(f"{title}, z = {axes[2][level]:.2f} m", fontsize=9)
        axis.set_xlabel("y [m]")
        axis.set_ylabel("x [m]")
        figure.colorbar(image, ax=axis, fraction=0.046, label="m")
    figure.suptitle(f"static scene, start pose, 2 cameras {args.width}x{args.height}; SDF error in the free space within "
                    f"0.2 m of an obstacle: median {100 * np.median(error):.1f} cm, p95 {100 * np.percentile(error, 95):.1f} cm",
                    fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return {"sdf_error_median_m": float(np.median(error)), "sdf_error_p95_m": float(np.percentile(error, 95)),
            "sdf_error_max_m": float(error.max()), "points_kept": int(valid.sum()),
            "robot_points_removed": int(len(robot_points)), "cloud_size": int(valid.size)}


def rerun_episode(robot, plant, grid, scene, log, world: int, goal, seed: int) -> dict:
    """One logged episode for the recording, the cloud re-rendered at every step from its joints."""
    from storm_jax.sim import moving_obstacle_path

    perceive = perceive_function(robot, plant, grid)
    joints = log.joint_positions[world]
    clouds, valids = [], []
    for step, q in enumerate(joints):
        _, cloud, _ = perceive(mjx_data_at(plant, q, (step + 1) * log.control_dt), jnp.asarray(q),
                               jax.random.fold_in(jax.random.key(seed), step))
        clouds.append(np.asarray(cloud.points))
        valids.append(np.asarray(cloud.valid))
    episode = dict(joint_positions=joints, goal_position=goal.position, goal_quaternion=goal.quaternion,
                   top_ee_paths=log.top_ee_paths[world], cloud_points=np.stack(clouds), cloud_valid=np.stack(valids),
                   boxes=np.asarray([(b.center, b.half_size) for b in scene.obstacles.boxes], np.float32).reshape(-1, 2, 3),
                   spheres=np.asarray([s.center + (s.radius,) for s in scene.obstacles.spheres], np.float32).reshape(-1, 4))
    if scene.moving_obstacle is not None:
        episode.update(moving_positions=moving_obstacle_path(scene, log.time), moving_radius=scene.moving_obstacle.shape.radius)
    return episode


def model_costs_for(margin: float) -> dict:
    """{world model: its cost terms} at the world terms' margin."""
    voxel = VoxelCollisionCost(margin=margin)
    return {"primitives": (WorldCollisionCost(margin=margin),), "voxel": (voxel,),
            "predicted": (voxel, MovingObstacleCost(margin=margin)), "learned": (LearnedSceneCollisionCost(margin=margin),)}


def summary(metrics, success, clearance, rows) -> dict:
    """The table's numbers of the worlds `rows` (an index array)."""
    closest = clearance[rows].min(-1)
    reached = metrics["reached"][rows]
    contact = metrics["scene_contact_steps"][rows]
    return {
        "episodes": int(len(rows)),
        "success_rate": float(success[rows].mean()),
        "contact_episodes": int((contact > 0).sum()),
        "min_clearance_m": float(closest.min()),
        "median_min_clearance_m": float(np.median(closest)),
        "scene_contact_steps_mean": float(contact.mean()),
        "self_contact_steps_mean": float(metrics["self_contact_steps"][rows].mean()),
        "median_time_to_reach_s": (float(np.median(metrics["time_to_reach"][rows][reached])) if reached.any() else None),
        "median_final_position_error_m": float(np.median(metrics["final_position_error"][rows])),
    }


def run_scene(name, robot, args, grid, recorded) -> dict:
    from storm_jax.bench.runner import run_reporting
    from storm_jax.sim import LoopConfig, compose_updates, episode_metrics, learned_perception_update, make_closed_loop, \
        make_plant, perception_update, tracked_obstacle_update

    chain = robot.chain
    scene = scene_config(name, robot, args)
    config = sj.MPCConfig(**mpc_overrides(args))
    margin = MARGINS[name] if args.margin is None else args.margin
    models, net = args.models, sj.load_scene_collision_net()
    seeds = args.seeds or [args.seed]
    model_costs = model_costs_for(margin)
    terms = {term.name: term for model in models for term in model_costs[model]}
    costs = (LearnedSelfCollisionCost(),) + tuple(terms.values())
    controller = sj.make_mpc(robot, config, sj.ReachTask(costs=sj.reach_costs() + costs))
    plant = make_plant(robot, config.control_dt, scene)
    tracking = sj.ObstacleTracking() if "predicted" in models else None
    updates = ([perception_update(chain, grid, plant, spheres_file=robot.spheres_file, tracking=tracking)]
               if {"voxel", "predicted"} & set(models) else []) + \
        ([learned_perception_update(chain, net, plant, spheres_file=robot.spheres_file)] if "learned" in models else [])
    if scene.moving_obstacle is not None:
        updates.insert(0, tracked_obstacle_update(scene))
    steps = int(round(args.duration / config.control_dt))
    loop = make_closed_loop(controller, plant, LoopConfig(num_steps=steps, log_top_paths=args.rerun),
                            world_update=compose_updates(*updates))
    world = world_for(grid, scene, net.empty_code())
    episodes, count = args.episodes, len(models)
    # worlds: model-major, then seed, then episode; the other models' terms weighted 0
    goals = [goal for seed in seeds for goal in goals_for(name, robot, episodes, seed)]
    keys = [key for seed in seeds for key in jax.random.split(jax.random.key(seed), episodes)]
    weights = [{term: {"weight": 0.0} for term in terms if term not in MODEL_TERMS[model]}
               for model in models for _ in goals]
    starts = np.repeat(robot.configuration("start")[None], count * len(goals), 0)
    began = time.perf_counter()
    log = run_reporting(loop, f"{name}: {count * len(goals)} worlds x {steps} steps", starts, goals * count,
                        keys * count, weights=weights, world=world)  # paired: the same goal and key per model
    loop_s = time.perf_counter() - began
    metrics = episode_metrics(log, chain)
    clearance = true_clearance(robot, scene, log.joint_positions, log.time)
    if name in MOVING_SCENES:  # dodged: no scene contact (obstacle or floor), and back at the target at the end
        from storm_jax.tasks.metrics import POSITION_TOLERANCE

        success = (metrics["scene_contact_steps"] == 0) & (metrics["final_position_error"] <= POSITION_TOLERANCE)
    else:
        success = metrics["success"]
    record = {"loop_wall_s": round(loop_s, 1), "steps": steps, "margin_m": margin, "seeds": seeds,
              "worlds": count * len(goals), "models": {}, "by_seed": {str(seed): {} for seed in seeds}}
    per_model = len(goals)
    for index, model in enumerate(models):
        rows = np.arange(index * per_model, (index + 1) * per_model)
        record["models"][model] = summary(metrics, success, clearance, rows)
        for position, seed in enumerate(seeds):
            record["by_seed"][str(seed)][model] = summary(metrics, success, clearance,
                                                          rows[position * episodes:(position + 1) * episodes])
        record["models"][model]["episodes_detail"] = [
            {"success": bool(success[r]), "min_clearance_m": float(clearance[r].min()),
             "scene_contact_steps": int(metrics["scene_contact_steps"][r]),
             "final_position_error_m": float(metrics["final_position_error"][r])} for r in rows]
        if args.rerun:
            recorded.append(rerun_episode(robot, plant, grid, scene, log, index * per_model, goals[0], args.seed))
    if args.no_timings:
        return record
    from storm_jax.bench.timing import time_calls

    timings = {model: step_times(robot, config, (LearnedSelfCollisionCost(),) + model_costs[model], goals[0], world,
                                 args.bench_calls) for model in models}
    for model in models:
        record["models"][model]["controller_step_ms"] = timings[model]["median_ms"]
        record["models"][model]["controller_step_p90_ms"] = timings[model]["p90_ms"]
    perceive = perceive_function(robot, plant, grid)
    data = mjx_data_at(plant, robot.configuration("start"), 1.0)
    perception_timing = time_calls(lambda d, q, k: perceive(d, q, k)[2], [(data, jnp.asarray(robot.configuration("start")),
                                                                            jax.random.key(0))], args.bench_calls, 2)

    def encode(d, q, k):  # cast + self-filter + encode (the SDF left unused: XLA drops it)
        cloud = perceive(d, q, k)[1]
        return net.encode(cloud.points, cloud.valid)

    encode = jax.jit(encode)
    learned_timing = time_calls(encode, [(data, jnp.asarray(robot.configuration("start")), jax.random.key(0))],
                                args.bench_calls, 2) if "learned" in models else {"median_ms": None}
    record.update(perception_update_ms=perception_timing["median_ms"],
                  learned_perception_update_ms=learned_timing["median_ms"])
    return record


def update_bench(args, robot) -> dict:
    """The perception update on its own, jitted, one world: (a) a cloud in -> the world out
    (`world_from_cloud` with tracking: self-filter, SDF on the experiment's grid, tracker), for
    one and two 48 x 36 cameras' clouds (the user's point-cloud path runs this); (b) the MJX ray
    cast of the crossing scene's cameras + (a); (c) the controller step with the predicted world
    (voxel + moving terms) and (b) + (c): the per-step compute of the closed loop on this device,
    against the 20 ms of a 50 Hz loop (on the CPU only)."""
    from storm_jax.bench.runner import run_metadata, write_json
    from storm_jax.bench.timing import time_calls
    from storm_jax.sim import camera_cloud, make_plant

    grid, grid_fields = grid_of(args)
    tracking = sj.ObstacleTracking()
    q = jnp.asarray(robot.configuration("start"), jnp.float32)
    world = world_for(grid, scene_config("crossing", robot, args, noisy=False), sj.load_scene_collision_net().empty_code())
    update = jax.jit(lambda w, c, t: sj.world_from_cloud(robot, grid, w, c, q, t, tracking=tracking))
    rows = []
    config = sj.MPCConfig(**mpc_overrides(args))
    for count in (1, 2):
        args.cameras = count
        scene = scene_config("crossing", robot, args)
        plant = make_plant(robot, config.control_dt, scene)
        data = mjx_data_at(plant, robot.configuration("start"), 1.5)
        cloud = jax.jit(lambda d, k, plant=plant: camera_cloud(plant, d, k))(data, jax.random.key(0))
        timing = time_calls(update, [(world, cloud, jnp.float32(1.5))], args.bench_calls, warmup=2)
        rows.append(dict(what="cloud -> world (filter + SDF + tracker)", cameras=count, points=int(cloud.valid.size),
                         median_ms=timing["median_ms"], p90_ms=timing["p90_ms"], compile_s=timing["compile_s"]))
        cast_update = jax.jit(lambda d, k, w, plant=plant: update(w, camera_cloud(plant, d, k), jnp.float32(1.5)))
        timing = time_calls(cast_update, [(data, jax.random.key(0), world)], args.bench_calls, warmup=2)
        rows.append(dict(what="ray cast + cloud -> world", cameras=count, points=int(cloud.valid.size),
                         median_ms=timing["median_ms"], p90_ms=timing["p90_ms"], compile_s=timing["compile_s"]))
        if count == 1:
            one_camera = timing["median_ms"]
    if jax.default_backend() == "cpu":  # the CPU loop's budget; on a GPU the update alone is asked for
        goal = goals_for("crossing", robot, 1, args.seed)[0]
        step = step_times(robot, config, (LearnedSelfCollisionCost(),) + model_costs_for(0.05)["predicted"], goal,
                          world, args.bench_calls)
        rows.append(dict(what="controller step (voxel + moving terms)", particles=args.particles, horizon=args.horizon,
                         iterations=args.iterations, median_ms=step["median_ms"], p90_ms=step["p90_ms"],
                         compile_s=step["compile_s"]))
        rows.append(dict(what="one camera: cast + update + controller step (per 50 Hz step, 20 ms budget)",
                         cameras=1, median_ms=one_camera + step["median_ms"]))
    for row in rows:
        print(f"{row['what']}{' x' + str(row['cameras']) if 'cameras' in row else ''}: {row['median_ms']:.3f} ms median",
              flush=True)
    result = {"metadata": run_metadata(), "device": str(jax.devices()[0].device_kind), "grid": grid_fields,
              "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}, "rows": rows}
    args.output.mkdir(parents=True, exist_ok=True)
    write_json(args.output / "update_bench.json", result)
    print(f"wrote {args.output / 'update_bench.json'} (device: {result['device']})")
    return result


def main(argv=None) -> int:
    args = parse_args(argv)
    from common import record_rerun
    from storm_jax.bench.runner import format_table, run_metadata, write_json

    robot = sj.load_robot("franka_panda")
    if args.sdf:
        sdf_bench(args, robot)
        return 0
    if args.update_bench:
        update_bench(args, robot)
        return 0
    grid, grid_fields = grid_of(args)
    began = time.perf_counter()
    results = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}, "grid": grid_fields,
               "metadata": run_metadata(), "scenes": {}}
    print(f"{len(args.scenes)} scene(s) x {len(args.models)} world models x {args.episodes} episode(s) of {args.duration:g} s, "
          f"{args.particles} particles x {args.horizon} steps x {args.iterations} iterations, {args.cameras} camera(s) "
          f"{args.width}x{args.height} at 30 Hz, SDF grid {grid.shape} x {grid.voxel_size} m", flush=True)
    recorded, rows = [], []
    for name in args.scenes:
        record = run_scene(name, robot, args, grid, recorded)
        results["scenes"][name] = record
        perception = {"voxel": record.get("perception_update_ms"), "predicted": record.get("perception_update_ms"),
                      "learned": record.get("learned_perception_update_ms")}
        for seed, models in record["by_seed"].items():
            for model, values in models.items():
                rows.append({"scene": name, "seed": seed, "model": model, **values,
                             "controller_step_ms": record["models"][model].get("controller_step_ms"),
                             "perception_ms": perception.get(model)})
    args.output.mkdir(parents=True, exist_ok=True)
    written = [args.output / "results.json"]
    if not args.no_timings:
        results["cloud_sdf"] = cloud_figure(args.output / "cloud_sdf.png", robot, args, grid)
        written.append(args.output / "cloud_sdf.png")
    results["wall_time_s"] = round(time.perf_counter() - began, 1)
    write_json(args.output / "results.json", results)
    for row in rows:
        row["min_clearance_cm"] = 100 * row["min_clearance_m"]
        row["success_count"] = f"{round(row['success_rate'] * row['episodes'])}/{row['episodes']}"
        row["time_to_reach"] = row["median_time_to_reach_s"]
    print(format_table(rows, [("scene", "scene", ""), ("seed", "seed", ""), ("model", "world model", ""),
                              ("success_count", "success", ""), ("contact_episodes", "episodes with contact", "d"),
                              ("min_clearance_cm", "min clearance cm", "+.1f"),
                              ("time_to_reach", "time to goal s", ".2f"),
                              ("controller_step_ms", "step ms", ".1f"), ("perception_ms", "perception ms", ".1f")]))
    if "cloud_sdf" in results:
        cloud = results["cloud_sdf"]
        print(f"static scene SDF vs true distances (free space within 0.2 m of an obstacle): median "
              f"{100 * cloud['sdf_error_median_m']:.1f} cm, p95 {100 * cloud['sdf_error_p95_m']:.1f} cm")
    if args.rerun:
        written.append(record_rerun(args.output / "episodes.rrd", robot, recorded, 0.02))
    print(f"wrote {', '.join(str(p) for p in written)} ({results['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
