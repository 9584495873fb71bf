"""The jitted controller: recompilation, batching, bad input, and closed-loop reaching.

The closed loop here uses the kinematic model as its own plant (the command becomes the next
state); the MJX plant is tested in test_sim.py.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import storm_jax as sj
from storm_jax import sim
from storm_jax.controller import particle_controls

ROBOT = sj.load_robot("franka_panda")
START = ROBOT.configuration("start")


# Tests of the sampling machinery (brake and noise-scale particles, the start-state blend) use the
# sampling-only controller: its step compiles ~5x faster than the refining default's.
SAMPLING_ONLY = sj.RefineConfig(steps=0)


@pytest.fixture(scope="module")
def panda():
    return ROBOT.chain


def reachable_goals(chain, count, seed, spread=0.8, min_manipulability=0.06):
    """Goal poses from FK of in-limit configurations near the start, away from singularities."""
    goals, _ = sj.sample_reaching_goals(chain, count, seed, START, spread=spread, limit_margin=0.2,
                                        min_distance=0.0, min_manipulability=min_manipulability)
    return goals


# The robustness matrix: the default controller on the kinematic plant (its own model) and on the
# kinematic plant with the execution and sensing errors a real arm has. Success is "held to the
# end": within 1 cm / 0.05 rad from the first time the goal is reached (and held 0.2 s) to the end.
# All cases run as one batch of worlds through one compiled loop (per-world perturbations; that
# they equal the static LoopConfig / plant errors is test_sim.py's).
PERTURBATIONS = {
    "nominal": {},
    "velocity_gain_0.95": {"velocity_gain": 0.95},
    "velocity_gain_1.05": {"velocity_gain": 1.05},
    "latency_one_period": {"latency_steps": 1},
    "velocity_noise_0.01": {"velocity_noise": 0.01},
    "acceleration_not_measured": {"acceleration_estimate": "zero"},
}
MATRIX_GOALS = 5
MATRIX_SECONDS = 4.0  # as experiments/benchmark.py: the median time to reach is ~1.6 s, the slowest ~3 s


@pytest.fixture(scope="module")
def matrix_goals(panda):
    return sj.sample_goal_set(ROBOT, "local", MATRIX_GOALS, 11, START)


@pytest.fixture(scope="module")
def matrix_run(panda, matrix_goals):
    controller = sj.make_mpc(panda, sj.MPCConfig())
    plant = sim.make_kinematic_plant(panda, controller.config.control_dt)
    steps = int(round(MATRIX_SECONDS / controller.config.control_dt))
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=steps))
    cases = len(PERTURBATIONS)
    keys = list(jax.random.split(jax.random.key(11), MATRIX_GOALS)) * cases  # the same keys in every case
    settings = [setting for setting in PERTURBATIONS.values() for _ in range(MATRIX_GOALS)]
    return loop.run(np.repeat(START[None], MATRIX_GOALS * cases, 0), list(matrix_goals.goals) * cases, keys,
                    perturbations=settings)


@pytest.fixture(scope="module", params=list(PERTURBATIONS))
def perturbed_run(request, panda, matrix_run):
    index = list(PERTURBATIONS).index(request.param)
    log = jax.tree.map(lambda x: x[index * MATRIX_GOALS:(index + 1) * MATRIX_GOALS], matrix_run)
    return request.param, log, sim.episode_metrics(log, panda)


def test_goals_are_held_to_the_end_under_model_errors(perturbed_run):
    name, _, metrics = perturbed_run
    held = metrics["held_to_end"]
    assert held.mean() >= 0.95, (
        f"{name}: {held.sum()}/{held.size} held to the end; reached {metrics['reached'].sum()}; final position "
        f"errors {np.round(metrics['final_position_error'], 4)}, orientation {np.round(metrics['final_orientation_error'], 3)}")


def test_kinematic_runs_stay_inside_the_joint_limits(panda, perturbed_run):
    name, log, metrics = perturbed_run
    assert metrics["joint_limit_violation"].max() == 0.0, name
    assert np.all(np.abs(log.joint_velocities) <= np.asarray(panda.velocity_limits)), name


def test_no_recompilation_over_100_calls_with_changing_goal(panda):
    config = sj.MPCConfig(num_particles=32, horizon=8)
    controller = sj.make_mpc(panda, config)
    state = sj.make_state(START)
    goals = reachable_goals(panda, 100, seed=3, min_manipulability=0.0)
    params = controller.init(state, goals[0], jax.random.key(0))
    for goal in goals:
        params = params.replace(task_params=goal)
        command, params, _ = controller.step(state, params)
        state = sj.JointState(*command)
    assert controller.mpc_step._cache_size() == 1


# Sampling alone must match one problem at a time to float32 round-off. With the default L-BFGS
# refinement it cannot: the batched reductions' different summation order is amplified by the
# curvature pairs and line-search decisions in the cost's flat directions (seen: plans differing by
# up to 0.12 rad/s^2 whose costs agree to 5e-4). There the costs must agree; the three problems'
# costs differ by 10-50 %, so a mix-up between them would show.
@pytest.mark.parametrize("refined", [False, True])
def test_vmap_over_problems_equals_one_at_a_time(panda, refined):
    refine = sj.RefineConfig() if refined else sj.RefineConfig(steps=0)
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=48, horizon=10, iterations=2, refine=refine))
    goals = reachable_goals(panda, 3, seed=5, min_manipulability=0.0)
    rng = np.random.default_rng(0)
    starts = [np.clip(START + rng.uniform(-0.3, 0.3, 7), np.asarray(panda.lower_limits),
                      np.asarray(panda.upper_limits)).astype(np.float32) for _ in goals]
    states = [sj.make_state(q, rng.uniform(-0.2, 0.2, 7)) for q in starts]
    params = [controller.init(s, g, jax.random.key(i)) for i, (s, g) in enumerate(zip(states, goals))]
    batched_command, batched_params, batched_info = jax.vmap(controller.mpc_step)(sj.stack_problems(states), sj.stack_problems(params))
    for i, (state, param) in enumerate(zip(states, params)):
        command, new_params, info = controller.mpc_step(state, param)
        if refined:
            np.testing.assert_allclose(batched_info.total_cost[i], info.total_cost, rtol=2e-3)
            continue
        np.testing.assert_allclose(batched_command.joint_positions[i], command.joint_positions, atol=1e-5)
        np.testing.assert_allclose(batched_command.joint_accelerations[i], command.joint_accelerations, atol=1e-4)
        np.testing.assert_allclose(batched_params.policy.mean[i], new_params.policy.mean, atol=1e-4)
        np.testing.assert_allclose(batched_info.total_cost[i], info.total_cost, rtol=1e-4)


def test_command_integrates_first_mean_action(panda):
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=32, horizon=8))
    state = sj.make_state(START, np.full(7, 0.1))
    params = controller.init(state, reachable_goals(panda, 1, seed=2)[0], jax.random.key(1))
    command, params, info = controller.mpc_step(state, params)
    first = np.clip(np.asarray(params.policy.mean[0]), -5.0, 5.0)
    dt = controller.config.control_dt
    velocity = np.asarray(state.joint_velocities) + dt * first
    np.testing.assert_allclose(command.joint_accelerations, first, atol=1e-6)
    np.testing.assert_allclose(command.joint_velocities, velocity, atol=1e-6)
    np.testing.assert_allclose(command.joint_positions, START + dt * velocity, atol=1e-6)
    # info: the mean trajectory starts where the command goes (control_dt == dt[0])
    np.testing.assert_allclose(info.mean_trajectory.joint_positions[0], command.joint_positions, atol=1e-5)
    assert info.top_ee_paths.shape == (5, 8, 3)
    assert np.isfinite(float(info.best_cost)) and np.isfinite(float(info.total_cost))


def test_planar_point_robot_uses_the_same_controller():
    chain = sj.load_robot("point_robot").chain
    config = sj.MPCConfig(num_particles=100, horizon=20, max_acceleration=2.0)
    task = sj.ReachTask(costs=(sj.GoalPoseCost(orientation_weight=0.0), sj.StopCost(), sj.JointBoundsCost()))
    controller = sj.make_mpc(chain, config, task)
    goal = sj.make_goal(chain, [0.5, -0.4, 0.0])
    plant = sim.make_kinematic_plant(chain, config.control_dt)
    log = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=200)).run([[-0.5, 0.5]], [goal], 0)
    assert np.linalg.norm(log.joint_positions[0, -1] - [0.5, -0.4]) < 0.01


def test_bad_inputs_raise_before_tracing(panda):
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=16, horizon=5))
    state = sj.make_state(START)
    goal = reachable_goals(panda, 1, seed=0, min_manipulability=0.0)[0]
    params = controller.init(state, goal, jax.random.key(0))
    with pytest.raises(ValueError, match="shape"):
        controller.step(sj.make_state(START[:6]), params)
    with pytest.raises(ValueError, match="NaN"):
        controller.step(state, params.replace(task_params=goal.replace(position=jnp.array([np.nan, 0.0, 0.5]))))
    with pytest.raises(ValueError, match="NaN"):
        sj.make_goal(panda, [0.3, np.nan, 0.5])
    with pytest.raises(ValueError, match="unit quaternion"):
        sj.make_goal(panda, [0.3, 0.0, 0.5], [1.0, 1.0, 0.0, 0.0])
    outside = START.copy()
    outside[3] = 0.5  # joint 4's upper limit is -0.0698
    with pytest.raises(ValueError, match="panda_joint4.*outside|outside.*panda_joint4"):
        controller.step(sj.make_state(outside), params)
    with pytest.raises(ValueError, match="unknown cost 'goal_position'"):
        sj.costs_from_dict({"goal_position": {"weight": 1.0}})
    with pytest.raises(TypeError, match="floating"):
        controller.step(sj.JointState(np.zeros(7, np.int32), np.zeros(7), np.zeros(7)), params)
    with pytest.raises(TypeError, match="JointState"):
        controller.step(np.zeros(7), params)
    assert controller.mpc_step._cache_size() == 0  # nothing above reached the compiler


def test_the_inputs_a_new_user_gets_wrong_raise_clear_errors(panda):
    """Each mistake is caught in Python with a message that says what to do, before any trace."""
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=16, horizon=5))
    state = sj.make_state(START)
    goals = reachable_goals(panda, 2, seed=0, min_manipulability=0.0)
    params = controller.init(state, goals[0], jax.random.key(0))
    limits = np.asarray(panda.velocity_limits)
    too_fast = np.zeros(7, np.float32)
    too_fast[2] = 100.0  # 46x joint 3's limit: a unit or order mistake, not noise
    with pytest.raises(ValueError, match="velocity limits: panda_joint3=100.0"):
        controller.init(sj.make_state(START, too_fast), goals[0], jax.random.key(0))
    with pytest.raises(ValueError, match="velocity limits: panda_joint3=100.0"):
        controller.step(sj.make_state(START, too_fast), params)
    just_past = np.where(np.arange(7) == 0, 1.2 * limits, 0.0)  # overshoot a plant may measure: accepted
    sj.check_state(panda, sj.make_state(START, just_past))
    with pytest.raises(ValueError, match=r"shape \(7,\).*got \(6,\)"):
        sj.make_state(START[:6], robot=ROBOT)
    with pytest.raises(ValueError, match="joint_velocities must have the shape of joint_positions"):
        sj.make_state(START, np.zeros(6))
    states = sj.stack_problems([state, state])
    batched = sj.stack_problems([params, controller.init(state, goals[1], jax.random.key(1))])
    with pytest.raises(ValueError, match=r"params.*has shape.*stack_problems.*in_axes=\(0, None\)"):
        controller.step_batch(states, params)  # unbatched params with batched states
    with pytest.raises(ValueError, match=r"\.position.*float32\[3\] in problem 0 but float32\[2\] in problem 1"):
        sj.stack_problems([goals[0], goals[1].replace(position=goals[1].position[:2])])
    assert controller.mpc_step._cache_size() == 0  # nothing above reached the compiler
    with pytest.raises(TypeError, match=r"JointState.*make_state"):  # the bare step: while tracing, before XLA
        controller.mpc_step(np.asarray(START), params)
    assert sj.check_batch(states, batched) == 2  # a correct batch (tests/test_experiments.py runs the README's)


def test_a_goal_out_of_reach_is_reported_and_warned_about_once(panda):
    centre, radius = sj.reach_sphere(panda)
    ee = np.asarray(sj.link_pose(panda, START)[0])
    assert np.linalg.norm(ee - centre) < radius  # the sphere holds the arm's own pose
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=16, horizon=5))
    state = sj.make_state(START)
    far = sj.make_goal(panda, [5.0, 0.0, 0.5], [0.0, 1.0, 0.0, 0.0])
    params = controller.init(state, far, jax.random.key(0))
    with pytest.warns(UserWarning, match="beyond the reach") as caught:
        for _ in range(3):
            command, params, info = controller.step(state, params)
            state = sj.JointState(*command)
    assert len([w for w in caught if "beyond the reach" in str(w.message)]) == 1
    expected = np.linalg.norm(np.array([5.0, 0.0, 0.5]) - centre) - radius
    assert float(info.goal_beyond_reach) == pytest.approx(expected, rel=1e-5)
    assert 3.5 < expected < 4.5  # the Panda reaches about a metre from its shoulder


def test_the_world_model_changes_every_call_without_recompiling(panda):
    from storm_jax.costs import WorldCollisionCost
    from storm_jax.world import World, make_world

    # sampling only: the property is the world flowing in as data. With the default refinement (its
    # line search holds several copies of the unrolled world distance) this step compiled in 184 s
    # against 44 s sampling only (2-core CPU, loaded: 2026-12-20)
    config = sj.MPCConfig(num_particles=32, horizon=8, refine=SAMPLING_ONLY)
    controller = sj.make_mpc(ROBOT, config, sj.ReachTask(costs=sj.storm_reacher_costs() + (WorldCollisionCost(),)))
    state = sj.make_state(START)
    goal = reachable_goals(panda, 1, seed=4, min_manipulability=0.0)[0]
    params = controller.init(state, goal, jax.random.key(0),
                             world=sj.make_world_model(primitives=make_world(spheres=[(0.5, 0.0, 0.5, 0.1)])))
    ee = np.asarray(sj.link_pose(panda, START)[0])
    costs = []
    for radius in (0.02, 0.05, 0.1, 0.15, 0.2):  # a ball around the hand, growing
        world = sj.make_world_model(primitives=make_world(spheres=[(*ee, radius)], table_height=0.0))
        command, params, info = controller.step(state, params.replace(world=world))
        costs.append(float(info.term_costs["world_collision"]))
    assert controller.mpc_step._cache_size() == 1
    assert costs == sorted(costs) and costs[-1] > costs[0]  # the cost saw each new world
    # the host-side checks see the world model: a wrong type or a NaN is an error before tracing
    with pytest.raises(TypeError, match="WorldModel"):
        controller.step(state, params.replace(world=make_world(spheres=[(*ee, 0.1)])))
    bad = make_world(spheres=[(*ee, 0.1)])
    bad = bad.replace(sphere_centres=bad.sphere_centres.at[0, 0].set(np.nan))
    with pytest.raises(ValueError, match="world.primitives contains NaN"):
        controller.step(state, params.replace(world=sj.make_world_model().replace(primitives=bad)))
    with pytest.raises(TypeError, match="world.primitives must be a PrimitiveWorld"):
        controller.init(state, goal, jax.random.key(0), world=sj.WorldModel(primitives=World(table_height=0.0)))


def test_brake_particles_come_to_rest_at_their_time(panda):
    from storm_jax.controller import brake_profile

    dt = sj.dt_schedule(30, 0.02, 0.2)
    velocity = np.array([0.5, -0.3, 0.2, 0.4, -0.1, 0.6, -0.7], np.float32)
    profiles = brake_profile(dt, (0.1, 0.33, 10.0))
    ends = np.cumsum(dt.astype(np.float64))
    for profile, duration in zip(profiles, (0.1, 0.33, ends[-1])):
        accelerations = -profile[:, None] * velocity
        trajectory = sj.integrate(np.zeros(7, np.float32), velocity, jnp.asarray(accelerations), dt)
        speeds = np.abs(np.asarray(trajectory.joint_velocities))
        after = ends >= duration - 1e-6
        assert speeds[after].max() < 1e-5  # at rest from T on
        assert (speeds[~after] > 1e-3).all()  # still moving before
        rates = accelerations[~after & (ends <= duration)] / -velocity  # constant deceleration
        np.testing.assert_allclose(rates, 1.0 / duration, rtol=1e-5)
    config = sj.MPCConfig(num_particles=40, horizon=30, brake_times=(0.1, 0.33), refine=SAMPLING_ONLY)
    controller = sj.make_mpc(panda, config)
    policy = sj.GaussianPolicy(jnp.zeros((30, 7)), jnp.full(7, 0.1))
    controls = particle_controls(controller.setup, policy, jnp.zeros((config.num_sampled_particles, 30, 7)), velocity)
    assert controls.shape == (40, 30, 7)
    # like every particle, clipped to the acceleration limit (5 rad/s^2: 0.7 rad/s cannot stop in 0.1 s)
    np.testing.assert_allclose(controls[-2:], np.clip(-profiles[:2, :, None] * velocity, -5.0, 5.0), atol=1e-6)


def test_noise_scales_split_the_sampled_particles(panda):
    config = sj.MPCConfig(num_particles=106, horizon=6, brake_times=(), noise_scales=((1.0, 0.7), (0.1, 0.3)),
                          refine=SAMPLING_ONLY)
    scales = config.particle_noise_scales()
    assert scales.shape == (100,) and (scales == 1.0).sum() == 70 and (scales == np.float32(0.1)).sum() == 30
    controller = sj.make_mpc(panda, config)
    policy = sj.GaussianPolicy(jnp.zeros((6, 7)), jnp.full(7, 0.04))
    noise = jnp.ones((100, 6, 7))
    controls = np.asarray(particle_controls(controller.setup, policy, noise, jnp.zeros(7)))
    np.testing.assert_allclose(controls[:100, 0, 0], 0.2 * scales, rtol=1e-6)
    with pytest.raises(ValueError, match="noise_scales"):
        sj.MPCConfig(noise_scales=((1.0, 0.5), (0.1, 0.4)))


def test_start_state_blends_the_last_command_and_the_measurement(panda):
    """feedback_position / feedback_velocity: where the step plans from (oracle: the first row of
    the mean trajectory is start + dt * (v0 + dt a0))."""
    config = sj.MPCConfig(num_particles=32, horizon=8, feedback_position=0.25, feedback_velocity=0.0, refine=SAMPLING_ONLY)
    controller = sj.make_mpc(panda, config)
    state = sj.make_state(START, np.full(7, 0.1))
    params = controller.init(state, reachable_goals(panda, 1, seed=2)[0], jax.random.key(1))
    command, params, _ = controller.mpc_step(state, params)
    np.testing.assert_allclose(params.command.joint_positions, command.joint_positions)
    measured = sj.make_state(np.asarray(command.joint_positions) + 0.04, np.asarray(command.joint_velocities) * 1.5)
    command2, params2, info = controller.mpc_step(measured, params)
    start_q = np.asarray(command.joint_positions) + 0.25 * 0.04
    start_qd = np.asarray(command.joint_velocities)  # velocity feedback 0: the commanded velocity
    first = np.asarray(command2.joint_accelerations)
    dt = config.control_dt
    np.testing.assert_allclose(command2.joint_velocities, start_qd + dt * first, atol=1e-6)
    np.testing.assert_allclose(command2.joint_positions, start_q + dt * (start_qd + dt * first), atol=1e-6)


def hlo_counts(compiled) -> dict:
    """Instructions, fusions and while loops in a compiled step's optimized HLO (all computations)."""
    lines = [line.strip() for line in compiled.as_text().splitlines()]
    ops = [line for line in lines if " = " in line and not line.startswith(("HloModule", "ENTRY", "%fused", "}"))]
    return {"instructions": len(ops), "fusions": sum(" fusion(" in line for line in ops),
            "whiles": sum(" while(" in line for line in ops)}


