"""The physics plant (storm_jax.sim): scene, joint tracking, MJX vs C MuJoCo, closed loop, metrics.

Compiled objects are shared through module-scoped fixtures: one MJX closed loop (4 worlds, 150
control steps), one open-loop MJX plant rollout (75 control periods) and the controller's
unbatched step for the C MuJoCo loop. Tolerances were measured first (numbers in each test).
"""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import storm_jax
from storm_jax import sim
from storm_jax.sim.scene import derived_joint_gains
from storm_jax.types import JointState
from storm_jax.geometry import matrix_to_quaternion
from storm_jax.robot import Robot, load_robot
from storm_jax.world import Box, Capsule, Sphere, World

WORLDS = 4
STEPS = 150  # 3 s at control_dt 0.02
OPEN_LOOP_STEPS = 75  # 1.5 s
READY = np.array([0.0, -0.7853, 0.0, -2.356, 0.0, 1.5707, 0.7853])


# The loop and plant mechanics are tested with the sampling-only controller (its compile is ~5x
# shorter than the refining default's); the default itself runs in `default_reach` and in
# tests/test_controller.py's robustness matrix.
SAMPLING_ONLY = storm_jax.RefineConfig(steps=0)


@pytest.fixture(scope="module")
def robot():
    return load_robot("franka_panda")


@pytest.fixture(scope="module")
def chain(robot):
    return robot.chain


@pytest.fixture(scope="module")
def start(chain):
    import json

    meta = json.loads(storm_jax.robot_file("franka_panda", "robot.json").read_text())
    return np.asarray(meta["configurations"]["start"], np.float64)


@pytest.fixture(scope="module")
def controller(chain):
    # sampling only and no tracked posture: this module compares plants, and both the refinement and
    # the tracked posture turn 1e-6 rad of plant difference into different (equally good) plans
    # (measured with the tracked posture: 4e-3 rad apart after 1 s, MJX against C MuJoCo)
    return storm_jax.make_mpc(chain, storm_jax.MPCConfig(num_particles=60, horizon=15, refine=SAMPLING_ONLY),
                              storm_jax.ReachTask(tracked_posture_steps=0))


@pytest.fixture(scope="module")
def plant(robot, controller):
    return sim.make_plant(robot, controller.config.control_dt)


@pytest.fixture(scope="module")
def loop(controller, plant):
    return sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=STEPS))


@pytest.fixture(scope="module")
def open_loop(plant):
    """jit(simulate_commands): (start [dof], JointState of [steps, dof]) -> (q, qd, contacts)."""
    return jax.jit(lambda q0, commands: sim.simulate_commands(plant, q0, commands))


def pose_goal(chain, q):
    position, rotation = storm_jax.link_pose(chain, np.asarray(q, np.float32))
    return storm_jax.make_goal(chain, np.asarray(position), np.asarray(matrix_to_quaternion(rotation)))


# Goals: FK of in-limit configurations 0.2-0.25 rad per joint away from the start.
GOAL_OFFSETS = 0.6 * np.array([
    [0.3, 0.2, 0.0, 0.3, 0.0, -0.2, 0.3],
    [-0.4, -0.2, 0.2, -0.3, 0.2, 0.2, 0.0],
    [0.2, 0.3, -0.2, 0.2, -0.2, 0.1, -0.3],
    [-0.3, 0.1, 0.3, 0.4, 0.3, -0.2, 0.2],
])
KEYS = jax.random.split(jax.random.key(0), WORLDS)


@pytest.fixture(scope="module")
def reach_goals(chain, start):
    return [pose_goal(chain, start + offset) for offset in GOAL_OFFSETS]


@pytest.fixture(scope="module")
def reach_log(loop, start, reach_goals):
    return loop.run(np.tile(start, (WORLDS, 1)), reach_goals, KEYS)


def sinusoid(start, steps, dt=0.02):
    """A smooth joint trajectory from rest: q = q0 + a (1 - cos(w t)) / 2, [steps, dof] each."""
    t = (np.arange(steps) + 1)[:, None] * dt
    amplitude = np.array([0.3, 0.2, 0.3, 0.3, 0.5, 0.4, 0.6])
    omega = 2 * np.pi * np.array([0.5, 0.4, 0.6, 0.5, 0.7, 0.6, 0.8])
    q = start + 0.5 * amplitude * (1 - np.cos(omega * t))
    qd = 0.5 * amplitude * omega * np.sin(omega * t)
    qdd = 0.5 * amplitude * omega**2 * np.cos(omega * t)
    return JointState(*(x.astype(np.float32) for x in (q, qd, qdd)))


def ramp(start, goal, steps, ramp_steps=50):
    """Positions moving from start to goal with a smoothstep over ramp_steps, then held; no velocity."""
    s = np.minimum(1.0, (np.arange(steps) + 1) / ramp_steps)[:, None]
    q = start + (3 * s**2 - 2 * s**3) * (goal - start)
    zeros = np.zeros_like(q)
    return JointState(*(x.astype(np.float32) for x in (q, zeros, zeros)))


def run_mujoco_commands(plant, start, commands):
    data = sim.reset_mujoco(plant, start)
    previous = JointState(np.asarray(start, np.float32), np.zeros(plant.dof), np.zeros(plant.dof))
    positions, contacts = [], []
    for k in range(commands.joint_positions.shape[0]):
        command = JointState(*(x[k] for x in commands))
        contacts.append(sim.advance_mujoco(plant, data, previous, command))
        positions.append(data.qpos.copy())
        previous = command
    return np.array(positions), sim.ContactSummary(*(np.array(x) for x in zip(*contacts)))


# --- scene ------------------------------------------------------------------------------------


def test_scene_has_the_chains_joints_primitives_and_urdf_torque_limits(robot, chain, plant):
    model = plant.model
    assert model.nq == model.nv == model.nu == chain.dof == 7
    assert model.nmesh == 0
    primitives = {int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_PLANE)}
    assert set(np.unique(model.geom_type).tolist()) <= primitives
    np.testing.assert_allclose(plant.torque_limits, [87, 87, 87, 87, 12, 12, 12])
    # Franka's joint impedance example gains, from robot.json (SceneConfig's gains default to the robot's)
    np.testing.assert_array_equal(plant.stiffness, [600, 600, 600, 600, 250, 150, 50])
    np.testing.assert_array_equal(plant.damping, [50, 50, 50, 20, 20, 20, 10])
    assert (tuple(plant.stiffness), tuple(plant.damping)) == (robot.stiffness, robot.damping)
    np.testing.assert_allclose(model.jnt_range, np.stack([chain.lower_limits, chain.upper_limits], -1), atol=1e-6)
    assert plant.substeps == 10 and model.opt.timestep == pytest.approx(0.002)
    # MJX carries a fixed number of contacts instead of all ~2,200 sphere pairs
    from mujoco import mjx

    assert mjx.make_data(plant.mjx_model)._impl.ncon == plant.scene.max_contacts


