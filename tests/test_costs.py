"""Tests for storm_jax.costs: every built-in term against a float64 numpy re-implementation.

Rollouts are built by hand (a `Rollout` NamedTuple of chosen arrays); where a term needs
kinematics, the ee poses / Jacobians come from storm_jax's FK (tested in test_robot.py) and the
oracle reads the very same arrays, so only the cost arithmetic is under test here.

The costs run in float32 and several add 1e-12 under a square root (so a zero distance costs
weight * 1e-6, not 0). Tolerances: rtol 1e-5 on costs of O(1..100); "zero" means below
weight * 1e-5; the manipulability score (a sqrt of a 6x6 determinant) is compared with atol 1e-4
at normal and 1e-3 at near-singular configurations (sqrt amplifies the det's float32 error).
"""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import storm_jax
from storm_jax import (
    BUILTIN_COSTS,
    CostTerm,
    EndEffectorVelocityCost,
    Goal,
    GoalPoseCost,
    JointBoundsCost,
    ManipulabilityCost,
    MPCConfig,
    PostureCost,
    Rollout,
    SmoothnessCost,
    StopCost,
    costs_from_dict,
    dt_schedule,
    make_goal,
    make_mpc,
    make_state,
    storm_reacher_costs,
)
from storm_jax.costs import evaluate_terms

RTOL = 1e-5


@pytest.fixture(scope="module")
def panda():
    return storm_jax.load_robot("franka_panda").chain


@pytest.fixture(scope="module")
def planar():
    return storm_jax.load_robot("planar_arm").chain


@pytest.fixture(scope="module")
def point():
    return storm_jax.load_robot("point_robot").chain


def make_rollout(horizon=5, dof=7, links=2, **fields):
    """A Rollout of zeros (identity rotations, dt 0.02) with the given fields replaced."""
    base = dict(
        joint_positions=np.zeros((horizon, dof)),
        joint_velocities=np.zeros((horizon, dof)),
        joint_accelerations=np.zeros((horizon, dof)),
        dt=np.full(horizon, 0.02),
        ee_positions=np.zeros((horizon, 3)),
        ee_rotations=np.tile(np.eye(3), (horizon, 1, 1)),
        ee_jacobians=np.zeros((horizon, 6, dof)),
        link_positions=np.zeros((horizon, links, 3)),
        link_rotations=np.tile(np.eye(3), (horizon, links, 1, 1)),
        start_accelerations=np.zeros(dof),
    )
    base.update(fields)
    return Rollout(**{k: jnp.asarray(v, jnp.float32) for k, v in base.items()})


@jax.jit
def _kinematics(chain, q):
    """FK poses and ee Jacobians of joint positions [H, dof] (jitted: faster than op-by-op here)."""
    poses = jax.vmap(lambda x: storm_jax.forward_kinematics(chain, x))(q)
    return poses, jax.vmap(lambda x: storm_jax.jacobian(chain, x))(q)


def kinematic_rollout(chain, q, qd=None, qdd=None, dt=None, start_accelerations=None):
    """A Rollout for joint positions [H, dof], ee poses and Jacobians from storm_jax's FK."""
    q = jnp.asarray(q, jnp.float32)
    horizon = q.shape[0]
    poses, jac = _kinematics(chain, q)
    zeros = np.zeros((horizon, chain.dof))
    return make_rollout(
        horizon, chain.dof, chain.num_links,
        joint_positions=q, joint_velocities=zeros if qd is None else qd,
        joint_accelerations=zeros if qdd is None else qdd,
        dt=np.full(horizon, 0.02) if dt is None else dt,
        ee_positions=poses.positions[:, chain.end_effector], ee_rotations=poses.rotations[:, chain.end_effector],
        ee_jacobians=jac, link_positions=poses.positions, link_rotations=poses.rotations,
        start_accelerations=np.zeros(chain.dof) if start_accelerations is None else start_accelerations,
    )


def make_test_goal(position, rotation, posture):
    """A Goal from a scipy Rotation (our quaternion order is w, x, y, z)."""
    x, y, z, w = rotation.as_quat()
    return Goal(position=jnp.asarray(position, jnp.float32), quaternion=jnp.asarray([w, x, y, z], jnp.float32),
                posture=jnp.asarray(posture, jnp.float32))


