"""Inverse kinematics (storm_jax/ik.py), checked with MuJoCo's C forward kinematics as the oracle."""

import jax
import numpy as np
import pytest

import storm_jax as sj
from storm_jax.ik import IKConfig, solve_ik
from test_robot import MujocoOracle

CONFIG = IKConfig(num_seeds=16, iterations=60)


@pytest.fixture(scope="module")
def panda():
    robot = sj.load_robot("franka_panda")
    return robot, MujocoOracle(robot.urdf_path, robot.chain)


def _shrunk(chain, fraction):
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    margin = fraction * (upper - lower)
    return lower + margin, upper - margin


def _pose(oracle, chain, q):
    positions, rotations = oracle.poses(q)
    rotation = rotations[chain.end_effector]
    return positions[chain.end_effector], np.asarray(sj.matrix_to_quaternion(rotation.astype(np.float32)))


def test_solutions_reach_poses_of_random_configurations(panda):
    robot, oracle = panda
    chain = robot.chain
    lower, upper = _shrunk(chain, CONFIG.margin_fraction)
    rng = np.random.default_rng(3)
    start = robot.configuration("start")
    for trial in range(6):
        target = rng.uniform(lower, upper).astype(np.float32)
        position, quaternion = _pose(oracle, chain, target)
        solution = solve_ik(chain, position, quaternion, start, jax.random.key(trial), CONFIG)
        q = np.asarray(solution.joint_positions)
        assert bool(solution.converged) and int(solution.num_converged) >= 1
        assert np.all(q >= lower - 1e-6) and np.all(q <= upper + 1e-6)
        reached_position, reached_rotation = oracle.poses(q)
        _, goal_rotation = oracle.poses(target)
        assert np.linalg.norm(reached_position[chain.end_effector] - position) < 2e-3
        relative = goal_rotation[chain.end_effector].T @ reached_rotation[chain.end_effector]
        angle = np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1))
        assert angle < 2e-2
        assert float(solution.position_error) < CONFIG.position_tolerance
        assert float(solution.orientation_error) < CONFIG.orientation_tolerance


def test_a_reference_that_already_solves_the_pose_is_kept(panda):
    robot, oracle = panda
    chain = robot.chain
    reference = robot.configuration("start")
    position, quaternion = _pose(oracle, chain, reference)
    solution = solve_ik(chain, position, quaternion, reference, jax.random.key(0), CONFIG)
    assert bool(solution.converged)
    # the reference is one of the seeds and the nearest converged seed wins
    assert np.abs(np.asarray(solution.joint_positions) - reference).max() < 0.05


def test_nearest_of_several_solutions(panda):
    """Two references on either side of the same pose: each gets a solution no farther than the
    configuration the pose came from."""
    robot, oracle = panda
    chain = robot.chain
    target = robot.configuration("start").copy()
    position, quaternion = _pose(oracle, chain, target)
    for shift in (-0.6, 0.6):
        reference = target.copy()
        reference[0] += shift
        solution = solve_ik(chain, position, quaternion, reference, jax.random.key(1), CONFIG)
        assert bool(solution.converged)
        assert np.abs(np.asarray(solution.joint_positions) - reference).max() <= np.abs(target - reference).max() + 1e-3


def test_out_of_reach_is_not_converged(panda):
    robot, _ = panda
    solution = solve_ik(robot.chain, [3.0, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0], robot.configuration("start"),
                        jax.random.key(0), CONFIG)
    assert not bool(solution.converged)
    assert float(solution.position_error) > 1.5  # the Panda reaches ~0.85 m


def test_bad_input(panda):
    robot, _ = panda
    chain, start, key = robot.chain, robot.configuration("start"), jax.random.key(0)
    with pytest.raises(ValueError, match="position"):
        solve_ik(chain, [0.3, np.nan, 0.5], [1, 0, 0, 0], start, key, CONFIG)
    with pytest.raises(ValueError, match="quaternion"):
        solve_ik(chain, [0.3, 0.0, 0.5], [1, 1, 0, 0], start, key, CONFIG)
    with pytest.raises(ValueError, match="reference"):
        solve_ik(chain, [0.3, 0.0, 0.5], [1, 0, 0, 0], start[:3], key, CONFIG)
    with pytest.raises(TypeError, match="IKConfig"):
        solve_ik(chain, [0.3, 0.0, 0.5], [1, 0, 0, 0], start, key, {"num_seeds": 4})
    with pytest.raises(ValueError, match="num_seeds"):
        IKConfig(num_seeds=0)
    with pytest.raises(ValueError, match="margin_fraction"):
        IKConfig(margin_fraction=0.5)


