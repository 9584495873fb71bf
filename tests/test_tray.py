"""The ball-on-tray task (storm_jax/tasks/tray.py) and its scene: the model against a numpy loop,
the scene against MuJoCo's own kinematics, the observer against the plant, and the script end to end."""

import importlib.util
import json
import sys
from pathlib import Path

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import storm_jax as sj
from storm_jax import sim
from storm_jax.tasks.tray import (GRAVITY, ROLLING, BallOnTrayCost, Tray, TrayTask, ball_observer, tray_params,
                                  tray_schedule)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def panda():
    return sj.load_robot("franka_panda")


@pytest.fixture(scope="module")
def tray_plant(panda):
    return sim.make_plant(panda, 0.02, sim.SceneConfig(tray=Tray()))


def _rollout(chain, rotations, dt):
    horizon = len(dt)
    zeros = jnp.zeros((horizon, chain.dof), jnp.float32)
    return sj.Rollout(zeros, zeros, zeros, jnp.asarray(dt, jnp.float32), jnp.zeros((horizon, 3), jnp.float32),
                      jnp.asarray(rotations, jnp.float32), jnp.zeros((horizon, 6, chain.dof), jnp.float32),
                      jnp.zeros((horizon, chain.num_links, 3), jnp.float32),
                      jnp.zeros((horizon, chain.num_links, 3, 3), jnp.float32), jnp.zeros(chain.dof, jnp.float32))


def test_ball_cost_matches_a_numpy_loop(panda):
    """Rolling the ball forward under a tilting tray: the cost's cumulative sums vs a plain Euler loop."""
    chain = panda.chain
    tray = Tray()
    rng = np.random.default_rng(4)
    horizon = 12
    dt = np.linspace(0.02, 0.1, horizon)
    # hand pointing down, tilted by up to 4 degrees, differently at each step
    rotations = np.stack([(Rotation.from_rotvec(rng.normal(size=3) * 0.04) * Rotation.from_euler("x", np.pi)).as_matrix()
                          for _ in range(horizon)])
    term = BallOnTrayCost(tray=tray, prediction_time=0.5)
    params = tray_params(chain, [0.4, 0.0, 0.4], [0, 1, 0, 0], tray, ball_position=[0.03, -0.02], ball_velocity=[0.1, 0.05])
    got = np.asarray(term(_rollout(chain, rotations, dt), params, None, chain))
    position, velocity = np.array([0.03, -0.02]), np.array([0.1, 0.05])
    usable = np.asarray(tray.half_size) - tray.ball_radius
    elapsed, expected = 0.0, []
    for h in range(horizon):
        tray_rotation = rotations[h] @ np.diag([1.0, -1.0, -1.0])
        gravity = tray_rotation.T @ np.array([0.0, 0.0, -GRAVITY])
        velocity = velocity + dt[h] * ROLLING * gravity[:2]
        position = position + dt[h] * velocity
        elapsed += dt[h]
        cost = term.centre_weight * np.linalg.norm(position) + term.velocity_weight * np.linalg.norm(velocity)
        cost += term.edge_weight * max(np.max(np.abs(position) / usable) - term.edge_fraction, 0.0)
        expected.append(cost if elapsed <= term.prediction_time + 1e-6 else 0.0)
    np.testing.assert_allclose(got, expected, rtol=2e-4, atol=1e-4)
    assert got[0] > 0 and got[-1] == 0.0  # past prediction_time nothing counts