def test_scene_kinematics_match_the_chain(chain, plant):
    # Same URDF, fingers welded at 0 like the chain freezes them: MuJoCo's TCP body = chain FK.
    model, data = plant.model, mujoco.MjData(plant.model)
    tcp = model.body("panda_tcp").id
    rng = np.random.default_rng(0)
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    for q in rng.uniform(lower, upper, size=(5, chain.dof)):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        position, rotation = storm_jax.link_pose(chain, q.astype(np.float32))
        np.testing.assert_allclose(data.xpos[tcp], position, atol=2e-5)
        np.testing.assert_allclose(data.xmat[tcp].reshape(3, 3), rotation, atol=2e-5)


def test_scene_filters_contacts(plant):
    model = plant.model
    excluded = {(model.body(int(s >> 16)).name, model.body(int(s & 0xFFFF)).name) for s in model.exclude_signature}
    assert ("panda_link5", "panda_link7") in excluded and ("panda_link0", "panda_link2") in excluded
    # the start and ready poses are collision-free; joint 6 at 0 folds the hand onto link 5
    data = mujoco.MjData(model)
    folded = [0, 0, 0, -0.07, 0, 0, 0]
    for q, expect_contact in ((READY, False), ([0.8, 0.3, 0, -1.57, 0, 1.86, 0], False), (folded, True)):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        assert (data.ncon > 0) == expect_contact


def test_scene_options_and_errors(robot, chain, tmp_path):
    table = Box(center=(0.5, 0.0, 0.1), half_size=(0.2, 0.3, 0.1))
    model = sim.build_model(robot, sim.SceneConfig(table=table, floor=False, self_collision=False))
    assert model.geom("table").type == mujoco.mjtGeom.mjGEOM_BOX and model.ngeom == 82 + 1  # 82 URDF spheres, no floor
    xml = sim.scene_xml(robot)  # MJCF text that compiles back to the same scene
    assert "<actuator>" in xml and mujoco.MjModel.from_xml_string(xml).nu == 7
    with pytest.raises(ValueError, match="whole multiple"):
        sim.make_plant(robot, 0.025, sim.SceneConfig(timestep=0.002 * 4))
    with pytest.raises(ValueError, match="stiffness has 3 values"):
        sim.build_model(robot, sim.SceneConfig(stiffness=(1.0, 2.0, 3.0)))
    with pytest.raises(ValueError, match=r"joints \['shoulder'.*not in .*panda.urdf"):
        sim.build_model(Robot.from_chain(storm_jax.load_robot("planar_arm").chain, robot.urdf_path), sim.SceneConfig(
            stiffness=(1.0,) * 4, damping=(1.0,) * 4))
    # a robot without gains gets them from its URDF's masses (derived_joint_gains); without masses, an error
    planar = load_robot("planar_arm")
    derived = sim.build_model(planar)
    stiffness, damping = derived_joint_gains(planar)
    np.testing.assert_allclose(-derived.actuator_biasprm[:, 1], stiffness, rtol=1e-6)
    np.testing.assert_allclose(-derived.actuator_biasprm[:, 2], damping, rtol=1e-6)
    massless = tmp_path / "massless.urdf"
    massless.write_text(re.sub(r"<inertial>.*?</inertial>", "", Path(planar.urdf_path).read_text()))
    with pytest.raises(ValueError, match=r"no stiffness for robot 'planar_arm'.*cannot derive them.*SceneConfig\(stiffness=\.\.\., damping=\.\.\.\)"):
        derived_joint_gains(planar.replace(urdf_path=str(massless)))
    with pytest.raises(TypeError, match="not a bare KinematicChain"):
        sim.make_plant(chain, 0.02)
    with pytest.raises(ValueError, match="half_size"):
        Box(center=(0, 0, 0), half_size=(0.1, -1, 0.1))


def test_scene_obstacles_build_and_reject_bad_input(robot):
    turn = (np.cos(0.3), 0.0, 0.0, np.sin(0.3))  # 0.6 rad about z
    scene = sim.SceneConfig(obstacles=World(boxes=(Box(center=(0.5, 0.0, 0.2), half_size=(0.05, 0.2, 0.2),
                                                           quaternion=turn),),
                                            spheres=(Sphere(center=(0.3, 0.4, 0.5), radius=0.08),),
                                            capsules=(Capsule((-0.5, 0.5, 0.1), (-0.5, 0.5, 0.6), 0.05),)),
                            table=Box(center=(0.6, 0.0, 0.05), half_size=(0.3, 0.5, 0.05)))
    model = sim.build_model(robot, scene)
    box, ball, rod = model.geom("obstacle_0"), model.geom("obstacle_1"), model.geom("obstacle_2")
    assert box.type == mujoco.mjtGeom.mjGEOM_BOX and ball.type == mujoco.mjtGeom.mjGEOM_SPHERE
    assert rod.type == mujoco.mjtGeom.mjGEOM_CAPSULE
    np.testing.assert_allclose(model.geom_size[rod.id][:2], [0.05, 0.25], atol=1e-7)  # radius, half length
    np.testing.assert_allclose(model.geom_pos[rod.id], [-0.5, 0.5, 0.35], atol=1e-7)
    np.testing.assert_allclose(model.geom_quat[box.id], turn, atol=1e-7)
    assert model.ngeom == 82 + 1 + 1 + 3  # spheres, floor, table, obstacles
    # Every robot-sphere / box pair (table and the box obstacle) stays in MJX's candidate list.
    assert int(model.numeric("max_geom_pairs").data[0]) == 82 * 2
    world = scene.obstacle_world().arrays()
    assert int(world.box_mask.sum()) == 2 and int(world.sphere_mask.sum()) == 1 and bool(world.table_enabled)
    assert int(world.capsule_mask.sum()) == 1
    with pytest.raises(TypeError, match="World"):
        sim.SceneConfig(obstacles=(Sphere(center=(0, 0, 1), radius=0.1),))
    with pytest.raises(ValueError, match="table_height"):
        sim.SceneConfig(obstacles=World(table_height=0.1))
    with pytest.raises(ValueError, match="unit quaternion"):
        Box(center=(0, 0, 0), half_size=(0.1, 0.1, 0.1), quaternion=(1, 1, 0, 0))
    with pytest.raises(ValueError, match="radius"):
        Sphere(center=(0, 0, 0), radius=0.0)
    with pytest.raises(ValueError, match="center must be 3 finite"):
        Sphere(center=(0, np.nan, 0), radius=0.1)