def test_info_levels_change_the_diagnostics_not_the_command(panda):
    """MPCConfig.info "none" / "costs" / "full": the same command and carried params for the same
    key (compared to float32 rounding: the optimisation is the same code at every level, but XLA
    may fuse a loop differently once the diagnostics no longer read its last particles), fields
    that are not computed are None, and the none step compiles to fewer HLO instructions."""
    state = sj.make_state(START, np.full(7, 0.05))
    goal = reachable_goals(panda, 1, seed=4)[0]
    runs, counts = {}, {}
    task = sj.ReachTask(costs=(sj.GoalPoseCost(),))  # small: three compiles
    for level in ("none", "costs", "full"):
        controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=16, horizon=4, iterations=2, num_top_paths=3,
                                                     info=level), task)
        params = controller.init(state, goal, jax.random.key(3))
        compiled = controller.compile(state, params)  # also fills mpc_step's cache
        counts[level] = hlo_counts(compiled)
        outputs = []
        s, p = state, params
        for _ in range(2):  # the second step starts from a shifted, nonzero mean
            command, p, info = compiled(s, p)
            outputs.append((command, p))
            s = sj.JointState(*command)
        command, p, info = controller.mpc_step(s, p)
        assert controller.mpc_step._cache_size() == 1  # compile() was the only compile
        runs[level] = (outputs, info)
    print("optimized HLO per info level:", counts)
    for level in ("none", "costs"):
        raw = [[jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
                for x in jax.tree.leaves(runs[name][0])] for name in (level, "full")]
        pairs = list(zip(*raw))
        bitwise = all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in pairs)
        print(f"{level} vs full: command and params bitwise equal: {bitwise}")
        for a, b in pairs:
            if not jnp.issubdtype(a.dtype, jnp.floating):
                np.testing.assert_array_equal(a, b)  # the PRNG keys
            else:
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    none_info, costs_info, full_info = (runs[level][1] for level in ("none", "costs", "full"))
    assert none_info.level == "none" and jax.tree.leaves(none_info) == []
    assert all(getattr(none_info, name) is None for name in ("total_cost", "term_costs", "top_ee_paths", "covariance"))
    assert costs_info.mean_trajectory is None and costs_info.top_ee_paths is None
    assert set(costs_info.term_costs) == set(full_info.term_costs)
    for name in ("total_cost", "best_cost", "goal_beyond_reach", "covariance"):
        np.testing.assert_allclose(getattr(costs_info, name), getattr(full_info, name), rtol=1e-5, atol=1e-6)
    assert full_info.top_ee_paths.shape == (3, 4, 3)
    assert counts["none"]["instructions"] < counts["costs"]["instructions"] < counts["full"]["instructions"]