def test_the_default_ball_model_lags_the_tray_acceleration(panda):
    """tray_acceleration=True (the default; False: the paper's model): (5/7) (g_t - a_t), a_t the tray centre's acceleration in the tray
    plane; from rest (no velocity-product term) it is the centre's FK second derivative along q'',
    here by central differences of link_pose (an oracle independent of the Jacobian)."""
    chain, tray = panda.chain, Tray()
    rng = np.random.default_rng(7)
    start = panda.configuration("start")
    q = np.stack([start + rng.normal(scale=0.1, size=chain.dof) for _ in range(4)]).astype(np.float32)
    qdd = rng.normal(scale=2.0, size=(4, chain.dof)).astype(np.float32)
    positions, rotations, jacobians = [], [], []
    for row in q:
        position, rotation = sj.link_pose(chain, row)
        positions.append(np.asarray(position)), rotations.append(np.asarray(rotation))
        jacobians.append(np.asarray(sj.jacobian(chain, row)))
    zeros = jnp.zeros((4, chain.dof), jnp.float32)
    rollout = sj.Rollout(jnp.asarray(q), zeros, jnp.asarray(qdd), jnp.full(4, 0.02), jnp.asarray(np.stack(positions)),
                         jnp.asarray(np.stack(rotations)), jnp.asarray(np.stack(jacobians)),
                         jnp.zeros((4, chain.num_links, 3)), jnp.zeros((4, chain.num_links, 3, 3)), zeros[0])
    paper = np.asarray(BallOnTrayCost(tray=tray, tray_acceleration=False).ball_accelerations(rollout))
    lagging = np.asarray(BallOnTrayCost(tray=tray).ball_accelerations(rollout))  # the default

    def centre(joints):
        position, rotation = sj.link_pose(chain, np.asarray(joints, np.float32))
        return np.asarray(tray.pose(np.asarray(position, np.float64), np.asarray(rotation, np.float64))[0])

    step = 1e-2
    for k in range(4):
        # d/ds centre(q + s qdd) at s = 0 is J_c qdd, the centre's acceleration from rest
        acceleration = (centre(q[k] + step * qdd[k]) - centre(q[k] - step * qdd[k])) / (2 * step)
        tray_rotation = rotations[k] @ np.diag([1.0, -1.0, -1.0])
        in_plane = tray_rotation.T @ acceleration
        np.testing.assert_allclose(paper[k] - lagging[k], ROLLING * in_plane[:2], rtol=2e-2, atol=2e-3)
    assert np.abs(paper - lagging).max() > 0.1  # the accelerations matter at these rates


def test_a_level_tray_predicts_a_ball_at_rest(panda):
    chain = panda.chain
    level = np.tile(Rotation.from_euler("x", np.pi).as_matrix(), (6, 1, 1))
    params = tray_params(chain, [0.4, 0.0, 0.4], [0, 1, 0, 0])
    term = BallOnTrayCost(velocity_weight=0.0, edge_weight=0.0)
    cost = np.asarray(term(_rollout(chain, level, np.full(6, 0.05)), params, None, chain))
    np.testing.assert_allclose(cost, term.centre_weight * np.linalg.norm(Tray().ball_start), rtol=1e-4)


def test_scene_puts_the_ball_on_the_tray(panda, tray_plant):
    tray = tray_plant.scene.tray
    start = panda.configuration("start")
    data = sim.reset_mujoco(tray_plant, start)
    assert tray_plant.dof == 7 and tray_plant.model.nq == 14 and tray_plant.joint_names == panda.chain.joint_names
    # MuJoCo's tray body frame is ours (from FK and Tray.pose)
    link_position, link_rotation = sj.link_pose(panda.chain, start)
    centre, rotation = tray.pose(link_position, link_rotation)
    np.testing.assert_allclose(data.xpos[tray_plant.tray_body], centre, atol=1e-5)
    np.testing.assert_allclose(data.xmat[tray_plant.tray_body].reshape(3, 3), rotation, atol=1e-5)
    ball = np.asarray(rotation).T @ (data.qpos[-7:-4] - np.asarray(centre))
    np.testing.assert_allclose(ball, [*tray.ball_start, tray.ball_radius], atol=1e-5)
    # the tray and the ball are not robot geoms: ball-tray contact is neither self nor scene contact
    ball_geom = mujoco.mj_name2id(tray_plant.model, mujoco.mjtObj.mjOBJ_GEOM, "ball")
    plate = mujoco.mj_name2id(tray_plant.model, mujoco.mjtObj.mjOBJ_GEOM, "tray_plate")
    assert not tray_plant.robot_geoms[ball_geom] and not tray_plant.robot_geoms[plate]
    for _ in range(50):  # 0.1 s holding the start (impedance + gravity): the ball stays on the plate
        data.ctrl[:] = tray_plant.stiffness * start + data.qfrc_bias[:7]
        mujoco.mj_step(tray_plant.model, data)
    assert data.ncon >= 1
    rotation = data.xmat[tray_plant.tray_body].reshape(3, 3)
    ball = rotation.T @ (data.qpos[-7:-4] - data.xpos[tray_plant.tray_body])
    assert abs(ball[2] - tray.ball_radius) < 2e-3 and np.linalg.norm(ball[:2] - tray.ball_start) < 0.01
    with pytest.raises(ValueError, match="MujocoPlant does not run tray scenes"):
        sim.MujocoPlant(tray_plant)


