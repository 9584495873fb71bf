"""Sphere fitting (storm_jax.robot.spheres) and experiments/add_robot.py, against independent checks:
random surface points drawn here (area-weighted, numpy), clamp-based distances to the primitives
written here, a closed-form contact rate, and MuJoCo placing the written URDF's spheres."""

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from storm_jax.robot import load_robot
from storm_jax.robot.chain import load_chain
from storm_jax.robot.spheres import (
    SphereFitConfig,
    fit_link_spheres,
    primitive_signed_distance,
    read_collision_primitives,
)
from storm_jax.sim.checks import link_pair_contact_rates

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def _link(name, collisions="", mass=1.0):
    inertial = f'<inertial><mass value="{mass}"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>'
    return f'<link name="{name}">{inertial}{collisions}</link>'


def _collision(geometry, xyz="0 0 0", rpy="0 0 0"):
    return f'<collision><origin xyz="{xyz}" rpy="{rpy}"/><geometry>{geometry}</geometry></collision>'


def _joint(name, parent, child, xyz):
    return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="0 0 0"/><axis xyz="0 0 1"/>'
            f'<limit lower="-3.14159265" upper="3.14159265" effort="10" velocity="2"/></joint>')


def write_urdf(path, links, joints=()):
    path.write_text('<?xml version="1.0"?><robot name="toy">' + "".join(links) + "".join(joints) + "</robot>")
    return path


# a link with a rotated box, a tilted cylinder and a sphere, overlapping
MIXED = [_collision('<box size="0.2 0.08 0.05"/>', "0.1 0 0", "0.3 0.2 0.5"),
         _collision('<cylinder radius="0.04" length="0.25"/>', "0 0.05 0.1", "1.0 0 0.4"),
         _collision('<sphere radius="0.05"/>', "-0.05 -0.05 0")]


def random_surface_points(primitive, count, rng):
    """Area-weighted uniform points [count, 3] (link frame) on a primitive's surface."""
    if primitive.kind == "sphere":
        v = rng.normal(size=(count, 3))
        local = primitive.size[0] * v / np.linalg.norm(v, axis=1, keepdims=True)
    elif primitive.kind == "box":
        b = np.asarray(primitive.size)
        areas = np.array([b[1] * b[2], b[0] * b[2], b[0] * b[1]])
        axis = rng.choice(3, count, p=areas / areas.sum())
        local = rng.uniform(-b, b, (count, 3))
        local[np.arange(count), axis] = np.where(rng.random(count) < 0.5, -1, 1) * b[axis]
    else:
        radius, half = primitive.size
        side, cap = 2 * np.pi * radius * 2 * half, np.pi * radius**2
        part = rng.choice(3, count, p=np.array([side, cap, cap]) / (side + 2 * cap))
        angle = rng.uniform(0, 2 * np.pi, count)
        rho = np.where(part == 0, radius, radius * np.sqrt(rng.random(count)))
        z = np.where(part == 0, rng.uniform(-half, half, count), np.where(part == 1, -half, half))
        local = np.stack([rho * np.cos(angle), rho * np.sin(angle), z], -1)
    return local @ primitive.rotation.T + primitive.translation


def outside_distance(primitive, points):
    """Distance [n] of link-frame points to the primitive, 0 inside: by clamping into it."""
    local = (points - primitive.translation) @ primitive.rotation
    if primitive.kind == "sphere":
        return np.maximum(np.linalg.norm(local, axis=1) - primitive.size[0], 0)
    if primitive.kind == "box":
        b = np.asarray(primitive.size)
        return np.linalg.norm(local - np.clip(local, -b, b), axis=1)
    radius, half = primitive.size
    rho = np.linalg.norm(local[:, :2], axis=1)
    return np.hypot(np.maximum(rho - radius, 0), np.maximum(np.abs(local[:, 2]) - half, 0))


