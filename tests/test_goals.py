"""Goal sets (storm_jax.bench.goals) and the static collision check they rely on (storm_jax.sim.checks).

No simulation and no MJX: the checker is plain MuJoCo (mj_forward), the goal sets draw a few
goals each. Its penetration depths are checked against the cost-side exact geometry (the same
spheres, posed by the chain's FK) so that "collision free" means the same thing in both.
"""

import json
import math

import jax
import numpy as np
import pytest

import storm_jax
from storm_jax.bench import goals as goal_sets
from storm_jax.costs.collision import configuration_self_distance, world_clearance
from storm_jax.geometry import quaternion_to_matrix, rotation_angle
from storm_jax.robot.kinematics import forward_kinematics
from storm_jax.robot.spheres import load_spheres, sphere_centres
from storm_jax.sim.checks import ConfigurationChecker
from storm_jax.sim.scene import SceneConfig
from storm_jax.world import Box, Sphere, World


@pytest.fixture(scope="module")
def robot():
    return storm_jax.load_robot("franka_panda")


@pytest.fixture(scope="module")
def chain(robot):
    return robot.chain


@pytest.fixture(scope="module")
def start(robot):
    return robot.configuration("start").astype(np.float64)


@pytest.fixture(scope="module")
def checker(robot):
    return ConfigurationChecker(robot)


@pytest.fixture(scope="module")
def random_configurations(chain):
    """[300, dof] float32 configurations uniform over the joint ranges (many collide)."""
    rng = np.random.default_rng(1)
    return rng.uniform(chain.lower_limits, chain.upper_limits, (300, chain.dof)).astype(np.float32)


@pytest.fixture(scope="module")
def sets(robot, chain, start):
    return {name: storm_jax.sample_goal_set(robot, name, 6 if name != "hard" else 9, 0, start)
            for name in storm_jax.GOAL_SETS}


def manipulability(chain, q) -> float:
    jac = np.asarray(storm_jax.jacobian(chain, np.asarray(q, np.float32)), np.float64)
    return float(np.sqrt(max(np.linalg.det(jac @ jac.T), 0.0)))


def ee_pose(chain, q):
    position, rotation = storm_jax.link_pose(chain, np.asarray(q, np.float32))
    return np.asarray(position, np.float64), np.asarray(rotation, np.float64)


# --- the configuration checker -------------------------------------------------------------------


def test_checker_finds_no_collision_at_the_start_and_ready_configurations(robot, chain, checker, start):
    meta = json.loads(storm_jax.robot_file("franka_panda", "robot.json").read_text())
    for q in (start, meta["configurations"]["ready"]):
        depths = checker.penetrations(q)
        assert depths.self_penetration == 0.0 and depths.scene_penetration == 0.0
        assert not checker.in_collision(q) and checker.penetrating_contacts(q) == []
    # The closest pair of spheres checked for self-collision (one of link3, one of link5) is 3.39 cm
    # apart at the start (and at ready): not a contact.
    assert float(configuration_self_distance(robot, start)) == pytest.approx(-0.0339, abs=1e-4)


def test_checker_detects_the_floor(robot, chain, checker, random_configurations):
    flange = chain.link_index("panda_link8")
    flange_height = np.asarray(jax.vmap(lambda q: forward_kinematics(chain, q).positions[flange, 2])(
        random_configurations))
    below = random_configurations[flange_height < 0.0]
    assert len(below) >= 5, "the sample should hold configurations with the flange below the floor"
    depths = checker.penetrations(below)
    assert np.all(depths.scene_penetration > checker.tolerance) and np.all(checker.in_collision(below))
    contacts = checker.penetrating_contacts(below[0])
    assert contacts[0][0] == "world" and contacts[0][2] == pytest.approx(depths.scene_penetration[0])


