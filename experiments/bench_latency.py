"""Latency of the jitted MPC step (`controller.mpc_step`) over a grid of sizes, cost stacks and batches.

    python experiments/bench_latency.py --quick                       # small CPU subset (~1-2 min)
    python experiments/bench_latency.py --output results/latency.json  # the full grid (for the GPU)
    python experiments/bench_latency.py --particles 500 1000 --horizon 30 --batch 1 64 --max-seconds 540
    python experiments/bench_latency.py --stages                      # where the time of one step goes
    python experiments/bench_latency.py --closed-loop --worlds 64     # MJX closed loop (needs mujoco-mjx)

Grid mode. Each row builds a controller (MPCConfig(num_particles, horizon, iterations) and a
ReachTask(costs)) and runs it in a realistic loop: the kinematic plant (storm_jax.sim) executes each
command and its state is the next call's measurement, the policy params
returned by one call go into the next, and the goal moves a little every call (a precomputed list
of device-resident goals, so nothing but the call itself is timed). The first call is timed as
`compile_s` (trace + compile + one run); then `--warmup` untimed calls; then `--calls` timed calls,
each `block_until_ready` on all outputs. Batches > 1 run `jax.jit(jax.vmap(controller.mpc_step))`
over stacked states and params with a different goal for each problem. After every row the jitted
function must still hold exactly one executable (`_cache_size() == 1`): a recompilation is an error.

The full grid: particles {100, 500, 1000, 4000} x horizon {15, 30, 60} x iterations {1, 3} x cost
stack {pose, full} x batch {1, 64, 1024} (144 rows, ordered batch-major). `--particles`,
`--horizon`, `--iterations`, `--cost-stack` and `--batch` (each a list) replace an axis of the
grid; with `--quick` or `--tiny` they filter that preset's rows instead. `--max-seconds` stops the
grid cleanly: rows that would start (or whose timed calls are projected to end) after the budget
are skipped and reported; the JSON is rewritten after every row, so it is complete up to the row
that ran last. A compile cannot be interrupted: leave a margin (e.g. --max-seconds 480 in a
600 s window; the largest rows compile for tens of seconds). Cost stacks: "pose" = GoalPoseCost only; "full" = every built-in term with a
nonzero weight (GoalPose, Stop, JointBounds, Manipulability, Posture(1.0), Smoothness(0.01),
EndEffectorVelocity(1.0)); "reacher" = STORM's reacher set (MPCConfig's default); "all" = full +
the learned self-collision net + a primitive world (2 boxes and the table), i.e. every kind of cost
term the code has; "collision" / "collision_exact" = reacher + the same collision terms (learned /
exact self-distance). Only pose and full are in the default grid.

JSON (`--output`): a list of rows with particles, horizon, iterations, cost_stack, batch, status
("ok", "skipped", "oom", "error"), calls, median_ms / p10_ms / p90_ms / min_ms / mean_ms (per call
of the whole batch), per_problem_us (median / batch), compile_s, peak_memory_bytes (the device
allocator's peak so far in this process; None on the CPU), cache_size, and the run's metadata:
device, platform, jax_version, jaxlib_version, jax_plugins, date, cpu_count, cpus_available,
python_version, xla_flags. Timings of non-"ok" rows are None. Exit status 1 if any row failed
(other than running out of device memory) or recompiled.

`--stages` times separately jitted pieces of one step (default 500 x 30, full stack): sampling,
integration, FK + Jacobian, each cost term alone, all costs, the MPPI update, the step's epilogue,
and the whole `mpc_step`. `--closed-loop` times `storm_jax.sim`'s jitted MJX loop (controller +
plant for `--loop-steps` control steps over `--worlds` worlds): world-steps and control steps per
second. It imports mujoco; nothing else in this script does.

`--info none|costs|full` (one or more: an axis of the grid, default full) sets MPCConfig.info:
how much of StepInfo each step computes. Every grid row also reports the first call split into
`trace_s`, `lower_s`, `xla_compile_s` and `first_run_s` (jit(...).trace / .lower / .compile, then
one call of the compiled step; the jitted function reuses that executable, so the timed loop does
not compile again and `compile_s` is their sum), the compiled module's `temp_bytes` (XLA's
memory_analysis: scratch memory of one call), `flops` / `bytes_accessed` (XLA's cost_analysis)
and its op counts (`hlo_entry_fusions`, `hlo_fusions`, `hlo_whiles`, `hlo_instructions`,
`hlo_entry_copies`: among them the copies of params that pass through a step unchanged).
`--persistent-cache DIR` turns on JAX's persistent compilation cache in DIR for this run (a second
run then loads the executables: compare its xla_compile_s). `--plot` writes a log-log plot of the
latency per problem against particles (one line per horizon and setting, a panel per batch) next
to `--output` (same name, .png).

`--plant` times the MJX plant alone: `--loop-steps` control periods (default 25) of
`jax.vmap(plant_advance)` over `--worlds` worlds (default 64 256 1024 4096) in one jitted
`lax.fori_loop`, tracking a sinusoidal joint command; world-steps/s = worlds x periods x substeps /
s. `--profile DIR` captures a `jax.profiler` trace of `--calls` steps (default 20) of the first
`--particles` / `--horizon` / `--cost-stack` / `--info` (default 500 x 30, full stack, full info,
batch 1 or the first `--batch`) and writes DIR/kernels.json and DIR/kernels.md (per-kernel
count, per step, total and mean microseconds, parsed from the trace's .trace.json.gz by
experiments/profiling.py) plus the optimized HLO (DIR/step_hlo.txt) and its op counts; a trace
that cannot be captured or parsed is reported in those files, the HLO counts are always there.

XLA_FLAGS gets --xla_cpu_use_fusion_emitters=false appended before jax starts (experiments/common.py).
"""

from __future__ import annotations

import argparse
import gc
import itertools
import os
import sys
import time
import traceback

from common import (  # noqa: I001  (must come before jax: it sets XLA_FLAGS)
    format_table,
    peak_memory_bytes,
    run_metadata,
    set_xla_flags,
    summarize_ms,
    time_calls,
    write_json,
)
from profiling import hlo_sources, hlo_summary, kernel_table, write_report  # noqa: I001  (standard library only)