GOAL_ROTATION = Rotation.from_euler("xyz", [0.7, -0.4, 1.1])  # a rotated goal: its frame matters
GOAL_POSITION = np.array([0.4, -0.2, 0.5])

# --------------------------------------------------------------------------
# GoalPoseCost
# --------------------------------------------------------------------------


def test_goal_pose_zero_at_goal():
    goal = make_test_goal(GOAL_POSITION, GOAL_ROTATION, np.zeros(7))
    for error in ("storm", "geodesic"):
        term = GoalPoseCost(orientation_error=error)
        rollout = make_rollout(ee_positions=np.tile(GOAL_POSITION, (5, 1)),
                               ee_rotations=np.tile(GOAL_ROTATION.as_matrix(), (5, 1, 1)))
        cost = np.asarray(term(rollout, goal, None, None))
        assert cost.shape == (5,)
        # sqrt(1e-12) * 100 = 1e-4 from the epsilon; the orientation part is float32 round-off
        # (geodesic: the angle of R^T R = I + O(1e-7) is ~ sqrt of that, so up to ~1e-3 rad)
        assert np.all(cost < 100 * 1e-5 + 15 * (1e-3 if error == "geodesic" else 1e-5)), cost


def test_goal_pose_position_part_default_axis_weights():
    rng = np.random.default_rng(0)
    goal = make_test_goal(GOAL_POSITION, GOAL_ROTATION, np.zeros(7))
    positions = GOAL_POSITION + rng.normal(0, 0.3, (6, 3))
    rollout = make_rollout(6, ee_positions=positions, ee_rotations=np.tile(GOAL_ROTATION.as_matrix(), (6, 1, 1)))
    term = GoalPoseCost(position_weight=100.0, orientation_weight=0.0, weight=2.0)
    expected = 2.0 * 100.0 * np.linalg.norm(positions - GOAL_POSITION, axis=-1)
    np.testing.assert_allclose(term(rollout, goal, None, None), expected, rtol=RTOL)


def test_goal_pose_axis_weights_are_in_the_goal_frame():
    goal = make_test_goal(GOAL_POSITION, GOAL_ROTATION, np.zeros(7))
    r_goal = GOAL_ROTATION.as_matrix()
    term = GoalPoseCost(position_weight=10.0, orientation_weight=0.0, position_axis_weights=(1.0, 1.0, 0.0))
    steps = np.array([-0.3, 0.1, 0.5])
    # along the goal frame's z (world direction R_g[:, 2]): free
    along_z = GOAL_POSITION + steps[:, None] * r_goal[:, 2]
    cost_z = np.asarray(term(make_rollout(3, ee_positions=along_z), goal, None, None))
    assert np.all(cost_z < 10 * 1e-5), cost_z
    # along world z (not the goal's z): costs, since the goal frame is rotated
    along_world_z = GOAL_POSITION + steps[:, None] * np.array([0.0, 0.0, 1.0])
    cost_world = np.asarray(term(make_rollout(3, ee_positions=along_world_z), goal, None, None))
    local = (along_world_z - GOAL_POSITION) @ r_goal  # rows: R_g^T (p - p_g)
    np.testing.assert_allclose(cost_world, 10 * np.linalg.norm(local[:, :2], axis=-1), rtol=RTOL)
    assert np.all(cost_world > 0.1)
    # along the goal's x: full cost
    along_x = GOAL_POSITION + steps[:, None] * r_goal[:, 0]
    np.testing.assert_allclose(term(make_rollout(3, ee_positions=along_x), goal, None, None), 10 * np.abs(steps), rtol=1e-4)
    # general weights vs numpy: || diag(w) R_g^T (p - p_g) ||
    rng = np.random.default_rng(1)
    positions = GOAL_POSITION + rng.normal(0, 0.3, (5, 3))
    weights = (0.5, 2.0, 0.25)
    term = GoalPoseCost(position_weight=7.0, orientation_weight=0.0, position_axis_weights=weights)
    local = (r_goal.T @ (positions - GOAL_POSITION).T).T * np.asarray(weights)
    np.testing.assert_allclose(term(make_rollout(ee_positions=positions), goal, None, None),
                               7.0 * np.linalg.norm(local, axis=-1), rtol=RTOL)


