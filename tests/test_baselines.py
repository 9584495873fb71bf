"""The operational-space baselines (storm_jax.baselines): their pieces against independent numpy /
MuJoCo oracles, reaching in the closed loop on both plants, input checks, no recompiles.
"""

import mujoco
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import storm_jax as sj
from storm_jax import sim
from storm_jax.baselines import (damped_least_squares, limited_velocity, null_space_projector, osc_torque,
                                 pose_error, scale_into_box)
from storm_jax.baselines.common import position_limit_box
from storm_jax.geometry import rotation_angle

ROBOT = sj.load_robot("franka_panda")
CHAIN = ROBOT.chain
START = ROBOT.configuration("start")
DT = 0.02


def random_configuration(rng, margin=0.3):
    """A configuration [7] inside the joint limits by `margin` of each range."""
    lower, upper = np.asarray(CHAIN.lower_limits), np.asarray(CHAIN.upper_limits)
    span = upper - lower
    return (lower + margin * span + rng.uniform(size=7) * (1 - 2 * margin) * span).astype(np.float32)


def near_goal(offset, posture=True):
    """A goal `offset` [3] m from the start's end-effector position, the start's orientation."""
    position, rotation = sj.link_pose(CHAIN, START)
    quaternion = np.asarray(sj.matrix_to_quaternion(rotation), np.float64)
    quaternion /= np.linalg.norm(quaternion)
    return sj.make_goal(ROBOT, np.asarray(position) + np.asarray(offset), quaternion,
                        posture_near=START if posture else None)


@pytest.fixture(scope="module")
def mjx_plant():
    return sim.make_plant(ROBOT, DT)


def test_damped_least_squares_matches_the_augmented_least_squares_oracle():
    rng = np.random.default_rng(0)
    jacobian = rng.normal(size=(6, 7))
    twist = rng.normal(size=6)
    for damping in (0.0, 0.05, 0.5):
        # DLS minimises |J x - v|^2 + damping^2 |x|^2: the least-squares solution of [J; damping I] x = [v; 0]
        stacked = np.vstack([jacobian, damping * np.eye(7)])
        oracle = np.linalg.lstsq(stacked, np.concatenate([twist, np.zeros(7)]), rcond=None)[0]
        ours = np.asarray(damped_least_squares(jnp.asarray(jacobian, jnp.float32), jnp.asarray(twist, jnp.float32),
                                               damping))
        np.testing.assert_allclose(ours, oracle, rtol=2e-4, atol=2e-5)
        if damping == 0.0:  # undamped and J of full row rank: the pseudo-inverse solution
            np.testing.assert_allclose(ours, np.linalg.pinv(jacobian) @ twist, rtol=2e-4, atol=2e-5)


def test_null_space_velocity_leaves_the_end_effector_still_to_first_order():
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = random_configuration(rng)
        jacobian = np.asarray(sj.jacobian(CHAIN, q), np.float64)
        # undamped: the exact projector I - pinv(J) J of numpy
        exact = np.asarray(null_space_projector(jnp.asarray(jacobian, jnp.float32), 0.0))
        np.testing.assert_allclose(exact, np.eye(7) - np.linalg.pinv(jacobian) @ jacobian, atol=1e-4)
        # the controller's default damping: the twist of a null-space velocity is at most damping / 2 of it
        damping = sj.ResolvedRateGains().null_space_damping
        projector = np.asarray(null_space_projector(jnp.asarray(jacobian, jnp.float32), damping), np.float64)
        assert np.trace(projector) == pytest.approx(1.0, abs=0.02)  # 7 joints - 6 task directions: rank 1
        velocity = rng.normal(size=7)
        null_velocity = projector @ velocity
        assert np.linalg.norm(jacobian @ null_velocity) <= 0.5 * damping * np.linalg.norm(velocity) + 1e-5
        # through the forward kinematics: a 0.01 rad null-space step moves the hand to second order
        # only, against ~1 cm for a step of that size in a general direction
        direction = np.linalg.eigh(projector)[1][:, -1]  # the null-space direction
        here = np.asarray(sj.link_pose(CHAIN, q)[0], np.float64)
        moved = np.asarray(sj.link_pose(CHAIN, (q + 1e-2 * direction).astype(np.float32))[0]) - here
        step = (q + 1e-2 * velocity / np.linalg.norm(velocity)).astype(np.float32)
        general = np.asarray(sj.link_pose(CHAIN, step)[0])
        assert np.linalg.norm(moved) < 0.1 * np.linalg.norm(general - here)