def test_scene_obstacles_match_the_controller_world(robot, chain):
    """MuJoCo's smallest signed distance of the moving robot spheres to a rotated box and a sphere
    obstacle (2 m margin: every pair reports one) equals `world_clearance` on the scene's world:
    the plant and the collision costs see the same obstacles. (The margin is
    set in the spec: MuJoCo ignores geom_margin changed after compiling for static world geoms.
    The base link's spheres are static too, so MuJoCo never pairs them with the world.)"""
    from storm_jax.costs.collision import world_clearance

    turn = (np.cos(0.4), 0.2 * np.sin(0.4), 0.0, np.sqrt(0.96) * np.sin(0.4))  # 0.8 rad about a tilted axis
    scene = sim.SceneConfig(floor=False, self_collision=False,
                            obstacles=World(boxes=(Box(center=(0.45, 0.1, 0.35), half_size=(0.04, 0.25, 0.3),
                                                           quaternion=turn),),
                                            spheres=(Sphere(center=(0.3, -0.35, 0.45), radius=0.1),)))
    spec = sim.build_spec(robot, scene)
    for geom in spec.geoms:
        geom.margin = 2.0
    model = spec.compile()
    data = mujoco.MjData(model)
    world = scene.obstacle_world().arrays()
    rng = np.random.default_rng(5)
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    penetrating = 0
    for q in rng.uniform(lower, upper, (12, chain.dof)):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        reference = data.contact.dist[: data.ncon].min()
        ours = float(world_clearance(robot, world, q))
        assert abs(reference - ours) < 2e-4, (q, reference, ours)
        penetrating += ours < 0
    assert penetrating >= 2  # some samples are inside an obstacle (checks the sign there too)


# --- plant tracking (no controller) -----------------------------------------------------------


def test_plant_tracks_a_joint_sinusoid(plant, open_loop, start):
    # Amplitudes 0.2-0.6 rad at 0.4-0.8 Hz (up to 1.5 rad/s, 7.6 rad/s^2). Measured with linear
    # interpolation + M qdd feedforward: max error 2.4e-3 rad (joint 7), RMS 1.0e-3 rad.
    commands = sinusoid(start, OPEN_LOOP_STEPS)
    q, qd, contacts = open_loop(jnp.asarray(start, jnp.float32), commands)
    error = np.abs(np.asarray(q) - commands.joint_positions)
    assert error.max() < 5e-3, error.max(0)
    assert np.sqrt(np.mean(error**2)) < 2e-3
    assert np.abs(np.asarray(qd) - commands.joint_velocities).max() < 0.02  # measured 4.7e-3 rad/s
    assert np.asarray(contacts.num_contacts).max() == 0


VELOCITY = np.array([0.2, 0.1, -0.1, 0.15, 0.1, -0.1, 0.2])  # [rad/s], |v| = 0.38 rad/s


def test_plant_tracks_a_constant_velocity_stream_without_drift(plant, start):
    # Commands q0 + v t, qd = v, qdd = 0 for 1 s (C MuJoCo, from rest: the first period accelerates).
    # The reference is compared with the state at each substep's start; a reference one substep
    # ahead made the plant run ahead of it (measured then: velocity error ~1.5 % per period).
    data = sim.reset_mujoco(plant, start, VELOCITY)
    previous = JointState(start, VELOCITY, np.zeros(7))
    for k in range(1, 51):
        command = JointState(start + VELOCITY * 0.02 * k, VELOCITY, np.zeros(7))
        sim.advance_mujoco(plant, data, previous, command)
        previous = command
    np.testing.assert_allclose(data.qvel, VELOCITY, atol=2e-3)  # measured 2.7e-4 rad/s
    np.testing.assert_allclose(data.qpos, previous.joint_positions, atol=2e-4)


def test_zero_acceleration_commands_from_the_measured_state_do_not_grow(plant, start):
    # The loop of a controller that builds each command from the measured state (q + dt qd, qd, 0):
    # any excess the plant adds per period compounds. With the reference one substep ahead, |qd|
    # grew from 0.38 to 2.2 rad/s in 2 s; at the substep start it stays at 0.378 (measured).
    data = sim.reset_mujoco(plant, start, VELOCITY)
    previous = JointState(start, VELOCITY, np.zeros(7))
    for _ in range(100):
        command = JointState(data.qpos + 0.02 * data.qvel, data.qvel.copy(), np.zeros(7))
        sim.advance_mujoco(plant, data, previous, command)
        previous = command
    assert abs(np.linalg.norm(data.qvel) / np.linalg.norm(VELOCITY) - 1.0) < 0.01


def test_mjx_plant_matches_mujoco_open_loop(plant, open_loop, start):
    # Same commands, no contacts: float32 MJX vs float64 C stay within 1e-6 rad over 1.5 s.
    commands = sinusoid(start, OPEN_LOOP_STEPS)
    q_mjx = np.asarray(open_loop(jnp.asarray(start, jnp.float32), commands)[0])
    q_c, _ = run_mujoco_commands(plant, start, commands)
    assert np.abs(q_mjx - q_c).max() < 1e-4


@pytest.mark.parametrize("case", ["floor", "self"])
def test_plant_reports_contacts_in_mjx_and_mujoco(plant, open_loop, case):
    # floor: from the ready pose, joint 2 forward by 1.6 rad pushes the hand into the floor;
    # self: joint 6 towards 0 folds the hand onto link 5. Both stop the arm short of the command.
    if case == "floor":
        start, goal = READY, READY + np.array([0, 1.6, 0, 0, 0, 0, 0])
    else:
        start, goal = np.array([0, 0, 0, -0.0698, 0, 0.4, 0]), np.array([0, 0, 0, -0.0698, 0, 0.0, 0])
    commands = ramp(start, goal, OPEN_LOOP_STEPS)
    q_mjx, _, contacts_mjx = open_loop(jnp.asarray(start, jnp.float32), commands)
    q_mjx = np.asarray(q_mjx)
    q_c, contacts_c = run_mujoco_commands(plant, start, commands)
    depth = "scene_penetration" if case == "floor" else "self_penetration"
    other = "self_penetration" if case == "floor" else "scene_penetration"
    for q, contacts in ((q_mjx, contacts_mjx), (q_c, contacts_c)):
        d = np.asarray(getattr(contacts, depth))
        assert d.max() > 1e-4 and d.max() < 0.01  # measured ~1 mm (soft contacts)
        assert np.asarray(getattr(contacts, other)).max() == 0
        assert np.abs(q[-1] - goal).max() > 0.1  # the contact held the arm back
    np.testing.assert_allclose(q_mjx, q_c, atol=5e-3)