def test_manipulability_floor_orders_the_solutions(panda):
    """With a floor, the kept solution is above it (when a converged seed is) and its reported
    manipulability is MuJoCo's sqrt(det(J J^T))."""
    robot, oracle = panda
    chain = robot.chain
    start = robot.configuration("start")
    rng = np.random.default_rng(11)
    lower, upper = _shrunk(chain, CONFIG.margin_fraction)
    floor = 0.06
    config = IKConfig(num_seeds=16, iterations=60, min_manipulability=floor)
    checked = 0
    for trial in range(4):
        target = rng.uniform(lower, upper).astype(np.float32)
        position, quaternion = _pose(oracle, chain, target)
        solution = solve_ik(chain, position, quaternion, start, jax.random.key(trial), config)
        q = np.asarray(solution.joint_positions)
        jac = oracle.jacobian(q, chain.link_names[chain.end_effector])
        assert float(solution.manipulability) == pytest.approx(np.sqrt(np.linalg.det(jac @ jac.T)), rel=1e-2, abs=1e-4)
        if bool(solution.converged) and float(solution.manipulability) < floor:
            # allowed only when no converged seed clears the floor: the unfloored search must agree
            unfloored = solve_ik(chain, position, quaternion, start, jax.random.key(trial), CONFIG)
            assert float(unfloored.manipulability) < floor
        else:
            checked += 1
    assert checked >= 2


def test_make_goal_posture_near_solves_ik(panda):
    robot, oracle = panda
    chain = robot.chain
    start = robot.configuration("start")
    target = start.copy()
    target[[0, 3]] += (0.4, -0.3)
    position, quaternion = _pose(oracle, chain, target)
    plain = sj.make_goal(chain, position, quaternion)
    assert float(plain.posture_weight) == 0.0  # the joint-range middle is no target
    assert float(sj.make_goal(chain, position, quaternion, posture=target).posture_weight) == 1.0
    goal = sj.make_goal(robot, position, quaternion, posture_near=start)
    assert float(goal.posture_weight) == 1.0
    positions, _ = oracle.poses(np.asarray(goal.posture))
    assert np.linalg.norm(positions[chain.end_effector] - position) < 2e-3
    with pytest.raises(ValueError, match="either posture or posture_near"):
        sj.make_goal(chain, position, quaternion, posture=target, posture_near=start)
    with pytest.raises(ValueError, match="posture_weight"):
        sj.check_goal(chain, plain.replace(posture_weight=np.float32(-1.0)))


def test_path_check_prefers_a_solution_whose_path_clears_the_arm(panda):
    # A global goal (benchmark seed 0, goal 30) whose nearest IK solution lies across the arm's own
    # links from the start: a posture term pulling along that straight line drove the arm into
    # itself on the MJX plant. With the path check the kept solution's path must be free.
    from storm_jax.costs.collision import configuration_self_distance

    robot, oracle = panda
    chain = robot.chain
    start = robot.configuration("start")
    position, quaternion = _pose(oracle, chain, np.array([1.7585, -1.5404, 1.1381, -1.8451, -0.0052, 0.8456, 2.24]))
    fractions = np.linspace(0.0, 1.0, 41)[1:, None]

    def worst_on_path(q):
        return float(np.max(np.asarray(configuration_self_distance(robot, start + fractions * (np.asarray(q) - start)))))

    config = IKConfig()  # the default seeds, as make_goal uses
    plain = solve_ik(chain, position, quaternion, start, jax.random.key(0), config)
    checked = solve_ik(chain, position, quaternion, start, jax.random.key(0), IKConfig(path_samples=16, spheres_file=robot.spheres_file))
    assert bool(plain.converged) and bool(checked.converged)
    assert float(plain.path_self_distance) == -np.inf  # not checked
    assert worst_on_path(plain.joint_positions) > 0.0  # the nearest solution's path penetrates
    assert worst_on_path(checked.joint_positions) < 0.0  # the kept one's is free, also at 40 points
    assert float(checked.path_self_distance) < 0.0
    with pytest.raises(ValueError, match="path_samples"):
        IKConfig(path_samples=-1)
    with pytest.raises(ValueError, match="give spheres_file"):
        IKConfig(path_samples=16)



