"""Tasks as pluggable pieces: a toy task the library has never seen runs through the same controller
and closed loop; runtime cost weights and temperature (one compile for a whole weight sweep); the
ReachTask's checks; task parameters that change every step (a schedule, a task_update)."""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import storm_jax as sj
from storm_jax import sim
from storm_jax.costs import CostTerm

START = np.array([0.8, 0.3, 0.0, -1.57, 0.0, 1.86, 0.0], np.float32)


# --- a toy task, defined only here -----------------------------------------------------------


@struct.dataclass
class HeightParams:
    """Hold the end-effector at `height` [] m; `lean` [] rad: where joint 1 should stay."""

    height: jnp.ndarray
    lean: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class HeightCost(CostTerm):
    name: ClassVar[str] = "height"
    weight: float = 200.0

    def __call__(self, rollout, params, world, chain):
        return self.weight * jnp.abs(rollout.ee_positions[:, 2] - params.height)


@dataclasses.dataclass(frozen=True)
class LeanCost(CostTerm):
    """Squared offset of joint 1 from `params.lean`."""

    name: ClassVar[str] = "lean"
    weight: float = 20.0

    def __call__(self, rollout, params, world, chain):
        return self.weight * (rollout.joint_positions[:, 0] - params.lean) ** 2


@dataclasses.dataclass(frozen=True)
class HeightTask(sj.Task):
    costs: tuple = (HeightCost(), LeanCost(), sj.StopCost(), sj.JointBoundsCost())

    def check_params(self, chain, params):
        if not isinstance(params, HeightParams):
            raise TypeError(f"HeightTask takes HeightParams, got {type(params).__name__}")
        return super().check_params(chain, params)

    def log(self, params):
        return {"height": params.height}

    def metrics(self, log, chain):
        return {"final_height_error": np.abs(log.ee_positions[:, -1, 2] - log.task_log["height"][:, -1])}


def height_params(height, lean=0.8):
    return HeightParams(jnp.asarray(height, jnp.float32), jnp.asarray(lean, jnp.float32))


@pytest.fixture(scope="module")
def panda():
    return sj.load_robot("franka_panda").chain


@pytest.fixture(scope="module")
def toy(panda):
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=64, horizon=12, iterations=1), HeightTask())
    plant = sim.make_kinematic_plant(panda, controller.config.control_dt)
    return controller, plant


def test_a_task_the_controller_has_never_seen(panda, toy):
    controller, plant = toy
    start_height = float(sj.link_pose(panda, START)[0][2])
    target = start_height - 0.15
    params = controller.init(sj.make_state(START), height_params(target), jax.random.key(0))
    assert set(params.weights) == {"height", "lean", "stop", "joint_bounds"}
    command, params, info = controller.step(sj.make_state(START), params)
    assert set(info.term_costs) == {"height", "lean", "stop", "joint_bounds"}

    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=100))
    log = loop.run(START[None], [height_params(target)], 0)
    assert log.task_log["height"].shape == (1, 100)
    np.testing.assert_allclose(log.task_log["height"], target)
    metrics = controller.task.metrics(log, panda)
    assert metrics["final_height_error"][0] < 0.01, metrics  # from 0.15 m to within 1 cm in 2 s
    with pytest.raises(TypeError, match="HeightParams"):
        controller.init(sj.make_state(START), sj.make_goal(panda, [0.4, 0.0, 0.5]), jax.random.key(0))
    with pytest.raises(ValueError, match="NaN"):
        controller.step(sj.make_state(START), params.replace(task_params=height_params(np.nan)))