INFO_CHOICES = ("none", "costs", "full")  # storm_jax.config.INFO_LEVELS (checked by the test)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[1:]))
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--stages", action="store_true", help="time the stages of one step")
    mode.add_argument("--closed-loop", action="store_true", help="time the MJX closed loop (imports mujoco)")
    mode.add_argument("--plant", action="store_true", help="time the MJX plant alone (imports mujoco)")
    mode.add_argument("--profile", metavar="DIR", help="profile the steps of one row; kernel table into DIR")
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="a small CPU subset of the grid (~1-2 min on 2 cores)")
    size.add_argument("--tiny", action="store_true", help="two tiny rows, 5 calls (for the test)")
    parser.add_argument("--particles", type=int, nargs="+")
    parser.add_argument("--horizon", type=int, nargs="+")
    parser.add_argument("--iterations", type=int, nargs="+")
    parser.add_argument("--cost-stack", dest="cost_stack", nargs="+", choices=("pose", "full", "reacher", "collision", "collision_exact", "all"))
    parser.add_argument("--batch", type=int, nargs="+")
    parser.add_argument("--info", nargs="+", choices=INFO_CHOICES, help="MPCConfig.info (default full)")
    parser.add_argument("--refine-steps", dest="refine_steps", type=int, nargs="+",
                        help="MPCConfig.refine: optimiser steps on the sampled plan per step (default 0: "
                             "sampling only; RefineConfig's default, MPCConfig's, is 3)")
    parser.add_argument("--refine-method", dest="refine_method", default="lbfgs", choices=("adam", "lbfgs"),
                        help="MPCConfig.refine's optimiser (default lbfgs, RefineConfig's)")
    parser.add_argument("--calls", type=int, help="timed calls per row (default 200; --tiny 5; --stages 100; "
                                                  "--closed-loop: timed runs, default 3)")
    parser.add_argument("--warmup", type=int, help="untimed calls after the first (default 5; --tiny 1; at least 1)")
    parser.add_argument("--max-seconds", type=float, help="time budget of the whole run; later rows are skipped")
    parser.add_argument("--worlds", type=int, nargs="+", help="--closed-loop / --plant: numbers of worlds "
                                                              "(default 4 / 64 256 1024 4096)")
    parser.add_argument("--loop-steps", type=int, help="--closed-loop / --plant: control steps per run (default 25)")
    parser.add_argument("--persistent-cache", metavar="DIR", help="JAX's persistent compilation cache in DIR")
    parser.add_argument("--plot", action="store_true", help="grid: latency vs particles, PNG next to --output")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", help="write the rows as JSON here")
    args = parser.parse_args(argv)
    for name in ("particles", "horizon", "iterations", "batch", "worlds"):
        values = getattr(args, name)
        if values is not None and min(values) < 1:
            parser.error(f"--{name.replace('_', '-')} values must be >= 1")
    if args.calls is not None and args.calls < 1:
        parser.error("--calls must be >= 1")
    if args.warmup is not None and args.warmup < 1:
        parser.error("--warmup must be >= 1")
    if args.plot and not args.output:
        parser.error("--plot writes its PNG next to --output: give --output")
    if args.plot and (args.stages or args.closed_loop or args.plant or args.profile):
        parser.error("--plot is for the grid mode")
    if args.loop_steps is not None and args.loop_steps < 1:
        parser.error("--loop-steps must be >= 1")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

set_xla_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.costs.terms import (  # noqa: E402
    EndEffectorVelocityCost,
    GoalPoseCost,
    JointBoundsCost,
    ManipulabilityCost,
    PostureCost,
    SmoothnessCost,
    StopCost,
    reacher_costs,
)
from storm_jax.integrate import integrate  # noqa: E402
from storm_jax.sampling import sample_noise  # noqa: E402
from storm_jax.sim.kinematic import kinematic_advance, kinematic_reset, make_kinematic_plant  # noqa: E402

GRID = dict(particles=(100, 500, 1000, 4000), horizon=(15, 30, 60), iterations=(1, 3),
            cost_stack=("pose", "full"), batch=(1, 64, 1024), info=("full",), refine_steps=(0,))
# row order: first axis outermost
AXES = ("batch", "cost_stack", "particles", "horizon", "iterations", "info", "refine_steps")
ROW_FIELDS = ("particles", "horizon", "iterations", "cost_stack", "batch", "info", "refine_steps")  # a row's tuple
QUICK_ROWS = (  # (particles, horizon, iterations, cost_stack, batch); info from --info (default full)
    (500, 30, 1, "pose", 1),
    (500, 30, 1, "full", 1),
    (500, 30, 3, "full", 1),
    (500, 30, 1, "all", 1),
    (100, 15, 1, "full", 64),
)
TINY_ROWS = (
    (16, 6, 1, "pose", 1),
    (16, 6, 1, "full", 3),
)
TINY_SIZES = dict(particles=16, horizon=6, iterations=1, worlds=2, loop_steps=3)
GOAL_RADIUS = 0.05  # [m] the goal circles this far from its base position ...
GOAL_PERIOD = 100  # ... once every this many calls (~3 mm per call)


def cost_stack(name: str) -> tuple:
    if name == "pose":
        return (GoalPoseCost(),)
    if name == "full":
        return (GoalPoseCost(), StopCost(), JointBoundsCost(), ManipulabilityCost(), PostureCost(weight=1.0),
                SmoothnessCost(weight=0.01), EndEffectorVelocityCost(weight=1.0))
    if name == "reacher":
        return reacher_costs()
    if name in ("collision", "collision_exact", "all"):
        # Self-collision (the learned net, or the exact sphere check) and the table-top scene of
        # experiments/obstacles.py as a primitive world, on top of STORM's set ("collision*") or of
        # the full stack ("all": every cost term with a nonzero weight, collision included).
        from storm_jax.costs import SelfCollisionCost, WorldCollisionCost
        from storm_jax.learned import LearnedSelfCollisionCost

        from storm_jax.world import Box, World

        self_collision = SelfCollisionCost() if name == "collision_exact" else LearnedSelfCollisionCost()
        world = WorldCollisionCost(world=World(boxes=(Box((0.45, -0.25, 0.15), (0.08, 0.08, 0.15)),
                                                      Box((0.45, 0.25, 0.15), (0.08, 0.08, 0.15))),
                                               table_height=0.0))
        base = cost_stack("full") if name == "all" else reacher_costs()
        return base + (self_collision, world)
    raise ValueError(f"unknown cost stack {name!r}: pose, full, reacher, collision, collision_exact or all")