def test_goal_pose_storm_orientation():
    goal = make_test_goal(GOAL_POSITION, GOAL_ROTATION, np.zeros(7))
    rotations = Rotation.random(6, random_state=2).as_matrix()
    rollout = make_rollout(6, ee_positions=np.tile(GOAL_POSITION, (6, 1)), ee_rotations=rotations)
    term = GoalPoseCost(position_weight=0.0, orientation_weight=15.0)
    r_goal = GOAL_ROTATION.as_matrix()
    expected = []
    for r in rotations:
        diff = np.eye(3) - r_goal.T @ r
        row_norms = np.array([np.sqrt((row**2).sum()) for row in diff])
        expected.append(15.0 * np.sqrt((row_norms**2).sum()))
    np.testing.assert_allclose(term(rollout, goal, None, None), expected, rtol=1e-4)


@pytest.mark.parametrize("angle", [0.3, 1.2, 3.0])
def test_goal_pose_geodesic_orientation(angle):
    goal = make_test_goal(GOAL_POSITION, GOAL_ROTATION, np.zeros(7))
    axes = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, -2.0, 0.5]])
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    rotations = np.stack([(GOAL_ROTATION * Rotation.from_rotvec(angle * a)).as_matrix() for a in axes])
    rollout = make_rollout(4, ee_positions=np.tile(GOAL_POSITION, (4, 1)), ee_rotations=rotations)
    term = GoalPoseCost(position_weight=0.0, orientation_weight=15.0, orientation_error="geodesic")
    np.testing.assert_allclose(term(rollout, goal, None, None), 15.0 * angle, rtol=1e-4)
    # and the two parts add
    both = GoalPoseCost(position_weight=100.0, orientation_weight=15.0, orientation_error="geodesic")
    shifted = rollout._replace(ee_positions=rollout.ee_positions + jnp.array([0.0, 0.03, 0.04]))
    np.testing.assert_allclose(both(shifted, goal, None, None), 100.0 * 0.05 + 15.0 * angle, rtol=1e-4)


def test_goal_pose_invalid_orientation_error():
    with pytest.raises(ValueError, match="orientation_error"):
        GoalPoseCost(orientation_error="quaternion")


# --------------------------------------------------------------------------
# StopCost (eq. 9)
# --------------------------------------------------------------------------


def np_stop(qd, dt, a_max, weight):
    horizon = qd.shape[0]
    cost = np.zeros(horizon)
    for h in range(horizon):
        # row h is the state after step h: the time left to the end of the horizon is the
        # duration of the steps after it (0 for the last row, which must be at rest)
        limit = a_max * dt[h + 1:].sum()
        excess = np.maximum(np.abs(qd[h]) - limit, 0.0)
        cost[h] = weight * np.linalg.norm(excess) if np.any(excess > 0) else 0.0
    return cost


def test_stop_cost_matches_eq9():
    dt = dt_schedule(30, 0.02, 0.2).astype(np.float64)
    rng = np.random.default_rng(3)
    qd = rng.uniform(-3, 3, (30, 7))
    rollout = make_rollout(30, joint_velocities=qd, dt=dt)
    term = StopCost(weight=100.0, max_acceleration=1.5)
    expected = np_stop(qd, dt, 1.5, 100.0)
    assert np.any(expected == 0) and np.any(expected > 0)  # both branches exercised
    np.testing.assert_allclose(term(rollout, None, None, None), expected, rtol=1e-4, atol=1e-3)


