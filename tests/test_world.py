"""Primitive worlds (signed distances, padding, no recompiles), voxel SDFs, and the world costs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import storm_jax as sj
from storm_jax.controller import rollout as stage_rollout
from storm_jax.costs.collision import VoxelCollisionCost, WorldCollisionCost
from storm_jax.world import (
    FAR,
    Box,
    Capsule,
    Sphere,
    VoxelSDF,
    World,
    make_world,
    query_sdf,
    voxel_sdf_from_points,
    world_signed_distance,
)


def rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_hand_computed_distances():
    world = make_world(spheres=[(1, 0, 0, 0.5)])
    sd = np.asarray(world_signed_distance(world, jnp.array([[2.0, 0, 0], [1, 0, 0], [1, 0.2, 0]])))
    np.testing.assert_allclose(sd, [0.5, -0.5, -0.3], atol=1e-5)

    box = make_world(boxes=[dict(center=(0, 0, 1), half_size=(0.1, 0.2, 0.3))])
    points = jnp.array([[0.5, 0, 1], [0.0, 0, 1], [0.2, 0.4, 1.0], [0.05, 0, 1]])
    expected = [0.4, -0.1, np.hypot(0.1, 0.2), -0.05]
    np.testing.assert_allclose(np.asarray(world_signed_distance(box, points)), expected, atol=1e-5)

    capsule = make_world(capsules=[(0, 0, 0, 0, 0, 1, 0.1)])
    points = jnp.array([[0.5, 0, 0.5], [0, 0, 1.5], [0, 0, -0.3], [0.05, 0, 0.2]])
    np.testing.assert_allclose(np.asarray(world_signed_distance(capsule, points)), [0.4, 0.4, 0.2, -0.05], atol=1e-5)

    table = make_world(table_height=0.1)
    np.testing.assert_allclose(np.asarray(world_signed_distance(table, jnp.array([[3.0, 2, 0.5], [0, 0, 0]]))),
                               [0.4, -0.1], atol=1e-6)


def test_rotated_box_matches_brute_force():
    """Oriented box vs the distance to a dense sampling of its surface (sign from the inside test)."""
    centre, half, rotation = np.array([0.3, -0.2, 0.5]), np.array([0.15, 0.05, 0.1]), rotation_z(0.6)
    world = make_world(boxes=[dict(center=centre, half_size=half, rotation=rotation)])
    grid = np.linspace(-1, 1, 41)
    u, v = np.meshgrid(grid, grid)
    faces = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            local = np.zeros((u.size, 3))
            others = [a for a in range(3) if a != axis]
            local[:, axis] = sign
            local[:, others[0]], local[:, others[1]] = u.ravel(), v.ravel()
            faces.append(local * half)
    surface = np.concatenate(faces) @ rotation.T + centre
    points = np.random.default_rng(0).uniform(-0.3, 0.3, (300, 3)) + centre
    brute = np.linalg.norm(points[:, None] - surface[None], axis=-1).min(1)
    inside = np.all(np.abs((points - centre) @ rotation) <= half, axis=1)
    brute = np.where(inside, -brute, brute)
    assert inside.any() and (~inside).any()
    ours = np.asarray(world_signed_distance(world, jnp.asarray(points)))
    np.testing.assert_allclose(ours, brute, atol=0.006)  # surface sampling step 0.1 * half size


def test_union_padding_and_empty_world():
    world = make_world(spheres=[(0, 0, 0, 0.1)], boxes=[(1, 0, 0, 0.1, 0.1, 0.1)], max_spheres=4, max_boxes=3)
    assert world.sphere_centres.shape == (4, 3) and world.box_mask.tolist() == [True, False, False]
    sd = np.asarray(world_signed_distance(world, jnp.array([[0.5, 0, 0]])))
    np.testing.assert_allclose(sd, [0.4], atol=1e-5)  # padding (zeros) would have given less
    assert float(world_signed_distance(make_world(), jnp.zeros(3))) == FAR


def test_bad_worlds_rejected():
    with pytest.raises(ValueError, match="exceed"):
        make_world(spheres=[(0, 0, 0, 1)] * 3, max_spheres=2)
    with pytest.raises(ValueError, match="finite"):
        make_world(spheres=[(0, 0, np.nan, 1)])
    with pytest.raises(ValueError, match="half_size"):
        make_world(boxes=[dict(center=(0, 0, 0), half_size=(0, 1, 1))])
    with pytest.raises(ValueError, match="radii"):
        make_world(capsules=[(0, 0, 0, 1, 1, 1, -0.1)])


@pytest.fixture(scope="module")
def panda():
    return sj.load_robot("franka_panda", end_effector_link="panda_tcp")


@pytest.fixture(scope="module")
def panda_rollout(panda):
    chain = panda.chain
    controller = sj.make_mpc(chain, sj.MPCConfig(num_particles=16, horizon=4))
    start = np.asarray([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8], np.float32)
    return chain, stage_rollout(controller.setup, sj.make_state(start), jnp.zeros((4, chain.dof)))


def test_world_cost_from_the_world_model_does_not_recompile(panda, panda_rollout):
    chain, rollout = panda_rollout
    term = WorldCollisionCost(margin=0.02).bind(panda)
    traces = []

    @jax.jit
    def cost(world):
        traces.append(1)
        return term(rollout, None, world, chain)

    ee = np.asarray(rollout.ee_positions[0])
    near = sj.make_world_model(primitives=make_world(spheres=[(*ee, 0.05)]))
    far = sj.make_world_model(primitives=make_world(spheres=[(3.0, 3.0, 3.0, 0.05)], table_height=-0.5))
    hit, miss = np.asarray(cost(near)), np.asarray(cost(far))
    assert len(traces) == 1
    assert hit.shape == (4,) and np.all(hit > 0) and np.all(miss == 0)
    # The static fallback (a World in the term) gives the same cost as the same world in the world model.
    static = WorldCollisionCost(margin=0.02, world=World(spheres=(Sphere(tuple(ee), 0.05),))).bind(panda)
    np.testing.assert_allclose(np.asarray(static(rollout, None, None, chain)), hit, rtol=1e-5)


def test_world_cost_table_ignores_the_base(panda, panda_rollout):
    chain, rollout = panda_rollout
    # Base spheres reach below z = 0; they are ignored (the robot's static links, taken at bind), the
    # raised arm is clear of a z = 0 table.
    table = World(table_height=0.0)
    assert np.all(np.asarray(WorldCollisionCost(margin=0.0, world=table).bind(panda)(rollout, None, None, chain)) == 0)
    kept = WorldCollisionCost(margin=0.0, world=table, ignore_links=()).bind(panda)
    assert np.all(np.asarray(kept(rollout, None, None, chain)) > 0)


def test_voxel_sdf_of_a_sphere_cloud():
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(20000, 3))
    centre, radius, voxel = np.array([0.5, 0.0, 0.4]), 0.2, 0.02
    cloud = centre + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    origin = centre - 0.5
    sdf = voxel_sdf_from_points(cloud, origin, (51, 51, 51), voxel)
    queries = centre + rng.uniform(-0.45, 0.45, (500, 3))
    exact = np.linalg.norm(queries - centre, axis=1) - radius
    ours = np.asarray(jax.jit(query_sdf)(sdf, jnp.asarray(queries)))
    assert (exact < 0).any()
    assert np.abs(ours - exact).max() < 1.5 * voxel  # voxelisation: about one voxel
    beyond = np.asarray(query_sdf(sdf, jnp.asarray([centre + [2.0, 0, 0]])))
    assert beyond[0] > 1.5  # outside the grid: far stays far
    with pytest.raises(ValueError, match="inside the grid"):
        voxel_sdf_from_points(cloud + 10, origin, (5, 5, 5), voxel)


def test_query_sdf_is_trilinear_interpolation_with_or_without_the_corner_table():
    """query_sdf (8 gathers) and query_sdf with cell_corners (1 gather) against scipy's order-1
    map_coordinates on a random non-cubic grid, inside it and on its faces and corners; outside,
    the clamped value plus the distance to the grid box."""
    from scipy import ndimage

    from storm_jax.world import cell_corners

    rng = np.random.default_rng(3)
    values = rng.normal(size=(7, 5, 4)).astype(np.float32)
    sdf = VoxelSDF(values=jnp.asarray(values), origin=jnp.asarray([0.1, -0.2, 0.3], jnp.float32),
                   voxel_size=jnp.asarray(0.05, jnp.float32))
    index = rng.uniform(0, np.array(values.shape) - 1, (400, 3))
    index[:8] = np.array([[a, b, c] for a in (0, 6) for b in (0, 4) for c in (0, 3)])  # the grid's corners
    index[8:20, 1] = 4.0  # on the last face (the clamped cell's far side)
    points = np.asarray(sdf.origin) + 0.05 * index
    expected = ndimage.map_coordinates(values.astype(np.float64), index.T, order=1)
    plain = np.asarray(jax.jit(query_sdf)(sdf, jnp.asarray(points, jnp.float32)))
    corners = cell_corners(sdf)
    assert corners.shape == (6 * 4 * 3, 8)
    tabled = np.asarray(jax.jit(query_sdf)(sdf, jnp.asarray(points, jnp.float32), corners))
    np.testing.assert_allclose(plain, expected, atol=1e-5)
    np.testing.assert_allclose(tabled, expected, atol=1e-5)
    outside = np.asarray(sdf.origin) + 0.05 * np.array([[-2.0, 1.0, 1.0], [3.0, 1.0, 7.0]])
    clamped_index = np.array([[0.0, 1.0, 1.0], [3.0, 1.0, 3.0]])
    expected_outside = ndimage.map_coordinates(values.astype(np.float64), clamped_index.T, order=1) + 0.05 * np.array([2.0, 4.0])
    np.testing.assert_allclose(np.asarray(query_sdf(sdf, outside, corners)), expected_outside, atol=1e-5)
    with pytest.raises(ValueError, match="cell_corners"):
        query_sdf(sdf, points, corners[:-1])


def test_voxel_cost(panda, panda_rollout):
    chain, rollout = panda_rollout
    ee = np.asarray(rollout.ee_positions[0])
    cloud = ee + np.random.default_rng(0).uniform(-0.05, 0.05, (2000, 3))
    sdf = voxel_sdf_from_points(cloud, ee - 0.3, (31, 31, 31), 0.02)
    cost = np.asarray(VoxelCollisionCost(sdf=sdf).bind(panda)(rollout, None, None, chain))
    assert cost.shape == (4,) and np.all(cost > 0)
    assert VoxelCollisionCost(sdf=sdf) == VoxelCollisionCost(sdf=sdf)  # same object: same config
    assert hash(VoxelCollisionCost(sdf=sdf))  # hashable (a static jit argument)


def test_world_description_and_its_arrays_agree():
    world = World(boxes=(Box((0.4, 0.0, 0.2), (0.1, 0.1, 0.2), (np.cos(0.3), 0.0, 0.0, np.sin(0.3))),),
                  spheres=(Sphere((0.5, 0.2, 0.6), 0.1),), capsules=(Capsule((0.0, 0.5, 0.1), (0.0, 0.5, 0.7), 0.05),),
                  table_height=0.05)
    rows = make_world(spheres=[(0.5, 0.2, 0.6, 0.1)], capsules=[(0.0, 0.5, 0.1, 0.0, 0.5, 0.7, 0.05)],
                      boxes=[dict(center=(0.4, 0.0, 0.2), half_size=(0.1, 0.1, 0.2),
                                  quaternion=(np.cos(0.3), 0.0, 0.0, np.sin(0.3)))], table_height=0.05,
                      max_spheres=1, max_boxes=1, max_capsules=1)
    points = np.random.default_rng(0).uniform(-0.2, 0.9, (200, 3)).astype(np.float32)
    np.testing.assert_allclose(world_signed_distance(world.arrays(), points), world_signed_distance(rows, points),
                               atol=1e-6)
    padded = world.arrays(max_spheres=4, max_boxes=3, max_capsules=2)
    assert padded.sphere_centres.shape == (4, 3)
    np.testing.assert_allclose(world_signed_distance(padded, points), world_signed_distance(rows, points), atol=1e-6)
    assert hash(world) == hash(World(boxes=world.boxes, spheres=world.spheres, capsules=world.capsules,
                                     table_height=0.05))
    assert World().empty and not world.empty
    with pytest.raises(ValueError, match="radius"):
        Capsule((0, 0, 0), (0, 0, 1), 0.0)
    with pytest.raises(TypeError, match="Sphere"):
        World(spheres=(Box((0, 0, 0), (1, 1, 1)),))


def test_world_model_checks_and_static_sdfs_compare_by_content():
    """make_world_model refuses wrong kinds and non-finite values before tracing; a VoxelSDF baked
    into a VoxelCollisionCost is static config compared by its content, not by object identity."""
    world = make_world(spheres=[(0.5, 0.0, 0.4, 0.1)])
    model = sj.make_world_model(primitives=world)
    assert model.voxel_sdf is None and model.scene_code is None
    assert model.primitives.sphere_centres.dtype == jnp.float32
    with pytest.raises(TypeError, match="world.primitives must be a PrimitiveWorld"):
        sj.make_world_model(primitives=World(table_height=0.0))
    with pytest.raises(TypeError, match="world.voxel_sdf must be a VoxelSDF"):
        sj.make_world_model(voxel_sdf=np.zeros((4, 4, 4)))
    with pytest.raises(TypeError, match="world.scene_code must be a SceneCode"):
        sj.make_world_model(scene_code=np.zeros(3))
    with pytest.raises(ValueError, match="world.primitives contains NaN"):
        sj.make_world_model(primitives=world.replace(sphere_radii=world.sphere_radii.at[0].set(np.inf)))
    with pytest.raises(TypeError, match="WorldModel"):
        sj.world.check_world_model(world)  # a bare PrimitiveWorld is not the world model

    points = np.random.default_rng(0).uniform(-0.2, 0.2, (50, 3))
    sdf = voxel_sdf_from_points(points, (-0.3, -0.3, -0.3), (8, 8, 8), 0.08)
    same = voxel_sdf_from_points(points.copy(), (-0.3, -0.3, -0.3), (8, 8, 8), 0.08)  # another object, same data
    other = sdf.replace(values=sdf.values + 0.01)
    assert same is not sdf
    assert VoxelCollisionCost(sdf=sdf) == VoxelCollisionCost(sdf=same)
    assert hash(VoxelCollisionCost(sdf=sdf)) == hash(VoxelCollisionCost(sdf=same))
    assert VoxelCollisionCost(sdf=sdf) != VoxelCollisionCost(sdf=other)