def test_checker_scene_depth_is_the_exact_sphere_penetration(robot, chain, random_configurations):
    # Floor, a table and a sphere obstacle: MuJoCo's deepest robot-scene contact is the deepest
    # penetration of a link sphere into the world's primitives (costs.collision.world_clearance).
    scene = SceneConfig(table=Box(center=(0.55, 0.0, 0.15), half_size=(0.2, 0.4, 0.15)),
                        obstacles=World(spheres=(Sphere(center=(0.3, 0.3, 0.5), radius=0.1),)))
    depths = ConfigurationChecker(robot, scene).penetrations(random_configurations)
    clearance = np.asarray(world_clearance(robot, scene.obstacle_world().arrays(), random_configurations), np.float64)
    np.testing.assert_allclose(depths.scene_penetration, np.maximum(-clearance, 0.0), atol=1e-5)
    assert (depths.scene_penetration > 1e-3).sum() > 30  # measured 66 of 300


def test_checker_detects_self_collision(robot, chain, checker, random_configurations):
    depths = checker.penetrations(random_configurations)
    # The scene's contact filter and the cost's pair list agree: same depth everywhere.
    exact = np.asarray(configuration_self_distance(robot, random_configurations), np.float64)
    np.testing.assert_allclose(depths.self_penetration, np.maximum(exact, 0.0), atol=1e-5)
    colliding = np.flatnonzero(depths.self_penetration > checker.tolerance)
    assert colliding.size >= 10  # measured 27 of 300
    q = random_configurations[colliding[0]]
    assert checker.in_collision(q)
    first, second, depth = next(c for c in checker.penetrating_contacts(q) if c[0] != "world")
    assert depth == pytest.approx(float(depths.self_penetration[colliding[0]]))
    # Independently: the two bodies' spheres from collision_spheres.json, posed by the chain's FK.
    spheres = load_spheres(chain, robot.spheres_file)
    poses = forward_kinematics(chain, q)
    centres = np.asarray(sphere_centres(spheres, poses.positions, poses.rotations), np.float64)
    radii = np.asarray(spheres.radii, np.float64)
    links = np.asarray(spheres.link_indices)
    a, b = (np.flatnonzero(links == chain.link_index(name)) for name in (first, second))
    overlap = radii[a, None] + radii[None, b] - np.linalg.norm(centres[a, None] - centres[None, b], axis=-1)
    assert overlap.max() == pytest.approx(depth, abs=1e-5) and overlap.max() > checker.tolerance


def test_checker_follows_the_scene_settings(robot, chain, random_configurations):
    without = ConfigurationChecker(robot, SceneConfig(self_collision=False, floor=False))
    depths = without.penetrations(random_configurations)
    assert np.all(depths.self_penetration == 0.0) and np.all(depths.scene_penetration == 0.0)
    loose = ConfigurationChecker(robot, tolerance=1.0)  # 1 m: nothing counts
    assert not loose.in_collision(random_configurations).any()


def test_checker_rejects_bad_input(robot, chain, checker):
    with pytest.raises(ValueError, match=r"shape \[7\] or \[n, 7\]"):
        checker.penetrations(np.zeros(6))
    with pytest.raises(ValueError, match="NaN or inf"):
        checker.in_collision(np.full(7, np.nan))
    with pytest.raises(ValueError, match="one configuration"):
        checker.penetrating_contacts(np.zeros((2, 7)))
    with pytest.raises(ValueError, match="tolerance"):
        ConfigurationChecker(robot, tolerance=-0.001)
    with pytest.raises(TypeError, match="SceneConfig"):
        ConfigurationChecker(robot, scene="floor")
    with pytest.raises(ValueError, match=r"joints \[.shoulder.*not in .*panda.urdf"):
        ConfigurationChecker(storm_jax.Robot.from_chain(storm_jax.load_robot("planar_arm").chain, robot.urdf_path))


# --- goal sets -----------------------------------------------------------------------------------


