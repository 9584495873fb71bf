"""Arms nobody prepared: mesh collision geometry fitted with spheres (storm_jax.robot.spheres on a
mesh's convex hull), --max-spheres as a hard bound, the warnings and derived plant gains of
experiments/add_robot.py, and a random mesh arm (experiments/mesh_arm.py) that reaches its goals
on the kinematic plant with nothing else done."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from storm_jax.robot.spheres import CollisionPrimitive, SphereFitConfig, fit_link_spheres, primitive_signed_distance, read_collision_primitives

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def one_link_urdf(folder: Path, geometry: str) -> Path:
    inertial = '<inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>'
    path = folder / "one.urdf"
    path.write_text(f'<?xml version="1.0"?><robot name="one"><link name="body">{inertial}<collision>'
                    f'<origin xyz="0.1 0 0.05" rpy="0 0.4 0"/><geometry>{geometry}</geometry></collision></link></robot>')
    return path


def test_a_mesh_is_fitted_as_its_hull_within_max_spheres(tmp_path):
    # a box mesh, scaled x2 in the URDF: its hull is the box, so the box primitive is the reference
    trimesh.creation.box(extents=(0.15, 0.03, 0.04)).export(tmp_path / "bar.stl")
    primitives = read_collision_primitives(one_link_urdf(tmp_path, '<mesh filename="bar.stl" scale="2 2 2"/>'))
    (mesh,) = primitives["body"]
    assert mesh.kind == "mesh" and np.allclose(mesh.size, (0.15, 0.03, 0.04))
    box = CollisionPrimitive("body", "box", mesh.rotation, mesh.translation, (0.15, 0.03, 0.04))
    rng = np.random.default_rng(0)
    inside = box.to_link(rng.uniform(-1, 1, (500, 3)) * (0.15, 0.03, 0.04))
    outside = box.to_link(rng.normal(0, 0.3, (500, 3)))
    np.testing.assert_allclose(primitive_signed_distance(mesh, inside), primitive_signed_distance(box, inside),
                               atol=1e-7)  # exact inside (up to STL's float32 vertices)
    beyond = primitive_signed_distance(box, outside) > 0
    assert np.all((primitive_signed_distance(mesh, outside) > 0) == beyond)  # the sign exactly outside
    # the default bound is met; a tight excess with 3 spheres grows the excess instead of the count
    for config in (SphereFitConfig(resolution=0.01), SphereFitConfig(max_spheres=3, max_excess=0.01, resolution=0.01)):
        fit = fit_link_spheres(primitives["body"], config)
        assert len(fit.spheres) <= config.max_spheres
        surface = trimesh.creation.box(extents=(0.3, 0.06, 0.08)).sample(5000, seed=1)
        points = mesh.to_link(surface)
        gap = (np.linalg.norm(points[:, None] - fit.spheres[None, :, :3], axis=-1) - fit.spheres[None, :, 3]).min(1)
        assert gap.max() <= 1e-9  # every random surface point is covered
    assert len(fit.spheres) <= 3 and fit.excess > 0.01
    tight = fit_link_spheres(primitives["body"], SphereFitConfig(max_spheres=64, max_excess=0.025, resolution=0.01))
    assert len(tight.spheres) > 3 and tight.excess <= 0.025  # the excess bound holds when the count allows it


def test_mesh_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"mesh 'package://arm/meshes/gone.stl' not found; looked at"):
        read_collision_primitives(one_link_urdf(tmp_path, '<mesh filename="package://arm/meshes/gone.stl"/>'))
    (tmp_path / "junk.stl").write_text("not a mesh")
    with pytest.raises(ValueError, match="junk.stl"):
        read_collision_primitives(one_link_urdf(tmp_path, '<mesh filename="junk.stl"/>'))
    trimesh.creation.box(extents=(0.1, 0.1, 0.1)).export(tmp_path / "cube.obj")
    with pytest.raises(ValueError, match="non-positive scale"):
        read_collision_primitives(one_link_urdf(tmp_path, '<mesh filename="cube.obj" scale="1 0 1"/>'))
    cube = read_collision_primitives(one_link_urdf(tmp_path, '<mesh filename="cube.obj"/>'))["body"]
    with pytest.raises(ValueError, match="more than max_spheres 1"):
        spheres = [CollisionPrimitive("body", "sphere", np.eye(3), np.full(3, x), (0.05,)) for x in (0.0, 0.2)]
        fit_link_spheres(spheres + list(cube), SphereFitConfig(max_spheres=1))


@pytest.fixture(scope="module")
def added_arm(tmp_path_factory):
    """A random 6-joint mesh arm, through add_robot.py at small settings (and its printout)."""
    import contextlib
    import io

    sys.path.insert(0, str(EXPERIMENTS))
    try:
        import add_robot
        import mesh_arm
    finally:
        sys.path.remove(str(EXPERIMENTS))
    folder = tmp_path_factory.mktemp("mesh_arm")
    urdf = mesh_arm.write_mesh_arm(folder / "source", joints=6, seed=3)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert add_robot.main([str(urdf), "--output", str(folder / "robot"), "--resolution", "0.015",
                               "--max-spheres", "4", "--pair-samples", "200", "--no-plot"]) == 0
    return folder / "robot", printed.getvalue()


def test_add_robot_takes_a_mesh_urdf_and_derives_what_it_lacks(added_arm):
    from storm_jax.robot import load_robot
    from storm_jax.sim.scene import derived_joint_gains

    folder, printed = added_arm
    document = json.loads((folder / "collision_spheres.json").read_text())
    assert len(document["spheres"]) == 7 and all(len(s) <= 4 for s in document["spheres"].values())
    assert all(row["surface_coverage"] == 1.0 for row in document["fit"]["links"].values())
    assert {p["kind"] for rows in document["primitives"].values() for p in rows} == {"mesh"}
    joints = ", ".join(f"joint{i}" for i in range(1, 7))
    assert f"no acceleration_limits for joints {joints}" in printed and "MPCConfig.max_acceleration (5 rad/s^2)" in printed
    assert f"no jerk_limits for joints {joints}" in printed
    description = json.loads((folder / "robot.json").read_text())
    robot = load_robot(folder)
    stiffness, damping = derived_joint_gains(robot.replace(stiffness=None, damping=None))
    assert robot.stiffness == stiffness == tuple(description["stiffness"]) and robot.damping == damping
    # the rule: critically damped at 20 rad/s on each joint's (floored) inertia, the base joints stiffest
    np.testing.assert_allclose(np.array(stiffness) / np.array(damping), 10.0, rtol=1e-3)
    assert stiffness[1] == max(stiffness) and min(stiffness) >= 0.1 * max(stiffness) - 1e-3


def test_a_new_mesh_arm_reaches_its_goals_on_the_kinematic_plant(added_arm):
    import storm_jax as sj
    from storm_jax import sim
    from storm_jax.bench.goals import sample_goal_set
    from storm_jax.costs.terms import default_min_manipulability
    from storm_jax.sim.episodes import run_episodes

    folder, _ = added_arm
    robot = sj.load_robot(folder)
    start = robot.configuration("start")
    # the goal set's manipulability floor is the arm's (ManipulabilityCost's threshold, scaled for it)
    assert robot.manipulability_scale < 0.6  # a 6-joint arm of this size: well below the Panda
    threshold = default_min_manipulability(sj.ReachTask().costs, robot)
    goal_set = sample_goal_set(robot, "global", 2, 0, start, min_manipulability=threshold)
    goals = sj.ik_postures(robot, goal_set.goals, start, 0)
    controller = sj.make_mpc(robot, sj.MPCConfig(num_particles=96, horizon=20), sj.ReachTask())
    loop = sim.make_closed_loop(controller, sim.make_kinematic_plant(robot.chain, 0.02), sim.LoopConfig(num_steps=125))
    log = run_episodes(loop, np.repeat(start[None], 2, 0), goals, 0)
    metrics = sim.episode_metrics(log, robot.chain)
    assert metrics["held_to_end"].all(), metrics["final_position_error"]


def test_the_manipulability_threshold_scales_with_the_arm():
    import storm_jax as sj
    from storm_jax.costs.terms import ManipulabilityCost, default_min_manipulability
    from storm_jax.robot.kinematics import manipulability_scale

    for name in ("franka_panda", "ur5e", "franka_fr3"):  # every shipped arm carries what the rule gives
        robot = sj.load_robot(name)
        assert robot.manipulability_scale == manipulability_scale(robot.chain), name
    panda = sj.load_robot("franka_panda")
    assert panda.manipulability_scale == 1.0  # the reference arm
    half = panda.replace(manipulability_scale=0.5)
    task = sj.ReachTask().bind(half)
    (term,) = [t for t in task.costs if isinstance(t, ManipulabilityCost)]
    assert term.threshold == 0.025 == default_min_manipulability(sj.ReachTask().costs, half)
    (again,) = [t for t in task.bind(half).costs if isinstance(t, ManipulabilityCost)]
    assert again.threshold == 0.025  # a bound task bound again is not scaled twice
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="manipulability_scale must be a finite number > 0"):
            panda.replace(manipulability_scale=bad)
