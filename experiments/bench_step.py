"""Latency of the jitted MPC step (`controller.mpc_step`) over a grid of sizes, cost stacks and batches.

    python experiments/bench_step.py --quick                       # small CPU subset (~1-2 min)
    python experiments/bench_step.py --output results/latency.json  # the full grid (for the GPU)
    python experiments/bench_step.py --particles 500 1000 --horizon 30 --batch 1 64 --max-seconds 540

Each row builds a controller (MPCConfig(num_particles, horizon, iterations, info, refine) and a
ReachTask(costs)) and runs it in storm_jax.bench.latency.FeedbackLoop: the kinematic plant executes
each command and its state is the next call's measurement, the policy params returned by one call
go into the next, and the goal moves a little every call (a precomputed list of device-resident
goals, so nothing but the call itself is timed). The first call is timed as `compile_s` (trace +
compile + one run); then `--warmup` untimed calls; then `--calls` timed calls, each
`block_until_ready` on all outputs. Batches > 1 run `jax.jit(jax.vmap(controller.mpc_step))` over
stacked states and params with a different goal for each problem. After every row the jitted
function must still hold exactly one executable (`_cache_size() == 1`): a recompilation is an error.

The full grid: particles {100, 500, 1000, 4000} x horizon {15, 30, 60} x iterations {1, 3} x cost
stack {pose, full} x batch {1, 64, 1024} (144 rows, ordered batch-major), info full, sampling only
(--refine-steps 0). `--particles`, `--horizon`, `--iterations`, `--cost-stack`, `--batch`, `--info`
and `--refine-steps` (each a list) replace an axis of the grid; with `--quick` or `--tiny` they
filter that preset's rows instead. `--max-seconds` stops the grid cleanly: rows that would start
(or whose timed calls are projected to end) after the budget are skipped and reported; the JSON is
rewritten after every row, so it is complete up to the row that ran last. A compile cannot be
interrupted: leave a margin (e.g. --max-seconds 480 in a 600 s window; the largest rows compile for
tens of seconds). Cost stacks (storm_jax.bench.latency.cost_stack): "pose" = GoalPoseCost only;
"full" = every built-in term with a nonzero weight (GoalPose, Stop, JointBounds, Manipulability,
Posture(1.0), Smoothness(0.01), EndEffectorVelocity(1.0)); "reacher" = STORM's reacher set
(MPCConfig's default); "all" = full + the learned self-collision net + a primitive world (2 boxes
and the table), i.e. every kind of cost term the code has; "collision" / "collision_exact" =
reacher + the same collision terms (learned / exact self-distance). Only pose and full are in the
default grid.

JSON (`--output`): a list of rows with particles, horizon, iterations, cost_stack, batch, info,
refine_steps, status ("ok", "skipped", "oom", "error"), calls, median_ms / p10_ms / p90_ms / min_ms /
max_ms / mean_ms (per call of the whole batch), per_problem_us (median / batch), compile_s,
peak_memory_bytes (the device allocator's peak so far in this process; None on the CPU),
cache_size, and the run's metadata (storm_jax.bench.runner.run_metadata: device, platform,
jax_version, jaxlib_version, jax_plugins, date, cpu_count, cpus_available, python_version,
xla_flags). Timings of non-"ok" rows are None. Every row also reports the first call split into
`trace_s`, `lower_s`, `xla_compile_s` and `first_run_s` (jit(...).trace / .lower / .compile, then
one call of the compiled step; the jitted function reuses that executable, so the timed loop does
not compile again and `compile_s` is their sum), the compiled module's `temp_bytes` (XLA's
memory_analysis: scratch memory of one call), `flops` / `bytes_accessed` (XLA's cost_analysis) and
its op counts (`hlo_entry_fusions`, `hlo_fusions`, `hlo_whiles`, `hlo_instructions`,
`hlo_entry_copies`: among them the copies of params that pass through a step unchanged). Exit
status 1 if any row failed (other than running out of device memory) or recompiled.

`--persistent-cache DIR` turns on JAX's persistent compilation cache in DIR for this run (a second
run then loads the executables: compare its xla_compile_s). `--plot` writes a log-log plot of the
latency per problem against particles (one line per horizon and setting, a panel per batch) next
to `--output` (same name, .png).

The other step benchmarks: bench_stages.py (where the time of one step goes), bench_loop.py (the
MJX closed loop, the MJX plant alone), profile_step.py (a profiler trace's kernel table),
bench_default.py (the default controller against sampling only, side by side).
"""