def test_pose_error_is_the_reach_metrics_error_and_rotates_onto_the_goal():
    rng = np.random.default_rng(2)
    for angle in (1e-4, 0.3, 2.0, 3.1, np.pi - 1e-3):
        rotation = Rotation.random(random_state=rng).as_matrix()
        axis = rng.normal(size=3)
        goal_rotation = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix() @ rotation
        goal_quaternion = Rotation.from_matrix(goal_rotation).as_quat()[[3, 0, 1, 2]]  # (w, x, y, z)
        position, goal_position = rng.normal(size=3), rng.normal(size=3)
        error = pose_error(*(jnp.asarray(x, jnp.float32) for x in (position, rotation, goal_position, goal_quaternion)))
        error = np.asarray(error, np.float64)
        np.testing.assert_allclose(error[:3], goal_position - position, atol=1e-5)
        metric_angle = float(rotation_angle(jnp.asarray(goal_rotation.T @ rotation, jnp.float32)))
        assert np.linalg.norm(error[3:]) == pytest.approx(metric_angle, abs=2e-3)
        np.testing.assert_allclose(Rotation.from_rotvec(error[3:]).as_matrix() @ rotation, goal_rotation, atol=2e-3)


def test_limit_scaling_keeps_the_direction_and_respects_every_bound():
    rng = np.random.default_rng(3)
    limits = np.asarray(CHAIN.velocity_limits, np.float32)
    for _ in range(20):
        desired = rng.normal(size=7).astype(np.float32) * 3.0  # some joints over their limit
        scaled = np.asarray(scale_into_box(jnp.asarray(desired), -limits, limits))
        assert np.all(np.abs(scaled) <= limits + 1e-6)
        cosine = scaled @ desired / (np.linalg.norm(scaled) * np.linalg.norm(desired))
        assert cosine == pytest.approx(1.0, abs=1e-6)  # parallel: clipping per joint would turn it
        if np.any(np.abs(desired) > limits):
            assert np.max(np.abs(scaled) / limits) == pytest.approx(1.0, abs=1e-5)  # the binding joint on its limit
        else:
            np.testing.assert_allclose(scaled, desired)
        # from rest, an acceleration-limited first step points where the desired velocity points
        max_change = np.full(7, 5.0 * DT, np.float32)
        free = (np.full(7, -np.inf, np.float32), np.full(7, np.inf, np.float32))  # no position limit near
        first = np.asarray(limited_velocity(jnp.zeros(7), jnp.asarray(desired), free, limits, max_change))
        assert np.all(np.abs(first) <= max_change + 1e-6)
        assert first @ desired / (np.linalg.norm(first) * np.linalg.norm(desired)) == pytest.approx(1.0, abs=1e-6)
        # from a moving start, the change keeps its direction toward the scaled target
        moving = rng.uniform(-1, 1, 7).astype(np.float32)
        after = np.asarray(limited_velocity(jnp.asarray(moving), jnp.asarray(desired), free, limits, max_change))
        change, wanted = after - moving, scaled - moving
        assert change @ wanted / (np.linalg.norm(change) * np.linalg.norm(wanted)) == pytest.approx(1.0, abs=1e-5)
        assert np.all(np.abs(change) <= max_change + 1e-6)


