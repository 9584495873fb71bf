"""Soak: many reaching episodes with injected faults, on the batched MJX plant (the GPU when there
is one, the CPU otherwise), judged for what must never happen.

Each episode: robot.json's start, a goal of the "global" set (its IK posture), a random obstacle
scene the controller knows (spheres clear of the start and the goal configuration), and one fault
(storm_jax.sim.faults: measurement delay 1-3 periods, stale reports, dropouts, position /
velocity noise, velocity and torque saturation, +-10 % actuator gain, a payload, a goal jump
across the workspace, an unreachable goal, an obstacle appearing in the arm's path, NaN / inf in
the measured state). Worlds with every fault run side by side through one compiled closed loop, in
chunks. DIR/results.json has, per robot and fault: episodes, control steps, held rate, NaN
commands, commands outside the position / velocity / acceleration limits, the plant's joints
outside their limits, the deepest penetration into the obstacles; per robot: recompiles (the
loop's compiled executables and the compiles after the first chunk), memory (RSS and device bytes
after the first chunk and at the end), and what the checked `controller.step` says to a NaN state.

    python experiments/soak.py --robot franka_panda --episodes 78 --seed 0 --output results/soak
    python experiments/soak.py --robot franka_panda ur5e --episodes 78 --duration 0.4 --chunk-size 39 \\
        --particles 24 --horizon 6 --refine-steps 0 --output results/soak_smoke           # smoke size
    python experiments/soak.py --robot ur5e --faults none nonfinite goal_jump --episodes 30

Every chunk holds each fault alike (so all chunks share one compile): --episodes and --chunk-size
are multiples of the number of faults (x 3 with measurement_delay, whose worlds take 1, 2, 3
periods in turn).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from common import add_mpc_arguments, positive_int

FAULT_NAMES = ("none", "measurement_delay", "stale", "dropout", "noise", "velocity_saturation", "torque_saturation",
               "actuator_gain", "payload", "nonfinite", "goal_jump", "unreachable_goal", "obstacle_appears")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robot", nargs="+", default=["franka_panda"], help="robot names (load_robot)")
    parser.add_argument("--episodes", type=positive_int, default=78, help="episodes per robot (default 78)")
    parser.add_argument("--faults", nargs="+", default=list(FAULT_NAMES), choices=FAULT_NAMES,
                        help="faults, dealt to the episodes in turn (default: all)")
    parser.add_argument("--seed", type=int, default=0, help="goals, scenes, faults and controller keys")
    parser.add_argument("--duration", type=float, default=5.0, help="simulated seconds per episode (default 5)")
    parser.add_argument("--chunk-size", type=positive_int, default=None,
                        help="worlds per call of the compiled loop (default: all, at most 507)")
    parser.add_argument("--output", type=Path, default=Path("results/soak"), help="folder for results.json")
    add_mpc_arguments(parser)
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error("--duration must be > 0")
    # every chunk must hold each fault alike (the wrapper's queue lengths are static: one compile)
    period = len(args.faults) * (3 if "measurement_delay" in args.faults else 1)
    if args.chunk_size is None:
        args.chunk_size = min(args.episodes, max(period, 507 // period * period))
    for name, value in (("--episodes", args.episodes), ("--chunk-size", args.chunk_size)):
        if value % period:
            parser.error(f"{name} must be a multiple of {period} (the number of faults"
                         f"{', x 3 for the measurement delays of 1-3 periods' if period > len(args.faults) else ''}), "
                         f"got {value}")
    return args


def resident_bytes() -> int | None:
    """This process's resident memory (Linux /proc), or None."""
    try:
        with open("/proc/self/statm") as status:
            import os

            return int(status.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def device_bytes() -> int | None:
    import jax

    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:
        return None
    return None if not stats else stats.get("bytes_in_use")


def bad_input_answer(controller, start, goal) -> str:
    """What the checked step says to a measured state with a NaN (it must refuse, clearly)."""
    import jax
    import numpy as np

    import storm_jax as sj

    params = controller.init(sj.make_state(start), goal, jax.random.key(0))
    state = sj.make_state(np.where(np.arange(start.size) == 0, np.nan, start).astype(np.float32))
    try:
        controller.step(state, params)
    except (ValueError, TypeError) as error:
        return f"{type(error).__name__}: {error}"
    return "accepted (no error)"


def soak_robot(name: str, args, compiles: list, report) -> dict:
    """Runs one robot's soak; calls report(run) with the results so far after every chunk (a run
    cut short by a time limit still leaves them) and returns the complete run."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import storm_jax as sj
    from storm_jax import sim
    from storm_jax.bench.goals import sample_goal_set
    from storm_jax.bench.runner import config_record, mpc_overrides
    from storm_jax.bench.timing import cache_size
    from storm_jax.costs.collision import WorldCollisionCost
    from storm_jax.costs.terms import default_min_manipulability
    from storm_jax.sim import faults

    began = time.perf_counter()
    robot = sj.load_robot(name)
    chain, start = robot.chain, np.asarray(robot.configuration("start"), np.float32)
    task = sj.ReachTask(costs=sj.reach_costs() + (WorldCollisionCost(),))
    config = sj.MPCConfig(**dict(mpc_overrides(args), info="none"))
    controller = sj.make_mpc(robot, config, task)
    steps = int(round(args.duration / config.control_dt))
    episodes = args.episodes
    goal_set = sample_goal_set(robot, "global", episodes, args.seed, start,
                               min_manipulability=default_min_manipulability(task.costs) or 0.05)
    goals = sj.ik_postures(robot, goal_set.goals, start, args.seed)
    names = [args.faults[i % len(args.faults)] for i in range(episodes)]
    plan = faults.soak_plan(robot, controller, names, goals, goal_set.configurations, args.seed, steps)
    plant = sim.make_plant(robot, config.control_dt)
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=steps), world_update=plan.world_update)
    penetration = faults.make_penetration(robot, plan.appear_step)
    keys = jax.random.split(jax.random.key(args.seed), episodes)
    size = min(args.chunk_size, episodes)
    prepared = time.perf_counter() - began
    print(f"{name}: {episodes} episodes x {steps} steps, {len(args.faults)} faults, chunks of {size} "
          f"(goals, scenes and controller in {prepared:.0f} s)", flush=True)
    bad_input = dict(checked_step_with_nan_state=bad_input_answer(controller, start, goals[0]),
                     loop_with_nan_measurements="the step plans from its last command where a measured entry "
                                                "is not finite (storm_jax.controller.start_state)")
    columns, memory, seconds = {}, {}, []

    def results(done: int) -> dict:
        joined = {key: np.concatenate(parts) for key, parts in columns.items()}
        held, chosen_names = joined.pop("held"), np.asarray(names[:done])
        rows = [faults.fault_summary(fault, {k: v[chosen_names == fault] for k, v in joined.items()},
                                     held[chosen_names == fault], steps) for fault in args.faults]
        return dict(
            robot=name, plant="mjx", complete=done == episodes, episodes=done, control_steps=done * steps,
            control_dt=config.control_dt, chunk_size=size, faults=rows,
            recompiles=dict(loop_executables=cache_size(loop.simulate),
                            compiles_after_first_chunk=len(compiles) - compiles_before),
            memory=memory, seconds=dict(prepare=prepared, first_chunk=seconds[0], other_chunks=sum(seconds[1:])),
            bad_input=bad_input, config=config_record(config))

    for first in range(0, episodes, size):
        index = np.arange(first, first + size) % episodes  # the last chunk is padded with the first worlds
        starts = np.repeat(start[None], size, 0)
        params = loop.initial_params(starts, [plan.goals[i] for i in index], [keys[i] for i in index],
                                     world=[plan.worlds[i] for i in index])
        schedule = jax.tree.map(lambda x: x[index], plan.schedule)
        errors = loop.perturbations([plan.settings[i] for i in index], size)
        tic = time.perf_counter()
        log = loop.simulate(jnp.asarray(starts), params, schedule, errors).to_numpy()
        metrics = sim.episode_metrics(log, chain, torque_limits=plant.torque_limits)
        checks = faults.judge(log, controller)
        checks["penetration"], checks["final_penetration"] = map(
            np.asarray, penetration(jnp.asarray(log.joint_positions), params.world))
        checks["held"] = faults.held(metrics, [plan.names[i] for i in index], plan.switch_step, config.control_dt)
        seconds.append(time.perf_counter() - tic)
        keep = min(size, episodes - first)
        for key, value in checks.items():
            columns.setdefault(key, []).append(np.asarray(value)[:keep])
        if first == 0:
            memory["first_chunk"] = dict(rss_bytes=resident_bytes(), device_bytes=device_bytes())
            compiles_before = len(compiles)
            print(f"  first chunk (compiles) {seconds[0]:.0f} s", flush=True)
        memory["last_chunk"] = dict(rss_bytes=resident_bytes(), device_bytes=device_bytes())
        report(results(first + keep))
    return results(episodes)


def main(argv=None) -> int:
    args = parse_args(argv)
    from storm_jax.bench.runner import set_xla_flags

    set_xla_flags()
    import jax

    from storm_jax.bench.runner import run_metadata, write_json

    compiles = []  # one entry per backend compile of this process (jax.monitoring)
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, duration, **kwargs: compiles.append(event) if event.endswith("backend_compile_duration") else None)
    args.output.mkdir(parents=True, exist_ok=True)
    runs = []

    def report(run):  # the file holds every finished robot and the one under way
        write_json(args.output / "results.json", dict(metadata=run_metadata(), seed=args.seed,
                                                      duration=args.duration, runs=runs + [run]))

    for name in args.robot:
        runs.append(soak_robot(name, args, compiles, report))
    bad = 0
    for run in runs:
        for row in run["faults"]:
            violations = sum(row[k] for k in ("nonfinite_commands", "position_violations", "velocity_violations",
                                              "acceleration_violations"))
            bad += violations
            print(f"{run['robot']:>14} {row['fault']:>20}: {row['episodes']:4d} episodes, held {row['held_rate']:6.1%}, "
                  f"NaN commands {row['nonfinite_commands']}, limit violations {violations - row['nonfinite_commands']}, "
                  f"plant outside limits {row['plant_position_violations']}, "
                  f"max penetration {1000 * row['max_penetration']:.1f} mm (at the end {1000 * row['max_final_penetration']:.1f})")
        print(f"{run['robot']}: {run['control_steps']} control steps, recompiles {run['recompiles']}, "
              f"memory {run['memory']}, seconds {run['seconds']}")
    print(f"wrote {args.output / 'results.json'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