def test_table_contact_in_mjx_matches_mujoco(robot):
    # A table in front of the ready pose; joint 2 forward by 1 rad presses the hand onto it. Its
    # own compile (~20 s). Measured: penetration MJX 4.2 mm, C 3.6 mm; max |dq| 0.012 rad after
    # the impact (contact dynamics amplify float32 vs float64; with the old 16-pair budget the
    # pairs touching the box were culled and |dq| reached 0.14 rad).
    scene = sim.SceneConfig(table=Box(center=(0.55, 0.0, 0.15), half_size=(0.2, 0.4, 0.15)))
    plant = sim.make_plant(robot, 0.02, scene)
    goal = READY + np.array([0, 1.0, 0, 0, 0, 0, 0])
    commands = ramp(READY, goal, OPEN_LOOP_STEPS)
    q_mjx, _, contacts_mjx = jax.jit(lambda c: sim.simulate_commands(plant, READY, c))(commands)
    q_c, contacts_c = run_mujoco_commands(plant, READY, commands)
    for contacts in (contacts_mjx, contacts_c):
        assert 1e-4 < np.asarray(contacts.scene_penetration).max() < 0.01
    assert np.abs(q_c[-1] - goal).max() > 0.2  # the table held the arm back
    assert np.abs(np.asarray(q_mjx) - q_c).max() < 0.05


# --- closed loop ------------------------------------------------------------------------------


def test_closed_loop_log_shapes(reach_log, controller):
    log = reach_log
    assert log.joint_positions.shape == (WORLDS, STEPS, 7)
    assert log.ee_rotations.shape == (WORLDS, STEPS, 3, 3)
    assert log.self_penetration.shape == (WORLDS, STEPS)
    assert log.top_ee_paths is None
    assert log.time[0] == pytest.approx(controller.config.control_dt) and log.time.shape == (STEPS,)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(log))


@pytest.fixture(scope="module")
def default_reach(chain, plant, start, reach_goals):
    """The same goals with the controller at its default settings (500 particles x 30 steps)."""
    controller = storm_jax.make_mpc(chain, storm_jax.MPCConfig())
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=STEPS))
    log = loop.run(np.tile(start, (WORLDS, 1)), reach_goals, KEYS)
    metrics = sim.episode_metrics(log, chain, torque_limits=plant.torque_limits)
    print("reach summary:", sim.summarize(metrics))
    return metrics


def test_closed_loop_reaches_nearby_goals(default_reach):
    metrics = default_reach
    summary = sim.summarize(metrics)
    # Measured (defaults, 3 s): all 4 reached (1 cm / 0.05 rad held 0.2 s), median time 0.96 s.
    assert metrics["success"].all(), (metrics["time_to_reach"], metrics["final_position_error"])
    assert summary["max_joint_limit_violation"] == 0.0
    assert summary["max_self_penetration"] == 0.0 and summary["max_scene_penetration"] == 0.0
    assert summary["max_tracking_error"] < 0.005  # measured 2.8e-4 rad
    assert summary["max_torque_ratio"] < 1.0


def test_closed_loop_stays_at_its_goals(default_reach):
    # With mean step 0.8 this failed (final errors up to 2.6 cm); at the default 0.98 it holds.
    metrics = default_reach
    assert metrics["final_position_error"].max() < 0.02, metrics["final_position_error"]
    assert metrics["final_orientation_error"].max() < 0.1, metrics["final_orientation_error"]


def test_mjx_and_mujoco_closed_loops_agree(loop, controller, plant, start, reach_goals, reach_log):
    # Same start, goal and key, the same loop function with the C MuJoCo plant. Measured max |dq|
    # 2e-6 rad after 1 s and 1e-5 rad after 2 s (float32 MJX vs float64 C plant). This compares the
    # plants, so the controller samples only (the `controller` fixture): the default L-BFGS
    # refinement amplifies 1e-6 rad of plant difference into different (equally good) plans within
    # a few steps. The MJX side is world 0 of the module's reach run (the same loop compiled once;
    # a world of a batch equals it run alone to float32 round-off, test_controller.py); the first
    # second is compared.
    assert controller.config.refine.steps == 0
    one_second = 50
    log = jax.tree.map(lambda x: x[:1, :one_second], reach_log)
    log_c = sim.make_closed_loop(controller, sim.MujocoPlant(plant), loop.config).run(start[None], reach_goals[:1], [KEYS[0]])
    assert log_c.joint_positions.shape == (1, STEPS, 7)
    difference = np.abs(log_c.joint_positions[0, :one_second] - log.joint_positions[0])
    assert difference.max() < 1e-3, difference.max()
    np.testing.assert_allclose(log_c.ee_positions[0, :one_second], log.ee_positions[0], atol=1e-3)
    # The controller's own model through the same loop: it differs from the simulated arm by the
    # impedance tracking error only (measured max |dq| 3.1e-4 rad over the 3 s episode).
    kinematic = sim.make_kinematic_plant(controller.chain, controller.config.control_dt)
    log_k = sim.make_closed_loop(controller, kinematic, loop.config).run(start[None], reach_goals[:1], [KEYS[0]])
    assert np.abs(log_k.joint_positions[0, :one_second] - log.joint_positions[0]).max() < 2e-3
    assert np.abs(log_k.joint_positions[0, :one_second] - log_c.joint_positions[0, :one_second]).max() < 2e-3


def test_goal_outside_the_workspace_fails_safely(loop, chain, start):
    positions = ([3.0, 0.0, 0.5], [0.0, -3.0, 0.5], [-2.0, 2.0, 0.5], [0.0, 0.0, 3.5])  # 2 m or more beyond reach
    far = [storm_jax.make_goal(chain, p) for p in positions]
    log = loop.run(np.tile(start, (WORLDS, 1)), far, 1)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(log))
    metrics = sim.episode_metrics(log, chain)
    print("far-goal summary:", sim.summarize(metrics))
    assert not metrics["success"].any()
    assert np.all(metrics["final_position_error"] > 1.5)
    assert metrics["joint_limit_violation"].max() < 0.01