def test_position_limit_box_lets_each_joint_stop_before_its_limit():
    """From the box's top speed, braking at the acceleration limit in control periods (the
    position integrated as the kinematic plant does) ends at rest without passing the limit."""
    lower, upper = np.asarray(CHAIN.lower_limits), np.asarray(CHAIN.upper_limits)
    accelerations = np.full(7, 5.0, np.float32)
    for distance in (0.0, 0.003, 0.05, 0.4):
        q = (upper - distance).astype(np.float32)
        low, high = (np.asarray(x, np.float64) for x in position_limit_box(jnp.asarray(q), lower, upper,
                                                                            accelerations, DT))
        assert np.all(high >= 0) and np.all(low < 0)
        position, velocity = q.astype(np.float64), high.copy()
        for _ in range(200):
            position += DT * velocity  # the period at this velocity, then brake
            velocity = np.maximum(velocity - 5.0 * DT, 0.0)
        assert np.all(position <= upper + 1e-6), (distance, position - upper)
        if distance > 0.01:  # and the bound is not needlessly slow: it uses most of the room
            assert np.all(position >= upper - 0.3 * distance)
    # toward the far limit the box is the full braking speed over the whole range
    q = (upper - 0.01).astype(np.float32)
    low, _ = position_limit_box(jnp.asarray(q), lower, upper, accelerations, DT)
    assert np.all(np.asarray(low) < -1.0)


def mujoco_oracle(plant, q, qd, goal, gains, margin):
    """The OSC law in numpy float64 from C MuJoCo's mj_fullM, mj_jacBody and mj_jacDot (the module's
    formulas written out with an explicit Lambda and null-space matrix)."""
    model = plant.model
    data = mujoco.MjData(model)
    data.qpos[:7], data.qvel[:7] = q, qd
    mujoco.mj_forward(model, data)
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, CHAIN.end_effector_link)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacBody(model, data, jacp, jacr, body)
    dotp, dotr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacDot(model, data, dotp, dotr, data.xpos[body], body)
    mass, jacobian, rate = mass[:7, :7], np.vstack([jacp, jacr])[:, :7], np.vstack([dotp, dotr])[:, :7]
    position, rotation = data.xpos[body].copy(), data.xmat[body].reshape(3, 3).copy()
    goal_rotation = Rotation.from_quat(np.asarray(goal.quaternion, np.float64)[[1, 2, 3, 0]]).as_matrix()
    error = np.concatenate([np.asarray(goal.position, np.float64) - position,
                            Rotation.from_matrix(goal_rotation @ rotation.T).as_rotvec()])

    def clip(v, top):
        return v * min(1.0, top / max(np.linalg.norm(v), 1e-12))

    twist = jacobian @ qd
    v_linear = clip(gains.position_stiffness / gains.position_damping * error[:3], gains.max_linear_speed)
    v_angular = clip(gains.orientation_stiffness / gains.orientation_damping * error[3:], gains.max_angular_speed)
    acceleration = np.concatenate([gains.position_damping * (v_linear - twist[:3]),
                                   gains.orientation_damping * (v_angular - twist[3:])]) - rate @ qd
    inverse_mass = np.linalg.inv(mass)
    task_inertia = np.linalg.inv(jacobian @ inverse_mass @ jacobian.T + gains.damping * np.eye(6))
    lower, upper = np.asarray(CHAIN.lower_limits, np.float64), np.asarray(CHAIN.upper_limits, np.float64)
    band = margin * (upper - lower)
    push = np.maximum(0, band - (q - lower)) - np.maximum(0, band - (upper - q))
    posture = (gains.posture_stiffness * float(goal.posture_weight) * (np.asarray(goal.posture, np.float64) - q)
               - gains.posture_damping * qd + gains.limit_gain * push)
    null_space = np.eye(7) - jacobian.T @ task_inertia @ jacobian @ inverse_mass
    torque = jacobian.T @ task_inertia @ acceleration + null_space @ (mass @ posture)
    return mass, jacobian, position, torque, inverse_mass @ torque