def test_compiled_step_rejects_other_shapes_and_donation_consumes_params(panda):
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=16, horizon=5, iterations=1, info="none"),
                             sj.ReachTask(costs=(sj.GoalPoseCost(),)))
    state = sj.make_state(START)
    params = controller.init(state, reachable_goals(panda, 1, seed=2)[0], jax.random.key(0))
    with pytest.raises(ValueError, match="policy.mean"):  # checked like step(), before anything is traced
        controller.compile(state, params.replace(policy=params.policy.replace(mean=jnp.zeros((4, 7)))))
    donating = controller.compile(state, params, donate_params=True)
    command, new_params, _ = donating(state, params)
    assert params.policy.mean.is_deleted() and params.task_params.position.is_deleted()
    command, _, _ = donating(sj.JointState(*command), new_params)  # carry on with the returned params
    assert np.all(np.isfinite(np.asarray(command.joint_positions)))
    with pytest.raises(Exception):  # the compiled step takes only the shapes it was compiled for
        donating(sj.JointState(*(x[None] for x in state)), new_params)


def test_closed_loop_refuses_to_log_paths_the_controller_does_not_compute(panda):
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=12, horizon=3, iterations=1, info="costs",
                                                 refine=SAMPLING_ONLY))
    plant = sim.make_kinematic_plant(panda, controller.config.control_dt)
    with pytest.raises(ValueError, match="info='full'"):  # before anything is traced
        sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=2, log_top_paths=True))


