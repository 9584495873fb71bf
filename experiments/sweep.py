"""Sweep controller settings on one batch of reaching goals, on the MJX plant (or, with --plant
kinematic, on the controller's own model: the same sweep without the physics, much cheaper to compile).

Each setting of a grid (the Cartesian product of the values given) or of a JSON list runs the
same goals and seeds; the script writes DIR/sweep.csv (a row per setting: the setting and the
summary metrics) and DIR/sweep.png. Episodes are sharded over `jax.devices()`. The settings that
share a compiled loop are one batch of storm_jax.bench.tune (evaluate_batch), run in this process
or, with --ray, by the same Ray executor as experiments/tune.py's studies.

    python experiments/sweep.py --grid particles=100,500 sampler=halton_bspline,random_bspline
    python experiments/sweep.py --grid beta=0.3,1,3,10 goal_pose.orientation_weight=10,25,40,60   # one compile
    python experiments/sweep.py --list settings.json      # [{"particles": 500, "beta": 10}, ...]
    python experiments/sweep.py --grid particles=100,500 --ray local   # each compiled loop a Ray task

Static settings (each distinct combination compiles its own loop): particles, horizon, iterations,
gamma, step_size_mean, step_size_covariance, initial_covariance, covariance_floor, covariance_type
(scalar, per_joint), adapt_covariance, null_particles, sampler (halton_bspline, random_bspline,
halton_comb, random_comb, halton, random), fixed_bank, num_knots, refine_steps, refine_method (adam,
lbfgs), refine_learning_rate (MPCConfig.refine: gradient steps on the sampled plan).

Runtime settings (data in the controller's params: all the settings that share their static part
run as one batch of worlds through ONE compiled loop): beta (the MPPI temperature) and any cost
weight as TERM.FIELD, e.g. goal_pose.orientation_weight, stop.weight, manipulability.weight (the
terms of ReachTask(): goal_pose, stop, joint_bounds, manipulability; fields ending in "weight").
`--compile-each` bakes each setting's runtime values into its own task / config instead (one compile
per setting, as a controller with static weights needs): the same numbers, for comparing the cost.
"""

from __future__ import annotations

import argparse
import csv
import functools
import itertools
import json
import sys
import time
from pathlib import Path