def test_observer_reads_the_ball_in_the_tray_frame(panda, tray_plant):
    chain, tray = panda.chain, tray_plant.scene.tray
    start = panda.configuration("start")
    data = sim.reset_mujoco(tray_plant, start)
    observation = sim.ball_observation(tray_plant, data.qpos.astype(np.float32), data.qvel.astype(np.float32))
    params = tray_params(chain, [0.4, 0.0, 0.4], [0, 1, 0, 0], tray, ball_position=[0.0, 0.0])
    seen = ball_observer(chain, tray)(0, sj.make_state(start), params, observation)
    np.testing.assert_allclose(seen.ball_position, tray.ball_start, atol=1e-5)
    np.testing.assert_allclose(seen.ball_velocity, 0.0, atol=1e-5)
    assert float(seen.ball_height) == pytest.approx(tray.ball_radius, abs=1e-5)
    with pytest.raises(ValueError, match="observes the ball"):
        ball_observer(chain, tray)(0, sj.make_state(start), params, None)
    with pytest.raises(ValueError, match="position_noise"):
        ball_observer(chain, tray, position_noise=-1.0)


def test_task_checks(panda):
    chain = panda.chain
    params = tray_params(chain, [0.4, 0.0, 0.4], [0, 1, 0, 0])
    task = TrayTask()
    with pytest.raises(ValueError, match="ball_position"):
        task.check_params(chain, params.replace(ball_position=np.zeros(3, np.float32)))
    with pytest.raises(ValueError, match="NaN"):
        task.check_params(chain, params.replace(ball_velocity=np.array([np.nan, 0], np.float32)))
    with pytest.raises(TypeError, match="TrayParams"):
        task.check_params(chain, sj.make_goal(chain, [0.4, 0.0, 0.4]))
    with pytest.raises(ValueError, match="different Tray"):
        TrayTask(tray=Tray(offset=0.1), costs=(BallOnTrayCost(tray=Tray()),))
    with pytest.raises(ValueError, match="ball_start"):
        Tray(ball_start=(0.2, 0.0))
    with pytest.raises(TypeError, match="SceneConfig.tray"):
        sim.SceneConfig(tray="tray")
    schedule = tray_schedule(chain, Tray(), [[0.4, 0.0, 0.3], [0.5, 0.1, 0.3]], [0, 1, 0, 0], 3)
    hand = schedule.goal.position  # the hand's target: the Goal the tray's params are composed of
    assert hand.shape == (6, 3) and np.allclose(hand[3] - hand[0], [0.1, 0.1, 0])


@pytest.mark.slow  # an end-to-end run: the slow tier (.ci/run's third step, pytest -m slow)
def test_tray_script_end_to_end(tmp_path):
    """The experiment at tiny size, in-process: the four settings through one compiled MJX loop."""
    spec = importlib.util.spec_from_file_location("tray_experiment", ROOT / "experiments" / "tray.py")
    sys.path.insert(0, str(ROOT / "experiments"))
    try:
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        assert module.main(["--episodes", "1", "--targets", "1", "--dwell", "0.3", "--particles", "16", "--horizon",
                            "6", "--iterations", "1", "--refine-steps", "0", "--rerun", "--output", str(tmp_path)]) == 0
    finally:
        sys.path.remove(str(ROOT / "experiments"))
    results = json.loads((tmp_path / "results.json").read_text())
    assert [row["setting"] for row in results["rows"]] == ["ball term (TrayTask)", "ball term, position weight 100",
                                                           "ball term, position weight 1000", "ball term off"]
    for row in results["rows"]:
        # 0.3 s from rest: the ball is still on the tray, near where it started (4 cm off the centre)
        assert row["fell_off"] == 0 and 0 < row["median_ball_distance_cm"] < 8
        assert len(row["per_episode_max_once_centred_cm"]) == 1 and 0 <= row["episodes_within_2cm_once_centred"] <= 1
    assert results["config"]["mpc"]["refine"]["steps"] == 0
    ball_term = [term for term in results["config"]["task"]["costs"] if "tray_acceleration" in term]
    assert len(ball_term) == 1 and ball_term[0]["tray_acceleration"] is True  # the default model
    assert (tmp_path / "ball.png").stat().st_size > 1000 and (tmp_path / "episodes.rrd").stat().st_size > 1000