def test_offset_estimate_and_sent_command_follow_their_formula(panda):
    """MPCConfig.offset_gain: one step's offset estimate is the old one moved toward last command -
    measurement by the gain (less while the joint moves), rate-limited and clipped; the step plans
    from the planned (not the sent) last command; a NaN measured entry leaves its joint's estimate
    (oracle: numpy)."""
    config = sj.MPCConfig(num_particles=32, horizon=8, feedback_position=0.25, refine=SAMPLING_ONLY,
                          offset_gain=0.5, offset_rate=0.5, offset_limit=0.004)
    controller = sj.make_mpc(panda, config)
    state = sj.make_state(START)
    params = controller.init(state, reachable_goals(panda, 1, seed=2)[0], jax.random.key(1))
    np.testing.assert_array_equal(params.command_offset, np.zeros(7, np.float32))
    sag = np.array([0.0, 0.002, -0.02, 0.0, 0.05, -0.001, 0.0], np.float32)
    measured_q = np.asarray(params.command.joint_positions) - sag
    measured_q[0] = np.nan
    command, params1, _ = controller.mpc_step(sj.make_state(measured_q), params)
    largest = 0.5 * config.control_dt  # offset_rate * control_dt = 0.01 rad per step
    expected = np.clip(np.clip(0.5 * sag, -largest, largest), -0.004, 0.004)
    expected[0] = 0.0  # the NaN joint
    np.testing.assert_allclose(params1.command_offset, expected, atol=1e-7)
    np.testing.assert_allclose(params1.command.joint_positions, command.joint_positions)
    # the second step: start = planned + 0.25 (measured - planned), planned = sent - offset
    planned = np.asarray(command.joint_positions) - np.asarray(params1.command_offset)
    measured2 = np.asarray(command.joint_positions) - sag
    command2, params2, _ = controller.mpc_step(sj.make_state(measured2, np.asarray(command.joint_velocities)), params1)
    offset2 = np.asarray(params2.command_offset)
    start_q = planned + 0.25 * (measured2 - planned)
    start_qd = np.asarray(command.joint_velocities)
    first, dt = np.asarray(command2.joint_accelerations), config.control_dt
    np.testing.assert_allclose(command2.joint_positions, start_q + dt * (start_qd + dt * first) + offset2, atol=1e-6)
    # the gain falls with the last command's joint speed (offset_speed 0.1 rad/s: 0 from there on)
    near_rest = np.clip(1 - np.abs(np.asarray(command.joint_velocities)) / 0.1, 0, 1)
    offset1 = np.asarray(params1.command_offset)
    expected2 = np.clip(offset1 + np.clip(0.5 * near_rest * (sag - offset1), -largest, largest), -0.004, 0.004)
    np.testing.assert_allclose(offset2, expected2, atol=1e-7)
    for bad in (jnp.full(7, jnp.nan), jnp.zeros(6)):
        with pytest.raises(ValueError, match="params.command_offset"):
            controller.step(state, params2.replace(command_offset=bad))