def test_finite_difference_feedback_and_top_paths(controller, plant, start, reach_goals):
    # A second, small compile (2 worlds, 5 steps): the optional paths of the loop, MJX vs C.
    config = sim.LoopConfig(num_steps=5, acceleration_estimate="finite_difference", log_top_paths=True)
    small = sim.make_closed_loop(controller, plant, config)
    keys = jax.random.split(jax.random.key(3), 2)
    log = small.run(np.tile(start, (2, 1)), sim.stack_goals(reach_goals[:2]), keys)
    top, horizon = controller.config.num_top_paths, controller.config.horizon
    assert log.top_ee_paths.shape == (2, 5, top, horizon, 3)
    log_c = sim.make_closed_loop(controller, sim.MujocoPlant(plant), config).run(start[None], reach_goals[:1], [keys[0]])
    assert log_c.top_ee_paths.shape == (1, 5, top, horizon, 3)
    np.testing.assert_allclose(log_c.joint_positions[0], log.joint_positions[0], atol=1e-4)
    np.testing.assert_allclose(log_c.top_ee_paths[0], log.top_ee_paths[0], atol=1e-3)


def test_closed_loop_rejects_bad_input(robot, loop, start, reach_goals):
    with pytest.raises(ValueError, match=r"\[worlds, dof\]"):
        loop.run(np.tile(start[:6], (WORLDS, 1)), reach_goals, KEYS)
    with pytest.raises(ValueError, match="3 task parameters for 4"):
        loop.run(np.tile(start, (WORLDS, 1)), reach_goals[:3], KEYS)
    with pytest.raises(ValueError, match="2 keys for 4"):
        loop.run(np.tile(start, (WORLDS, 1)), reach_goals, KEYS[:2])
    with pytest.raises(ValueError, match="joint limits"):
        loop.run(np.tile(start + np.array([0, 0, 0, 2.0, 0, 0, 0]), (WORLDS, 1)), reach_goals, KEYS)
    with pytest.raises(ValueError, match="control_dt"):
        sim.make_closed_loop(loop.controller, sim.make_plant(robot, 0.04))


# --- metrics on synthetic arrays --------------------------------------------------------------


def test_time_to_reach_needs_the_hold():
    dt = 0.02  # hold 0.2 s = 10 intervals = 11 samples
    inside, outside = 0.005, 0.05
    pos = np.full((4, 40), outside)
    ang = np.zeros((4, 40))
    pos[0, 10:] = inside  # reached at sample 10 -> t = 11 dt, held to the end
    pos[1, 10:] = inside
    pos[1, 15] = outside  # broken at 15 -> first full hold starts at 16
    pos[2, 30:] = inside  # only 10 samples before the end (< 11): never held
    pos[3, 29:] = inside  # exactly 11 samples: counts
    expected = np.array([11 * dt, 17 * dt, np.inf, 30 * dt])
    np.testing.assert_allclose(sim.time_to_reach(pos, ang, dt), expected)
    ang[0, 12] = 0.06  # orientation outside also breaks the hold
    np.testing.assert_allclose(sim.time_to_reach(pos[:1], ang[:1], dt), [14 * dt])
    nan = pos[:1].copy()
    nan[0, 20] = np.nan  # NaN counts as outside
    np.testing.assert_allclose(sim.time_to_reach(nan, np.zeros_like(nan), dt), [22 * dt])
    assert sim.time_to_reach(pos[:, :5], ang[:, :5], dt).tolist() == [np.inf] * 4


def test_violations_jerk_and_tracking_by_hand():
    q = np.zeros((2, 3, 2))
    q[0, 1] = [1.2, -0.5]  # joint 0 above its upper 1.0 by 0.2
    q[1, 2] = [0.0, -1.35]  # joint 1 below its lower -1.0 by 0.35
    np.testing.assert_allclose(sim.limit_violation(q, [-1.0, -1.0], [1.0, 1.0]), [0.2, 0.35])
    np.testing.assert_allclose(sim.velocity_violation(q, [2.0, 1.3]), [0.0, 0.05])
    dt = 0.1
    t = np.arange(6)[:, None] * dt
    cubic = np.concatenate([t**3, 2 * t**2], -1)[None]  # jerk 6 and 0
    np.testing.assert_allclose(sim.finite_difference_jerk(cubic, dt), np.broadcast_to([6.0, 0.0], (1, 3, 2)), atol=1e-9)


def synthetic_log(chain, steps=20):
    """Two worlds: world 0 sits on its goal; world 1 is 0.1 m off and has contacts and a jump."""
    dof = chain.dof
    q = np.tile(np.asarray(READY, np.float64), (2, steps, 1))
    q[1, 10:, 0] += 0.05  # a 0.05 rad step: commanded stays, so tracking error 0.05
    position, rotation = (np.asarray(x) for x in storm_jax.link_pose(chain, np.asarray(READY, np.float32)))
    ee_positions = np.tile(position, (2, steps, 1))
    ee_positions[1] += [0.1, 0.0, 0.0]
    ee_rotations = np.tile(rotation, (2, steps, 1, 1))
    quaternion = np.asarray(matrix_to_quaternion(rotation))
    penetration = np.zeros((2, steps))
    penetration[1, 3:6] = [0.001, 0.004, 0.002]
    return sim.EpisodeLog(
        joint_positions=q, joint_velocities=np.zeros((2, steps, dof)),
        commanded_positions=np.tile(np.asarray(READY), (2, steps, 1)),
        commanded_velocities=np.zeros((2, steps, dof)), commanded_accelerations=np.zeros((2, steps, dof)),
        ee_positions=ee_positions, ee_rotations=ee_rotations, torques=np.zeros((2, steps, dof)),
        self_penetration=penetration, scene_penetration=np.zeros((2, steps)),
        num_contacts=(penetration > 0).astype(int), cost=np.zeros((2, steps)),
        start_positions=np.tile(READY, (2, 1)), control_dt=0.02,
        task_log=dict(goal_position=np.tile(position, (2, steps, 1)), goal_quaternion=np.tile(quaternion, (2, steps, 1))))


