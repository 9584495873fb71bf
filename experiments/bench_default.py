"""The default controller against sampling only, measured side by side in one process.

    python experiments/bench_default.py --output results/default.json                # CPU: 500 calls each
    python experiments/bench_default.py --calls 2000 --batch 1024 --output results/default_gpu.json
    python experiments/bench_default.py --variant grid3=steps=3 zoom10=steps=10,line_search=zoom

Every variant is `MPCConfig(info="none", refine=...)` with the default `ReachTask()` (STORM's
reacher costs), 500 x 30 unless --particles / --horizon say otherwise. The built-in variants:
"default" (`RefineConfig()`), "sampling" (`RefineConfig(steps=0)`); `--variant NAME=SPEC` adds
one, SPEC a comma list of RefineConfig fields (`steps=3,line_search=zoom,step_sizes=1/0.5/0.25`,
`exclude_from_gradient=` for none) and ReachTask's `tracked_posture_steps=N` (0: no posture kept
in the step; the benchmark's goals have no posture, so the default task tracks one).

What it measures, for every variant:
- compile: the first call of the step split into trace / lower / XLA compile / first run, and the
  same split for the closed loop over the kinematic plant (`storm_jax.sim.make_closed_loop`, 2
  worlds, `--loop-steps` steps: the demo's kind of program);
- latency: the feedback loop of experiments/bench_step.py (storm_jax.bench.latency.FeedbackLoop:
  the kinematic plant executes each command, the goal moves every call; each call waited for),
  `--calls` timed calls after
  `--warmup`. The variants' calls are interleaved (variant A call k, variant B call k, ...), so a
  load that comes and goes on a shared machine falls on all of them alike. p50 / p90 / p99 / max;
- batch: with --batch B, `jax.vmap(mpc_step)` over B problems, `--batch-calls` timed calls;
- the ratio of each variant's median to sampling's.

JSON (--output): {"metadata", "rows": [one per variant and measurement]}; a table is printed last.
XLA_FLAGS gets --xla_cpu_use_fusion_emitters=false appended before jax starts (storm_jax.bench.runner).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path


BUILT_IN = {"default": {}, "sampling": {"steps": 0}}


def parse_spec(text: str) -> dict:
    """RefineConfig fields (and ReachTask's tracked_posture_steps) from 'steps=3,line_search=zoom,step_sizes=1/0.5'."""
    fields = {}
    for item in filter(None, text.split(",")):
        name, _, value = item.partition("=")
        if name == "step_sizes":
            fields[name] = tuple(float(v) for v in value.split("/"))
        elif name in ("steps", "memory", "tracked_posture_steps"):
            fields[name] = int(value)
        elif name in ("first_step", "learning_rate", "damping"):
            fields[name] = float(value)
        elif name == "unroll":
            fields[name] = value.lower() in ("1", "true", "yes")
        elif name in ("method", "line_search", "preconditioner"):
            fields[name] = value
        elif name == "exclude_from_gradient":
            fields[name] = tuple(filter(None, value.split("/")))
        else:
            raise argparse.ArgumentTypeError(f"unknown RefineConfig / ReachTask field {name!r} in {text!r}")
    return fields


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[1:]))
    parser.add_argument("--variant", nargs="+", default=[], metavar="NAME=SPEC", help="more variants (see above)")
    parser.add_argument("--only", nargs="+", default=None, metavar="NAME", help="run only these variants")
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--calls", type=int, default=500, help="timed calls per variant (default 500)")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--batch", type=int, default=None, help="also time B problems in one call")
    parser.add_argument("--batch-calls", dest="batch_calls", type=int, default=30)
    parser.add_argument("--batch-variants", dest="batch_variants", nargs="+", default=None, metavar="NAME",
                        help="the variants timed with --batch (default: all)")
    parser.add_argument("--loop-steps", dest="loop_steps", type=int, default=50,
                        help="steps of the closed loop whose compile is timed (0: skip it)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args(argv)
    variants = dict(BUILT_IN)
    for item in args.variant:
        name, _, spec = item.partition("=")
        if not name:
            parser.error(f"--variant takes NAME=SPEC, got {item!r}")
        try:
            variants[name] = parse_spec(spec)
        except (argparse.ArgumentTypeError, ValueError) as error:
            parser.error(f"--variant {item!r}: {error}")
    if args.only:
        unknown = [name for name in args.only if name not in variants]
        if unknown:
            parser.error(f"--only: unknown variants {unknown}; known: {sorted(variants)}")
        variants = {name: variants[name] for name in args.only}
    args.variants = variants
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer before jax starts

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.latency import FeedbackLoop  # noqa: E402
from storm_jax.bench.runner import format_table, peak_memory_bytes, run_metadata, write_json  # noqa: E402
from storm_jax.bench.timing import compiled_facts, summarize_ms, timed_compile  # noqa: E402

PERCENTILES = (50, 90, 99)  # the rows' p50_ms (= median_ms), p90_ms, p99_ms
TASK_FIELDS = ("tracked_posture_steps",)  # a variant's ReachTask fields; the rest are RefineConfig's


def split_spec(spec: dict) -> tuple[sj.RefineConfig, dict]:
    """A variant's RefineConfig and ReachTask keyword arguments."""
    task = {name: value for name, value in spec.items() if name in TASK_FIELDS}
    return sj.RefineConfig(**{name: value for name, value in spec.items() if name not in TASK_FIELDS}), task


def closed_loop_compile(robot, config, loop_steps: int, task_options: dict) -> dict:
    """trace / lower / XLA compile seconds of the closed loop over the kinematic plant (2 worlds)."""
    from storm_jax import sim

    controller = sj.make_mpc(robot, config, sj.ReachTask(**task_options))
    plant = sim.make_kinematic_plant(robot.chain, config.control_dt)
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=loop_steps))
    start = robot.configuration("start")
    goal = sj.make_goal(robot.chain, [0.45, 0.2, 0.45], [0.0, 1.0, 0.0, 0.0])
    starts = np.stack([start, start]).astype(np.float32)
    params = loop.initial_params(starts, [goal, goal], 0)
    split, _ = timed_compile(loop.simulate, jax.numpy.asarray(starts), params, None, None)
    record = {f"loop_{key}": value for key, value in split.items()}
    record["loop_compile_s"] = sum(split.values())
    return record