def test_fit_covers_random_surface_points_and_keeps_its_excess_bound(tmp_path):
    primitives = read_collision_primitives(write_urdf(tmp_path / "one.urdf", [_link("body", "".join(MIXED))]))["body"]
    # max_spheres is a hard bound that would grow the excess past 0.02 (8 spheres do not cover
    # this link within it): room for as many as the bound needs
    config = SphereFitConfig(max_spheres=256, max_excess=0.02, resolution=0.005)
    fit = fit_link_spheres(primitives, config)
    assert len(fit.spheres) > 8
    spheres = fit.spheres
    assert spheres.shape[1] == 4 and np.all(spheres[:, 3] > 0)
    rng = np.random.default_rng(7)
    for primitive in primitives:
        points = random_surface_points(primitive, 20_000, rng)
        gap = (np.linalg.norm(points[:, None] - spheres[None, :, :3], axis=-1) - spheres[None, :, 3]).min(1)
        # every random surface point is inside a sphere (1e-12: round-off on the kept sphere's own surface)
        assert gap.max() <= 1e-12, (primitive.kind, gap.max())
    # no point of any sphere lies further than the excess bound from the geometry
    directions = rng.normal(size=(4000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    shell = (spheres[:, None, :3] + spheres[:, None, 3:] * directions[None]).reshape(-1, 3)
    protrusion = np.min([outside_distance(p, shell) for p in primitives], 0)
    assert protrusion.max() <= fit.excess + 1e-6 and fit.excess <= config.max_excess
    # the sphere primitive is kept as it is
    kept = [p for p in primitives if p.kind == "sphere"][0]
    assert np.any(np.all(np.isclose(spheres, np.append(kept.translation, kept.size[0])), axis=1))


def test_fit_meets_the_target_count_when_it_can():
    from storm_jax.robot.spheres import CollisionPrimitive

    tube = CollisionPrimitive("tube", "cylinder", np.eye(3), np.zeros(3), (0.05, 0.2))
    loose = fit_link_spheres([tube], SphereFitConfig(max_spheres=6, max_excess=0.05))
    tight = fit_link_spheres([tube], SphereFitConfig(max_spheres=64, max_excess=0.015))
    assert len(loose.spheres) <= 6
    # a tighter bound needs more spheres and protrudes less (volume: no sphere bigger than allowed)
    assert len(tight.spheres) > len(loose.spheres) and tight.excess < loose.excess
    assert tight.spheres[:, 3].max() <= 0.05 + 0.015 + 1e-9
    # max_spheres is a hard bound: 6 spheres at a bound they cannot meet grow the excess instead
    capped = fit_link_spheres([tube], SphereFitConfig(max_spheres=6, max_excess=0.015))
    assert len(capped.spheres) <= 6 and capped.excess > 0.015


def test_signed_distance_matches_a_dense_surface_sample(tmp_path):
    primitives = read_collision_primitives(write_urdf(tmp_path / "one.urdf", [_link("body", "".join(MIXED))]))["body"]
    rng = np.random.default_rng(3)
    for primitive in primitives:
        surface = random_surface_points(primitive, 40_000, rng)
        queries = primitive.translation + rng.normal(0, 0.08, (200, 3))
        nearest = np.linalg.norm(queries[:, None] - surface[None], axis=-1).min(1)
        signed = primitive_signed_distance(primitive, queries)
        outside = outside_distance(primitive, queries) > 0
        assert np.all((signed > 0) == outside)
        # |sd| is the distance to the surface, up to the sample's spacing (~2 mm here)
        np.testing.assert_allclose(np.abs(signed), nearest, atol=4e-3)


def test_bad_urdfs_get_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        read_collision_primitives(tmp_path / "missing.urdf")
    # meshes are fitted (tests/test_add_robot_mesh.py); a missing mesh file is an error naming it
    mesh = write_urdf(tmp_path / "mesh.urdf", [_link("body", _collision('<mesh filename="body.stl"/>'))])
    with pytest.raises(FileNotFoundError, match=r"mesh 'body.stl' not found"):
        read_collision_primitives(mesh)
    unknown = write_urdf(tmp_path / "cone.urdf", [_link("body", _collision('<cone radius="0.1"/>'))])
    with pytest.raises(ValueError, match=r"link 'body' has a collision geometry of cone; sphere fitting takes one of"):
        read_collision_primitives(unknown)
    bare = write_urdf(tmp_path / "bare.urdf", [_link("body")])
    with pytest.raises(ValueError, match="no collision geometry"):
        read_collision_primitives(bare)
    flat = write_urdf(tmp_path / "flat.urdf", [_link("body", _collision('<box size="0.1 0 0.1"/>'))])
    with pytest.raises(ValueError, match="non-positive size"):
        read_collision_primitives(flat)
    with pytest.raises(ValueError, match="must exceed the coverage margin"):
        SphereFitConfig(max_excess=0.003, resolution=0.005)


def toy_arm(tmp_path, base, first, second, height=0.0):
    """base (fixed to the world) - joint 1 at (0, 0, height) - link1 - joint 2 0.3 m along x - link2."""
    return write_urdf(tmp_path / "toy.urdf", [_link("base", base), _link("link1", first), _link("link2", second)],
                      [_joint("joint1", "base", "link1", f"0 0 {height}"), _joint("joint2", "link1", "link2", "0.3 0 0")])


def test_contact_rates_follow_mujocos_filter_and_the_geometry(tmp_path):
    ball = '<sphere radius="0.05"/>'
    urdf = toy_arm(tmp_path, _collision(ball), _collision(ball),
                   _collision(ball) + _collision(ball, "0.3 0 0"))
    rates = link_pair_contact_rates(urdf, samples=2000, seed=1)
    # base and link1 always overlap at the origin (MuJoCo tests a root link's child: the root is
    # welded to the world); link1 - link2 is parent and child: filtered out
    assert rates[("base", "link1")] == 1.0 and ("link1", "link2") not in rates
    # link2's tip is 0.6 |cos(q2 / 2)| from the base's ball: contact when that is < 0.1, i.e.
    # |q2| > 2 acos(1/6), for q2 uniform in [-pi, pi]
    expected = (math.pi - 2 * math.acos(1 / 6)) / math.pi
    assert abs(rates[("base", "link2")] - expected) < 4 * math.sqrt(expected * (1 - expected) / 2000)


def test_add_robot_writes_a_folder_that_loads_and_simulates(tmp_path, monkeypatch):
    # a post 0.3 m high, a box arm lying on it, a cylinder forearm
    urdf = toy_arm(tmp_path, _collision('<cylinder radius="0.06" length="0.3"/>', "0 0 0.15"),
                   _collision('<box size="0.3 0.05 0.05"/>', "0.15 0 0.03"),
                   _collision('<cylinder radius="0.03" length="0.25"/>', "0.12 0 0.03", "0 1.5707963 0"), height=0.3)
    monkeypatch.syspath_prepend(str(EXPERIMENTS))
    import add_robot

    output = tmp_path / "toy_arm"
    assert add_robot.main([str(urdf), "--output", str(output), "--resolution", "0.01", "--max-excess", "0.03",
                           "--pair-samples", "300", "--rerun", str(tmp_path / "spheres.rrd")]) == 0
    assert sorted(p.name for p in output.iterdir()) == ["collision_spheres.json", "robot.json", "spheres.png", "toy.urdf"]
    robot = load_robot(output)
    document = json.loads(Path(robot.spheres_file).read_text())
    assert document["fit"]["total_spheres"] == sum(len(s) for s in document["spheres"].values())
    assert all(row["surface_coverage"] == 1.0 for row in document["fit"]["links"].values())
    assert ["base", "link1"] in document["skip_pairs"]  # the cylinder and the box touch at every angle
    # the written URDF keeps the kinematics and carries the spheres as its collision geometry
    source, written = load_chain(urdf), robot.chain
    np.testing.assert_array_equal(source.origin_translation, written.origin_translation)
    model = mujoco.MjModel.from_xml_path(robot.urdf_path)
    data = mujoco.MjData(model)
    start = robot.configuration("start")
    data.qpos[:] = start
    mujoco.mj_forward(model, data)
    spheres = [(link, row) for link, rows in document["spheres"].items() for row in rows]
    assert model.ngeom == len(spheres) and set(model.geom_type.tolist()) == {int(mujoco.mjtGeom.mjGEOM_SPHERE)}
    np.testing.assert_allclose(model.geom_size[:, 0], [row[3] for _, row in spheres])
    for geom, (link, row) in enumerate(spheres):
        body = model.body(link).id
        expected = data.xpos[body] + data.xmat[body].reshape(3, 3) @ row[:3]
        np.testing.assert_allclose(data.geom_xpos[geom], expected, atol=1e-9)
    # the chosen start has no contact but between skipped pairs
    skipped = {tuple(sorted(p)) for p in document["skip_pairs"]}
    touching = {tuple(sorted((model.body(model.geom_bodyid[c.geom[0]]).name, model.body(model.geom_bodyid[c.geom[1]]).name)))
                for c in data.contact[:data.ncon] if c.dist < 0}
    assert touching <= skipped
    # the recording holds every primitive and every link's spheres (and rerun's properties entity)
    cli = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    stats = subprocess.run([cli, "rrd", "stats", str(tmp_path / "spheres.rrd")], capture_output=True, text=True,
                           env=dict(os.environ, RERUN_ANALYTICS="0"))
    assert stats.returncode == 0, stats.stderr
    assert f"num_entity_paths = {3 + len(document['spheres']) + 1}" in stats.stdout
    with pytest.raises(SystemExit, match="would overwrite the input"):
        add_robot.main([str(output / "toy.urdf"), "--output", str(output), "--no-plot"])


def test_ur5e_spheres_are_the_tools_fit():
    """The committed UR5e spheres are what add_robot.py fits to ur5e_primitives.urdf (two links; the
    fit is deterministic), and its plant URDF has the primitives URDF's kinematics."""
    robot = load_robot("ur5e")
    folder = Path(robot.urdf_path).parent
    document = json.loads((folder / "collision_spheres.json").read_text())
    primitives = read_collision_primitives(folder / "ur5e_primitives.urdf")
    settings = document["fit"]["config"]
    config = SphereFitConfig(max_spheres=settings["max_spheres"], max_excess=settings["max_excess_m"],
                             resolution=settings["resolution_m"], candidate_spacing=settings["candidate_spacing_m"],
                             coverage_margin=settings["coverage_margin_m"])
    for link in ("wrist_1_link", "wrist_3_link"):
        np.testing.assert_allclose(document["spheres"][link], fit_link_spheres(primitives[link], config).spheres,
                                   atol=1e-5)
    source = load_chain(folder / "ur5e_primitives.urdf", "base_link", "tool0")
    np.testing.assert_array_equal(source.origin_translation, robot.chain.origin_translation)
    np.testing.assert_array_equal(source.origin_rotation, robot.chain.origin_rotation)
    assert source.link_names == robot.chain.link_names
