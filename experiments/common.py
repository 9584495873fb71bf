"""What the experiment scripts share that is no library code: their command-line flags and their
figures and recordings.

Every script has one shape: parse the arguments (flags from here; no JAX yet, so --help answers at
once), set the XLA flags, call library functions (storm_jax, storm_jax.bench), write JSON (with
`storm_jax.bench.runner.run_metadata`) and the figures, print a short summary:

    from common import add_episode_arguments
    args = parse_args()
    from storm_jax.bench.runner import set_xla_flags
    set_xla_flags()          # before the first computation

The plumbing (metadata, JSON, timing, the feedback loop of the step benchmarks) lives in
storm_jax.bench; the figures (matplotlib) and the rerun recordings live here, so that storm_jax.bench
imports no viewer. Importing this module has no side effects: it imports neither jax nor numpy at
module level and touches no environment variable; every function does its own imports.
"""

from __future__ import annotations

import argparse

# Names and defaults the argument parsers offer before jax is imported (so --help answers at once);
# tests check them against the library (storm_jax.bench.goals.GOAL_SETS, tasks.track.PATHS,
# config.INFO_LEVELS, bench.scenes.SCENES, bench.latency.COST_STACKS, MPCConfig's defaults).
GOAL_SET_NAMES = ("local", "global", "hard")
TARGET_PATH_NAMES = ("circle", "circle_fast", "figure_eight", "random_walk", "steps")
INFO_CHOICES = ("none", "costs", "full")
OBSTACLE_SCENE_NAMES = ("blocks", "wall")
COST_STACK_NAMES = ("pose", "full", "reacher", "collision", "collision_exact", "all")
MPC_DEFAULTS = dict(particles=500, horizon=30, iterations=1, refine_steps=3)


