"""The fault wrapper and a small soak: with every fault injected, no NaN and no command outside the
limits ever leaves the controller, and worlds with different faults share one compiled loop.

The fast tier soaks the kinematic plant (the MJX compile alone takes minutes on 2 cores); the MJX
faults (actuator gain, torque saturation, payload) and experiments/soak.py end to end run in the
slow tier.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import storm_jax as sj
from storm_jax import sim
from storm_jax.bench.goals import sample_goal_set
from storm_jax.costs.collision import WorldCollisionCost
from storm_jax.sim import faults
from storm_jax.sim.perturbed import PERTURBATION_FIELDS, Perturbations, PerturbedPlant
from storm_jax.types import JointState

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
SMALL = sj.MPCConfig(num_particles=16, horizon=5, refine=sj.RefineConfig(steps=0), info="none")


@pytest.fixture(scope="module")
def robot():
    return sj.load_robot("franka_panda")


@pytest.fixture(scope="module")
def start(robot):
    return np.asarray(robot.configuration("start"), np.float32)


def kinematic_wrapper(robot, settings):
    plant = sim.make_kinematic_plant(robot.chain, 0.02)
    return plant, PerturbedPlant(plant, Perturbations.from_settings(settings),
                                 velocity_limits=tuple(np.asarray(robot.chain.velocity_limits)))


def moving(start, worlds, steps, speed=0.2):
    """Commands that move every joint at `speed` rad/s from the start: [steps] JointStates of [worlds, dof]."""
    out = []
    for k in range(1, steps + 1):
        q = np.repeat((start + 0.02 * k * speed)[None], worlds, 0)
        out.append(JointState(q, np.full_like(q, speed), np.zeros_like(q)))
    return out


def test_sensing_faults_delay_repeat_and_glitch_the_reports_not_the_plant(robot, start):
    settings = [{}, {"measurement_delay": 2}, {"stale_probability": 1.0}, {"dropout_probability": 0.3, "dropout_steps": 3},
                {"nonfinite_probability": 1.0}, {"position_noise": 0.01}]
    plant, wrapper = kinematic_wrapper(robot, settings)
    worlds = len(settings)
    states = wrapper.reset_batch(np.repeat(start[None], worlds, 0), keys=jax.random.split(jax.random.key(3), worlds))
    step = jax.jit(wrapper.step_batch)
    reports, truths = [], []
    for command in moving(start, worlds, 12):
        states = step(states, command)
        reports.append(np.asarray(wrapper.observe_batch(states).joint_positions))
        truths.append(np.asarray(plant.observe_batch(states.plant).joint_positions))
    reports, truths = np.stack(reports, 1), np.stack(truths, 1)  # [worlds, steps, dof]
    np.testing.assert_allclose(truths[0], truths[1], atol=1e-6)  # the plant itself moves alike in every world
    np.testing.assert_allclose(reports[0], truths[0], atol=1e-6)  # no fault: the truth
    np.testing.assert_allclose(reports[1, 2:], truths[1, :-2], atol=1e-6)  # two periods late
    np.testing.assert_allclose(reports[1, :2], np.repeat(start[None], 2, 0), atol=1e-6)  # the start before
    np.testing.assert_allclose(reports[2], np.repeat(start[None], 12, 0), atol=1e-6)  # always stale: the first report
    # dropouts: a report is fresh (the truth) or repeats the one before, in runs of 3 (or back to back, 6, ...)
    previous = np.concatenate([start[None], reports[3, :-1]])
    repeated = np.abs(reports[3] - previous).max(-1) < 1e-7
    fresh = np.abs(reports[3] - truths[3]).max(-1) < 1e-6
    assert (repeated | fresh).all() and repeated.any() and fresh.any()
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], repeated.astype(int), [0]]))))[::2]
    assert all(run % 3 == 0 for run in runs[:-1])  # the last may be cut short by the end
    glitched = ~np.isfinite(reports[4])
    assert glitched.sum(-1).max() <= 1 and glitched.any()  # at most one entry per report, some NaN / inf
    noise = reports[5] - truths[5]
    assert 0.003 < noise.std() < 0.03
    assert np.isfinite(truths).all()


def test_velocity_saturation_clips_what_the_plant_executes(robot, start):
    plant, wrapper = kinematic_wrapper(robot, [{"velocity_saturation": 0.5}])
    limits = np.asarray(robot.chain.velocity_limits)
    states = wrapper.reset_batch(start[None])
    fast = JointState(start[None] + 0.02 * limits, limits[None].astype(np.float32), np.ones((1, start.size), np.float32))
    states = wrapper.step_batch(states, fast)
    np.testing.assert_allclose(np.asarray(plant.observe_batch(states.plant).joint_velocities)[0], 0.5 * limits, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(states.executed.joint_velocities)[0], limits.astype(np.float32))  # logged as issued


def test_fault_settings_are_checked(robot):
    assert set(faults.PLANT_FAULTS) | set(faults.TASK_FAULTS) == set(faults.FAULTS)
    assert all(set(faults.PLANT_FAULTS[name](np.random.default_rng(0))) <= set(PERTURBATION_FIELDS)
               for name in faults.PLANT_FAULTS)
    for bad, match in (({"stale_probability": 1.5}, "stale_probability must be a probability"),
                       ({"measurement_delay": -1}, "measurement_delay must be an integer >= 0"),
                       ({"dropout_steps": 0}, "dropout_steps must be an integer >= 1"),
                       ({"torque_saturation": 0.0}, "torque_saturation must be a number in"),
                       ({"payload": float("nan")}, "payload must be a finite mass"),
                       ({"velocity_saturation": -1.0}, "velocity_saturation must be"),
                       ({"delay": 1}, "unknown field")):
        with pytest.raises(ValueError, match=match):
            Perturbations.from_settings([bad])
    with pytest.raises(ValueError, match="need the MJX plant"):
        kinematic_wrapper(robot, [{"payload": 1.0}])
    with pytest.raises(ValueError, match="velocity limits"):
        PerturbedPlant(sim.make_kinematic_plant(robot.chain, 0.02), Perturbations.same(1, velocity_saturation=0.5))
    sys.path.insert(0, str(EXPERIMENTS))
    import soak

    assert soak.FAULT_NAMES == faults.FAULTS  # the script offers what the library has (before jax starts)


def test_small_soak_never_gives_a_nan_or_out_of_limit_command(robot, start):
    # every fault the kinematic plant can have (measurement delays 1, 2, 3) through one compiled
    # loop; a second chunk (the worlds in another order, other keys) must not compile again
    names = [name for name in faults.FAULTS if name not in faults.MJX_FAULTS] + ["measurement_delay"] * 2
    worlds, steps = len(names), 20
    controller = sj.make_mpc(robot, SMALL, sj.ReachTask(costs=sj.reach_costs() + (WorldCollisionCost(),)))
    goal_set = sample_goal_set(robot, "global", worlds, 7, start, min_manipulability=0.05)
    plan = faults.soak_plan(robot, controller, names, list(goal_set.goals), goal_set.configurations, 7, steps)
    loop = sim.make_closed_loop(controller, sim.make_kinematic_plant(robot.chain, SMALL.control_dt),
                                sim.LoopConfig(num_steps=steps), world_update=plan.world_update)
    penetration = faults.make_penetration(robot, plan.appear_step)
    for chunk, order in enumerate((np.arange(worlds), np.roll(np.arange(worlds), worlds // 2))):
        params = loop.initial_params(np.repeat(start[None], worlds, 0), [plan.goals[i] for i in order],
                                     jax.random.split(jax.random.key(chunk), worlds),
                                     world=[plan.worlds[i] for i in order])
        schedule = jax.tree.map(lambda x: x[order], plan.schedule)
        errors = loop.perturbations([plan.settings[i] for i in order], worlds)
        log = loop.simulate(jnp.asarray(np.repeat(start[None], worlds, 0)), params, schedule, errors).to_numpy()
        checks = faults.judge(log, controller)
        for key in ("nonfinite_commands", "position_violations", "velocity_violations", "acceleration_violations"):
            assert checks[key].sum() == 0, (key, [names[i] for i in order[checks[key] > 0]])
        deepest, last = map(np.asarray, penetration(jnp.asarray(log.joint_positions), params.world))
        assert deepest.shape == (worlds,) and np.isfinite(deepest).all() and (last <= deepest + 1e-7).all()
    assert loop.simulate._cache_size() == 1  # 0 recompiles
    jumped = [i for i, name in enumerate(names) if name == "goal_jump"][0]  # the schedule switches goal halfway
    assert not np.allclose(plan.schedule.position[jumped, 0], plan.schedule.position[jumped, -1])
    far = [i for i, name in enumerate(names) if name == "unreachable_goal"][0]
    assert np.linalg.norm(plan.goals[far].position - controller.setup.reach_centre) > controller.setup.reach_radius


def test_a_goal_jump_is_judged_on_its_second_goal():
    """faults.held: a goal_jump world succeeds when it holds the goal in force from the jump to the
    end; leaving the first goal at the jump is no failure (every other fault: held_to_end). Oracle:
    the error traces below, written by hand (tolerance 1 cm, hold 0.2 s = 10 steps at 50 Hz)."""
    switch, dt = 50, 0.02
    near, far = 0.001, 0.2
    reached_both = np.r_[np.full(20, far), np.full(30, near), np.full(10, far), np.full(40, near)]
    never_second = np.r_[np.full(20, far), np.full(30, near), np.full(50, far)]
    late_second = np.r_[np.full(50, far), np.full(45, far), np.full(5, near)]  # in tolerance < 0.2 s
    position = np.stack([reached_both, reached_both, never_second, late_second])
    from storm_jax.tasks.metrics import reach_metrics

    whole = reach_metrics(position, np.zeros_like(position), dt)
    metrics = dict(held_to_end=whole["held_to_end"], position_error=position, orientation_error=np.zeros_like(position))
    names = ["none", "goal_jump", "goal_jump", "goal_jump"]
    assert not metrics["held_to_end"][1]  # over the whole episode the jump counts against it
    np.testing.assert_array_equal(faults.held(metrics, names, switch, dt), [False, True, False, False])


def test_the_controller_plans_through_a_nan_measurement(robot, start):
    # the jitted step (what the loop runs): a NaN / inf entry is the last command's, never a NaN command
    controller = sj.make_mpc(robot, SMALL)
    goal = sj.make_goal(robot, sj.link_pose(robot.chain, start + 0.2)[0])
    params = controller.init(sj.make_state(start), goal, jax.random.key(0))
    _, params, _ = controller.step(sj.make_state(start), params)
    for bad in (np.nan, np.inf, -np.inf):
        state = sj.make_state(np.where(np.arange(start.size) == 2, bad, start).astype(np.float32))
        command, after, _ = controller.mpc_step(state, params)
        assert all(np.isfinite(np.asarray(x)).all() for x in command)
        assert np.isfinite(np.asarray(after.policy.mean)).all()
        with pytest.raises(ValueError, match="NaN or inf"):  # the checked step refuses it before tracing
            controller.step(state, params)
    assert controller.mpc_step._cache_size() == 1


@pytest.mark.slow
def test_mjx_faults_change_the_physics(robot, start):
    plant = sim.make_plant(robot, 0.02)
    settings = [{}, {"actuator_gain": 0.9}, {"torque_saturation": 0.3}, {"payload": 2.0}]
    wrapper = PerturbedPlant(plant, Perturbations.from_settings(settings))
    worlds = len(settings)
    states = wrapper.reset_batch(np.repeat(start[None], worlds, 0))
    step = jax.jit(wrapper.step_batch)
    hold = JointState(*(np.repeat(x[None], worlds, 0) for x in (start, np.zeros_like(start), np.zeros_like(start))))
    states = step(step(states, hold), hold)
    compiled = step._cache_size()  # the reset's state and a stepped one (weak types differ): at most 2
    for _ in range(8):
        states = step(states, hold)
    seen = wrapper.observe_batch(states)
    drift = np.abs(np.asarray(seen.joint_positions) - start).max(-1)
    torques = np.abs(np.asarray(seen.torques))
    assert drift[0] < 1e-3 and np.isfinite(drift).all()
    assert drift[3] > drift[0]  # the unmodelled payload sags the arm
    assert (torques[2] <= 0.3 * plant.torque_limits + 1e-3).all()  # saturated at 30 % of the limits
    assert not np.allclose(torques[1], torques[0])  # a weaker actuator
    assert compiled <= 2 and step._cache_size() == compiled  # stepping on compiles nothing


@pytest.mark.slow
def test_soak_script_end_to_end(tmp_path):
    import json

    sys.path.insert(0, str(EXPERIMENTS))
    import soak

    output = tmp_path / "soak"
    code = soak.main(["--robot", "franka_panda", "--episodes", "78", "--duration", "0.2", "--chunk-size", "39",
                      "--particles", "24", "--horizon", "6", "--refine-steps", "0", "--output", str(output)])
    results = json.loads((output / "results.json").read_text())
    run = results["runs"][0]
    assert code == 0 and run["episodes"] == 78 and {row["fault"] for row in run["faults"]} == set(soak.FAULT_NAMES)
    assert run["recompiles"] == {"loop_executables": 1, "compiles_after_first_chunk": 0}
    assert all(row["nonfinite_commands"] == 0 and row["velocity_violations"] == 0 for row in run["faults"])
    assert run["bad_input"]["checked_step_with_nan_state"].startswith("ValueError")