def test_offset_compensation_brings_a_sagging_plant_to_the_goal(panda):
    """A plant whose joints settle short of every command by a fixed offset (a joint controller under
    an unmodelled load; plain numpy loop): with offset_gain the end-effector ends nearer the goal
    than without, within 1 cm, and the estimate has converged to the offset."""
    goal = reachable_goals(panda, 1, seed=5)[0]
    sag = np.array([0.0, 0.03, 0.0, -0.03, 0.0, 0.02, 0.0], np.float32)
    errors, offsets = {}, {}
    for gain in (0.0, 0.2):
        controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=64, horizon=12, refine=SAMPLING_ONLY,
                                                     info="none", offset_gain=gain))
        state = sj.make_state(START)
        params = controller.init(state, goal, jax.random.key(3))
        step = jax.jit(controller.mpc_step)
        for _ in range(250):
            command, params, _ = step(state, params)
            state = sj.make_state(np.asarray(command.joint_positions) - sag, np.asarray(command.joint_velocities))
        position, _ = sj.link_pose(panda, state.joint_positions)
        errors[gain] = float(np.linalg.norm(np.asarray(position) - np.asarray(goal.position)))
        offsets[gain] = np.asarray(params.command_offset)
    assert errors[0.2] < 0.01 < errors[0.0], errors
    np.testing.assert_allclose(offsets[0.2], sag, atol=2e-3)
    np.testing.assert_array_equal(offsets[0.0], np.zeros(7, np.float32))