def test_stop_cost_zero_under_limit_positive_over():
    dt = dt_schedule(30, 0.02, 0.2).astype(np.float64)
    time_left = np.cumsum(dt[::-1])[::-1] - dt  # after row h; 0 after the last
    a_max = 2.0
    # every joint at 95% of its row's limit (which shrinks to 0 at the last row)
    qd = 0.95 * a_max * time_left[:, None] * np.array([1, -1, 0.5, -0.2, 1, 0.9, -1.0])
    term = StopCost(weight=100.0, max_acceleration=a_max)
    cost = np.asarray(term(make_rollout(30, joint_velocities=qd, dt=dt), None, None, None))
    np.testing.assert_array_equal(cost, 0.0)
    # 10% over: one joint at the second-last row; any speed at the last row
    qd_over = qd.copy()
    qd_over[-2, 2] = 1.1 * a_max * dt[-1]
    qd_over[-1, 4] = 0.05
    cost = np.asarray(term(make_rollout(30, joint_velocities=qd_over, dt=dt), None, None, None))
    np.testing.assert_array_equal(cost[:-2], 0.0)
    np.testing.assert_allclose(cost[-2], 100.0 * 0.1 * a_max * dt[-1], rtol=1e-4)
    np.testing.assert_allclose(cost[-1], 100.0 * 0.05, rtol=1e-4)
    # the same speed is fine at the start of the horizon, where there is time left to brake
    qd_early = np.zeros_like(qd)
    qd_early[0, 2] = 1.1 * a_max * dt[-1]
    assert np.all(np.asarray(term(make_rollout(30, joint_velocities=qd_early, dt=dt), None, None, None)) == 0)


# --------------------------------------------------------------------------
# JointBoundsCost
# --------------------------------------------------------------------------


def np_hinge(values, lower, upper, fraction):
    values = np.asarray(values, np.float64)
    total = np.zeros(values.shape[0])
    for h in range(values.shape[0]):
        for j in range(values.shape[1]):
            if not (np.isfinite(lower[j]) and np.isfinite(upper[j])):
                continue  # the test chains have no one-sided limits
            margin = fraction * (upper[j] - lower[j])
            total[h] += max(values[h, j] - (upper[j] - margin), 0.0) + max((lower[j] + margin) - values[h, j], 0.0)
    return total


def test_joint_bounds_zero_inside(panda):
    lower, upper = np.asarray(panda.lower_limits), np.asarray(panda.upper_limits)
    rng = np.random.default_rng(4)
    q = rng.uniform(lower + 0.2 * (upper - lower), upper - 0.2 * (upper - lower), (5, 7))
    qd = 0.5 * np.asarray(panda.velocity_limits) * rng.uniform(-1, 1, (5, 7))
    cost = JointBoundsCost()(make_rollout(joint_positions=q, joint_velocities=qd), None, None, panda)
    np.testing.assert_array_equal(cost, 0.0)


def test_joint_bounds_hinge_values(panda):
    lower, upper = np.asarray(panda.lower_limits, np.float64), np.asarray(panda.upper_limits, np.float64)
    vel = np.asarray(panda.velocity_limits, np.float64)
    middle = 0.5 * (lower + upper)
    q = np.tile(middle, (4, 1))
    margin3 = 0.05 * (upper[3] - lower[3])
    q[0, 3] = upper[3] - margin3 + 0.01  # inside the limit, but inside the margin: 0.01 of hinge
    q[1, 3] = upper[3] + 0.2  # beyond the limit itself
    q[2, 0] = lower[0] - 0.1
    q[2, 5] = upper[5] - 0.5 * 0.05 * (upper[5] - lower[5])
    qd = np.zeros((4, 7))
    qd[3, 1] = 0.95 * vel[1] + 0.3  # velocity margin is 0.05 of the range [-v, v]: limit 0.9 v
    qd[3, 4] = -1.5 * vel[4]
    rollout = make_rollout(4, joint_positions=q, joint_velocities=qd)
    term = JointBoundsCost(weight=1000.0)
    expected = 1000.0 * (np_hinge(q, lower, upper, 0.05) + np_hinge(qd, -vel, vel, 0.05))
    np.testing.assert_allclose(term(rollout, None, None, panda), expected, rtol=1e-4)
    np.testing.assert_allclose(expected[0], 1000.0 * 0.01, rtol=1e-6)  # the hand value of the first row
    np.testing.assert_allclose(expected[1], 1000.0 * (0.2 + margin3), rtol=1e-6)
    assert np.all(expected > 0)
    # velocities off: the last row (velocities only) costs nothing
    no_vel = JointBoundsCost(include_velocities=False)(rollout, None, None, panda)
    np.testing.assert_allclose(no_vel, 1000.0 * np_hinge(q, lower, upper, 0.05), rtol=1e-4)
    assert no_vel[3] == 0.0