def test_episode_metrics_and_summary_on_a_synthetic_log(chain):
    metrics = sim.episode_metrics(synthetic_log(chain), chain)
    np.testing.assert_allclose(metrics["final_position_error"], [0.0, 0.1], atol=1e-6)
    np.testing.assert_allclose(metrics["final_orientation_error"], [0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(metrics["time_to_reach"], [0.02, np.inf])
    assert metrics["success"].tolist() == [True, False]
    np.testing.assert_allclose(metrics["max_self_penetration"], [0.0, 0.004])
    assert metrics["contact_steps"].tolist() == [0, 3] and metrics["self_contact_steps"].tolist() == [0, 3]
    np.testing.assert_allclose(metrics["tracking_error_max"], [0.0, 0.05], atol=1e-12)
    np.testing.assert_allclose(metrics["tracking_error_rms"], [0.0, 0.05 * np.sqrt(10 / (20 * 7))], rtol=1e-9)
    # the step gives third differences 0.05, -0.1, 0.05 (over dt^3) at three rows of joint 0
    jerk = 0.05 / 0.02**3
    np.testing.assert_allclose(metrics["jerk_max"], [0.0, 2 * jerk], rtol=1e-9)
    np.testing.assert_allclose(metrics["jerk_rms"], [0.0, jerk * np.sqrt(6 / (17 * 7))], rtol=1e-9)
    assert metrics["joint_limit_violation"].tolist() == [0.0, 0.0]
    summary = sim.summarize(metrics)
    assert summary["success_rate"] == 0.5 and summary["median_time_to_reach"] == pytest.approx(0.02)
    assert summary["median_final_position_error"] == pytest.approx(0.05, abs=1e-6)
    assert summary["max_self_penetration"] == pytest.approx(0.004)


@pytest.mark.slow  # an end-to-end run: the slow tier (.ci/run's third step, pytest -m slow)
def test_closed_loop_never_penetrates_an_obstacle_between_start_and_goal(robot, chain, start):
    """Two blocks on the table between the start and the goals (the experiments/obstacles.py
    scene). Without a collision cost the controller's own plan runs through them (the control
    case, run on the kinematic model to save an MJX compile: 3 of 4 plans pass 3.1-5.1 cm inside a
    block; on MJX the same controller penetrates 4.3-7.8 mm, the plant's contact pushing back); with WorldCollisionCost on the scene's own world the
    MJX closed loop never touches them and still gets most of the way. Run at 200 x 30 (the default
    horizon): at 100 x 20 the horizon is 1.3 s, and with the stop cost requiring rest at its end
    one arm in four stayed at the start (0.83 m away; without the stop cost all four reached the
    goals). Measured at 200 x 30, 3 s, 4 goals: no contact, 0.83-0.91 m -> 2-10 mm from the goals
    (2-5 mm at 500 x 30)."""
    from storm_jax.costs.collision import WorldCollisionCost, world_clearance
    from storm_jax.robot.kinematics import forward_kinematics

    scene = sim.SceneConfig(obstacles=World(boxes=(Box(center=(0.45, 0.05, 0.2), half_size=(0.07, 0.07, 0.2)),
                                                   Box(center=(0.62, -0.12, 0.15), half_size=(0.06, 0.06, 0.15)))))
    scene_world = scene.obstacle_world()  # the blocks and the floor, for the cost and for the check
    world = scene_world.arrays()
    start_pose = forward_kinematics(chain, start)
    down = np.asarray(matrix_to_quaternion(start_pose.rotations[chain.end_effector]), np.float64)
    goals = [storm_jax.make_goal(chain, position, down / np.linalg.norm(down))
             for position in ((0.472, -0.428, 0.195), (0.373, -0.362, 0.3), (0.467, -0.372, 0.255), (0.52, -0.362, 0.19))]

    @jax.jit
    def clearance(q):  # [worlds, steps, dof] -> [worlds]: closest approach over the episode
        return world_clearance(robot, world, q).min(-1)


    config = storm_jax.MPCConfig(num_particles=200)

    def task(extra=()):
        return storm_jax.ReachTask(costs=storm_jax.storm_reacher_costs() + extra)

    # Control case: no collision cost, the model as its own plant (the same loop, kinematic plant).
    blind = storm_jax.make_mpc(chain, config, task())
    kinematic = sim.make_kinematic_plant(chain, config.control_dt)
    visited = sim.make_closed_loop(blind, kinematic, sim.LoopConfig(num_steps=STEPS)).run(
        np.repeat(start[None], len(goals), 0), goals, [jax.random.key(i) for i in range(len(goals))])
    assert np.asarray(clearance(jnp.asarray(visited.joint_positions))).min() < -0.005  # the blocks are in the way

    controller = storm_jax.make_mpc(robot, config, task((WorldCollisionCost(world=scene_world),)))
    plant = sim.make_plant(robot, controller.config.control_dt, scene)
    loop = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=STEPS))
    log = loop.run(np.repeat(start[None], len(goals), 0), sim.stack_goals(goals),
                   jax.random.split(jax.random.key(0), len(goals)))
    metrics, closest = sim.episode_metrics(log, chain), np.asarray(clearance(jnp.asarray(log.joint_positions)))
    assert metrics["max_scene_penetration"].max() == 0 and metrics["scene_contact_steps"].max() == 0
    assert closest.min() > 0, closest
    initial = np.linalg.norm(np.asarray(start_pose.positions[chain.end_effector])[None]
                             - np.stack([np.asarray(g.position) for g in goals]), axis=-1)
    final = metrics["final_position_error"]
    assert initial.min() > 0.8 and (initial - final).min() > 0.2, final  # every arm moved towards its goal ...
    assert (final < 0.15).sum() >= 2, final  # ... and most went around the blocks, not stopped in front


@pytest.mark.parametrize("which", ["kinematic", pytest.param("mjx", marks=pytest.mark.slow)])
def test_a_hand_written_loop_over_the_plant_interface_is_the_closed_loop(which, controller, plant, start, reach_goals):
    # The loop of storm_jax.sim's docstring, one world and 10 steps by hand: controller.step +
    # plant.step + plant.observe gives the closed loop's log (vmapped there: float32 noise only).
    steps = 10
    plant = plant if which == "mjx" else sim.make_kinematic_plant(controller.chain, controller.config.control_dt)
    step, observe = jax.jit(plant.step), jax.jit(plant.observe)
    state = plant.reset(start)
    params = controller.init(storm_jax.make_state(start), reach_goals[0], KEYS[0])
    positions, commands = [], []
    for _ in range(steps):
        seen = observe(state)
        measured = storm_jax.JointState(seen.joint_positions, seen.joint_velocities, seen.joint_accelerations)
        command, params, _ = controller.step(measured, params)
        state = step(state, command)
        positions.append(observe(state).joint_positions)
        commands.append(command.joint_positions)
    seen = observe(state)
    assert seen.joint_positions.shape == seen.torques.shape == (7,) and seen.sensors is None
    np.testing.assert_array_equal(seen.command.joint_positions, commands[-1])  # the state keeps the last command
    log = sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=steps)).run(start[None], reach_goals[:1],
                                                                                        [KEYS[0]])
    assert np.abs(log.joint_positions[0, -1] - start).max() > 1e-3  # the arm moved
    np.testing.assert_allclose(np.array(positions), log.joint_positions[0], atol=1e-4)
    np.testing.assert_allclose(np.array(commands), log.commanded_positions[0], atol=1e-4)


