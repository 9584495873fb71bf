"""Trains the learned scene-collision checker (storm_jax.learned.scene_collision): a point-cloud
encoder of random primitive scenes and a query head that predicts the signed distance at points.

Data, drawn fresh for every step on the device (no dataset on disk): random scenes of 1-6 spheres
and boxes in the Panda's workspace (`random_primitive_scene`), scan-like clouds of their surfaces
(`surface_cloud`: faces toward two random viewpoints, noise, dropout), and queries near the
surfaces and uniform in the workspace (`query_points`) labelled with the exact signed distance
(`world_signed_distance`), clipped to the net's clearance range. optax Adam on the MSE in
decimetres with extra weight near contact. The report is measured on fixed test scenes of another
seed, and on clouds from the MJX camera pipeline (`storm_jax.sim.perception`: two noisy cameras
ray-casting the same kind of scenes) to show the domain gap.

    python experiments/train_scene_collision.py                  # 6000 steps (the shipped net: 762 s here)
    python experiments/train_scene_collision.py --quick          # smoke run (seconds), no files written

Writes robots/franka_panda/scene_collision_net.npz (--weights) and the report
experiments/measurements/scene_collision_training_cpu_<date>.json (--report).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path


NEAR_BAND = 0.01  # "near contact": truly within 1 cm of contact or penetrating


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes-per-step", type=int, default=16)
    parser.add_argument("--cloud", type=int, default=1024, help="cloud points per training scene")
    parser.add_argument("--queries", type=int, default=512, help="queries per training scene")
    parser.add_argument("--steps", type=int, default=6000,
                        help="training steps (the cosine learning-rate schedule spans them)")
    parser.add_argument("--time-budget", type=float, default=840.0, help="seconds of training at most")
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--near-weight", type=float, default=4.0,
                        help="loss weight of the queries within 5 cm of a surface (the others: 1)")
    parser.add_argument("--test-scenes", type=int, default=64)
    parser.add_argument("--camera-scenes", type=int, default=8, help="test scenes seen through the MJX cameras")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="tiny run, writes nothing")
    parser.add_argument("--weights", type=Path, default=Path("robots/franka_panda/scene_collision_net.npz"))
    parser.add_argument("--report", type=Path, default=None,
                        help="default experiments/measurements/scene_collision_training_cpu_<date>.json")
    args = parser.parse_args(argv)
    if min(args.scenes_per_step, args.cloud, args.queries, args.steps, args.test_scenes) < 1 or args.camera_scenes < 0:
        parser.error("sizes must be positive")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.timing import time_calls  # noqa: E402
from storm_jax.learned.scene_collision import (  # noqa: E402
    TARGET_SCALE,
    ClearanceHead,
    SceneCollisionConfig,
    SceneCollisionNet,
    init_scene_collision_net,
    query_points,
    random_primitive_scene,
    save_scene_collision_net,
    surface_cloud,
)


def batch(key, scenes: int, cloud: int, queries: int):
    """(points [B, N, 3], valid [B, N], queries [B, Q, 3], distances [B, Q]) of fresh scenes."""
    def one(key):
        scene_key, cloud_key, query_key = jax.random.split(key, 3)
        world = random_primitive_scene(scene_key)
        points, valid = surface_cloud(cloud_key, world, cloud)
        q, d = query_points(query_key, world, queries)
        return points, valid, q, d

    return jax.vmap(one)(jax.random.split(key, scenes))


def predict(params, config, points, valid, queries):
    """Raw head output [B, Q] (decimetres, unclipped) for a batch, through SceneCollisionNet's
    normalisation and cropping."""
    net = SceneCollisionNet(params, config)

    def one(p, v, q):
        code = net.encode(p, v)
        raw = ClearanceHead(config).apply({"params": params["head"]}, net.normalise(q), code.scale, code.shift)
        return raw

    return jax.vmap(one)(points, valid, queries)


def train(config: SceneCollisionConfig, args):
    net = init_scene_collision_net(config, jax.random.key(args.seed))
    schedule = optax.cosine_decay_schedule(args.lr, args.steps, alpha=0.05)
    optimiser = optax.adam(schedule)
    state = optimiser.init(net.params)
    low, high = config.clearance_range

    def loss_fn(params, key):
        points, valid, queries, distances = batch(key, args.scenes_per_step, args.cloud, args.queries)
        target = TARGET_SCALE * jnp.clip(distances, low, high)
        weight = jnp.where(distances < 0.05, args.near_weight, 1.0)
        error = predict(params, config, points, valid, queries) - target
        # over-predicted clearance near contact (a missed collision) costs twice an under-prediction
        weight = weight * jnp.where((error > 0) & (distances < 0.05), 2.0, 1.0)
        return (weight * error ** 2).sum() / weight.sum()

    @jax.jit
    def steps(params, state, key):
        def step(carry, key):
            params, state = carry
            loss, grads = jax.value_and_grad(loss_fn)(params, key)
            updates, state = optimiser.update(grads, state, params)
            return (optax.apply_updates(params, updates), state), loss

        (params, state), losses = jax.lax.scan(step, (params, state), jax.random.split(key, 10))
        return params, state, losses.mean()

    params, history, started, done = net.params, [], time.perf_counter(), 0
    key = jax.random.key(args.seed + 1)
    while done < args.steps and time.perf_counter() - started < args.time_budget:
        params, state, loss = steps(params, state, jax.random.fold_in(key, done))
        done += 10
        history.append(float(loss))
        if len(history) % 20 == 0:
            print(f"step {done}: loss {np.mean(history[-20:]):.4f} dm^2 ({time.perf_counter() - started:.0f} s)",
                  flush=True)
    return SceneCollisionNet(jax.tree.map(np.asarray, params), config), {
        "steps": done, "seconds": round(time.perf_counter() - started, 1), "loss_first": history[0],
        "loss_last_20": float(np.mean(history[-20:]))}


def evaluate(net, points, valid, queries, distances) -> dict:
    """Per-query metrics against the exact signed distance, of clouds [S, N, 3] / [S, N] and
    queries [S, Q, 3] / [S, Q]."""
    low, high = net.config.clearance_range
    predicted = np.asarray(jax.jit(jax.vmap(lambda p, v, q: net.distance(net.encode(p, v), q)))(
        points, valid, queries)).ravel()
    truth = np.asarray(distances).ravel()
    clipped = np.clip(truth, low, high)
    error = np.abs(predicted - clipped)
    colliding = truth <= 0
    near = truth < NEAR_BAND  # within 1 cm of contact, or penetrating
    baseline = np.abs(clipped - clipped.mean())
    return {
        "queries": int(truth.size),
        "mae_m": float(error.mean()),
        "median_abs_error_m": float(np.median(error)),
        "mae_within_10cm_m": float(error[truth < 0.1].mean()),
        "mean_baseline_mae_m": float(baseline.mean()),
        "collision_accuracy": float(((predicted <= 0) == colliding).mean()),
        "colliding_fraction": float(colliding.mean()),
        "near_contact_queries": int(near.sum()),
        # what a cost sees as free: predicted clearance > 0 (no margin) or > 2 cm (the default margin)
        "false_negative_rate_near_contact": float((predicted[near] > 0).mean()),
        "false_negative_rate_near_contact_2cm_margin": float((predicted[near] > 0.02).mean()),
        "false_positive_rate_beyond_5cm": float((predicted[truth > 0.05] <= 0).mean()),
    }


def test_set(key, scenes: int, cloud: int, queries: int):
    return jax.jit(lambda k: batch(k, scenes, cloud, queries))(key)


def camera_test_set(args, scenes: int, queries: int, seed: int):
    """Clouds of `scenes` random scenes ray-cast by the MJX cameras of experiments/perceive.py (two
    48 x 36 cameras, 5 mm noise, 2 % dropout; floor included, as the real pipeline sees it), with
    queries of the same scenes."""
    from storm_jax.sim import SceneConfig, camera_cloud, make_plant
    from storm_jax.sim.plant import _import_mjx
    from storm_jax.world import Box, Sphere, World
    import mujoco

    robot = sj.load_robot("franka_panda")
    noise = dict(depth_noise_std=0.005, dropout=0.02)
    target = (0.4, 0.2, 0.3)
    cameras = (sj.DepthCamera.looking_at((1.5, -0.3, 1.0), target, width=48, height=36, **noise),
               sj.DepthCamera.looking_at((0.3, 1.5, 1.0), target, width=48, height=36, **noise))
    key = jax.random.key(seed)
    clouds, valids, all_queries, all_distances = [], [], [], []
    q_start = robot.configuration("start")
    for index in range(scenes):
        world_key, query_key, cloud_key = jax.random.split(jax.random.fold_in(key, index), 3)
        arrays = jax.device_get(random_primitive_scene(world_key))
        spheres = tuple(Sphere(center=tuple(map(float, c)), radius=float(r))
                        for c, r, m in zip(arrays.sphere_centres, arrays.sphere_radii, arrays.sphere_mask) if m)
        boxes = []
        for c, h, rot, m in zip(arrays.box_centres, arrays.box_half_sizes, arrays.box_rotations, arrays.box_mask):
            if m:
                quaternion = np.asarray(sj.matrix_to_quaternion(jnp.asarray(rot)), np.float64)
                boxes.append(Box(center=tuple(map(float, c)), half_size=tuple(map(float, h)),
                                 quaternion=tuple(quaternion / np.linalg.norm(quaternion))))
        world = World(spheres=spheres, boxes=tuple(boxes))
        plant = make_plant(robot, 0.02, SceneConfig(obstacles=world, cameras=cameras))
        data = mujoco.MjData(plant.model)
        data.qpos[: robot.chain.dof] = q_start
        mujoco.mj_forward(plant.model, data)
        cloud = jax.jit(lambda d, k: camera_cloud(plant, d, k))(_import_mjx().put_data(plant.model, data), cloud_key)
        cloud = sj.filter_robot_points(robot.chain, jnp.asarray(q_start), cloud, spheres_file=robot.spheres_file)
        q, d = query_points(query_key, arrays, queries)
        clouds.append(np.asarray(cloud.points))
        valids.append(np.asarray(cloud.valid))
        all_queries.append(np.asarray(q))
        all_distances.append(np.asarray(d))
    return tuple(jnp.asarray(np.stack(v)) for v in (clouds, valids, all_queries, all_distances))


def query_ms(net, spheres: int = 74, particles: int = 500, horizon: int = 30, calls: int = 10) -> float:
    """Median time [ms] of the head on particles x horizon x spheres points (the Panda's 74 moving
    spheres: one cost evaluation of a 500 x 30 MPC step)."""
    code = net.encode(jnp.zeros((16, 3)) + 0.4, jnp.ones(16, bool))
    points = jax.random.uniform(jax.random.key(0), (particles, horizon, spheres, 3), minval=-0.2, maxval=0.8)
    return round(time_calls(jax.jit(net.distance), [(code, points)], calls, warmup=1)["median_ms"], 1)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.quick:
        args.steps, args.test_scenes, args.camera_scenes, args.cloud, args.queries = 20, 4, 1, 256, 64
    config = SceneCollisionConfig()
    began = time.perf_counter()
    net, history = train(config, args)
    print(f"trained {history['steps']} steps in {history['seconds']} s", flush=True)
    report = {"config": {k: v for k, v in vars(config).items()}, "training": history,
              "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
              "near_band_m": NEAR_BAND}
    test_key = jax.random.key(args.seed + 1000)
    train_like = test_set(jax.random.key(args.seed + 2000), args.test_scenes, args.cloud, args.queries)
    report["train_distribution_fresh"] = evaluate(net, *train_like)
    report["test"] = evaluate(net, *test_set(test_key, args.test_scenes, args.cloud, args.queries))
    if args.camera_scenes:
        report["test_camera_clouds"] = evaluate(net, *camera_test_set(args, args.camera_scenes, args.queries,
                                                                      args.seed + 3000))
    report["query_ms_500x30x74"] = query_ms(net, calls=3 if args.quick else 10)
    encode = jax.jit(net.encode)
    report["encode_ms_3456_points"] = round(time_calls(encode, [(jnp.zeros((3456, 3)), jnp.ones(3456, bool))],
                                                       3 if args.quick else 10, warmup=1)["median_ms"], 2)
    from storm_jax.bench.runner import run_metadata

    report["metadata"] = run_metadata()
    report["total_seconds"] = round(time.perf_counter() - began, 1)
    print(json.dumps({k: v for k, v in report.items() if k != "metadata"}, indent=1))
    if args.quick:
        return 0
    args.weights.parent.mkdir(parents=True, exist_ok=True)
    save_scene_collision_net(args.weights, net)
    path = args.report or Path("experiments/measurements") / \
        f"scene_collision_training_cpu_{datetime.date.today().isoformat()}.json"
    from storm_jax.bench.runner import write_json

    write_json(path, report)
    print(f"wrote {args.weights} ({args.weights.stat().st_size / 1e3:.0f} kB) and {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