# ---------------------------------------------------------------------------------------------
# Problems: states, goals, params
# ---------------------------------------------------------------------------------------------


_BASE_GOALS = {}


def base_goals(chain, start, count, seed):
    """`count` reachable goal poses: FK of configurations within 0.5 rad of `start` (numpy, cached:
    jax.clear_caches() after every grid row would otherwise mean one more FK compile per row)."""
    cache_key = (id(chain), count, seed)
    if cache_key not in _BASE_GOALS:
        _BASE_GOALS[cache_key] = _base_goals(chain, start, count, seed)
    return _BASE_GOALS[cache_key]


def _base_goals(chain, start, count, seed):
    rng = np.random.default_rng(seed)
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    qs = np.clip(start + rng.uniform(-0.5, 0.5, (count, chain.dof)), lower + 0.1, upper - 0.1).astype(np.float32)
    positions, rotations = jax.jit(jax.vmap(lambda q: sj.link_pose(chain, q)))(jnp.asarray(qs))
    quaternions = jax.vmap(sj.matrix_to_quaternion)(rotations)
    return np.asarray(positions, np.float64), np.asarray(quaternions, np.float64)


def goal_sequence(chain, start, batch, num_calls, seed):
    """One device-resident Goal per call (fields [3] etc., or [batch, 3] etc. for batch > 1).

    Every problem's goal position moves along a horizontal circle of GOAL_RADIUS through its base
    position (one turn per GOAL_PERIOD calls, each problem with its own phase); orientation and
    posture stay. Built before timing, so selecting a call's goal is a Python list lookup.
    """
    positions, quaternions = base_goals(chain, start, batch, seed)
    posture = np.asarray(sj.make_goal(chain, positions[0], quaternions[0]).posture, np.float32)
    phase = np.random.default_rng(seed + 1).uniform(0, 2 * np.pi, batch)
    angle = 2 * np.pi * np.arange(num_calls)[:, None] / GOAL_PERIOD + phase  # [calls, batch]
    offset = GOAL_RADIUS * np.stack([np.cos(angle) - np.cos(phase), np.sin(angle) - np.sin(phase),
                                     np.zeros_like(angle)], axis=-1)
    moving = (positions[None] + offset).astype(np.float32)  # [calls, batch, 3]
    quaternion = jnp.asarray(quaternions, jnp.float32)
    posture = jnp.asarray(np.broadcast_to(posture, (batch, chain.dof)))
    posture_weight = jnp.zeros(batch, jnp.float32)  # the joint-range middle: no posture target (as make_goal's)
    if batch == 1:
        quaternion, posture, posture_weight = quaternion[0], posture[0], posture_weight[0]
        moving = moving[:, 0]
    return [sj.Goal(position=jax.device_put(moving[k]), quaternion=quaternion, posture=posture,
                    posture_weight=posture_weight) for k in range(num_calls)]


def initial_problem(controller, start, goal, batch, seed):
    """(state, params) for one problem or a stacked batch (params checked by controller.init)."""
    chain = controller.chain
    state = sj.make_state(start)
    first_goal = goal if batch == 1 else jax.tree.map(lambda x: x[0], goal)
    params = controller.init(state, sj.make_goal(chain, np.asarray(first_goal.position),
                                                 np.asarray(first_goal.quaternion),
                                                 np.asarray(first_goal.posture)), jax.random.key(seed))
    if batch == 1:
        return state, params.replace(task_params=goal)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), state)
    params = sj.stack_problems([params] * batch)
    keys = jax.random.split(jax.random.key(seed), batch)
    return sj.RobotState(*states), params.replace(task_params=goal, key=keys)


def cache_size(fn):
    size = getattr(fn, "_cache_size", None)
    return None if size is None else int(size())


# ---------------------------------------------------------------------------------------------
# Grid mode
# ---------------------------------------------------------------------------------------------


class FeedbackLoop:
    """One row's controller in the feedback loop of the grid mode: `call` runs a step on a goal,
    waits for every output, lets the kinematic plant execute the command and returns the next
    measurement."""

    def __init__(self, chain, start, particles, horizon, iterations, stack, batch, info, num_goals, seed, goal_seed,
                 refine):
        self.config = sj.MPCConfig(num_particles=particles, horizon=horizon, iterations=iterations, info=info,
                                   refine=refine)
        self.controller = sj.make_mpc(sj.load_robot("franka_panda"), self.config, sj.ReachTask(costs=cost_stack(stack)))
        self.step = self.controller.mpc_step if batch == 1 else jax.jit(jax.vmap(self.controller.mpc_step))
        self.goals = goal_sequence(chain, start, batch, num_goals, goal_seed)
        self.state, self.params = initial_problem(self.controller, start, self.goals[0], batch, seed)
        # the controller's own model executes each command (no tracking error): its state is the next measurement
        plant = make_kinematic_plant(chain, self.config.control_dt)
        self.advance = jax.jit(lambda s, c: kinematic_advance(plant, s, c))
        self.plant_state = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape) if batch > 1 else x,
                                        kinematic_reset(plant, start))

    def compile_split(self) -> tuple[dict, object]:
        """The first call as trace / lower / XLA compile / one run of the compiled step (seconds),
        and the compiled step; the jitted step reuses that executable afterwards."""
        params = self.params.replace(task_params=self.goals[0])
        begin = time.perf_counter()
        traced = self.step.trace(self.state, params) if hasattr(self.step, "trace") else None
        traced_at = time.perf_counter()
        lowered = traced.lower() if traced is not None else self.step.lower(self.state, params)
        lowered_at = time.perf_counter()
        compiled = lowered.compile()
        compiled_at = time.perf_counter()
        command, self.params, info = compiled(self.state, params)
        jax.block_until_ready((command, self.params, info))
        ran_at = time.perf_counter()
        self._execute(command)
        split = dict(trace_s=(traced_at - begin) if traced is not None else None, lower_s=lowered_at - traced_at,
                     xla_compile_s=compiled_at - lowered_at, first_run_s=ran_at - compiled_at)
        split["compile_s"] = ran_at - begin
        return split, compiled

    def _execute(self, command):
        self.plant_state = self.advance(self.plant_state, command)
        self.state = sj.RobotState(self.plant_state.qpos, self.plant_state.qvel, command.joint_accelerations)

    def call(self, k: int) -> float:
        """Step k of the loop (goal k); returns its wall time [s] (the step and the wait only)."""
        params = self.params.replace(task_params=self.goals[k])
        begin = time.perf_counter()
        command, self.params, info = self.step(self.state, params)
        jax.block_until_ready((command, self.params, info))
        seconds = time.perf_counter() - begin
        self._execute(command)
        self.command = command
        return seconds