def test_osc_matches_a_numpy_computation_from_mujoco_c(mjx_plant):
    rng = np.random.default_rng(4)
    controller = sj.make_osc(ROBOT, sim.mass_matrix_function(mjx_plant))
    gains = sj.OSCConfig().gains
    for trial in range(3):
        q = random_configuration(rng, margin=0.05 if trial == 2 else 0.25)  # the last one near limits: the push acts
        qd = rng.normal(size=7).astype(np.float32) * 0.5
        quaternion = Rotation.random(random_state=rng).as_quat()[[3, 0, 1, 2]]  # (w, x, y, z)
        goal = sj.make_goal(CHAIN, np.asarray(sj.link_pose(CHAIN, q)[0]) + rng.uniform(-0.1, 0.1, 3), quaternion,
                            posture=random_configuration(rng))
        mass, jacobian, position, torque, acceleration = mujoco_oracle(mjx_plant, q.astype(np.float64),
                                                                       qd.astype(np.float64), goal, gains, 0.1)
        np.testing.assert_allclose(np.asarray(sj.link_pose(CHAIN, q)[0]), position, atol=1e-5)  # same TCP
        np.testing.assert_allclose(np.asarray(sj.jacobian(CHAIN, q)), jacobian, atol=1e-5)
        ours_mass = np.asarray(controller.mass_matrix(jnp.asarray(q)))
        np.testing.assert_allclose(ours_mass, mass, rtol=1e-4, atol=1e-5)
        gains_tree = controller.default_gains()
        ours_torque, ours_acceleration = (np.asarray(x, np.float64) for x in osc_torque(
            CHAIN, jnp.asarray(ours_mass), jnp.asarray(q), jnp.asarray(qd), goal, gains_tree, 0.1))
        np.testing.assert_allclose(ours_torque, torque, rtol=2e-3, atol=2e-3 * np.abs(torque).max())
        np.testing.assert_allclose(ours_acceleration, acceleration, rtol=2e-3, atol=2e-3 * np.abs(acceleration).max())


def test_osc_null_space_torque_adds_no_task_acceleration(mjx_plant):
    """Dynamic consistency: with the task's stiffness off and the arm at rest, the torque is the
    projected posture torque alone, and J M^-1 tau = 0 (undamped Lambda)."""
    controller = sj.make_osc(ROBOT, sim.mass_matrix_function(mjx_plant))
    gains = controller.default_gains().replace(position_stiffness=jnp.float32(0.0),
                                               orientation_stiffness=jnp.float32(0.0), damping=jnp.float32(0.0))
    rng = np.random.default_rng(5)
    for _ in range(3):
        q = random_configuration(rng)
        position, rotation = sj.link_pose(CHAIN, q)
        goal = sj.make_goal(CHAIN, np.asarray(position), np.asarray(sj.matrix_to_quaternion(rotation), np.float64),
                            posture=random_configuration(rng))
        mass = controller.mass_matrix(jnp.asarray(q))
        torque, acceleration = osc_torque(CHAIN, mass, jnp.asarray(q), jnp.zeros(7), goal, gains, 0.1)
        jacobian = np.asarray(sj.jacobian(CHAIN, q), np.float64)
        # not trivially 0: the null space of a 7-joint arm under a 6-D task is one direction, so most
        # of a random posture torque is projected out, not all of it
        assert np.linalg.norm(np.asarray(acceleration)) > 1e-2 and np.linalg.norm(np.asarray(torque)) > 1e-2
        task_acceleration = jacobian @ np.asarray(acceleration, np.float64)
        assert np.linalg.norm(task_acceleration) < 2e-3 * np.linalg.norm(np.asarray(acceleration)) + 1e-5


def run_near_goals(controller, plant, seconds):
    goals = [near_goal([0.05, -0.05, -0.03]), near_goal([-0.04, 0.06, 0.04], posture=False)]
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=int(round(seconds / DT))))
    log = loop.run(np.repeat(START[None], len(goals), 0), goals, 0)
    return log, sim.episode_metrics(log, CHAIN)