def test_a_schedule_and_a_task_update_change_the_parameters_every_step(panda, toy):
    controller, plant = toy
    start_height = float(sj.link_pose(panda, START)[0][2])
    steps = 100
    # a target that steps down by 10 cm half way through the episode
    heights = np.where(np.arange(steps) < steps // 2, start_height, start_height - 0.1).astype(np.float32)
    schedule = HeightParams(jnp.asarray(heights)[None], jnp.full((1, steps), 0.8, jnp.float32))
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=steps))
    log = loop.run(START[None], [height_params(start_height)], 0, schedule=schedule)
    np.testing.assert_allclose(log.task_log["height"][0], heights)
    z = log.ee_positions[0, :, 2]
    assert abs(z[steps // 2 - 1] - start_height) < 0.01 and abs(z[-1] - (start_height - 0.1)) < 0.01
    with pytest.raises(ValueError, match="schedule"):
        loop.run(START[None], [height_params(start_height)], 0,
                 schedule=HeightParams(jnp.zeros((1, steps - 1)), jnp.zeros((1, steps - 1))))

    # the same step-down as a function of the step index, traced into the loop
    def lower_later(step, state, params):
        return params.replace(height=jnp.where(step < steps // 2, params.height, start_height - 0.1))

    updated = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=steps), task_update=lower_later)
    log_updated = updated.run(START[None], [height_params(start_height)], 0)
    np.testing.assert_allclose(log_updated.task_log["height"][0], heights)
    np.testing.assert_allclose(log_updated.joint_positions, log.joint_positions, atol=1e-5)


# --- runtime weights -------------------------------------------------------------------------


def test_weight_sweep_of_16_settings_compiles_once_and_matches_separate_runs(panda):
    # sampling only: the batched and the separate steps then agree to 1e-4; with L-BFGS refinement
    # they agree in cost, not to 1e-4 in the plan (storm_jax.refine; tests/test_controller.py's
    # vmap test checks that case)
    config = sj.MPCConfig(num_particles=32, horizon=8, iterations=2, refine=sj.RefineConfig(steps=0))
    controller = sj.make_mpc(panda, config)
    state = sj.make_state(START)
    goal = sj.make_goal(panda, [0.45, 0.2, 0.45], [0.0, 1.0, 0.0, 0.0])
    base = controller.init(state, goal, jax.random.key(0))
    settings = [({"goal_pose": {"orientation_weight": w}, "stop": {"weight": s}}, t)
                for w in (5.0, 25.0, 60.0, 120.0) for s, t in ((10.0, 0.3), (100.0, 1.0), (300.0, 3.0), (0.0, 10.0))]
    params = [controller.with_weights(base, weights, temperature=t) for weights, t in settings]
    swept = jax.jit(jax.vmap(controller.mpc_step))
    commands, _, infos = swept(sj.stack_problems([state] * 16), sj.stack_problems(params))
    assert swept._cache_size() == 1  # one compile for the 16 settings
    for i, p in enumerate(params):
        command, _, info = controller.mpc_step(state, p)
        np.testing.assert_allclose(commands.joint_accelerations[i], command.joint_accelerations, atol=1e-4)
        np.testing.assert_allclose(infos.term_costs["goal_pose"][i], info.term_costs["goal_pose"], rtol=1e-4)
    assert controller.mpc_step._cache_size() == 1  # the 16 separate runs share one compile too
    # the weights are not ignored: the orientation weight scales the pose cost, the settings differ
    pose = np.asarray(infos.term_costs["goal_pose"])
    assert len({round(float(x), 3) for x in commands.joint_accelerations[:, 0]}) > 8
    assert pose[12] > pose[0]  # orientation weight 120 vs 5 on the same trajectory family
    stop = np.asarray(infos.term_costs["stop"])
    assert np.all(stop[3::4] == 0.0)  # stop weight 0 -> no stop cost


def test_weights_are_checked_before_tracing(panda):
    task = sj.ReachTask(costs=sj.storm_reacher_costs() + (sj.PostureCost(weight=0.0),))
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=16, horizon=5), task)
    params = controller.init(sj.make_state(START), sj.make_goal(panda, [0.4, 0.0, 0.5]), jax.random.key(0))
    assert params.temperature == 1.0 and float(params.weights["goal_pose"]["orientation_weight"]) == 25.0
    with pytest.raises(ValueError, match="no active cost term 'goal'"):
        controller.with_weights(params, {"goal": {"weight": 1.0}})
    with pytest.raises(ValueError, match="off in the task"):
        controller.with_weights(params, {"posture": {"weight": 1.0}})
    with pytest.raises(ValueError, match="no weight 'threshold'"):
        controller.with_weights(params, {"manipulability": {"threshold": 0.1}})
    with pytest.raises(ValueError, match=">= 0"):
        controller.with_weights(params, {"stop": {"weight": -1.0}})
    with pytest.raises(ValueError, match="temperature"):
        controller.with_weights(params, temperature=0.0)
    with pytest.raises(ValueError, match="temperature"):
        controller.step(sj.make_state(START), params.replace(temperature=jnp.float32(np.nan)))
    with pytest.raises(ValueError, match="every active term"):
        controller.step(sj.make_state(START), params.replace(weights={}))
    assert controller.mpc_step._cache_size() == 0