def nonnegative_int(text: str) -> int:
    """argparse type: an int >= 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an int >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def unit_interval(text: str) -> float:
    value = float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def add_size_arguments(parser, defaults, *, type=int, nargs=None) -> None:
    """--particles / --horizon / --iterations (default None), each with `defaults(name)` (a text,
    name one of MPC_DEFAULTS' keys) closing its help; `nargs` as argparse's."""
    for flag, what in (("particles", "MPC particles"), ("horizon", "MPC horizon steps"),
                       ("iterations", "MPPI iterations per step")):
        parser.add_argument(f"--{flag}", type=type, nargs=nargs, default=None, help=f"{what} {defaults(flag)}")


def add_mpc_arguments(parser) -> None:
    """The controller-size flags every MPC script shares: --particles / --horizon / --iterations /
    --refine-steps (None: MPCConfig's default; read by `mpc_overrides`)."""
    add_size_arguments(parser, lambda name: f"(default: MPCConfig's, {MPC_DEFAULTS[name]})")
    parser.add_argument("--refine-steps", dest="refine_steps", type=nonnegative_int, default=None,
                        help="L-BFGS steps on the sampled plan, MPCConfig.refine = RefineConfig(steps=N) "
                             f"(default: MPCConfig's, {MPC_DEFAULTS['refine_steps']}; 0: sampling only)")
    parser.add_argument("--offset-gain", dest="offset_gain", type=unit_interval, default=None,
                        help="integral action, MPCConfig.offset_gain in [0, 1] (default: MPCConfig's, 0: off)")


def add_episode_arguments(parser, output: str) -> None:
    """The experiment scripts' shared flags: --seed, the controller size (`add_mpc_arguments`),
    --rerun and --output (default results/<output>)."""
    from pathlib import Path

    parser.add_argument("--seed", type=int, default=0)
    add_mpc_arguments(parser)
    parser.add_argument("--rerun", action="store_true", help="also write DIR/episodes.rrd")
    parser.add_argument("--output", type=Path, default=Path("results") / output)


def add_step_arguments(parser, *, lists: bool, calls: str, stack_default: str = "full") -> None:
    """The step benchmarks' shared flags (bench_step.py, bench_stages.py, bench_loop.py,
    profile_step.py): --tiny, the controller size (--particles / --horizon / --iterations),
    --cost-stack, --info, --calls (`calls`: its help), --warmup, --seed, --output. `lists`: each
    size flag takes a list (an axis of bench_step.py's grid); otherwise one value, stored as a
    one-item list, so every script reads `(args.particles or [default])[0]`."""
    nargs = "+" if lists else 1
    tiny = dict(particles="; --tiny 16", horizon="; --tiny 6", iterations="")

    def default(value) -> str:
        return AXIS_HELP if lists else f"(default {value})"

    parser.add_argument("--tiny", action="store_true", help="tiny sizes and few calls (for the tests)")
    add_size_arguments(parser, lambda name: default(f"{MPC_DEFAULTS[name]}{tiny[name]}"), type=positive_int,
                       nargs=nargs)
    parser.add_argument("--cost-stack", dest="cost_stack", nargs=nargs, choices=COST_STACK_NAMES,
                        help=f"the task's cost terms (storm_jax.bench.latency.cost_stack) {default(stack_default)}")
    parser.add_argument("--info", nargs=nargs, choices=INFO_CHOICES,
                        help=f"MPCConfig.info: how much of StepInfo a step computes {default('full')}")
    parser.add_argument("--calls", type=positive_int, help=calls)
    parser.add_argument("--warmup", type=positive_int, help="untimed calls after the first (default 5; --tiny 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", help="write the rows as JSON here")


AXIS_HELP = "(a list: replaces that axis of the grid; with --quick / --tiny, keeps the preset's rows with these values)"


def add_refine_arguments(parser, *, lists: bool) -> None:
    """--refine-steps (default 0: sampling only, the step benchmarks' rows; MPCConfig's default
    refines `MPC_DEFAULTS['refine_steps']` steps) and --refine-method."""
    parser.add_argument("--refine-steps", dest="refine_steps", type=nonnegative_int, nargs="+" if lists else 1,
                        help="MPCConfig.refine: optimiser steps on the sampled plan per step (default 0: sampling "
                             f"only; MPCConfig's default refines {MPC_DEFAULTS['refine_steps']})"
                             + (" " + AXIS_HELP if lists else ""))
    parser.add_argument("--refine-method", dest="refine_method", default="lbfgs", choices=("adam", "lbfgs"),
                        help="MPCConfig.refine's optimiser (default lbfgs, RefineConfig's)")


def script_parser(doc: str):
    """An argument parser whose description is the first line of `doc` (a script's docstring) and
    whose epilog is the rest."""
    return argparse.ArgumentParser(description=doc.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                   epilog="\n".join(doc.splitlines()[1:]))


def time_series_plot(path, curves: dict, dt: float, ylabel: str, *, scale: float = 1.0, title: str | None = None,
                     line: tuple | None = None) -> None:
    """PNG of {label: values [steps]} against time (row k at (k + 1) dt), values x scale; `line`:
    (value, label) of a dashed horizontal reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    figure, axis = plt.subplots(figsize=(7, 3.5))
    for label, values in curves.items():
        axis.plot((np.arange(np.size(values)) + 1) * dt, scale * np.asarray(values), label=label, lw=1)
    if line is not None:
        axis.axhline(scale * line[0], color="0.5", ls="--", lw=0.8, label=line[1])
    axis.set_xlabel("time [s]")
    axis.set_ylabel(ylabel)
    if title:
        axis.set_title(title)
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def record_rerun(path, robot, episodes, dt: float):
    """The rerun recording of `episodes` (storm_jax.viz.rerun_log.record_episodes dicts) with the
    robot's collision spheres; rerun is imported only here."""
    from storm_jax.robot.spheres import load_spheres
    from storm_jax.viz.rerun_log import record_episodes

    return record_episodes(path, robot.chain, load_spheres(robot.chain, robot.spheres_file), episodes, dt)