def test_perturbed_plant_delays_scales_and_blurs_any_plant(chain):
    # The wrapper alone, on the kinematic plant (the loop tests above run it through the loop).
    plant = sim.make_kinematic_plant(chain, 0.02)
    errors = sim.Perturbations.same(2, velocity_gain=1.1, latency_steps=1, velocity_noise=0.05,
                                    acceleration_estimate="zero")
    perturbed = sim.PerturbedPlant(plant, errors)
    starts = np.stack([READY, READY + 0.1]).astype(np.float32)
    velocity = np.linspace(-0.3, 0.3, 7, dtype=np.float32)
    command = JointState(starts + 0.02 * velocity, np.tile(velocity, (2, 1)), np.ones((2, 7), np.float32))
    states = perturbed.reset_batch(starts, keys=jax.random.split(jax.random.key(1), 2))
    held = perturbed.step_batch(states, command)  # one period late: the start is held
    np.testing.assert_allclose(plant.observe_batch(held.plant).joint_positions, starts, atol=1e-7)
    moved = perturbed.step_batch(held, command)  # now the first command, 10 % fast
    np.testing.assert_allclose(plant.observe_batch(moved.plant).joint_positions, starts + 0.02 * 1.1 * velocity,
                               atol=1e-6)
    seen, true = perturbed.observe_batch(moved), plant.observe_batch(moved.plant)
    blur = np.asarray(seen.joint_velocities - true.joint_velocities)
    assert 0.01 < blur.std() < 0.1 and not np.allclose(blur[0], blur[1])  # noise per world
    np.testing.assert_array_equal(seen.joint_accelerations, 0.0)  # not measured
    np.testing.assert_array_equal(seen.command.joint_velocities, command.joint_velocities)  # logged before the gain
    one = sim.PerturbedPlant(plant, sim.Perturbations.same(1, latency_steps=1))  # the one-world form: a batch of one
    np.testing.assert_allclose(one.observe(one.step(one.reset(READY), JointState(*(x[0] for x in command)))
                                           ).joint_positions, READY, atol=1e-6)


def test_kinematic_plant_executes_the_commanded_velocity_with_its_gain(chain):
    plant = sim.make_kinematic_plant(chain, 0.02, velocity_gain=1.05)
    state = plant.reset(READY)
    velocity = np.linspace(-0.3, 0.3, 7)
    command = JointState(READY + 0.02 * velocity, velocity, np.zeros(7))
    after = plant.step(state, command)
    np.testing.assert_allclose(after.qvel, 1.05 * velocity, rtol=1e-6)
    np.testing.assert_allclose(after.qpos, READY + 0.02 * 1.05 * velocity, atol=1e-6)
    exact = sim.make_kinematic_plant(chain, 0.02).step(state, command)
    np.testing.assert_allclose(exact.qpos, command.joint_positions, atol=1e-6)  # gain 1: the command
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="velocity_gain"):
            sim.make_kinematic_plant(chain, 0.02, velocity_gain=bad)
    with pytest.raises(TypeError, match="KinematicPlant"):
        sim.make_closed_loop(storm_jax.make_mpc(chain, storm_jax.MPCConfig(num_particles=16, horizon=4)), object())


def test_loop_latency_noise_and_unmeasured_acceleration(robot, chain, start):
    controller = storm_jax.make_mpc(chain, storm_jax.MPCConfig(num_particles=32, horizon=8, refine=SAMPLING_ONLY))
    plant = sim.make_kinematic_plant(chain, controller.config.control_dt)
    goal = pose_goal(chain, start + 0.3)
    starts = np.asarray(start, np.float32)[None]

    def run(**changes):
        return sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=6, **changes)).run(starts, [goal], 3)

    plain, late = run(), run(latency_steps=1)
    # one period late: the plant holds the start for the first period, then executes the command
    # issued one step earlier (which itself was planned from the held start)
    np.testing.assert_allclose(late.joint_positions[0, 0], start, atol=1e-6)
    np.testing.assert_allclose(late.joint_velocities[0, 0], 0.0, atol=1e-7)
    np.testing.assert_allclose(late.commanded_positions[0, 1], plain.commanded_positions[0, 0], atol=1e-5)
    # the default controller plans from its commanded velocity (feedback_velocity 0): velocity
    # noise does not reach it; one that plans from the measured velocity sees it
    np.testing.assert_array_equal(run(velocity_noise=0.01).joint_positions, plain.joint_positions)
    measuring = storm_jax.make_mpc(chain, storm_jax.MPCConfig(num_particles=32, horizon=8, feedback_velocity=1.0,
                                                              refine=SAMPLING_ONLY))

    def run_measuring(**changes):
        loop = sim.make_closed_loop(measuring, plant, sim.LoopConfig(num_steps=6, **changes))
        return loop.run(starts, [goal], 3).joint_positions

    noisy = run_measuring(velocity_noise=0.01)
    np.testing.assert_array_equal(noisy, run_measuring(velocity_noise=0.01))  # seeded
    assert np.abs(noisy - run_measuring()).max() > 1e-6  # the controller saw the noise
    blind = run(acceleration_estimate="zero")
    assert np.isfinite(blind.joint_positions).all()
    with pytest.raises(ValueError, match="latency_steps"):
        sim.LoopConfig(latency_steps=-1)
    with pytest.raises(ValueError, match="velocity_noise"):
        sim.LoopConfig(velocity_noise=-0.1)
    # the C MuJoCo plant runs through the same loop, latency included
    c_late = sim.make_closed_loop(controller, sim.MujocoPlant(sim.make_plant(robot, 0.02)),
                                  sim.LoopConfig(num_steps=3, latency_steps=1)).run(starts, [goal], 3)
    np.testing.assert_allclose(c_late.joint_positions[0, 0], start, atol=1e-3)  # held (gravity-compensated)
    np.testing.assert_allclose(c_late.commanded_positions[0, 1], late.commanded_positions[0, 1], atol=1e-4)


