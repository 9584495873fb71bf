"""Throughput of the MJX closed loop (controller + plant), or of the MJX plant alone, over many worlds.

    python experiments/bench_loop.py --worlds 64                      # the closed loop (needs mujoco-mjx)
    python experiments/bench_loop.py --plant --worlds 64 256 1024 4096

Closed loop (default): `storm_jax.sim`'s jitted MJX loop, `--loop-steps` control steps (default
25) over each of `--worlds` worlds (default 4), the controller of `--particles` / `--horizon` /
`--iterations` / `--cost-stack` (default reacher) / `--info`, `--calls` timed runs (default 3)
after the compiling one: world-steps and control steps per second, the real-time factor per world.

`--plant`: the MJX plant alone, `--loop-steps` control periods (default 25) of
`plant.step_batch` over `--worlds` worlds (default 64 256 1024 4096) in one jitted
`lax.fori_loop`, tracking a sinusoidal joint command; world-steps/s = worlds x periods x substeps /
s. One world count running out of device memory is reported ("oom") and the others still run.

JSON (`--output`, rewritten after every world count): one row per world count with mode, worlds,
control_steps, substeps, compile_s, run_s (median of the timed runs), world_steps_per_s,
control_steps_per_s, cache_size, status, median_ms / p10_ms / ..., and the run's metadata. Exit
status 1 if a row failed or recompiled. Both modes import mujoco.
"""

from __future__ import annotations

import gc
import sys
import time

from common import add_step_arguments, positive_int, script_parser  # noqa: I001


def parse_args(argv=None):
    parser = script_parser(__doc__)
    parser.add_argument("--plant", action="store_true", help="time the MJX plant alone (no controller)")
    add_step_arguments(parser, lists=False, calls="timed runs per world count (default 3; --tiny 1)",
                       stack_default="reacher")
    parser.add_argument("--worlds", type=positive_int, nargs="+", help="numbers of worlds (default 4; --plant: "
                                                                         "64 256 1024 4096; --tiny 2)")
    parser.add_argument("--loop-steps", type=positive_int, help="control steps per run (default 25; --tiny 3)")
    return parser.parse_args(argv)


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.latency import TINY_SIZES, base_goals, cost_stack  # noqa: E402
from storm_jax.bench.runner import peak_memory_bytes, run_benchmark, write_json  # noqa: E402
from storm_jax.bench.timing import cache_size, classify_error, summarize_ms  # noqa: E402


def run_closed_loop(args, robot, start, meta):
    try:
        from storm_jax.sim import LoopConfig, make_closed_loop, make_plant
    except ImportError as error:
        raise SystemExit(f"the closed loop needs storm_jax.sim with mujoco and mujoco-mjx installed: {error}")
    particles = (args.particles or [TINY_SIZES["particles"] if args.tiny else 500])[0]
    horizon = (args.horizon or [TINY_SIZES["horizon"] if args.tiny else 30])[0]
    iterations = (args.iterations or [1])[0]
    stack = (args.cost_stack or ["reacher"])[0]
    worlds_list = args.worlds or [TINY_SIZES["worlds"] if args.tiny else 4]
    steps = args.loop_steps if args.loop_steps is not None else (TINY_SIZES["loop_steps"] if args.tiny else 25)
    repeats = args.calls if args.calls is not None else (1 if args.tiny else 3)
    info = (args.info or ["full"])[0]
    config = sj.MPCConfig(num_particles=particles, horizon=horizon, iterations=iterations, info=info)
    chain = robot.chain
    controller = sj.make_mpc(robot, config, sj.ReachTask(costs=cost_stack(stack)))
    plant = make_plant(robot, config.control_dt)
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


PLANT_AMPLITUDE = 0.2  # [rad] each joint moves this far and back, toward the middle of its range ...
PLANT_PERIOD = 2.0  # [s] ... once in this time: q = q0 + a (1 - cos(w t)), starting at rest


def run_plant(args, robot, start, meta):
    try:
        from storm_jax.sim import make_plant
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
        return sj.JointState(starts + amplitude * (1 - jnp.cos(omega * time_s)), amplitude * omega * jnp.sin(omega * time_s),
                               amplitude * omega ** 2 * jnp.cos(omega * time_s))

    @jax.jit
    def simulate(data, starts, amplitude):
        def period(k, carry):
            return plant.step_batch(carry, command_at((k + 1) * control_dt, starts, amplitude))

        state = jax.lax.fori_loop(0, periods, period, data)
        return plant.observe_batch(state).joint_positions

    reset = jax.jit(plant.reset_batch)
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


def main(argv=None) -> int:
    args = parse_args(argv)

    def measure(robot, meta):
        start = robot.configuration("start")
        return run_plant(args, robot, start, meta) if args.plant else run_closed_loop(args, robot, start, meta)

    rows = run_benchmark(args, measure)
    return 1 if any(row["status"] == "error" for row in rows) else 0

if __name__ == "__main__":
    sys.exit(main())