def compiled_facts(compiled) -> dict:
    """XLA's view of a compiled step: scratch memory, flops and bytes (when it reports them) and the
    optimized module's op counts (experiments/profiling.py)."""
    facts = dict(temp_bytes=None, flops=None, bytes_accessed=None)
    try:
        memory = compiled.memory_analysis()
        facts["temp_bytes"] = int(memory.temp_size_in_bytes)
    except Exception:
        pass
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        facts["flops"] = float(cost.get("flops")) if cost.get("flops") is not None else None
        facts["bytes_accessed"] = float(cost["bytes accessed"]) if "bytes accessed" in cost else None
    except Exception:
        pass
    try:
        counts = hlo_summary(compiled.as_text())
        facts.update(hlo_entry_fusions=counts["entry"]["fusions"], hlo_fusions=counts["module"]["fusions"],
                     hlo_whiles=counts["module"]["whiles"], hlo_instructions=counts["module"]["instructions"],
                     hlo_entry_copies=counts["entry"]["copies"])
    except Exception:
        pass
    return facts


def measure_row(chain, start, particles, horizon, iterations, stack, batch, info, refine, calls, warmup, seed,
                goal_seed, deadline):
    """Times one grid row; returns the row's measurements (status "ok" or "skipped").

    seed: the PRNG keys of the controller; goal_seed: the goals (the same in every row of a batch size).
    """
    loop = FeedbackLoop(chain, start, particles, horizon, iterations, stack, batch, info, 1 + warmup + calls, seed,
                        goal_seed, refine)
    split, compiled = loop.compile_split()
    facts = compiled_facts(compiled)
    del compiled
    compile_s = split["compile_s"]
    warm = [loop.call(k) for k in range(1, 1 + warmup)]  # at least one: it projects the timed calls
    projected = calls * min(warm)
    if deadline is not None and time.monotonic() + projected > deadline:
        late = time.monotonic() > deadline
        reason = ("--max-seconds budget spent while compiling and warming up" if late else
                  f"projected {projected:.1f} s of timed calls exceed the rest of --max-seconds")
        return dict(status="skipped", reason=reason, compile_s=compile_s, calls=0)

    times = np.array([loop.call(k) for k in range(1 + warmup, 1 + warmup + calls)])
    if not bool(np.all(np.isfinite(np.asarray(loop.command.joint_positions)))):
        raise FloatingPointError("the command became non-finite during the timed loop")
    row = dict(status="ok", calls=calls, cache_size=cache_size(loop.step), **split, **facts)
    row.update(summarize_ms(times))
    row["per_problem_us"] = 1e3 * row["median_ms"] / batch
    row["peak_memory_bytes"] = peak_memory_bytes()
    return row


def grid_rows(args):
    """The rows to run: (particles, horizon, iterations, cost_stack, batch, info, refine_steps) tuples, in order."""
    chosen = {axis: getattr(args, axis) for axis in AXES}
    if args.tiny or args.quick:
        preset = TINY_ROWS if args.tiny else QUICK_ROWS
        rows = [row + (info, refine) for row in preset for info in (chosen["info"] or GRID["info"])
                for refine in (chosen["refine_steps"] or GRID["refine_steps"])
                if all(chosen[name] is None or value in chosen[name] for name, value in zip(ROW_FIELDS, row))]
        if not rows:
            raise SystemExit("the axis flags filter out every row of the preset")
        return rows
    values = {axis: chosen[axis] if chosen[axis] is not None else GRID[axis] for axis in AXES}
    rows = []
    for combination in itertools.product(*(values[axis] for axis in AXES)):
        named = dict(zip(AXES, combination))
        rows.append(tuple(named[name] for name in ROW_FIELDS))
    return rows


def classify_error(error: BaseException) -> str:
    text = f"{type(error).__name__}: {error}"
    if "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower():
        return "oom"
    return "error"


TABLE = [("particles", "particles", ""), ("horizon", "H", ""), ("iterations", "it", ""),
         ("cost_stack", "costs", ""), ("batch", "batch", ""), ("info", "info", ""),
         ("refine_steps", "refine", ""), ("status", "status", ""),
         ("median_ms", "median ms", ".3f"), ("p10_ms", "p10 ms", ".3f"), ("p90_ms", "p90 ms", ".3f"),
         ("per_problem_us", "us/problem", ".1f"), ("compile_s", "compile s", ".2f"),
         ("xla_compile_s", "xla s", ".2f"), ("hlo_fusions", "fusions", ""), ("peak_memory_bytes", "peak bytes", ",")]