def check_reached_within_limits(log, metrics, max_acceleration=5.0):
    assert metrics["held_to_end"].all(), (metrics["final_position_error"], metrics["final_orientation_error"])
    assert metrics["joint_limit_violation"].max() == 0.0
    assert np.all(np.abs(log.commanded_velocities) <= 0.95 * np.asarray(CHAIN.velocity_limits) + 1e-5)
    assert np.abs(log.commanded_accelerations).max() <= max_acceleration + 1e-3
    straight = np.linalg.norm(np.asarray(log.goal_positions[:, 0]) - np.asarray(sj.link_pose(CHAIN, START)[0]), axis=-1)
    # the end effector goes about straight to a near goal: its path at most 1.5x the distance
    assert np.all(metrics["ee_path_length"] <= 1.5 * straight + 0.005), (metrics["ee_path_length"], straight)


def test_resolved_rate_reaches_near_goals_on_the_kinematic_plant():
    controller = sj.make_resolved_rate(ROBOT)
    log, metrics = run_near_goals(controller, sim.make_kinematic_plant(CHAIN, DT), 1.5)
    check_reached_within_limits(log, metrics)
    assert log.cost is None  # StepInfo(level="none"): nothing to log


def test_osc_reaches_near_goals_on_the_mjx_plant(mjx_plant):
    controller = sj.make_osc(ROBOT, sim.mass_matrix_function(mjx_plant))
    log, metrics = run_near_goals(controller, mjx_plant, 2.0)
    check_reached_within_limits(log, metrics)
    assert metrics["contact_steps"].max() == 0
    # the plant's joint impedance has little to correct: the commands are the motion the OSC torque produces
    assert metrics["tracking_error_max"].max() < 2e-3


def test_bad_inputs_raise_before_tracing():
    controller = sj.make_resolved_rate(ROBOT)
    state = sj.make_state(START)
    goal = near_goal([0.05, 0.0, 0.0], posture=False)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="NaN"):
        controller.init(state, goal.replace(position=np.array([np.nan, 0.0, 0.5], np.float32)), key)
    with pytest.raises(ValueError, match="shape"):
        controller.init(state, goal.replace(posture=np.zeros(6, np.float32)), key)
    with pytest.raises(ValueError, match="shape"):
        controller.init(sj.JointState(np.zeros(6, np.float32), np.zeros(6, np.float32), np.zeros(6, np.float32)),
                        goal, key)
    with pytest.raises(ValueError, match="position_gain must be >= 0"):
        controller.init(state, goal, key, weights={"position_gain": -1.0})
    with pytest.raises(ValueError, match="unknown ResolvedRateGains field"):
        controller.init(state, goal, key, weights={"stiffness": 1.0})
    with pytest.raises(ValueError, match="temperature"):
        controller.init(state, goal, key, temperature=1.0)
    params = controller.init(state, goal, key)
    with pytest.raises(ValueError, match="finite"):
        controller.with_gains(params, {"damping": float("nan")})
    with pytest.raises(ValueError, match="NaN"):
        controller.step(state, params.replace(task_params=params.task_params.replace(
            quaternion=jnp.array([np.nan, 0.0, 0.0, 1.0]))))
    with pytest.raises(ValueError, match="max_linear_speed must be > 0"):
        sj.ResolvedRateConfig(gains=sj.ResolvedRateGains(max_linear_speed=0.0))
    with pytest.raises(ValueError, match="position_damping must be > 0"):
        sj.OSCConfig(gains=sj.OSCGains(position_damping=0.0))
    with pytest.raises(ValueError, match="posture_stiffness must be >= 0"):
        sj.OSCConfig(gains=sj.OSCGains(posture_stiffness=-2.0))
    with pytest.raises(ValueError, match="velocity_fraction"):
        sj.ResolvedRateConfig(velocity_fraction=0.0)
    with pytest.raises(ValueError, match="info must be 'none'"):
        sj.OSCConfig(info="full")
    with pytest.raises(TypeError, match="mass matrix"):
        sj.make_osc(CHAIN, None)  # no M(q)
    with pytest.raises(ValueError, match=r"mass_matrix\(q\) must be \[7, 7\]"):
        sj.make_osc(CHAIN, lambda q: jnp.eye(6))
    assert controller.mpc_step._cache_size() == 0  # nothing above reached the compiler


