"""Sweep controller settings on one batch of reaching goals, on the MJX plant.

Each setting of a grid (the Cartesian product of the values given) or of a JSON list runs the
same goals and seeds; the script writes DIR/sweep.csv (a row per setting: the setting and the
summary metrics) and DIR/sweep.png. Episodes are sharded over `jax.devices()`.

    python experiments/sweep.py --grid particles=100,500 sampler=halton_bspline,random_bspline
    python experiments/sweep.py --list settings.json      # [{"particles": 500, "beta": 10}, ...]

Settings: particles, horizon, iterations, beta, gamma, step_size_mean, step_size_covariance,
initial_covariance, covariance_floor, covariance_type (scalar, per_joint), adapt_covariance,
null_particles, sampler (halton_bspline, random_bspline, halton_comb, random_comb, halton, random),
fixed_bank, num_knots.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import sys
import time
from pathlib import Path

from common import set_xla_flags

set_xla_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.goals import default_min_manipulability, sample_reaching_goals  # noqa: E402

# setting name -> (parser of one value, how it changes an MPCConfig)
SETTINGS = {
    "particles": (int, lambda c, v: c.replace(num_particles=v)),
    "horizon": (int, lambda c, v: c.replace(horizon=v)),
    "iterations": (int, lambda c, v: c.replace(iterations=v)),
    "beta": (float, lambda c, v: c.replace(beta=v)),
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
}
METRICS = ("success_rate", "median_final_position_error", "p95_final_position_error",
           "median_final_orientation_error", "median_time_to_reach", "max_joint_limit_violation",
           "max_self_penetration", "max_scene_penetration", "median_jerk_rms", "max_tracking_error")


def parse_grid(items: list[str]) -> list[dict]:
    axes = []
    for item in items:
        name, _, values = item.partition("=")
        if name not in SETTINGS or not values:
            raise SystemExit(f"bad --grid item {item!r}: use NAME=V1,V2 with NAME in {', '.join(SETTINGS)}")
        parse = SETTINGS[name][0]
        axes.append([(name, parse(v)) for v in values.split(",")])
    return [dict(combo) for combo in itertools.product(*axes)] if axes else [{}]


def parse_list(path: Path) -> list[dict]:
    settings = json.loads(path.read_text())
    if not isinstance(settings, list) or not all(isinstance(s, dict) for s in settings):
        raise SystemExit(f"{path} must hold a JSON list of objects")
    for setting in settings:
        unknown = set(setting) - set(SETTINGS)
        if unknown:
            raise SystemExit(f"{path}: unknown setting(s) {sorted(unknown)}; known: {', '.join(SETTINGS)}")
    return [{k: SETTINGS[k][0](v) for k, v in s.items()} for s in settings]


def build_config(base: sj.MPCConfig, setting: dict) -> sj.MPCConfig:
    config = base
    for name, value in setting.items():
        config = SETTINGS[name][1](config, value)
    return config


def plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [row["setting"] or "default" for row in rows]
    figure, axes = plt.subplots(1, 3, figsize=(4 + 1.2 * len(rows), 4))
    for axis, key, label in zip(axes, ("success_rate", "median_time_to_reach", "median_jerk_rms"),
                                ("success rate", "median time to reach [s]", "median RMS jerk [rad/s^3]")):
        axis.bar(range(len(rows)), [row[key] for row in rows])
        axis.set_xticks(range(len(rows)), labels, rotation=60, ha="right", fontsize=7)
        axis.set_title(label, fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--grid", nargs="+", default=[], metavar="NAME=V1,V2", help="a grid of settings")
    source.add_argument("--list", type=Path, help="a JSON file with a list of settings")
    parser.add_argument("--episodes", type=int, default=16, help="goals per setting (default 16)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=4.0, help="simulated seconds per episode")
    parser.add_argument("--spread", type=float, default=1.0, help="goal spread around the start [rad]")
    parser.add_argument("--min-manipulability", type=float, default=None,
                        help="keep goals above this manipulability (default: the default cost stack's threshold)")
    parser.add_argument("--chunk-size", type=int, default=None, help="worlds per loop call (default: all)")
    parser.add_argument("--output", type=Path, default=Path("results/sweep"))
    args = parser.parse_args(argv)
    if args.episodes < 1 or not args.duration > 0:
        parser.error("--episodes must be >= 1 and --duration > 0")

    settings = parse_list(args.list) if args.list else parse_grid(args.grid)
    chain = sj.load_panda()
    robot = json.loads(sj.robot_file("franka_panda", "robot.json").read_text())
    start = np.asarray(robot["configurations"]["start"], np.float32)
    base = sj.MPCConfig()
    if args.min_manipulability is None:
        args.min_manipulability = default_min_manipulability(base.costs)
    goals, _ = sample_reaching_goals(chain, args.episodes, args.seed, start, spread=args.spread,
                                     min_manipulability=args.min_manipulability)
    configs = [build_config(base, s) for s in settings]  # all validated before anything runs

    from tqdm import tqdm

    from storm_jax.sim import LoopConfig, episode_metrics, make_closed_loop, make_plant, summarize
    from storm_jax.sim.episodes import run_episodes

    plant = make_plant(chain, base.control_dt)
    steps = int(round(args.duration / base.control_dt))
    starts = np.repeat(start[None], args.episodes, axis=0)
    args.output.mkdir(parents=True, exist_ok=True)
    print(f"{len(settings)} setting(s) x {args.episodes} episodes of {args.duration:g} s on "
          f"{len(jax.devices())} device(s): {', '.join(str(d) for d in jax.devices())}", flush=True)
    rows = []
    for setting, config in tqdm(list(zip(settings, configs)), desc="settings", unit="setting"):
        started = time.perf_counter()
        loop = make_closed_loop(sj.make_mpc(chain, config), plant, LoopConfig(num_steps=steps))
        log = run_episodes(loop, starts, goals, args.seed, chunk_size=args.chunk_size)
        summary = summarize(episode_metrics(log, chain))
        row = {"setting": " ".join(f"{k}={v}" for k, v in setting.items()), **setting,
               **{k: summary[k] for k in METRICS}, "wall_time_s": time.perf_counter() - started}
        rows.append(row)
        tqdm.write(f"{row['setting'] or 'default'}: success {100 * row['success_rate']:.0f} %, "
                   f"median final error {100 * row['median_final_position_error']:.2f} cm, "
                   f"{row['wall_time_s']:.0f} s")
    columns = ["setting", *sorted({k for s in settings for k in s}), *METRICS, "wall_time_s"]
    with open(args.output / "sweep.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    plot(args.output / "sweep.png", rows)
    print(f"wrote {args.output / 'sweep.csv'} and {args.output / 'sweep.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