def run_grid(args, chain, start, meta, t0):
    calls = args.calls if args.calls is not None else (5 if args.tiny else 200)
    warmup = args.warmup if args.warmup is not None else (1 if args.tiny else 5)
    deadline = None if args.max_seconds is None else t0 + args.max_seconds
    rows, failed = [], False
    plan = grid_rows(args)
    print(f"{len(plan)} rows, {calls} timed calls each after {warmup} warm-up calls"
          + (f", budget {args.max_seconds:.0f} s" if deadline else ""), flush=True)
    out_of_time = False
    for index, (particles, horizon, iterations, stack, batch, info, refine_steps) in enumerate(plan):
        row = dict(particles=particles, horizon=horizon, iterations=iterations, cost_stack=stack, batch=batch,
                   info=info, refine_steps=refine_steps)
        if not out_of_time and deadline is not None and time.monotonic() >= deadline:
            out_of_time = True
        if out_of_time:
            row.update(status="skipped", reason="--max-seconds budget spent", calls=0)
        else:
            try:
                refine = sj.RefineConfig(steps=refine_steps, method=args.refine_method)
                row.update(refine_method=args.refine_method if refine_steps else None)
                row.update(measure_row(chain, start, particles, horizon, iterations, stack, batch, info, refine,
                                       calls, warmup, args.seed + index, args.seed, deadline))
                if row["status"] == "skipped":
                    out_of_time = True
                elif row.get("cache_size") not in (1, None):
                    row.update(status="error", reason=f"recompiled: {row['cache_size']} executables after the loop")
            except Exception as error:  # keep going: one row running out of memory must not lose the rest
                row.update(status=classify_error(error), reason=f"{type(error).__name__}: {str(error)[:400]}",
                           calls=0)
                if row["status"] == "error":
                    traceback.print_exc()
            finally:
                gc.collect()
                jax.clear_caches()
        if row["status"] not in ("ok",):
            for key in ("median_ms", "p10_ms", "p90_ms", "min_ms", "mean_ms", "per_problem_us"):
                row[key] = None
            row.setdefault("compile_s", None)
            row.setdefault("peak_memory_bytes", None)
            row.setdefault("cache_size", None)
        failed |= row["status"] == "error"
        row.update(meta)
        rows.append(row)
        if row["status"] != "skipped" or row.get("compile_s") is not None:  # unstarted rows: summarised below
            print(format_table([row], TABLE).splitlines()[-1] + ("" if row["status"] == "ok" else
                                                                   f"   ({row.get('reason')})"), flush=True)
        if args.output:
            write_json(args.output, rows)
    skipped = [r for r in rows if r["status"] == "skipped"]
    print()
    print(format_table(rows, TABLE))
    if skipped:
        print(f"\n{len(skipped)} of {len(rows)} rows skipped for the --max-seconds budget "
              f"(the first: {skipped[0]['reason']})")
    return rows, failed


# ---------------------------------------------------------------------------------------------
# Stages mode
# ---------------------------------------------------------------------------------------------


def run_stages(args, chain, start, meta):
    particles = (args.particles or [TINY_SIZES["particles"] if args.tiny else 500])[0]
    horizon = (args.horizon or [TINY_SIZES["horizon"] if args.tiny else 30])[0]
    iterations = (args.iterations or [1])[0]
    stack = (args.cost_stack or ["full"])[0]
    calls = args.calls if args.calls is not None else (5 if args.tiny else 100)
    warmup = args.warmup if args.warmup is not None else (1 if args.tiny else 5)
    info = (args.info or ["full"])[0]
    config = sj.MPCConfig(num_particles=particles, horizon=horizon, iterations=iterations, info=info)
    # the controller's own stages (storm_jax.controller), each on its setup
    from storm_jax.controller import (discounted, discounted_costs, mppi_update, particle_controls, particle_noise,
                                      rollout, shift, step_outputs, trajectory_costs)
    controller = sj.make_mpc(sj.load_robot("franka_panda"), config, sj.ReachTask(costs=cost_stack(stack)))
    setup, dof, sampled = controller.setup, chain.dof, config.num_sampled_particles
    dt, discount = jnp.asarray(setup.dt), setup.discount
    print(f"stages of one step: {particles} particles x horizon {horizon}, {iterations} iteration(s), "
          f"cost stack {stack} ({', '.join(t.name for t in controller.task.costs if t.active)}); {calls} calls each")

    # A realistic operating point: run the controller for a few steps first (nonzero mean, moving robot).
    goals = goal_sequence(chain, start, 1, 20, args.seed)
    state, params = initial_problem(controller, start, goals[0], 1, args.seed)
    for goal in goals[:10]:
        command, params, _ = controller.mpc_step(state, params.replace(task_params=goal))
        state = sj.RobotState(*command)
    policy, goal, weights, temperature = params.policy, params.task_params, params.weights, params.temperature
    keys = list(jax.random.split(jax.random.key(args.seed), 8))

    def sample(key, policy):
        return particle_controls(setup, shift(setup, policy), particle_noise(setup, key), state.joint_velocities)

    def kinematics(q):
        position, rotation, jac = sj.pose_and_jacobian(chain, q)
        return position, rotation, jac

    def rollouts_of(state, controls):
        return jax.vmap(lambda s, u: rollout(setup, s, u), in_axes=(None, 0))(state, controls)

    def total_costs(rollouts, goal):
        _, per_step = jax.vmap(lambda r: trajectory_costs(setup, r, goal, weights))(rollouts)
        return discounted(setup, per_step)

    def update(policy, controls, totals):
        return mppi_update(setup, policy, controls, totals, temperature)

    def epilogue(state, policy, controls, totals, goal):
        return step_outputs(setup, state, policy, jax.random.key(0), controls, totals, params.replace(task_params=goal))

    # materialised inputs of the later stages
    controls = jax.jit(sample)(keys[0], policy)
    trajectory = jax.jit(lambda s, u: integrate(s.joint_positions, s.joint_velocities, u, dt))(state, controls)
    rollouts = jax.jit(rollouts_of)(state, controls)
    totals = jax.jit(total_costs)(rollouts, goal)
    updated = jax.jit(update)(policy, controls, totals)

    stages = []

    def stage(name, fn, arg_sets, group):
        result = time_calls(jax.jit(fn), arg_sets, calls, warmup)
        result.update(stage=name, group=group)
        stages.append(result)
        print(f"  {name:44s} {result['median_ms']:9.3f} ms  (p10 {result['p10_ms']:.3f}, p90 {result['p90_ms']:.3f};"
              f" compile {result['compile_s']:.2f} s)", flush=True)

    tiny_array = jnp.zeros(4, jnp.float32)
    stage("dispatch floor (jit of x + 1, 4 floats)", lambda x: x + 1, [(tiny_array,)], "reference")
    stage("sampling: noise only", lambda k: sample_noise(config.sampler, k, sampled, horizon, dof),
          [(k,) for k in keys], "detail")
    stage("sampling: noise + particle assembly", sample, [(k, policy) for k in keys], "step")
    stage("integration", lambda s, u: integrate(s.joint_positions, s.joint_velocities, u, dt),
          [(state, controls)], "step")
    stage(f"FK + Jacobian ({particles}x{horizon} states, EE)", jax.vmap(jax.vmap(kinematics)),
          [(trajectory.joint_positions,)], "step")
    stage("rollout (integration + FK + J, all links)", rollouts_of, [(state, controls)], "detail")
    for term in controller.task.costs:
        if term.active:
            stage(f"cost: {term.name}",
                  lambda r, g, term=term: (jax.vmap(lambda x: term(x, g, chain))(r) * discount).sum(-1),
                  [(rollouts, goal)], "detail")
    stage("costs: all terms, discounted totals", total_costs, [(rollouts, goal)], "step")
    stage("rollout + all costs, fused (discounted_costs)",
          lambda s, u, g: discounted_costs(setup, s, g, weights, u)[1], [(state, controls, goal)], "detail")
    stage("MPPI update (weights, mean, covariance)", update, [(policy, controls, totals)], "step")
    shown = {"full": f"top-k, {config.num_top_paths + 2} rollouts, mean costs", "costs": "argmin, 1 rollout, mean costs",
             "none": "the command only"}[info]
    stage(f"epilogue (info {info}: {shown})", epilogue, [(state, updated, controls, totals, goal)], "epilogue")

    step_goals = goal_sequence(chain, start, 1, 1 + warmup + calls, args.seed + 1)
    # the whole step in the feedback loop of the grid mode
    loop_state, loop_params = state, params
    full = dict(stage="full mpc_step (feedback loop)", group="reference")
    times = []
    for k, g in enumerate(step_goals):
        begin = time.perf_counter()
        command, loop_params, step_info = controller.mpc_step(loop_state, loop_params.replace(task_params=g))
        jax.block_until_ready((command, loop_params, step_info))
        if k > warmup:
            times.append(time.perf_counter() - begin)
        loop_state = sj.RobotState(*command)
    full.update(summarize_ms(times), calls=len(times), compile_s=None)
    stages.append(full)
    print(f"  {full['stage']:44s} {full['median_ms']:9.3f} ms  (p10 {full['p10_ms']:.3f}, p90 {full['p90_ms']:.3f})")

    per_iteration = sum(s["median_ms"] for s in stages if s["group"] == "step")
    epilogue_ms = sum(s["median_ms"] for s in stages if s["group"] == "epilogue")
    modelled = iterations * per_iteration + epilogue_ms
    print(f"\n  sum of step stages x {iterations} iteration(s) + epilogue: {modelled:.3f} ms"
          f" vs full step {full['median_ms']:.3f} ms")
    print("  share of the full step (median):")
    for s in stages:
        if s["group"] in ("step", "epilogue", "detail"):
            factor = iterations if s["group"] == "step" else 1
            print(f"    {s['stage']:44s} {100 * factor * s['median_ms'] / full['median_ms']:6.1f} %"
                  + ("  (detail, inside another stage)" if s["group"] == "detail" else ""))
    for s in stages:
        s.update(particles=particles, horizon=horizon, iterations=iterations, cost_stack=stack, batch=1, info=info)
        s.update(meta)
    return stages