def main(argv=None) -> int:
    args = parse_args(argv)
    robot = sj.load_robot("franka_panda")
    start = robot.configuration("start")
    meta = run_metadata()
    rows = []
    loops = {}
    for name, spec in args.variants.items():
        refine, task_options = split_spec(spec)
        loop = FeedbackLoop(robot, start, args.particles, args.horizon, 1, "reacher", 1, "none",
                            1 + args.warmup + args.calls, args.seed, args.seed + 1, refine, task_options=task_options)
        split, compiled = loop.compile_split()
        facts = compiled_facts(compiled)
        del compiled
        row = dict(variant=name, refine=dataclasses.asdict(refine), task=task_options, particles=args.particles,
                   horizon=args.horizon,
                   **split, **facts)
        if args.loop_steps:
            row.update(closed_loop_compile(robot, loop.config, args.loop_steps, task_options))
        print(f"{name}: step compile {split['compile_s']:.1f} s (XLA {split['xla_compile_s']:.1f} s)"
              + (f", closed loop {row['loop_compile_s']:.1f} s" if args.loop_steps else ""), flush=True)
        rows.append(row)
        loops[name] = loop
    for k in range(1, 1 + args.warmup):
        for loop in loops.values():
            loop.call(k)
    times = {name: [] for name in loops}
    for k in range(1 + args.warmup, 1 + args.warmup + args.calls):
        for name, loop in loops.items():
            times[name].append(loop.call(k))
    for row in rows:
        loop = loops[row["variant"]]
        row.update(summarize_ms(times[row["variant"]], PERCENTILES), calls=args.calls, cache_size=loop.step._cache_size(),
                   finite=bool(np.all(np.isfinite(np.asarray(loop.command.joint_positions)))))
    sampling = next((row for row in rows if row["refine"]["steps"] == 0 and not row["task"]), None)
    for row in rows:
        row["ratio_to_sampling"] = None if sampling is None else row["p50_ms"] / sampling["p50_ms"]
    del loops
    if args.batch:
        for row in rows:
            if args.batch_variants is not None and row["variant"] not in args.batch_variants:
                continue
            refine, task_options = split_spec(args.variants[row["variant"]])
            loop = FeedbackLoop(robot, start, args.particles, args.horizon, 1, "reacher", args.batch, "none",
                                2 + args.batch_calls, args.seed, args.seed + 1, refine, task_options=task_options)
            split, _ = loop.compile_split()
            loop.call(1)
            seconds = [loop.call(k) for k in range(2, 2 + args.batch_calls)]
            row.update({f"batch_{key}": value for key, value in summarize_ms(seconds, PERCENTILES).items()},
                       batch=args.batch, batch_compile_s=split["compile_s"], batch_peak_memory_bytes=peak_memory_bytes())
            del loop
            print(f"{row['variant']}: batch {args.batch} p50 {row['batch_p50_ms']:.2f} ms", flush=True)
    bad = [row["variant"] for row in rows if row["cache_size"] != 1 or not row["finite"]]
    result = dict(metadata=meta, args={k: v for k, v in vars(args).items() if k != "output"}, rows=rows)
    if args.output:
        write_json(args.output, result)
    columns = [("variant", "variant", ""), ("p50_ms", "p50", ".3f"), ("p90_ms", "p90", ".3f"), ("p99_ms", "p99", ".3f"),
               ("max_ms", "max", ".3f"), ("ratio_to_sampling", "x sampling", ".2f"), ("compile_s", "compile s", ".1f"),
               ("xla_compile_s", "XLA s", ".1f")]
    if args.loop_steps:
        columns.append(("loop_compile_s", "loop compile s", ".1f"))
    if args.batch:
        columns.append(("batch_p50_ms", f"batch {args.batch} p50", ".2f"))
    print(format_table(rows, columns))
    print(f"device: {meta.get('device')}, jax {meta.get('jax_version')}, {meta.get('date')}")
    if bad:
        print(f"recompiled or non-finite: {bad}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