def test_floor_check_prefers_a_solution_whose_path_stays_above_the_floor():
    """The UR5e reaches below its base: for this goal (benchmark hard set, seed 0, goal 6) the IK
    solution nearest the start puts a link ~20 cm into the floor, where the MJX plant's floor
    stopped the arm. With floor_height the kept solution's path stays above z = 0 (oracle: MuJoCo's
    link poses and the spheres file, at 40 points on the path)."""
    from storm_jax.robot.spheres import load_spheres

    robot = sj.load_robot("ur5e")
    chain, start = robot.chain, robot.configuration("start")
    oracle = MujocoOracle(robot.urdf_path, chain)
    spheres = load_spheres(chain, robot.spheres_file)
    moving = ~np.isin(spheres.link_indices, [chain.link_index(name) for name in robot.static_links])
    centres, radii = np.asarray(spheres.centres)[moving], np.asarray(spheres.radii)[moving]
    links = np.asarray(spheres.link_indices)[moving]
    fractions = np.linspace(0.0, 1.0, 41)[1:, None]

    def deepest_below_floor(q):
        depths = []
        for point in start + fractions * (np.asarray(q) - start):
            positions, rotations = oracle.poses(point)
            z = positions[links, 2] + np.einsum("nj,nj->n", rotations[links, 2], centres)
            depths.append(np.max(radii - z))
        return max(depths)

    position = np.array([0.276, -0.1108, 0.4075])
    quaternion = np.array([0.7461, -0.1415, -0.2574, 0.5976])
    quaternion /= np.linalg.norm(quaternion)
    path_only = IKConfig(path_samples=16, spheres_file=robot.spheres_file)
    floor = IKConfig(path_samples=16, spheres_file=robot.spheres_file, floor_height=0.0,
                     static_links=tuple(robot.static_links))
    plain = solve_ik(chain, position, quaternion, start, jax.random.key(0), path_only)
    checked = solve_ik(chain, position, quaternion, start, jax.random.key(0), floor)
    assert bool(plain.converged) and bool(checked.converged)
    assert float(plain.path_floor_distance) == -np.inf  # not checked
    assert deepest_below_floor(plain.joint_positions) > 0.05  # the nearest solution goes into the floor
    assert deepest_below_floor(checked.joint_positions) < 0.0  # the kept one's path stays above it
    assert float(checked.path_floor_distance) < 0.0
    np.testing.assert_allclose(float(checked.path_floor_distance), deepest_below_floor(checked.joint_positions),
                               atol=0.02)  # 16 points against 40: close, not equal
    # ik_posture checks the floor by default (the plants' floor at z = 0)
    goal = sj.ik_posture(robot, sj.make_goal(chain, position, quaternion), start, jax.random.key(0))
    assert deepest_below_floor(goal.posture) < 0.0
    with pytest.raises(ValueError, match="floor_height"):
        IKConfig(floor_height=float("nan"))
    with pytest.raises(TypeError, match="static_links"):
        IKConfig(static_links="base_link")


def test_of_solutions_short_of_the_manipulability_floor_the_least_short_comes_first():
    """UR5e, benchmark global set seed 0, goal 1: no converged solution reaches ik_posture's floor
    (1.1 x the cost's 0.0245); the nearest one had 0.0225, below the cost's own threshold, and the
    manipulability cost pushed the arm 1.6 cm off the goal. The kept one must clear the cost's
    threshold (oracle: MuJoCo's Jacobian)."""
    from storm_jax.ik import _manipulability_penalty

    robot = sj.load_robot("ur5e")
    chain, start = robot.chain, robot.configuration("start")
    oracle = MujocoOracle(robot.urdf_path, chain)
    threshold = 0.0245
    config = IKConfig(min_manipulability=1.1 * threshold, path_samples=16, spheres_file=robot.spheres_file,
                      floor_height=0.0, static_links=tuple(robot.static_links))
    position = np.array([-0.2751018, 0.1439939, 0.7419715])
    quaternion = np.array([0.4758574, -0.8129752, -0.2195403, -0.2538369])
    quaternion /= np.linalg.norm(quaternion)
    solution = solve_ik(chain, position, quaternion, start, jax.random.fold_in(jax.random.key(0), 1), config)
    assert bool(solution.converged)
    jacobian = oracle.jacobian(np.asarray(solution.joint_positions), robot.end_effector_link)
    manipulability = np.sqrt(np.linalg.det(jacobian @ jacobian.T))
    assert threshold <= manipulability < config.min_manipulability
    penalty = np.asarray(_manipulability_penalty(config, np.array([0.03, 0.027, 0.026, 0.02, 0.0], np.float32)))
    assert penalty[0] == penalty[1] == 0.0 and 100.0 < penalty[2] < penalty[3] < penalty[4] <= 110.0


def test_joints_of_more_than_a_turn_take_the_turn_nearest_the_reference():
    """The UR5e's joints span +-2 pi: solutions a turn away from the reference come back as the
    same angles modulo 2 pi, each within half a turn of the reference where the shrunk limits
    allow; the Panda's joints (less than a turn) are never shifted."""
    from storm_jax.ik import _nearest_turn, shrunk_limits

    for name, shifted in (("ur5e", True), ("franka_panda", False)):
        chain = sj.load_robot(name).chain
        lower, upper = (np.asarray(v) for v in shrunk_limits(chain, CONFIG.margin_fraction))
        rng = np.random.default_rng(0)
        reference = rng.uniform(lower / 2, upper / 2).astype(np.float32)
        solutions = rng.uniform(lower, upper, (256, chain.dof)).astype(np.float32)
        moved = np.asarray(_nearest_turn(chain, solutions, reference, lower, upper))
        turns = (moved - solutions) / (2 * np.pi)
        np.testing.assert_allclose(turns, np.round(turns), atol=1e-5)  # whole turns only: the same pose
        assert np.all((moved >= lower) & (moved <= upper))
        if not shifted:
            np.testing.assert_array_equal(moved, solutions)
            continue
        far = np.abs(moved - reference) > np.pi + 1e-5
        # a joint stays more than half a turn away only where the nearer turn is outside the limits
        nearer = moved - 2 * np.pi * np.sign(moved - reference)
        assert np.all(~far | (nearer < lower) | (nearer > upper))
        assert np.abs(solutions - reference).max() > np.pi and (moved != solutions).any()