# ---------------------------------------------------------------------------------------------
# Closed-loop mode (MJX)
# ---------------------------------------------------------------------------------------------


def run_closed_loop(args, chain, start, meta):
    try:
        from storm_jax.sim import LoopConfig, make_closed_loop, make_plant
    except ImportError as error:
        raise SystemExit(f"--closed-loop needs storm_jax.sim with mujoco and mujoco-mjx installed: {error}")
    particles = (args.particles or [TINY_SIZES["particles"] if args.tiny else 500])[0]
    horizon = (args.horizon or [TINY_SIZES["horizon"] if args.tiny else 30])[0]
    iterations = (args.iterations or [1])[0]
    stack = (args.cost_stack or ["reacher"])[0]
    worlds_list = args.worlds or [TINY_SIZES["worlds"] if args.tiny else 4]
    steps = args.loop_steps if args.loop_steps is not None else (TINY_SIZES["loop_steps"] if args.tiny else 25)
    repeats = args.calls if args.calls is not None else (1 if args.tiny else 3)
    info = (args.info or ["full"])[0]
    config = sj.MPCConfig(num_particles=particles, horizon=horizon, iterations=iterations, info=info)
    controller = sj.make_mpc(sj.load_robot("franka_panda"), config, sj.ReachTask(costs=cost_stack(stack)))
    plant = make_plant(sj.load_robot("franka_panda"), config.control_dt)
    loop = make_closed_loop(controller, plant, LoopConfig(num_steps=steps))
    print(f"MJX closed loop: {particles} particles x horizon {horizon}, {iterations} iteration(s), costs {stack}; "
          f"{steps} control steps x {plant.substeps} substeps of {plant.timestep * 1e3:.1f} ms; {repeats} timed runs")
    rows = []
    rng = np.random.default_rng(args.seed)
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    for worlds in worlds_list:
        starts = np.clip(start + rng.uniform(-0.1, 0.1, (worlds, chain.dof)), lower + 0.05, upper - 0.05)
        positions, quaternions = base_goals(chain, start, worlds, args.seed + worlds)
        goals = [sj.make_goal(chain, p, q) for p, q in zip(positions, quaternions)]
        params = loop.initial_params(starts.astype(np.float32), goals, args.seed)
        starts = jnp.asarray(starts, jnp.float32)
        begin = time.perf_counter()
        jax.block_until_ready(loop.simulate(starts, params))
        compile_s = time.perf_counter() - begin
        times = []
        for _ in range(repeats):
            begin = time.perf_counter()
            log = jax.block_until_ready(loop.simulate(starts, params))
            times.append(time.perf_counter() - begin)
        size = cache_size(loop.simulate)
        seconds = float(np.median(times))
        row = dict(mode="closed_loop", particles=particles, horizon=horizon, iterations=iterations, cost_stack=stack,
                   batch=worlds, worlds=worlds, control_steps=steps, substeps=plant.substeps, calls=repeats,
                   compile_s=compile_s, run_s=seconds, cache_size=size, status="ok",
                   world_steps_per_s=worlds * steps * plant.substeps / seconds,
                   control_steps_per_s=worlds * steps / seconds,
                   realtime_factor=steps * config.control_dt / seconds,
                   info=info, final_cost_mean=None if log.cost is None else float(np.mean(np.asarray(log.cost)[:, -1])),
                   peak_memory_bytes=peak_memory_bytes())
        row.update(summarize_ms(times))
        if size not in (1, None):
            row.update(status="error", reason=f"recompiled: {size} executables")
        row.update(meta)
        rows.append(row)
        if args.output:  # complete up to the last world count, should a timeout end the run
            write_json(args.output, rows)
        print(f"  {worlds:5d} worlds: {seconds:8.3f} s per run of {steps} steps, compile {compile_s:.1f} s | "
              f"{row['world_steps_per_s']:12,.0f} world-steps/s, {row['control_steps_per_s']:10,.1f} control steps/s "
              f"(all worlds), real-time factor {row['realtime_factor']:.3f} per world", flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# Plant mode (MJX alone)
# ---------------------------------------------------------------------------------------------

PLANT_AMPLITUDE = 0.2  # [rad] each joint moves this far and back, toward the middle of its range ...
PLANT_PERIOD = 2.0  # [s] ... once in this time: q = q0 + a (1 - cos(w t)), starting at rest


def run_plant(args, robot, start, meta):
    try:
        from storm_jax.sim import make_plant, plant_advance, plant_reset
    except ImportError as error:
        raise SystemExit(f"--plant needs storm_jax.sim with mujoco and mujoco-mjx installed: {error}")
    chain = robot.chain
    worlds_list = args.worlds or ([TINY_SIZES["worlds"]] if args.tiny else [64, 256, 1024, 4096])
    periods = args.loop_steps if args.loop_steps is not None else (TINY_SIZES["loop_steps"] if args.tiny else 25)
    repeats = args.calls if args.calls is not None else (1 if args.tiny else 3)
    control_dt = sj.MPCConfig().control_dt
    plant = make_plant(robot, control_dt)
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    print(f"MJX plant alone: {periods} control periods x {plant.substeps} substeps of {plant.timestep * 1e3:.1f} ms, "
          f"a {PLANT_AMPLITUDE} rad / {PLANT_PERIOD} s joint motion; {repeats} timed runs", flush=True)
    omega = 2 * np.pi / PLANT_PERIOD

    def command_at(time_s, starts, amplitude):
        return sj.JointCommand(starts + amplitude * (1 - jnp.cos(omega * time_s)), amplitude * omega * jnp.sin(omega * time_s),
                               amplitude * omega ** 2 * jnp.cos(omega * time_s))

    @jax.jit
    def simulate(data, starts, amplitude):
        def period(k, carry):
            data, previous = carry
            command = command_at((k + 1) * control_dt, starts, amplitude)
            data, _ = jax.vmap(lambda d, p, c: plant_advance(plant, d, p, c))(data, previous, command)
            return data, command

        data, _ = jax.lax.fori_loop(0, periods, period, (data, command_at(0.0, starts, amplitude)))
        return data.qpos[:, :chain.dof]

    reset = jax.jit(jax.vmap(lambda q: plant_reset(plant, q)))
    rows = []
    rng = np.random.default_rng(args.seed)
    for worlds in worlds_list:
        row = dict(mode="plant", worlds=worlds, batch=worlds, control_steps=periods, substeps=plant.substeps,
                   calls=repeats)
        try:
            starts = np.clip(start + rng.uniform(-0.1, 0.1, (worlds, chain.dof)), lower + 0.05, upper - 0.05)
            amplitude = PLANT_AMPLITUDE * np.where(starts < 0.5 * (lower + upper), 1.0, -1.0)
            starts, amplitude = jnp.asarray(starts, jnp.float32), jnp.asarray(amplitude, jnp.float32)
            data = jax.block_until_ready(reset(starts))
            begin = time.perf_counter()
            jax.block_until_ready(simulate(data, starts, amplitude))
            compile_s = time.perf_counter() - begin
            times = []
            for _ in range(repeats):
                begin = time.perf_counter()
                final = jax.block_until_ready(simulate(data, starts, amplitude))
                times.append(time.perf_counter() - begin)
            seconds = float(np.median(times))
            row.update(status="ok" if bool(np.all(np.isfinite(np.asarray(final)))) else "error", compile_s=compile_s,
                       run_s=seconds, world_steps_per_s=worlds * periods * plant.substeps / seconds,
                       control_steps_per_s=worlds * periods / seconds, cache_size=cache_size(simulate),
                       peak_memory_bytes=peak_memory_bytes())
            row.update(summarize_ms(times))
            if row["status"] == "error":
                row["reason"] = "non-finite joint positions"
            print(f"  {worlds:5d} worlds: {seconds:8.3f} s per run, compile {compile_s:.1f} s | "
                  f"{row['world_steps_per_s']:14,.0f} world-steps/s", flush=True)
        except Exception as error:  # out of memory at the largest batch must not lose the others
            row.update(status=classify_error(error), reason=f"{type(error).__name__}: {str(error)[:400]}")
            print(f"  {worlds:5d} worlds: {row['status']} ({row['reason'][:120]})", flush=True)
        finally:
            gc.collect()
        row.update(meta)
        rows.append(row)
        if args.output:
            write_json(args.output, rows)
    return rows


# ---------------------------------------------------------------------------------------------
# Profile mode
# ---------------------------------------------------------------------------------------------


def run_profile(args, chain, start, meta):
    folder = args.profile
    particles = (args.particles or [TINY_SIZES["particles"] if args.tiny else 500])[0]
    horizon = (args.horizon or [TINY_SIZES["horizon"] if args.tiny else 30])[0]
    iterations = (args.iterations or [1])[0]
    stack = (args.cost_stack or ["full"])[0]
    batch = (args.batch or [1])[0]
    info = (args.info or ["full"])[0]
    calls = args.calls if args.calls is not None else (3 if args.tiny else 20)
    warmup = args.warmup if args.warmup is not None else (1 if args.tiny else 5)
    title = (f"{particles} particles x horizon {horizon}, {iterations} iteration(s), costs {stack}, batch {batch}, "
             f"info {info}, {calls} steps on {meta['device']} ({meta['platform']}), jax {meta['jax_version']}")
    print(f"profile: {title}", flush=True)
    loop = FeedbackLoop(chain, start, particles, horizon, iterations, stack, batch, info, 1 + warmup + calls, args.seed,
                        args.seed, sj.RefineConfig(steps=(args.refine_steps or [0])[0], method=args.refine_method))
    split, compiled = loop.compile_split()
    text = compiled.as_text()
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "step_hlo.txt"), "w") as handle:
        handle.write(text)
    hlo = hlo_summary(text)
    for k in range(1, 1 + warmup):
        loop.call(k)
    times, error = [], None
    try:
        with jax.profiler.trace(os.path.join(folder, "trace"), create_perfetto_trace=True):
            for k in range(1 + warmup, 1 + warmup + calls):
                times.append(loop.call(k))
    except Exception as failure:  # no profiler backend (e.g. CUPTI missing): the HLO counts still stand
        error = f"{type(failure).__name__}: {str(failure)[:400]}"
    rows, summary = kernel_table(os.path.join(folder, "trace"), steps=calls, module="mpc_step")
    if not rows and "error" not in summary:  # a module name this filter does not know: keep everything
        rows, summary = kernel_table(os.path.join(folder, "trace"), steps=calls)
        summary["note"] = "no kernel named a module containing 'mpc_step': all modules counted"
    if error:
        summary["profiler_error"] = error
    sources = hlo_sources(text)
    for row in rows:  # GPU kernel names may differ from the HLO's: match the hlo_op, then the name
        row["source"] = sources.get(row.get("hlo_op") or "") or sources.get(row["name"])
    summary.update(summarize_ms(times))
    paths = write_report(folder, rows, summary, hlo, title)
    print(f"  optimized HLO: entry {hlo['entry']}; module {hlo['module']}")
    print(f"  trace: {summary.get('how') or summary.get('error')}; {summary.get('events', 0)} kernel events, "
          f"{summary.get('kernels_per_step') or 0:.1f} per step, "
          f"{summary.get('us_per_step') or 0:.1f} us of kernels per step; steps took median "
          f"{summary['median_ms'] or 0:.3f} ms while profiled")
    for row in rows[:15]:
        print(f"    {row['total_us']:10.1f} us  {row['count']:5d} x  {row['name'][:50]:50s} {', '.join(row['source'] or [])}")
    print(f"  wrote {', '.join(paths)}")
    record = dict(mode="profile", particles=particles, horizon=horizon, iterations=iterations, cost_stack=stack,
                  batch=batch, info=info, status="ok" if rows else "error", calls=calls, **split, **compiled_facts(compiled),
                  kernels_per_step=summary.get("kernels_per_step"), kernel_us_per_step=summary.get("us_per_step"),
                  profile_dir=folder, reason=summary.get("error") or error)
    record.update(summarize_ms(times))
    record.update(meta)
    return [record]