def test_joint_bounds_continuous_joint(planar):
    assert not np.isfinite(np.asarray(planar.lower_limits)[0])  # the shoulder is continuous
    q = np.zeros((4, 4))
    q[:, 0] = [0.0, 1e3, -1e3, 50.0]  # any angle of a continuous joint is fine
    q[:, 3] = 0.05  # slide mid-range
    rollout = make_rollout(4, 4, joint_positions=q)
    cost = np.asarray(JointBoundsCost()(rollout, None, None, planar))
    assert np.all(np.isfinite(cost))
    np.testing.assert_array_equal(cost, 0.0)
    # the other joints still bind
    q[1, 1] = 3.0
    cost = np.asarray(JointBoundsCost(weight=1.0)(make_rollout(4, 4, joint_positions=q), None, None, planar))
    np.testing.assert_allclose(cost, [0.0, 3.0 - (2.5 - 0.05 * 5.0), 0.0, 0.0], rtol=1e-5, atol=1e-7)
    # infinite velocity limits never bind either
    free = planar.replace(velocity_limits=jnp.full(4, jnp.inf))
    qd = np.full((4, 4), 1e6)
    q[1, 1] = 0.0
    cost = np.asarray(JointBoundsCost()(make_rollout(4, 4, joint_positions=q, joint_velocities=qd), None, None, free))
    assert np.all(np.isfinite(cost))
    np.testing.assert_array_equal(cost, 0.0)


# --------------------------------------------------------------------------
# ManipulabilityCost (eq. 10)
# --------------------------------------------------------------------------

NORMAL = [[0.8, 0.3, 0.0, -1.57, 0.0, 1.86, 0.0], [0.0, -0.7853, 0.0, -2.356, 0.0, 1.5707, 0.7853],
          [0.3, 0.2, -0.2, -1.5, 0.1, 1.2, 0.5]]
STRETCHED = [[0.0, 0.0, 0.0, -0.0698, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, -0.0698, 0.0, 3.0, 0.0]]


@pytest.fixture(scope="module")
def panda_rollout(panda):
    """Normal then near-singular Panda configurations, FK computed once for the module."""
    return kinematic_rollout(panda, np.array(NORMAL + STRETCHED))


def np_manipulability(jac, threshold, weight, transpose_first=False):
    jac = np.asarray(jac, np.float64)
    scores, costs = [], []
    for j in jac:
        gram = j.T @ j if transpose_first else j @ j.T
        score = np.sqrt(max(np.linalg.det(gram), 0.0))
        scores.append(score)
        costs.append(weight * (1.0 - score) if score < threshold else 0.0)
    return np.array(scores), np.array(costs)


@pytest.mark.parametrize("threshold", [0.05, 0.1, 1.0])
def test_manipulability_panda(panda, panda_rollout, threshold):
    rollout = panda_rollout
    scores, expected = np_manipulability(rollout.ee_jacobians, threshold, 30.0)
    assert np.all(scores[:3] > 0.05) and np.all(scores[3:] < 0.005)  # the stretched arm is near-singular
    term = ManipulabilityCost(weight=30.0, threshold=threshold)
    cost = np.asarray(term(rollout, None, None, panda))
    assert np.all(np.isfinite(cost))
    # cost = w (1 - score) below the threshold: compare scores through the cost (see tolerances)
    np.testing.assert_allclose(cost[:3], expected[:3], atol=30 * 1e-4)
    np.testing.assert_allclose(cost[3:], expected[3:], atol=30 * 1e-3)
    if threshold == 0.05:  # normal configurations are above it: no cost; singular ones pay ~w
        np.testing.assert_array_equal(cost[:3], 0.0)
        assert np.all(cost[3:] > 30 * 0.99)