from common import GOAL_SET_NAMES


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--grid", nargs="+", default=[], metavar="NAME=V1,V2", help="a grid of settings")
    source.add_argument("--list", type=Path, help="a JSON file with a list of settings")
    parser.add_argument("--episodes", type=int, default=16, help="goals per setting (default 16)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=4.0, help="simulated seconds per episode")
    parser.add_argument("--spread", type=float, default=1.0, help="goal spread around the start [rad]")
    parser.add_argument("--goal-set", choices=["spread", *GOAL_SET_NAMES], default="spread",
                        help="goals: 'spread' (sample_reaching_goals with --spread, the default) or one of the "
                             "benchmark's versioned goal sets (sample_goal_set: collision-free goal configurations)")
    parser.add_argument("--no-ik-posture", action="store_true",
                        help="goals without the IK posture nearest to the start (make_goal's posture_near): the "
                             "default task's posture term is then off")
    parser.add_argument("--min-manipulability", type=float, default=None,
                        help="keep goals above this manipulability (default: the default cost stack's threshold)")
    parser.add_argument("--chunk-size", type=int, default=None, help="worlds per loop call (default: all)")
    parser.add_argument("--output", type=Path, default=Path("results/sweep"))
    parser.add_argument("--no-progress", action="store_true", help="no progress bars inside a setting")
    parser.add_argument("--plant", choices=("mjx", "kinematic"), default="mjx",
                        help="mjx (default): the physics plant; kinematic: the controller's own model as the plant")
    parser.add_argument("--ray", default=None, metavar="local|ADDRESS",
                        help="run each compiled loop's settings as a Ray task (storm_jax.bench.tune.RayExecutor): "
                             "'local' starts an instance on this machine, else a cluster address")
    parser.add_argument("--compile-each", action="store_true",
                        help="bake every setting's weights into its own task and compile one loop per setting "
                             "(the way a static-weight controller must; for comparing compile counts and time)")
    args = parser.parse_args(argv)
    if args.episodes < 1 or not args.duration > 0:
        parser.error("--episodes must be >= 1 and --duration > 0")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.costs.terms import default_min_manipulability  # noqa: E402

# setting name -> (parser of one value, how it changes an MPCConfig)
SETTINGS = {
    "particles": (int, lambda c, v: c.replace(num_particles=v)),
    "horizon": (int, lambda c, v: c.replace(horizon=v)),
    "iterations": (int, lambda c, v: c.replace(iterations=v)),
    "gamma": (float, lambda c, v: c.replace(gamma=v)),
    "step_size_mean": (float, lambda c, v: c.replace(step_size_mean=v)),
    "step_size_covariance": (float, lambda c, v: c.replace(step_size_covariance=v)),
    "initial_covariance": (float, lambda c, v: c.replace(initial_covariance=v)),
    "covariance_floor": (float, lambda c, v: c.replace(covariance_floor=v)),
    "covariance_type": (str, lambda c, v: c.replace(covariance_type=v)),
    "adapt_covariance": (lambda s: str(s).lower() in ("1", "true", "yes", "on"),
                         lambda c, v: c.replace(adapt_covariance=v)),
    "null_particles": (int, lambda c, v: c.replace(num_null_particles=v)),
    "sampler": (str, lambda c, v: c.replace(sampler=sj.SamplerConfig(**{**vars(c.sampler), "strategy": v}))),
    "fixed_bank": (lambda s: str(s).lower() in ("1", "true", "yes", "on"),
                   lambda c, v: c.replace(sampler=sj.SamplerConfig(**{**vars(c.sampler), "fixed_bank": v}))),
    "num_knots": (int, lambda c, v: c.replace(sampler=sj.SamplerConfig(**{**vars(c.sampler), "num_knots": v}))),
    "refine_steps": (int, lambda c, v: c.replace(refine=sj.RefineConfig(**{**vars(c.refine), "steps": v}))),
    "refine_method": (str, lambda c, v: c.replace(refine=sj.RefineConfig(**{**vars(c.refine), "method": v}))),
    "refine_learning_rate": (float, lambda c, v: c.replace(refine=sj.RefineConfig(**{**vars(c.refine),
                                                                                       "learning_rate": v}))),
}
# summary key -> CSV column, the unit in its name (rates are fractions of the episodes; "self" is
# robot into robot, "floor" robot into the floor: the sweep's scene has no obstacles)
METRICS = {
    "success_rate": "success_rate",
    "reach_rate": "reach_rate",
    "median_final_position_error": "median_final_position_error_m",
    "p95_final_position_error": "p95_final_position_error_m",
    "median_final_orientation_error": "median_final_orientation_error_rad",
    "median_time_to_reach": "median_time_to_reach_s",
    "max_joint_limit_violation": "max_joint_limit_violation_rad",
    "max_self_penetration": "max_self_penetration_m",
    "max_scene_penetration": "max_floor_penetration_m",
    "median_jerk_rms": "median_jerk_rms_rad_s3",
    "max_tracking_error": "max_joint_tracking_error_rad",
}
# (CSV column, panel title, scale, top of the y axis or None: from the values) of the plot
PANELS = (
    ("success_rate", "held to the end [%]", 100.0, 105.0),
    ("median_final_position_error_m", "median final error [mm]", 1000.0, None),
    ("median_time_to_reach_s", "median time to reach [s]", 1.0, None),
    ("median_jerk_rms_rad_s3", "median RMS jerk [rad/s^3]", 1.0, None),
)


def is_runtime(name: str) -> bool:
    """beta or TERM.FIELD: a value in the params pytree, not in the static config."""
    return name == "beta" or "." in name


def check_runtime_name(name: str, where: str) -> None:
    if name == "beta":
        return
    term, _, field = name.partition(".")
    terms = {t.name: t for t in sj.ReachTask().costs}
    if term not in terms or field not in terms[term].weight_fields():
        known = ", ".join(f"{t}.{f}" for t, c in terms.items() for f in c.weight_fields())
        raise SystemExit(f"{where}: unknown setting {name!r}; runtime weights: beta, {known}")


def parse_value(name: str, value):
    return float(value) if is_runtime(name) else SETTINGS[name][0](value)


def parse_grid(items: list[str]) -> list[dict]:
    axes = []
    for item in items:
        name, _, values = item.partition("=")
        if not values or not (name in SETTINGS or is_runtime(name)):
            raise SystemExit(f"bad --grid item {item!r}: use NAME=V1,V2 with NAME in {', '.join(SETTINGS)}, beta "
                             "or a cost weight TERM.FIELD")
        if is_runtime(name):
            check_runtime_name(name, "--grid")
        parse = lambda v, name=name: parse_value(name, v)  # noqa: E731
        axes.append([(name, parse(v)) for v in values.split(",")])
    return [dict(combo) for combo in itertools.product(*axes)] if axes else [{}]


def parse_list(path: Path) -> list[dict]:
    settings = json.loads(path.read_text())
    if not isinstance(settings, list) or not all(isinstance(s, dict) for s in settings):
        raise SystemExit(f"{path} must hold a JSON list of objects")
    for setting in settings:
        unknown = {k for k in setting if k not in SETTINGS and not is_runtime(k)}
        if unknown:
            raise SystemExit(f"{path}: unknown setting(s) {sorted(unknown)}; known: {', '.join(SETTINGS)}, beta, "
                             "TERM.FIELD")
        for name in setting:
            if is_runtime(name):
                check_runtime_name(name, str(path))
    return [{k: parse_value(k, v) for k, v in s.items()} for s in settings]


def build_config(base: sj.MPCConfig, setting: dict) -> sj.MPCConfig:
    """The static part of a setting applied to `base`."""
    config = base
    for name, value in setting.items():
        if not is_runtime(name):
            config = SETTINGS[name][1](config, value)
    return config


def baked_task(task: sj.ReachTask, weights: dict) -> sj.ReachTask:
    """The task with `weights` ({term: {field: value}}) written into its terms' static config."""
    import dataclasses

    return dataclasses.replace(task, costs=tuple(dataclasses.replace(term, **weights.get(term.name, {}))
                                                 for term in task.costs))


def runtime_weights(setting: dict) -> tuple[dict, float | None]:
    """The runtime part of a setting: ({term: {field: value}}, temperature or None)."""
    weights = {}
    for name, value in setting.items():
        if is_runtime(name) and name != "beta":
            term, _, field = name.partition(".")
            weights.setdefault(term, {})[field] = value
    return weights, setting.get("beta")


def plot(path: Path, rows: list[dict]) -> None:
    """One bar panel per PANELS entry, each bar labelled with its value ("n/a": no episode reached)."""
    import math

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [row["setting"] or "default" for row in rows]
    figure, axes = plt.subplots(1, len(PANELS), figsize=(2.4 * len(PANELS) + 0.8 * len(rows), 4))
    for axis, (key, title, scale, fixed_top) in zip(axes, PANELS):
        values = [scale * row[key] if row[key] is not None and math.isfinite(row[key]) else None for row in rows]
        bars = axis.bar(range(len(rows)), [0.0 if v is None else v for v in values])
        axis.bar_label(bars, ["n/a" if v is None else f"{v:.3g}" for v in values], fontsize=7)
        top = max([v for v in values if v is not None] + [0.0])
        axis.set_ylim(0.0, fixed_top or (1.2 * top if top > 0 else 1.0))  # all zero: a zero baseline, not +-0.04
        axis.set_xticks(range(len(rows)), labels, rotation=60, ha="right", fontsize=7)
        axis.set_title(title, fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> int:
    args = parse_args(argv)
    begun = time.perf_counter()

    settings = parse_list(args.list) if args.list else parse_grid(args.grid)
    base = sj.MPCConfig()
    task = sj.ReachTask()
    if args.min_manipulability is None:
        args.min_manipulability = default_min_manipulability(task.costs)
    configs = [build_config(base, s) for s in settings]  # all validated before anything runs

    from tqdm import tqdm

    from storm_jax.bench.tune import TrialBatch, TrialSpec, TuneProblem, evaluate_batch, make_executor

    problem = TuneProblem(plant=args.plant, episodes=args.episodes, duration=args.duration, seed=args.seed,
                          spread=args.spread, goal_set=args.goal_set, min_manipulability=args.min_manipulability,
                          ik_posture=not args.no_ik_posture, timing_calls=0, chunk_size=args.chunk_size)
    args.output.mkdir(parents=True, exist_ok=True)
    print(f"{len(settings)} setting(s) x {args.episodes} episodes of {args.duration:g} s, {args.plant} plant, on "
          f"{len(jax.devices())} device(s): {', '.join(str(d) for d in jax.devices())}", flush=True)
    # settings that differ only in runtime values share one compiled loop: one batch of
    # settings x episodes worlds (storm_jax.bench.tune.evaluate_batch), each setting's episodes
    # with the same goals and keys as any other's; a trial number is the setting's index
    if args.compile_each:  # the runtime values become static: a task and a config per setting
        batches = []
        for index, (setting, config) in enumerate(zip(settings, configs)):
            values, temperature = runtime_weights(setting)
            config = config if temperature is None else config.replace(beta=temperature)
            batches.append(TrialBatch(problem, config, baked_task(task, values), (TrialSpec(index),)))
    else:
        shared: dict = {}
        for index, (setting, config) in enumerate(zip(settings, configs)):
            shared.setdefault(config, []).append(TrialSpec(index, *runtime_weights(setting)))
        batches = [TrialBatch(problem, config, task, tuple(members)) for config, members in shared.items()]
    evaluate = functools.partial(evaluate_batch, progress=not args.no_progress and args.ray is None)
    rows, compiles = [None] * len(settings), 0
    with make_executor(args.ray, evaluate=evaluate) as executor:
        for batch, results in tqdm(executor.map_unordered(batches), total=len(batches), desc="compiled loops",
                                   unit="loop"):
            if isinstance(results, BaseException):
                raise SystemExit(f"settings {[t.number for t in batch.trials]} failed: {results!r}")
            compiles += results[0]["compiled"]
            for result in results:
                setting = settings[result["number"]]
                summary = result["summary"]
                row = {"setting": " ".join(f"{k}={v}" for k, v in setting.items()), **setting,
                       **{column: summary[key] for key, column in METRICS.items()}, "wall_time_s": result["wall_s"]}
                rows[result["number"]] = row
                tqdm.write(f"{row['setting'] or 'default'}: held to the end {100 * row['success_rate']:.0f} %, "
                           f"median final error {100 * row['median_final_position_error_m']:.2f} cm")
    print(f"{len(settings)} setting(s) ran through {compiles} compiled loop(s) in {time.perf_counter() - begun:.0f} s",
          flush=True)
    columns = ["setting", *sorted({k for s in settings for k in s}), *METRICS.values(), "wall_time_s"]
    with open(args.output / "sweep.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    plot(args.output / "sweep.png", rows)
    print(f"wrote {args.output / 'sweep.csv'} and {args.output / 'sweep.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
