"""Robot sphere model, exact self-distance (vs MuJoCo on the same spheres), collision cost terms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import storm_jax as sj
from storm_jax.controller import rollout as stage_rollout
from storm_jax.costs.collision import (
    SelfCollisionCost,
    WorldCollisionCost,
    configuration_self_distance,
    self_distance,
)
from storm_jax.robot.collision_model import self_collision_pairs
from storm_jax.robot.kinematics import frames
from storm_jax.robot.spheres import load_skip_pairs, posed_spheres


@pytest.fixture(scope="module")
def robot():
    return sj.load_robot("franka_panda", end_effector_link="panda_tcp")


@pytest.fixture(scope="module")
def chain(robot):
    return robot.chain


@pytest.fixture(scope="module")
def samples(robot, chain):
    """Uniform in-limit configurations and their exact self-distances (about 1 in 8 collides)."""
    rng = np.random.default_rng(1)
    q = rng.uniform(np.asarray(chain.lower_limits), np.asarray(chain.upper_limits), (600, chain.dof)).astype(np.float32)
    d = np.asarray(jax.jit(lambda x: configuration_self_distance(robot, x))(q))
    return q, d


def test_posed_spheres_match_link_poses(robot, chain):
    model = robot.collision_model
    q = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, chain.dof)), jnp.float32)
    rotations, positions = jax.vmap(lambda x: tuple(map(jnp.stack, frames(chain, x))))(q)  # [3, links, ...]
    centres = np.asarray(posed_spheres(model.spheres, positions, rotations))  # [3, S, 3]
    links = model.spheres.link_indices
    expected = (np.asarray(positions)[:, links]
                + np.einsum("bsij,sj->bsi", np.asarray(rotations)[:, links], np.asarray(model.spheres.centres)))
    assert centres.shape == (3, len(links), 3)
    np.testing.assert_allclose(centres, expected, atol=1e-5)


def test_pairs_exclude_same_link_adjacent_and_skipped(robot, chain):
    model = robot.collision_model
    links = model.spheres.link_indices
    a, b = links[model.pair_first], links[model.pair_second]
    assert np.all(a != b) and np.all(model.pair_first < model.pair_second)
    pairs = {frozenset((int(x), int(y))) for x, y in zip(a, b)}
    for first, second in load_skip_pairs(sj.robot_file("franka_panda", "collision_spheres.json")):
        assert frozenset((chain.link_index(first), chain.link_index(second))) not in pairs
    for child, parent in enumerate(chain.parents):
        assert frozenset((child, parent)) not in pairs
    # Rigidly connected links (link7 - link8 - hand - fingers) never change distance: not pairs.
    hand_group = {chain.link_index(n) for n in ("panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger")}
    assert not any(pair <= hand_group for pair in pairs)
    assert SelfCollisionCost().bind(robot).model is model  # loaded once by load_robot, shared by the terms


@pytest.mark.parametrize("name,count", [("franka_panda", 2081), ("ur5e", 718)])
def test_pairs_are_mujocos_candidate_pairs(name, count):
    """With a 2 m margin MuJoCo reports one contact per sphere pair its filter keeps (weld groups,
    weld parents, the scene's excludes): the same number of pairs, between the same links."""
    import mujoco

    from storm_jax.sim import SceneConfig, build_spec

    robot = sj.load_robot(name)
    chain = robot.chain
    spec = build_spec(robot, SceneConfig(floor=False))
    for geom in spec.geoms:
        geom.margin = 2.0
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:] = robot.configuration("start")
    mujoco.mj_forward(model, data)
    body = lambda geom: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[geom])  # noqa: E731
    theirs = sorted(tuple(sorted((body(data.contact.geom1[i]), body(data.contact.geom2[i])))) for i in range(data.ncon))
    ours_model = robot.collision_model
    links = ours_model.spheres.link_indices
    ours = sorted(tuple(sorted((chain.link_names[links[a]], chain.link_names[links[b]])))
                  for a, b in zip(ours_model.pair_first, ours_model.pair_second))
    assert len(ours) == data.ncon == count
    assert ours == theirs


def test_self_distance_matches_mujoco(chain, samples):
    """MuJoCo's own contact filter (parent/child, excludes from skip_pairs) on the URDF's spheres,
    with a 2 m margin so every candidate pair reports its signed distance: min dist = -ours."""
    import mujoco

    from storm_jax.sim import SceneConfig, build_model

    q, d = samples
    assert (d > 0).sum() >= 20 and (d < 0).sum() >= 20
    order = np.argsort(-d)
    picked = np.concatenate([order[:6], order[-3:], np.random.default_rng(2).choice(len(d), 6, replace=False)])
    assert (d[picked] > 0).sum() >= 6 and (d[picked] < 0).sum() >= 3
    model = build_model(sj.load_robot("franka_panda"), SceneConfig(floor=False))
    model.geom_margin[:] = 2.0
    data = mujoco.MjData(model)
    for i in picked:
        data.qpos[:] = q[i]
        mujoco.mj_forward(model, data)
        reference = -data.contact.dist[: data.ncon].min()
        assert abs(reference - d[i]) < 1e-4, (i, reference, d[i])


def test_self_collision_cost_on_a_rollout(robot, chain, samples):
    q, d = samples
    colliding = q[np.argmax(d)]
    controller = sj.make_mpc(chain, sj.MPCConfig(num_particles=16, horizon=4))
    state = sj.make_state(colliding)
    rollout = stage_rollout(controller.setup, state, jnp.zeros((4, chain.dof)))
    term = SelfCollisionCost(margin=0.01).bind(robot)
    cost = np.asarray(term(rollout, None, None, chain))
    assert cost.shape == (4,)
    np.testing.assert_allclose(cost, 5000.0 * (d.max() + 0.01), rtol=1e-4)
    free = q[np.argmin(d)]
    free_rollout = stage_rollout(controller.setup, sj.make_state(free), jnp.zeros((4, chain.dof)))
    assert np.all(np.asarray(term(free_rollout, None, None, chain)) == 0)