def test_terminal_costs_get_their_own_weights(panda):
    task = sj.ReachTask(costs=(sj.StopCost(),), terminal_costs=(sj.GoalPoseCost(),))
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=16, horizon=5), task)
    state = sj.make_state(START)
    params = controller.init(state, sj.make_goal(panda, [0.4, 0.0, 0.5]), jax.random.key(0))
    assert set(params.weights) == {"stop", "terminal_goal_pose"}
    _, _, info = controller.step(state, params)
    _, _, doubled = controller.step(state, controller.with_weights(params, {"terminal_goal_pose": {"weight": 2.0}}))
    assert set(info.term_costs) == {"stop", "terminal_goal_pose"}
    assert float(doubled.term_costs["terminal_goal_pose"]) > 1.5 * float(info.term_costs["terminal_goal_pose"])


def test_task_validation():
    with pytest.raises(ValueError, match="goal_pose"):
        sj.ReachTask(costs=(sj.GoalPoseCost(), sj.StopCost(), sj.GoalPoseCost(position_weight=1.0)))
    with pytest.raises(TypeError, match="costs"):
        sj.ReachTask(costs=(sj.GoalPoseCost(), "stop"))
    with pytest.raises(ValueError, match="weight > 0"):
        sj.ReachTask(costs=(sj.GoalPoseCost(weight=0.0), sj.StopCost(weight=0.0)))
    with pytest.raises(ValueError, match="weight > 0"):
        sj.ReachTask(costs=())
    with pytest.raises(TypeError, match="terminal_costs"):
        sj.ReachTask(terminal_costs=(object(),))
    assert len(sj.ReachTask(costs=(), terminal_costs=(sj.GoalPoseCost(),)).terminal_costs) == 1
    task = sj.ReachTask(costs=[sj.GoalPoseCost(), sj.StopCost()])
    assert isinstance(task.costs, tuple) and hash(task) == hash(sj.ReachTask(costs=(sj.GoalPoseCost(), sj.StopCost())))
    assert [type(t) for t in sj.ReachTask().costs] == [sj.GoalPoseCost, sj.StopCost, sj.JointBoundsCost,
                                                        sj.ManipulabilityCost, sj.PostureCost]
    with pytest.raises(TypeError, match="Task"):
        sj.make_mpc(sj.load_robot("point_robot").chain, sj.MPCConfig(num_particles=16, horizon=4), task=sj.storm_reacher_costs())


# --- ReachTask's tracked posture ---------------------------------------------------------------


_TRACKERS = {}


def _tracker(task, chain, calls: int):
    """jit((goal, joints) -> the task's view of `goal` after `calls` steps with the arm held at
    `joints`, and its state); one compile per (task, chain, calls)."""
    key = (task, id(chain), calls)
    if key in _TRACKERS:
        return _TRACKERS[key]

    @jax.jit
    def run(goal, joints):
        state = task.init_state(goal, joints, chain)

        def call(state, _):
            seen, state = task.step_params(goal, state, joints, chain)
            return state, seen.posture_weight
        state, _ = jax.lax.scan(call, state, None, length=calls)
        return task.step_params(goal, state, joints, chain)
    _TRACKERS[key] = run
    return run


def _tracked(task, chain, goal, joints, calls: int):
    return _tracker(task, chain, calls)(goal, joints)


def _pose_error(chain, goal, q):
    from storm_jax.geometry import quaternion_to_matrix, rotation_angle
    from storm_jax.robot.kinematics import link_pose
    position, rotation = link_pose(chain, q)
    return (float(np.linalg.norm(np.asarray(position) - np.asarray(goal.position))),
            float(rotation_angle(np.asarray(quaternion_to_matrix(goal.quaternion)).T @ np.asarray(rotation))))