def test_manipulability_uses_jtj_for_few_joints(point):
    rng = np.random.default_rng(5)
    q = rng.uniform(-0.9, 0.9, (3, 2))
    rollout = kinematic_rollout(point, q)
    scores, _ = np_manipulability(rollout.ee_jacobians, 2.0, 1.0, transpose_first=True)
    np.testing.assert_allclose(scores, 1.0, atol=1e-6)  # two orthogonal unit slides
    cost = np.asarray(ManipulabilityCost(weight=30.0, threshold=0.1)(rollout, None, None, point))
    np.testing.assert_array_equal(cost, 0.0)  # with J J^T (rank 2 of 6) the score would be 0: cost 30
    # a scaled Jacobian: score = det(diag(a, b)) = a b
    jac = np.zeros((3, 6, 2))
    jac[:, 0, 0], jac[:, 1, 1] = [0.4, 0.2, 1.0], [0.5, 0.1, 0.05]
    rollout = rollout._replace(ee_jacobians=jnp.asarray(jac, jnp.float32))
    cost = np.asarray(ManipulabilityCost(weight=2.0, threshold=0.06)(rollout, None, None, point))
    assert np.all(np.isfinite(cost))
    np.testing.assert_allclose(cost, [0.0, 2.0 * (1 - 0.02), 2.0 * (1 - 0.05)], rtol=1e-5)


# --------------------------------------------------------------------------
# Posture, smoothness, end-effector velocity
# --------------------------------------------------------------------------


def test_posture_cost(panda):
    rng = np.random.default_rng(6)
    q = rng.uniform(-1, 1, (5, 7))
    posture = rng.uniform(-1, 1, 7)
    goal = make_test_goal(GOAL_POSITION, GOAL_ROTATION, posture)
    rollout = make_rollout(joint_positions=q)
    np.testing.assert_allclose(PostureCost(weight=3.0)(rollout, goal, None, panda),
                               3.0 * np.linalg.norm(q - posture, axis=-1), rtol=RTOL)
    weights = (1.0, 0.0, 2.0, 0.5, 0.0, 1.0, 3.0)
    np.testing.assert_allclose(PostureCost(weight=3.0, joint_weights=weights)(rollout, goal, None, panda),
                               3.0 * np.linalg.norm((q - posture) * np.asarray(weights), axis=-1), rtol=RTOL)
    with pytest.raises(ValueError, match="joint_weights"):
        PostureCost(weight=1.0, joint_weights=(1.0, 2.0))(rollout, goal, None, panda)
    # the goal's posture_weight scales it: 0 for a goal without a posture (make_goal's filler)
    np.testing.assert_allclose(PostureCost(weight=3.0)(rollout, goal.replace(posture_weight=jnp.float32(0.5)), None, panda),
                               1.5 * np.linalg.norm(q - posture, axis=-1), rtol=RTOL)
    filler = storm_jax.make_goal(panda, GOAL_POSITION)
    assert np.all(np.asarray(PostureCost(weight=3.0)(rollout, filler, None, panda)) == 0.0)


def test_joint_velocity_cost(panda):
    rng = np.random.default_rng(7)
    qd = rng.uniform(-2, 2, (12, 7))
    weights = (1.0, 2.0, 0.5, 1.0, 0.0, 1.0, 3.0)
    rollout = make_rollout(12, joint_velocities=qd)
    np.testing.assert_allclose(storm_jax.JointVelocityCost(weight=4.0)(rollout, None, None, panda),
                               4.0 * np.linalg.norm(qd, axis=-1), rtol=1e-5)
    np.testing.assert_allclose(storm_jax.JointVelocityCost(weight=2.0, joint_weights=weights)(rollout, None, None, panda),
                               2.0 * np.linalg.norm(qd * np.asarray(weights), axis=-1), rtol=1e-5)
    with pytest.raises(ValueError, match="joint_weights needs 7"):
        storm_jax.JointVelocityCost(weight=1.0, joint_weights=(1.0,) * 6)(rollout, None, None, panda)