def test_self_distance_batched_shapes(robot):
    model = robot.collision_model
    centres = jnp.zeros((2, 5, len(model.spheres.radii), 3))
    assert self_distance(model, centres).shape == (2, 5)


@pytest.mark.parametrize("bad", [-0.1, float("nan"), "x"])
def test_bad_margins_rejected(bad):
    with pytest.raises(ValueError, match="margin"):
        SelfCollisionCost(margin=bad)
    with pytest.raises(ValueError, match="margin"):
        WorldCollisionCost(margin=bad)


def test_bad_worlds_rejected():
    from storm_jax.world import Box, World

    with pytest.raises(TypeError, match="World"):
        WorldCollisionCost(world=((0.0, 0.0, 0.0),))
    with pytest.raises(ValueError, match="half_size"):
        World(boxes=(Box((0.0, 0.0, 0.0), (0.1, 0.0, 0.1)),))
    with pytest.raises(TypeError, match="boxes"):
        World(boxes=Box((0.0, 0.0, 0.0), (0.1, 0.1, 0.1)))
    with pytest.raises(TypeError):
        sj.costs.VoxelCollisionCost(sdf=np.zeros(3))


def test_posed_spheres_any_link_order():
    from storm_jax.robot.spheres import LinkSpheres

    rng = np.random.default_rng(3)
    spheres = LinkSpheres(np.array([2, 0, 2, 1]), rng.random((4, 3)).astype(np.float32), np.ones(4, np.float32))
    positions, rotations = rng.random((5, 3, 3)).astype(np.float32), rng.random((5, 3, 3, 3)).astype(np.float32)
    expected = positions[:, spheres.link_indices] + np.einsum("bsij,sj->bsi", rotations[:, spheres.link_indices],
                                                              spheres.centres)
    np.testing.assert_allclose(np.asarray(posed_spheres(spheres, positions, rotations)), expected, atol=1e-6)


def test_collision_model_tells_apart_chains_that_drive_more_joints():
    # Regression: a model cache's key once left out dof_indices, so the 8-joint chain (arm + one
    # finger) got the 7-joint chain's pair list. A driven finger is its own rigid body: more pairs.
    arm = sj.load_robot("franka_panda")
    with_finger = sj.load_robot("franka_panda", joint_names=arm.joint_names + ("panda_finger_joint1",))
    arm_pairs = len(arm.collision_model.pair_first)
    finger_pairs = len(with_finger.collision_model.pair_first)
    fresh = self_collision_pairs(with_finger.chain, with_finger.collision_model.spheres.link_indices,
                                 load_skip_pairs(with_finger.spheres_file))
    assert finger_pairs == len(fresh[0])
    assert finger_pairs > arm_pairs


def test_sphere_terms_take_the_robots_spheres_when_bound(robot, chain):
    """A term reads the spheres it was bound to (no lookup by the chain): unbound it refuses, bound
    to a robot without spheres make_mpc names the robot and the term before tracing, and an
    explicit spheres_file builds its own model on the robot's chain."""
    from storm_jax.robot.robot import Robot
    from storm_jax.world import Box, World

    world = World(boxes=(Box((0.4, 0.0, 0.4), (0.1, 0.1, 0.1)),))
    rollout = stage_rollout(sj.make_mpc(robot, sj.MPCConfig(num_particles=16, horizon=4)).setup,
                            sj.make_state(robot.configuration("start")), jnp.zeros((4, chain.dof)))
    with pytest.raises(ValueError, match="bind it to a robot"):
        SelfCollisionCost()(rollout, None, None, chain)
    with pytest.raises(ValueError, match="bind it to a robot"):
        WorldCollisionCost(world=world)(rollout, None, None, chain)
    bare = Robot.from_chain(chain)
    task = sj.ReachTask(costs=sj.storm_reacher_costs() + (SelfCollisionCost(),))
    with pytest.raises(ValueError, match=f"SelfCollisionCost needs collision spheres, and robot '{bare.name}'"):
        sj.make_mpc(bare, sj.MPCConfig(num_particles=16, horizon=4), task)
    with pytest.raises(ValueError, match="WorldCollisionCost needs collision spheres"):
        WorldCollisionCost().bind(bare)
    own = SelfCollisionCost(spheres_file=robot.spheres_file)
    bound = own.bind(bare)
    assert bound.model is not robot.collision_model and bound.model == robot.collision_model  # by content
    # two loads of one robot bind equal terms (static config: the same compiled step)
    again = SelfCollisionCost().bind(sj.load_robot("franka_panda", end_effector_link="panda_tcp"))
    assert again == SelfCollisionCost().bind(robot) and hash(again) == hash(SelfCollisionCost().bind(robot))
    np.testing.assert_array_equal(np.asarray(bound(rollout, None, None, chain)),
                                  np.asarray(SelfCollisionCost().bind(robot)(rollout, None, None, chain)))
    np.testing.assert_array_equal(np.asarray(own(rollout, None, None, chain)), np.asarray(bound(rollout, None, None, chain)))
    assert WorldCollisionCost().bind(robot).ignore_links == robot.static_links == ("panda_link0",)
    with pytest.raises(TypeError, match="make_mpc takes a Robot"):
        sj.make_mpc(robot.spheres_file)
