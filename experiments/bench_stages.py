"""Where the time of one MPC step goes: separately jitted pieces of the step, each timed alone.

    python experiments/bench_stages.py                       # 500 x 30, full stack
    python experiments/bench_stages.py --particles 1000 --horizon 60 --cost-stack reacher --info none

Times sampling, integration, FK + Jacobian, each cost term alone, all costs, the MPPI update, the
step's epilogue, and the whole `mpc_step` in the feedback loop of bench_step.py (after a few steps
of the controller, so the robot moves and the mean is nonzero), `--calls` timed calls each (default
100; --tiny 5) after `--warmup` (default 5). Prints each stage's share of the full step.

JSON (`--output`): one row per stage with stage, group ("step": the stages of one iteration,
"epilogue", "detail": inside another stage, "reference"), median_ms / p10_ms / p90_ms / min_ms /
max_ms / mean_ms, compile_s, calls, the controller size and the run's metadata.
"""

from __future__ import annotations

import sys
import time

from common import add_step_arguments, script_parser  # noqa: I001


def parse_args(argv=None):
    parser = script_parser(__doc__)
    add_step_arguments(parser, lists=False, calls="timed calls per stage (default 100; --tiny 5)")
    return parser.parse_args(argv)


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import storm_jax as sj  # noqa: E402
from storm_jax.bench.latency import TINY_SIZES, cost_stack, goal_sequence, initial_problem  # noqa: E402
from storm_jax.bench.runner import run_benchmark  # noqa: E402
from storm_jax.bench.timing import summarize_ms, time_calls  # noqa: E402
from storm_jax.controller import (discounted, discounted_costs, mppi_update, particle_controls,  # noqa: E402
                                  particle_noise, rollout, shift, step_outputs, trajectory_costs)
from storm_jax.integrate import integrate  # noqa: E402
from storm_jax.sampling import sample_noise  # noqa: E402


def run_stages(args, robot, start, meta):
    particles = (args.particles or [TINY_SIZES["particles"] if args.tiny else 500])[0]
    horizon = (args.horizon or [TINY_SIZES["horizon"] if args.tiny else 30])[0]
    iterations = (args.iterations or [1])[0]
    stack = (args.cost_stack or ["full"])[0]
    calls = args.calls if args.calls is not None else (5 if args.tiny else 100)
    warmup = args.warmup if args.warmup is not None else (1 if args.tiny else 5)
    info = (args.info or ["full"])[0]
    config = sj.MPCConfig(num_particles=particles, horizon=horizon, iterations=iterations, info=info)
    chain = robot.chain
    controller = sj.make_mpc(robot, config, sj.ReachTask(costs=cost_stack(stack)))
    setup, dof, sampled = controller.setup, chain.dof, config.num_sampled_particles
    dt, discount = jnp.asarray(setup.dt), setup.discount
    print(f"stages of one step: {particles} particles x horizon {horizon}, {iterations} iteration(s), "
          f"cost stack {stack} ({', '.join(t.name for t in controller.task.costs if t.active)}); {calls} calls each")

    # A realistic operating point: run the controller for a few steps first (nonzero mean, moving robot).
    goals = goal_sequence(chain, start, 1, 20, args.seed)
    state, params = initial_problem(controller, start, goals[0], 1, args.seed)
    for goal in goals[:10]:
        command, params, _ = controller.mpc_step(state, params.replace(task_params=goal))
        state = sj.JointState(*command)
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
        _, per_step = jax.vmap(lambda r: trajectory_costs(setup, r, goal, params.world, weights))(rollouts)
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
                  lambda r, g, term=term: (jax.vmap(lambda x: term(x, g, params.world, chain))(r) * discount).sum(-1),
                  [(rollouts, goal)], "detail")
    stage("costs: all terms, discounted totals", total_costs, [(rollouts, goal)], "step")
    stage("rollout + all costs, fused (discounted_costs)",
          lambda s, u, g: discounted_costs(setup, s, g, params.world, weights, u)[1], [(state, controls, goal)], "detail")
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
        loop_state = sj.JointState(*command)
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


def main(argv=None) -> int:
    args = parse_args(argv)
    run_benchmark(args, lambda robot, meta: run_stages(args, robot, robot.configuration("start"), meta))
    return 0

if __name__ == "__main__":
    sys.exit(main())