def test_per_world_perturbations_equal_the_static_errors_in_one_compiled_loop(chain, start, loop):
    # plans from the measured velocity (feedback_velocity 1), so the velocity noise reaches the plan;
    # 60 x 15 as the module's controller (a 32 x 8 one barely moves the arm in 0.5 s)
    controller = storm_jax.make_mpc(chain, storm_jax.MPCConfig(num_particles=60, horizon=15, feedback_velocity=1.0,
                                                               refine=SAMPLING_ONLY))
    goal = pose_goal(chain, start + 0.3)
    starts = np.asarray(start, np.float32)[None]
    key = jax.random.key(5)
    cases = [(1.0, {}), (1.05, {}), (1.0, {"latency_steps": 2}), (1.0, {"latency_steps": 1}),
             (1.0, {"velocity_noise": 0.02}), (0.9, {"acceleration_estimate": "zero", "latency_steps": 1}),
             (1.0, {"acceleration_estimate": "finite_difference"})]
    static = []
    for gain, changes in cases:  # each error the static way: its own plant / LoopConfig, its own compile
        plant = sim.make_kinematic_plant(chain, controller.config.control_dt, velocity_gain=gain)
        static.append(sim.make_closed_loop(controller, plant, sim.LoopConfig(num_steps=25, **changes)).run(
            starts, [goal], [key]))
    batched_loop = sim.make_closed_loop(controller, sim.make_kinematic_plant(chain, controller.config.control_dt),
                                        sim.LoopConfig(num_steps=25))
    settings = [dict(changes, velocity_gain=gain) for gain, changes in cases]
    batched = batched_loop.run(np.repeat(starts, len(cases), 0), [goal] * len(cases), [key] * len(cases),
                               perturbations=settings)
    # float32 in a batch of 7 vs one world: summation orders differ (accelerations are the noisiest)
    tolerance = dict(joint_positions=2e-5, commanded_positions=2e-5, joint_velocities=2e-4, commanded_accelerations=2e-3)
    for world, single in enumerate(static):
        for field, atol in tolerance.items():
            np.testing.assert_allclose(getattr(batched, field)[world], getattr(single, field)[0], atol=atol,
                                       err_msg=f"{cases[world]}: {field}")
    moved = np.abs(static[0].joint_positions[0, -1] - start).max()
    # the cases differ (each error changes the run; on a kinematic plant the finite difference of the
    # velocities is the commanded acceleration, so that case only has to agree)
    for world in range(1, len(cases) - 1):
        assert np.abs(static[world].joint_positions - static[0].joint_positions).max() > 0.01 * moved, cases[world]
    # other values with the same largest latency and noise: the same compiled loop
    batched_loop.run(np.repeat(starts, len(cases), 0), [goal] * len(cases), [key] * len(cases),
                     perturbations=[dict(s, velocity_gain=1.02) for s in settings])
    assert batched_loop.simulate._cache_size() == 1
    with pytest.raises(ValueError, match="unknown field"):
        batched_loop.run(starts, [goal], [key], perturbations={"gain": 1.1})
    with pytest.raises(ValueError, match="latency_steps"):
        batched_loop.run(starts, [goal], [key], perturbations={"latency_steps": -1})
    with pytest.raises(ValueError, match="velocity_gain must be"):
        batched_loop.run(starts, [goal], [key], perturbations={"velocity_gain": 0.0})
    with pytest.raises(ValueError, match="2 perturbation settings for 1 worlds"):
        batched_loop.run(starts, [goal], [key], perturbations=[{}, {}])
    with pytest.raises(ValueError, match="velocity_gain needs a KinematicPlant"):  # MJX: its own execution errors
        loop.perturbations({"velocity_gain": 1.05}, 1)


def test_ur5e_plant_tracks_a_sinusoid_from_its_collision_free_start():
    """The second shipped arm runs on the same plant code: its scene has its six joints, the URDF's
    torque limits and robot.json's gains; from its start it tracks a smooth joint trajectory (C
    MuJoCo, the same physics as MJX, see test_mjx_plant_matches_mujoco_open_loop) without contact."""
    robot = load_robot("ur5e")
    plant = sim.make_plant(robot, 0.02)
    assert plant.model.nu == plant.dof == robot.dof == 6
    assert (tuple(plant.stiffness), tuple(plant.damping)) == (robot.stiffness, robot.damping)
    np.testing.assert_allclose(plant.torque_limits, [150, 150, 150, 28, 28, 28])
    start = robot.configuration("start").astype(np.float64)
    commands = sinusoid(np.append(start, 0.0), 50)  # 1 s; the helper's seventh joint is dropped
    commands = JointState(*(x[:, :6] for x in commands))
    positions, contacts = run_mujoco_commands(plant, start, commands)
    # measured: max error 4.3e-4 rad (wrist 2); the Panda's bound in test_plant_tracks_a_joint_sinusoid
    assert np.abs(positions - commands.joint_positions).max() < 5e-3
    assert contacts.num_contacts.max() == 0
def test_run_episodes_reports_the_compile_then_a_bar(robot, chain, start, capsys):
    """(That the episodes do not depend on the chunking: tests/test_experiments.py, on the demo.)"""
    from storm_jax.sim.episodes import run_episodes

    controller = storm_jax.make_mpc(chain, storm_jax.MPCConfig(num_particles=16, horizon=4, iterations=1, refine=SAMPLING_ONLY))
    loop = sim.make_closed_loop(controller, sim.make_kinematic_plant(chain, controller.config.control_dt),
                                sim.LoopConfig(num_steps=3))
    goals = list(storm_jax.sample_goal_set(robot, "local", 3, 5, start).goals)
    starts = np.repeat(np.asarray(start)[None], 3, 0)
    log = run_episodes(loop, starts, goals, 7, chunk_size=2, progress=True)
    report = capsys.readouterr().err
    assert "compiling the closed loop (2 worlds x 3 steps) and running its first chunk ..." in report
    assert "running its first chunk: " in report and "3/3" in report  # the end line, then the full bar
    assert log.joint_positions.shape == (3, 3, 7)
    run_episodes(loop, starts, goals, 7, chunk_size=2, progress=True)  # compiled already: says so
    assert "compiling" not in capsys.readouterr().err