def test_smoothness_cost():
    rng = np.random.default_rng(7)
    dt = dt_schedule(10, 0.02, 0.2).astype(np.float64)
    qdd = rng.normal(0, 1, (10, 3))
    start = rng.normal(0, 1, 3)
    rollout = make_rollout(10, 3, joint_accelerations=qdd, dt=dt, start_accelerations=start)
    expected = np.zeros(10)
    previous = start
    for h in range(10):
        jerk = (qdd[h] - previous) / dt[h]
        expected[h] = 0.5 * (jerk**2).sum()
        previous = qdd[h]
    np.testing.assert_allclose(SmoothnessCost(weight=0.5)(rollout, None, None, None), expected, rtol=1e-4)
    # constant acceleration equal to the start one: no jerk
    constant = make_rollout(10, 3, joint_accelerations=np.tile(start, (10, 1)), dt=dt, start_accelerations=start)
    np.testing.assert_allclose(SmoothnessCost(weight=0.5)(constant, None, None, None), 0.0, atol=1e-6)


def test_end_effector_velocity_cost(panda, panda_rollout):
    rng = np.random.default_rng(8)
    q = np.asarray(panda_rollout.joint_positions)
    qd = rng.uniform(-1, 1, q.shape)
    rollout = panda_rollout._replace(joint_velocities=jnp.asarray(qd, jnp.float32))
    jac = np.asarray(rollout.ee_jacobians, np.float64)
    expected = [4.0 * np.linalg.norm(jac[h, :3] @ qd[h]) for h in range(len(q))]
    np.testing.assert_allclose(EndEffectorVelocityCost(weight=4.0)(rollout, None, None, panda), expected, rtol=1e-4)
    # the angular rows are not part of it: a pure wrist roll (last joint, axis through the tcp) is free
    roll = np.zeros_like(qd)
    roll[:, 6] = 1.0
    linear = np.linalg.norm(np.einsum("hij,hj->hi", jac[:, :3], roll), axis=-1)
    angular = np.linalg.norm(np.einsum("hij,hj->hi", jac[:, 3:], roll), axis=-1)
    assert np.all(linear < 1e-5) and np.all(angular > 0.99)
    cost = np.asarray(EndEffectorVelocityCost(weight=4.0)(rollout._replace(joint_velocities=jnp.asarray(roll, jnp.float32)),
                                                          None, None, panda))
    assert np.all(cost < 4.0 * 2e-5)


# --------------------------------------------------------------------------
# weights, activity, construction
# --------------------------------------------------------------------------


def test_zero_weight_terms_are_inactive_and_omitted(panda):
    terms = (GoalPoseCost(), StopCost(weight=0.0), PostureCost(), SmoothnessCost(weight=0.0),
             GoalPoseCost(position_weight=0.0, orientation_weight=0.0).__class__(weight=0.0),
             JointBoundsCost(weight=2.0))
    assert [t.active for t in terms] == [True, False, False, False, False, True]
    assert not GoalPoseCost(position_weight=0.0, orientation_weight=0.0).active
    goal = make_test_goal(GOAL_POSITION, GOAL_ROTATION, np.zeros(7))
    rollout = make_rollout(links=panda.num_links)
    out = evaluate_terms((GoalPoseCost(), StopCost(weight=0.0), PostureCost(), JointBoundsCost(weight=2.0)),
                         rollout, goal, None, panda)
    assert set(out) == {"goal_pose", "joint_bounds"}
    assert all(v.shape == (5,) for v in out.values())


@pytest.mark.parametrize("cls", list(BUILTIN_COSTS.values()))
@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_bad_weights_raise(cls, bad):
    with pytest.raises(ValueError, match="weight"):
        cls(weight=bad)


@pytest.mark.parametrize("field", ["position_weight", "orientation_weight"])
def test_bad_goal_pose_part_weights_raise(field):
    with pytest.raises(ValueError, match=field):
        GoalPoseCost(**{field: -0.5})
    with pytest.raises(ValueError, match=field):
        GoalPoseCost(**{field: float("nan")})