def test_goal_sets_are_deterministic_per_seed(robot, chain, start, sets):
    for name, drawn in sets.items():
        storm_jax.sample_goal_set(robot, "global", 2, 5, start)  # drawing something else in between
        np.random.seed(123)  # and the global numpy state change nothing
        again = storm_jax.sample_goal_set(robot, name, len(drawn), 0, start)
        np.testing.assert_array_equal(again.configurations, drawn.configurations)
        for first, second in zip(again.goals, drawn.goals):
            np.testing.assert_array_equal(first.position, second.position)
            np.testing.assert_array_equal(first.quaternion, second.quaternion)
        assert (again.kinds, again.rejected, again.tries) == (drawn.kinds, drawn.rejected, drawn.tries)
        other = storm_jax.sample_goal_set(robot, name, len(drawn), 1, start)
        assert not np.any(np.all(other.configurations == drawn.configurations, axis=-1)), name


def test_goal_sets_are_collision_free_within_limits_and_match_their_configurations(robot, chain, start, checker, sets):
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    start_position, _ = ee_pose(chain, start)
    for name, drawn in sets.items():
        assert drawn.name == name and drawn.seed == 0 and drawn.version == goal_sets.GOAL_SET_VERSION
        assert len(drawn) == len(drawn.configurations) == len(drawn.kinds)
        assert drawn.configurations.shape == (len(drawn), chain.dof) and drawn.configurations.dtype == np.float32
        assert not np.any(checker.in_collision(drawn.configurations)), name
        margin = 0.15 if name == "local" else 0.05
        assert np.all(drawn.configurations >= lower + margin - 1e-6), name
        assert np.all(drawn.configurations <= upper - margin + 1e-6), name
        min_distance = 0.1 if name == "local" else 0.2
        for goal, q in zip(drawn.goals, drawn.configurations):
            position, rotation = ee_pose(chain, q)
            np.testing.assert_allclose(goal.position, position, atol=1e-5)
            goal_rotation = np.asarray(quaternion_to_matrix(goal.quaternion), np.float64)
            assert float(rotation_angle((goal_rotation.T @ rotation).astype(np.float32))) < 1e-3
            assert position[2] >= 0.05 and np.linalg.norm(position - start_position) >= min_distance
    assert all(kind == "local" for kind in sets["local"].kinds)
    # "global" spans the middle 90 % of every range
    centre, half = 0.5 * (lower + upper), 0.45 * (upper - lower)
    assert np.all(np.abs(sets["global"].configurations - centre) <= half + 1e-6)


def test_rejections_are_counted(robot, chain, start, sets):
    for drawn in sets.values():
        assert tuple(drawn.rejected) == goal_sets.REJECTION_REASONS
        assert drawn.tries == len(drawn) + sum(drawn.rejected.values())
    # Seed 0's local set meets a configuration with the wrist in the floor among its 17 candidates
    # (sample_reaching_goals' goal 4: link7 1.3 cm below z = 0, the end-effector 15 cm above it).
    assert sets["local"].rejected["scene_collision"] >= 1
    with pytest.raises(RuntimeError, match=r"found only \d+ of 12 goals in 5 tries \(rejected: .*\)"):
        storm_jax.sample_goal_set(robot, "hard", 12, 0, start, max_tries=5)


def test_local_set_is_the_reaching_sampler_without_the_colliding_goals(robot, chain, start, checker, sets):
    unchecked_goals, unchecked = storm_jax.sample_reaching_goals(chain, 10, 0, start, min_manipulability=0.05)
    free = [i for i, q in enumerate(unchecked) if not checker.in_collision(q)]
    assert len(free) < len(unchecked)  # measured: goal 4 collides with the floor
    checked_goals, checked = storm_jax.sample_reaching_goals(chain, 6, 0, start, min_manipulability=0.05,
                                                             checker=checker)
    np.testing.assert_array_equal(checked, unchecked[free][:6])
    for goal, index in zip(checked_goals, free):
        np.testing.assert_array_equal(goal.position, unchecked_goals[index].position)
        np.testing.assert_array_equal(goal.quaternion, unchecked_goals[index].quaternion)
    np.testing.assert_array_equal(sets["local"].configurations, checked)  # same loop, same draws