def test_closed_loop_takes_a_baseline_and_refuses_other_objects():
    plant = sim.make_kinematic_plant(CHAIN, DT)
    with pytest.raises(TypeError, match="lacks chain, task, config, init, mpc_step"):
        sim.make_closed_loop(object(), plant)

    class NoInfo:
        chain, task, init, mpc_step = CHAIN, sj.ReachTask(), print, print
        config = type("Config", (), {"control_dt": DT})()

    with pytest.raises(TypeError, match="config.info"):
        sim.make_closed_loop(NoInfo(), plant)
    with pytest.raises(ValueError, match="log_top_paths"):
        sim.make_closed_loop(sj.make_resolved_rate(ROBOT), plant, sim.LoopConfig(log_top_paths=True))


def test_new_goals_and_gains_do_not_recompile():
    controller = sj.make_resolved_rate(ROBOT)
    state = sj.make_state(START)
    params = controller.init(state, near_goal([0.05, 0.0, 0.0], posture=False), jax.random.key(0))
    rng = np.random.default_rng(6)
    for k in range(10):
        goal = near_goal(rng.uniform(-0.1, 0.1, 3), posture=False)
        params = controller.with_gains(params.replace(task_params=goal), {"position_gain": 1.0 + k})
        command, params, info = controller.step(state, params)
        state = sj.JointState(*command)
    assert controller.mpc_step._cache_size() == 1
    assert info.total_cost is None

    # a gain sweep is a batch of worlds through one compiled loop: a faster gain reaches sooner
    loop = sim.make_closed_loop(controller, sim.make_kinematic_plant(CHAIN, DT), sim.LoopConfig(num_steps=60))
    goals = [near_goal([0.06, 0.0, 0.0], posture=False)] * 2
    starts = np.repeat(START[None], 2, 0)
    slow_fast = loop.run(starts, goals, 0, weights=[{"position_gain": 2.0}, {"position_gain": 6.0}])
    moved = loop.run(starts, [near_goal([0.0, 0.06, 0.0], posture=False)] * 2, 1)
    assert loop.simulate._cache_size() == 1
    reach = sim.episode_metrics(slow_fast, CHAIN)["time_to_reach"]
    assert reach[1] < reach[0]
    assert not np.allclose(moved.ee_positions[:, -1], slow_fast.ee_positions[:, -1], atol=0.03)


def test_osc_new_goals_and_gains_do_not_recompile(mjx_plant):
    controller = sj.make_osc(ROBOT, sim.mass_matrix_function(mjx_plant))
    state = sj.make_state(START)
    params = controller.init(state, near_goal([0.05, 0.0, 0.0], posture=False), jax.random.key(0))
    for k in range(4):
        params = controller.with_gains(params.replace(task_params=near_goal([0.02 * k, 0.05, 0.0], posture=False)),
                                       {"position_stiffness": 20.0 + 10 * k})
        command, params, _ = controller.step(state, params)
    assert controller.mpc_step._cache_size() == 1


def test_path_length_of_a_known_polyline():
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0]], np.float64)
    np.testing.assert_allclose(sim.path_length(square), 4.0)
    np.testing.assert_allclose(sim.path_length(np.stack([square, 2 * square])), [4.0, 8.0])  # [worlds, steps, 3]
    assert sim.path_length(square[:1]) == 0.0
    with pytest.raises(ValueError, match="steps, 3"):
        sim.path_length(np.zeros((4, 2)))