def test_costs_from_dict():
    terms = costs_from_dict({"goal_pose": {"position_weight": 50.0, "orientation_error": "geodesic"},
                             "stop": None, "smoothness": {"weight": 0.1}})
    assert [type(t) for t in terms] == [GoalPoseCost, StopCost, SmoothnessCost]
    assert terms[0].position_weight == 50.0 and terms[0].orientation_error == "geodesic"
    assert terms[0].orientation_weight == GoalPoseCost().orientation_weight  # untouched fields: defaults
    assert terms[1] == StopCost() and terms[2].weight == 0.1
    with pytest.raises(ValueError) as error:
        costs_from_dict({"goal_pose": {}, "colision": {}})
    message = str(error.value)
    assert "colision" in message
    for name in BUILTIN_COSTS:
        assert name in message
    with pytest.raises(ValueError, match="positon_weight"):
        costs_from_dict({"goal_pose": {"positon_weight": 1.0}})
    with pytest.raises(ValueError, match="weight"):  # field values are validated by the constructor
        costs_from_dict({"stop": {"weight": -1.0}})


# --------------------------------------------------------------------------
# a user-defined cost needs no controller change
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EndEffectorHeightCost(CostTerm):
    """Squared distance of the end-effector's height to `height`."""

    name: ClassVar[str] = "ee_height"
    weight: float = 5.0
    height: float = 0.3

    def __call__(self, rollout, params, world, chain):
        return self.weight * (rollout.ee_positions[:, 2] - self.height) ** 2


def test_costs_from_dict_extra():
    (term,) = costs_from_dict({"ee_height": {"height": 0.7}}, extra={"ee_height": EndEffectorHeightCost})
    assert term == EndEffectorHeightCost(height=0.7)
    with pytest.raises(ValueError, match="EndEffectorHeightCost.weight"):  # the base class validates
        EndEffectorHeightCost(weight=-2.0)


def test_user_defined_cost_in_controller(panda):
    config = MPCConfig(num_particles=32, horizon=8)
    controller = make_mpc(panda, config, storm_jax.ReachTask(costs=storm_reacher_costs() + (EndEffectorHeightCost(),)))
    q0 = [0.8, 0.3, 0.0, -1.57, 0.0, 1.86, 0.0]
    state = make_state(q0)
    goal = make_goal(panda, [0.4, 0.2, 0.4], [0.0, 1.0, 0.0, 0.0])
    params = controller.init(state, goal, jax.random.key(0))
    command, params, info = controller.mpc_step(state, params)
    names = {term.name for term in storm_reacher_costs()}
    assert set(info.term_costs) == names | {"ee_height"}
    # the controller reports the discounted sum of our term along the mean trajectory's ee path
    z = np.asarray(info.mean_ee_path, np.float64)[:, 2]
    expected = (config.gamma ** np.arange(8) * 5.0 * (z - 0.3) ** 2).sum()
    np.testing.assert_allclose(info.term_costs["ee_height"], expected, rtol=1e-4)
    total = sum(float(v) for v in info.term_costs.values())
    np.testing.assert_allclose(info.total_cost, total, rtol=1e-4)
    assert np.all(np.isfinite(np.asarray(command.joint_positions)))


def test_tool_axis_cost_is_a_hinge_on_the_axis_angle(panda):
    rotations = Rotation.from_rotvec(np.outer(np.deg2rad([0.0, 3.0, 5.0, 8.0, 30.0]), [1.0, 0.0, 0.0]))
    rollout = make_rollout(5, ee_rotations=(Rotation.from_euler("x", 180, degrees=True) * rotations).as_matrix())
    term = storm_jax.ToolAxisCost(weight=10.0, max_angle=np.deg2rad(5.0))  # tool z within 5 deg of down
    expected = 10.0 * np.maximum(np.deg2rad([0.0, 3.0, 5.0, 8.0, 30.0]) - np.deg2rad(5.0), 0.0)
    np.testing.assert_allclose(term(rollout, None, None, panda), expected, atol=2e-3)
    assert term.direction == (0.0, 0.0, -1.0) and storm_jax.ToolAxisCost(axis=(0, 0, 2)).axis == (0.0, 0.0, 1.0)
    for bad in (dict(axis=(0, 0, 0)), dict(direction=(1, np.nan, 0)), dict(max_angle=-0.1), dict(weight=-1.0)):
        with pytest.raises(ValueError):
            storm_jax.ToolAxisCost(**bad)