def test_hard_set_kinds_meet_their_definitions(robot, chain, start, sets):
    drawn = sets["hard"]
    assert drawn.kinds == goal_sets.HARD_KINDS * 3
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    _, start_rotation = ee_pose(chain, start)
    for kind, q, goal in zip(drawn.kinds, drawn.configurations, drawn.goals):
        limit_distance = np.minimum(q - lower, upper - q) / (upper - lower)  # [dof] fraction of the range
        m = manipulability(chain, q)
        goal_rotation = np.asarray(quaternion_to_matrix(goal.quaternion), np.float64)
        rotation = float(rotation_angle((start_rotation.T @ goal_rotation).astype(np.float32)))
        if kind == "near_limit":
            assert limit_distance.min() <= 0.1 + 1e-6 and m >= 0.05 - 1e-6
        elif kind == "low_manipulability":
            assert 0.02 - 1e-6 <= m < 0.05 + 1e-6
        else:
            assert rotation > 2 * math.pi / 3 - 1e-4 and m >= 0.05 - 1e-6
        if kind != "near_limit":
            assert limit_distance.min() >= 0.05 - 1e-6  # drawn from the middle 90 %


def test_surface_below_the_end_effector_is_the_table_top_over_the_table():
    assert goal_sets._surface_height_function(SceneConfig())(np.array([0.5, 0.0, 0.3])) == 0.0
    quarter_turn = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))  # about z: x and y extents swap
    table = Box(center=(0.5, 0.0, 0.2), half_size=(0.1, 0.3, 0.2), quaternion=quarter_turn)
    height = goal_sets._surface_height_function(SceneConfig(table=table))
    assert height(np.array([0.75, 0.05, 1.0])) == pytest.approx(0.4)  # inside the turned footprint
    assert height(np.array([0.5, 0.2, 1.0])) == 0.0  # inside the unturned one only


def test_goal_sets_stay_above_a_table(robot, chain, start):
    table = Box(center=(0.5, 0.0, 0.2), half_size=(0.25, 0.5, 0.2))
    scene = SceneConfig(table=table)
    drawn = storm_jax.sample_goal_set(robot, "global", 8, 2, start, scene=scene)
    assert not np.any(ConfigurationChecker(robot, scene).in_collision(drawn.configurations))
    over_table = 0
    for goal in drawn.goals:
        x, y, z = np.asarray(goal.position, np.float64)
        if abs(x - 0.5) <= 0.25 and abs(y) <= 0.5:
            over_table += 1
            assert z >= 0.4 + 0.05
    assert over_table >= 1  # measured 1 of 8 (0.6 m high); 4 candidates were rejected as too low


def test_goal_sets_reject_bad_input(robot, chain, start):
    with pytest.raises(TypeError, match="Robot"):
        storm_jax.sample_goal_set(chain, "local", 4, 0, start)
    with pytest.raises(ValueError, match="unknown goal set 'easy': choose one of local, global, hard"):
        storm_jax.sample_goal_set(robot, "easy", 4, 0, start)
    with pytest.raises(ValueError, match="count must be a positive integer"):
        storm_jax.sample_goal_set(robot, "local", 0, 0, start)
    with pytest.raises(ValueError, match=r"start must have shape \(7,\)"):
        storm_jax.sample_goal_set(robot, "local", 4, 0, start[:6])
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        storm_jax.sample_goal_set(robot, "local", 4, -1, start)
    with pytest.raises(ValueError, match="min_manipulability > 0.02"):
        storm_jax.sample_goal_set(robot, "hard", 4, 0, start, min_manipulability=0.01)
    with pytest.raises(TypeError, match="SceneConfig"):
        storm_jax.sample_goal_set(robot, "local", 4, 0, start, scene={"floor": True})
    with pytest.raises(ValueError, match=r"start must have shape \(7,\)"):
        storm_jax.sample_reaching_goals(chain, 4, 0, start[:6])