def test_tracked_posture_converges_to_the_pose_and_leaves_a_stuck_candidate(panda):
    """Pose-only goals (FK of random joints) get a posture whose pose is the goal's; where the
    candidate from the current joints stays stuck (a joint limit), a converged one takes over."""
    from storm_jax.geometry import matrix_to_quaternion
    from storm_jax.robot.kinematics import link_pose
    task, single = sj.ReachTask(), sj.ReachTask(tracked_posture_steps=2, tracked_posture_seeds=1)
    rng = np.random.default_rng(0)
    lower, upper = np.asarray(panda.lower_limits), np.asarray(panda.upper_limits)
    stuck_found = 0
    for _ in range(24):
        target = (lower + rng.uniform(0.1, 0.9, panda.dof) * (upper - lower)).astype(np.float32)
        position, rotation = link_pose(panda, jnp.asarray(target))
        goal = sj.make_goal(panda, np.asarray(position), np.asarray(matrix_to_quaternion(rotation)))
        assert float(goal.posture_weight) == 0.0
        seen, state = _tracked(task, panda, goal, jnp.asarray(START), 60)
        assert float(seen.posture_weight) == 1.0 and state.postures.shape == (8, panda.dof)
        position_error, angle = _pose_error(panda, goal, seen.posture)
        assert position_error < 2e-3 and angle < 2e-2, (position_error, angle)
        alone, _ = _tracked(single, panda, goal, jnp.asarray(START), 60)
        stuck_found += _pose_error(panda, goal, alone.posture)[0] > 1e-2
    assert stuck_found >= 1  # the case the other candidates are for did occur
    # a goal with a posture keeps it
    given = sj.make_goal(panda, [0.5, 0.0, 0.4], [0.0, 1.0, 0.0, 0.0], posture=START)
    seen, state = _tracked(task, panda, given, jnp.asarray(START) * 0.5, 5)
    np.testing.assert_array_equal(np.asarray(seen.posture), START)
    assert int(state.active) == 0


def test_pose_only_goal_is_reached_and_task_state_is_checked(panda):
    controller = sj.make_mpc(panda, sj.MPCConfig(num_particles=64, horizon=12, info="none"), sj.ReachTask())
    from storm_jax.geometry import matrix_to_quaternion
    from storm_jax.robot.kinematics import link_pose
    target = START + np.array([0.4, -0.3, 0.3, 0.4, 0.3, -0.3, 0.5], np.float32)
    position, rotation = link_pose(panda, jnp.asarray(target))
    goal = sj.make_goal(panda, np.asarray(position), np.asarray(matrix_to_quaternion(rotation)))
    state = sj.make_state(START)
    params = controller.init(state, goal, jax.random.key(0))
    for _ in range(150):  # 3 s
        command, params, _ = controller.step(state, params)
        state = sj.JointState(*command)
        params = params.replace(task_params=goal)  # the caller replaces the goal, the task state stays
    position_error, angle = _pose_error(panda, goal, state.joint_positions)
    assert position_error < 0.01 and angle < 0.05, (position_error, angle)
    assert controller.mpc_step._cache_size() == 1
    with pytest.raises(ValueError, match="task_state"):
        controller.step(state, params.replace(task_state=None))
    # the expected shapes are cached per task-parameter signature: a wrong shape is still caught
    fewer = params.task_state.replace(postures=params.task_state.postures[:-1])
    with pytest.raises(ValueError, match="task_state"):
        controller.step(state, params.replace(task_state=fewer))
    # step_batch checks each problem's task state the same way (batch axis included)
    states, batched = sj.stack_problems([state, state]), sj.stack_problems([params, params])
    command, _, _ = controller.step_batch(states, batched)
    assert command.joint_positions.shape == (2, panda.dof)
    with pytest.raises(ValueError, match="task_state"):
        controller.step_batch(states, batched.replace(
            task_state=batched.task_state.replace(postures=batched.task_state.postures[:, :-1])))