from __future__ import annotations

import gc
import itertools
import os
import sys
import time
import traceback

from common import add_refine_arguments, add_step_arguments, positive_int, script_parser  # noqa: I001


def parse_args(argv=None):
    parser = script_parser(__doc__)
    parser.add_argument("--quick", action="store_true", help="a small CPU subset of the grid (~1-2 min on 2 cores)")
    add_step_arguments(parser, lists=True, calls="timed calls per row (default 200; --tiny 5)")
    parser.add_argument("--batch", type=positive_int, nargs="+", help="problems per call (a list: an axis of the grid)")
    add_refine_arguments(parser, lists=True)
    parser.add_argument("--max-seconds", type=float, help="time budget of the whole run; later rows are skipped")
    parser.add_argument("--persistent-cache", metavar="DIR", help="JAX's persistent compilation cache in DIR")
    parser.add_argument("--plot", action="store_true", help="latency vs particles, PNG next to --output")
    args = parser.parse_args(argv)
    if args.quick and args.tiny:
        parser.error("--quick and --tiny are two presets: give one")
    if args.plot and not args.output:
        parser.error("--plot writes its PNG next to --output: give --output")
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.latency import FeedbackLoop, base_goals  # noqa: E402
from storm_jax.bench.runner import format_table, peak_memory_bytes, run_benchmark, write_json  # noqa: E402
from storm_jax.bench.timing import cache_size, classify_error, compiled_facts, summarize_ms  # noqa: E402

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
TIMINGS = ("median_ms", "p10_ms", "p90_ms", "min_ms", "max_ms", "mean_ms", "per_problem_us")


def measure_row(robot, start, particles, horizon, iterations, stack, batch, info, refine, calls, warmup, seed,
                goal_seed, deadline, base):
    """Times one grid row; returns the row's measurements (status "ok" or "skipped").

    seed: the PRNG keys of the controller; goal_seed and base (its `base_goals`): the goals (the
    same in every row of a batch size).
    """
    loop = FeedbackLoop(robot, start, particles, horizon, iterations, stack, batch, info, 1 + warmup + calls, seed,
                        goal_seed, refine, base)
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


TABLE = [("particles", "particles", ""), ("horizon", "H", ""), ("iterations", "it", ""),
         ("cost_stack", "costs", ""), ("batch", "batch", ""), ("info", "info", ""),
         ("refine_steps", "refine", ""), ("status", "status", ""),
         ("median_ms", "median ms", ".3f"), ("p10_ms", "p10 ms", ".3f"), ("p90_ms", "p90 ms", ".3f"),
         ("per_problem_us", "us/problem", ".1f"), ("compile_s", "compile s", ".2f"),
         ("xla_compile_s", "xla s", ".2f"), ("hlo_fusions", "fusions", ""), ("peak_memory_bytes", "peak bytes", ",")]


def run_grid(args, robot, start, meta, t0):
    calls = args.calls if args.calls is not None else (5 if args.tiny else 200)
    warmup = args.warmup if args.warmup is not None else (1 if args.tiny else 5)
    deadline = None if args.max_seconds is None else t0 + args.max_seconds
    rows, failed = [], False
    plan = grid_rows(args)
    print(f"{len(plan)} rows, {calls} timed calls each after {warmup} warm-up calls"
          + (f", budget {args.max_seconds:.0f} s" if deadline else ""), flush=True)
    out_of_time = False
    bases = {}  # base goals per batch size, drawn once: jax.clear_caches() after a row drops the FK executable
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
                if batch not in bases:
                    bases[batch] = base_goals(robot.chain, start, batch, args.seed)
                row.update(measure_row(robot, start, particles, horizon, iterations, stack, batch, info, refine,
                                       calls, warmup, args.seed + index, args.seed, deadline, bases[batch]))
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
            for key in TIMINGS:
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


def main(argv=None) -> int:
    t0 = time.monotonic()
    args = parse_args(argv)
    failed = []

    def measure(robot, meta):
        rows, failed_rows = run_grid(args, robot, robot.configuration("start"), meta, t0)
        failed.append(failed_rows)
        return rows

    rows = run_benchmark(args, measure)
    if args.plot:
        plot = write_plot(os.path.splitext(args.output)[0] + ".png", rows)
        if plot:
            print(f"wrote {plot}")
    return 1 if any(failed) else 0

if __name__ == "__main__":
    sys.exit(main())
