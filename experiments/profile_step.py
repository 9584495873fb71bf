"""A profiler trace of MPC steps, read into a per-kernel table, with the optimized HLO's op counts.

    python experiments/profile_step.py DIR                                  # 500 x 30, full stack, full info
    python experiments/profile_step.py DIR --particles 500 --horizon 30 --cost-stack reacher --info none \
        --refine-steps 3 --calls 20
    python experiments/profile_step.py DIR --reread --steps 20              # re-read DIR's trace

Captures a `jax.profiler` trace of `--calls` steps (default 20; --tiny 3) of one controller in the
feedback loop of bench_step.py (`--particles` / `--horizon` / `--iterations` / `--cost-stack` /
`--info` / `--refine-steps`, default 500 x 30, full stack, full info, sampling only; `--batch`
problems per call, default 1) after `--warmup` untimed calls, and writes DIR/kernels.json and
DIR/kernels.md (per-kernel count, per step, total and mean microseconds, parsed from the trace's
.trace.json.gz by storm_jax.bench.profiling) plus the optimized HLO (DIR/step_hlo.txt) and its op
counts; a trace that cannot be captured or parsed is reported in those files, the HLO counts are
always there. `--output`: the run as one JSON row (compile split, XLA facts, kernels per step).

`--reread` re-reads DIR (written by this script, or any jax.profiler trace folder; nothing is
compiled or run): prints and rewrites its kernel table (`--steps`, `--module`, `--hlo`, `--top`).
"""

from __future__ import annotations

import json
import os
import sys

from common import add_refine_arguments, add_step_arguments, positive_int, script_parser  # noqa: I001


def parse_args(argv=None):
    parser = script_parser(__doc__)
    parser.add_argument("profile", metavar="DIR", help="the folder of the trace, the kernel table and the HLO")
    add_step_arguments(parser, lists=False, calls="profiled steps (default 20; --tiny 3)")
    parser.add_argument("--batch", type=positive_int, nargs=1, help="problems per call (default 1)")
    add_refine_arguments(parser, lists=False)
    parser.add_argument("--reread", action="store_true", help="re-read DIR's trace instead of profiling")
    parser.add_argument("--steps", type=int, help="--reread: profiled steps, for the per-step columns")
    parser.add_argument("--module", help="--reread: keep the kernels of HLO modules whose name contains this")
    parser.add_argument("--hlo", help="--reread: the optimized HLO text (default: DIR/step_hlo.txt when there)")
    parser.add_argument("--top", type=int, default=25, help="--reread: rows to print")
    return parser.parse_args(argv)


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.latency import TINY_SIZES, FeedbackLoop  # noqa: E402
from storm_jax.bench.profiling import hlo_sources, hlo_summary, kernel_table, write_report  # noqa: E402
from storm_jax.bench.runner import run_benchmark  # noqa: E402
from storm_jax.bench.timing import compiled_facts, summarize_ms  # noqa: E402


def run_profile(args, robot, start, meta):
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
    loop = FeedbackLoop(robot, start, particles, horizon, iterations, stack, batch, info, 1 + warmup + calls, args.seed,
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


def reread(args) -> int:
    """Prints and rewrites the kernel table of the trace folder `args.profile`; 1 if it has no kernels."""
    rows, summary = kernel_table(args.profile, steps=args.steps, module=args.module)
    hlo_path = args.hlo or os.path.join(args.profile, "step_hlo.txt")
    hlo = None
    if os.path.exists(hlo_path):
        with open(hlo_path) as handle:
            text = handle.read()
        hlo, sources = hlo_summary(text), hlo_sources(text)
        for row in rows:
            row["source"] = sources.get(row.get("hlo_op") or "") or sources.get(row["name"])
    print(json.dumps(summary, indent=1))
    for row in rows[:args.top]:
        print(f"{row['total_us']:12.1f} us {row['count']:6d} x  {row['name'][:60]:60s} {', '.join(row.get('source') or [])}")
    write_report(args.profile, rows, summary, hlo, title=f"kernels of {args.profile}")
    return 0 if rows else 1


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.reread:
        return reread(args)
    run_benchmark(args, lambda robot, meta: run_profile(args, robot, robot.configuration("start"), meta))
    return 0

if __name__ == "__main__":
    sys.exit(main())