# ---------------------------------------------------------------------------------------------
# Plot (grid mode)
# ---------------------------------------------------------------------------------------------


def write_plot(path, rows) -> str | None:
    """Log-log median latency per problem against particles: one panel per batch size, one line
    per (horizon, iterations, cost stack, info); dashed: proportional to particles (through each
    line's largest point), where a line that is flatter is still latency-bound."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in rows if r.get("status") == "ok" and r.get("per_problem_us")]
    if not done:
        print("--plot: no finished rows to plot")
        return None
    batches = sorted({r["batch"] for r in done})
    figure, axes = plt.subplots(1, len(batches), figsize=(5.5 * len(batches), 4.2), squeeze=False)
    for axis, batch in zip(axes[0], batches):
        lines = {}
        for r in done:
            if r["batch"] == batch:
                lines.setdefault((r["horizon"], r["iterations"], r["cost_stack"], r.get("info", "full")), []).append(r)
        for (horizon, iterations, stack, info), group in sorted(lines.items()):
            group.sort(key=lambda r: r["particles"])
            x = np.array([r["particles"] for r in group], float)
            y = np.array([r["per_problem_us"] for r in group]) / 1e3
            label = f"H {horizon}, {iterations} it, {stack}" + ("" if info == "full" else f", info {info}")
            (line,) = axis.loglog(x, y, marker="o", lw=1.2, label=label)
            if len(x) > 1:
                axis.loglog(x, y[-1] * x / x[-1], ls="--", lw=0.7, color=line.get_color())
        axis.set_xlabel("particles")
        axis.set_ylabel("median ms per problem" + (" (per call / batch)" if batch > 1 else " (per step)"))
        axis.set_title(f"batch {batch}")
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=7)
    first = done[0]
    figure.suptitle(f"{first.get('device')} ({first.get('platform')}), jax {first.get('jax_version')}; "
                    "dashed: proportional to particles", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


# ---------------------------------------------------------------------------------------------


def enable_persistent_cache(folder: str) -> None:
    """JAX's persistent compilation cache in `folder`, for every compile of this run (the script's
    choice for itself: storm_jax sets no JAX option)."""
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def main(argv=None) -> int:
    t0 = time.monotonic()
    args = parse_args(argv)
    robot = sj.load_robot("franka_panda")
    chain, start = robot.chain, robot.configuration("start")
    meta = run_metadata()
    print(f"{meta['date']} | jax {meta['jax_version']} (jaxlib {meta['jaxlib_version']}) | device {meta['device']} "
          f"({meta['platform']} x{meta['device_count']}) | {meta['cpu_count']} host cpus "
          f"({meta['cpus_available']} available) | XLA_FLAGS={meta['xla_flags']}", flush=True)
    if args.persistent_cache:
        enable_persistent_cache(args.persistent_cache)
    meta["persistent_cache"] = args.persistent_cache
    failed = False
    if args.stages:
        rows = run_stages(args, chain, start, meta)
    elif args.closed_loop:
        rows = run_closed_loop(args, chain, start, meta)
        failed = any(row["status"] == "error" for row in rows)
    elif args.plant:
        rows = run_plant(args, robot, start, meta)
        failed = any(row["status"] == "error" for row in rows)
    elif args.profile:
        rows = run_profile(args, chain, start, meta)
    else:
        rows, failed = run_grid(args, chain, start, meta, t0)
    if args.output:
        write_json(args.output, rows)
        print(f"wrote {len(rows)} rows to {args.output}")
        if args.plot:
            plot = write_plot(os.path.splitext(args.output)[0] + ".png", rows)
            if plot:
                print(f"wrote {plot}")
    print(f"total {time.monotonic() - t0:.1f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
