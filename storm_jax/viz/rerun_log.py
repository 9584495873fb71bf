"""Rerun recordings of reaching episodes: the robot's collision spheres at every control step,
the goal frame, the end-effector trace and the top sampled end-effector paths of each step.

Headless: writes an `.rrd` file that `rerun FILE.rrd` opens later.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import jax
import numpy as np

from storm_jax.geometry import quaternion_to_matrix
from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.kinematics import forward_kinematics
from storm_jax.robot.spheres import LinkSpheres, sphere_centres

_AXIS_COLOURS = np.array([[230, 60, 60], [60, 200, 60], [60, 90, 230]], np.uint8)


def record_episodes(path: str | Path, chain: KinematicChain, spheres: LinkSpheres, episodes: Sequence[dict],
                    control_dt: float, application: str = "storm_jax") -> Path:
    """Writes one recording holding every episode under `episode_<i>/`.

    Each episode dict holds `joint_positions` [steps, dof], `goal_position` [3],
    `goal_quaternion` [4] (w, x, y, z) and optionally `top_ee_paths` [steps, k, horizon, 3],
    `target_positions` [steps, 3] (a moving target: its true position at each step),
    `perceived_positions` [steps, 3] (where the controller believed it was), `ball_positions`
    [steps, 3] with `ball_radius` (a ball on a tray), `tray_outlines` [steps, 5, 3] (the tray's
    closed outline), `boxes` [n, 2, 3] (axis-aligned obstacles: centre and half size per box,
    metres), `spheres` [n, 4] (sphere obstacles: centre and radius), `moving_positions` [steps, 3]
    with `moving_radius` (a moving ball obstacle) and `cloud_points` [steps, P, 3] with
    `cloud_valid` [steps, P] (a perceived point cloud: its valid points are logged).
    """
    try:
        import rerun as rr  # imported here: the library itself never imports rerun
    except ImportError as missing:
        raise ImportError("recordings need rerun-sdk: pip install 'storm_jax[experiments]'") from missing

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recording = rr.RecordingStream(application)
    recording.save(str(path))
    ee = chain.end_effector
    poses = jax.jit(jax.vmap(lambda q: forward_kinematics(chain, q)))
    centres_of = jax.jit(jax.vmap(lambda p, r: sphere_centres(spheres, p, r)))
    radii = np.asarray(spheres.radii)
    for index, episode in enumerate(episodes):
        root = f"episode_{index}"
        joints = np.asarray(episode["joint_positions"], np.float32)
        link_poses = poses(joints)
        centres = np.asarray(centres_of(link_poses.positions, link_poses.rotations))
        ee_path = np.asarray(link_poses.positions[:, ee])
        goal_position = np.asarray(episode["goal_position"], np.float32)
        goal_rotation = np.asarray(quaternion_to_matrix(np.asarray(episode["goal_quaternion"], np.float32)))
        recording.set_time("time", duration=0.0)
        recording.log(f"{root}/goal", rr.Arrows3D(origins=np.repeat(goal_position[None], 3, 0),
                                                   vectors=0.1 * goal_rotation.T, colors=_AXIS_COLOURS))
        boxes = episode.get("boxes")
        if boxes is not None and len(boxes):
            boxes = np.asarray(boxes, np.float32)
            recording.log(f"{root}/obstacles", rr.Boxes3D(centers=boxes[:, 0], half_sizes=boxes[:, 1],
                                                          colors=[200, 120, 60]))
        spheres_ = episode.get("spheres")
        if spheres_ is not None and len(spheres_):
            spheres_ = np.asarray(spheres_, np.float32)
            recording.log(f"{root}/obstacle_spheres", rr.Points3D(spheres_[:, :3], radii=spheres_[:, 3],
                                                                  colors=[200, 120, 60]))
        moving, clouds, cloud_valid = (episode.get(k) for k in ("moving_positions", "cloud_points", "cloud_valid"))
        top_paths = episode.get("top_ee_paths")
        targets, perceived = episode.get("target_positions"), episode.get("perceived_positions")
        balls, outlines = episode.get("ball_positions"), episode.get("tray_outlines")
        for step in range(len(joints)):
            recording.set_time("time", duration=step * control_dt)
            recording.log(f"{root}/robot", rr.Points3D(centres[step], radii=radii, colors=[200, 200, 210]))
            recording.log(f"{root}/ee_trace", rr.LineStrips3D([ee_path[: step + 1]], colors=[20, 20, 20]))
            if targets is not None:
                recording.log(f"{root}/target", rr.Points3D(np.asarray(targets[step])[None], radii=0.012,
                                                            colors=[230, 60, 60]))
            if perceived is not None:
                recording.log(f"{root}/perceived_target", rr.Points3D(np.asarray(perceived[step])[None], radii=0.008,
                                                                      colors=[240, 180, 40]))
            if balls is not None:
                recording.log(f"{root}/ball", rr.Points3D(np.asarray(balls[step])[None],
                                                          radii=float(episode.get("ball_radius", 0.02)),
                                                          colors=[240, 120, 20]))
            if outlines is not None:
                recording.log(f"{root}/tray", rr.LineStrips3D([np.asarray(outlines[step])], colors=[90, 160, 90]))
            if moving is not None:
                recording.log(f"{root}/moving_obstacle", rr.Points3D(np.asarray(moving[step])[None],
                                                                     radii=float(episode.get("moving_radius", 0.05)),
                                                                     colors=[200, 60, 160]))
            if clouds is not None:
                points = np.asarray(clouds[step])[np.asarray(cloud_valid[step], bool)]
                recording.log(f"{root}/point_cloud", rr.Points3D(points, radii=0.004, colors=[30, 170, 170]))
            if top_paths is not None:
                recording.log(f"{root}/top_rollouts", rr.LineStrips3D(np.asarray(top_paths[step]), colors=[40, 120, 255]))
    recording.flush()
    return path


def record_sphere_fit(path: str | Path, chain: KinematicChain, spheres: LinkSpheres, primitives: dict,
                      configurations: np.ndarray, application: str = "storm_jax") -> Path:
    """Writes a recording of the collision spheres over the collision primitives they were fitted to,
    posed at each configuration [n, dof] in turn (one time step of 1 s each): `primitives/<link>`
    (solid grey cylinders, boxes, spheres: `storm_jax.robot.spheres.read_collision_primitives`)
    and `spheres/<link>` (red wireframes). Links of `primitives` outside the chain are left out.
    """
    import rerun as rr  # imported here: the library itself never imports rerun

    from storm_jax.geometry import matrix_to_quaternion

    def xyzw(rotations: np.ndarray) -> np.ndarray:
        return np.roll(np.asarray(matrix_to_quaternion(np.asarray(rotations, np.float32))), -1, axis=-1)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recording = rr.RecordingStream(application)
    recording.save(str(path))
    configurations = np.atleast_2d(np.asarray(configurations, np.float32))
    link_poses = jax.jit(jax.vmap(lambda q: forward_kinematics(chain, q)))(configurations)
    centres = np.asarray(jax.vmap(lambda p, r: sphere_centres(spheres, p, r))(link_poses.positions,
                                                                                link_poses.rotations))
    radii = np.asarray(spheres.radii)
    links = np.asarray(spheres.link_indices)
    for step in range(len(configurations)):
        recording.set_time("time", duration=float(step))
        positions, rotations = np.asarray(link_poses.positions[step]), np.asarray(link_poses.rotations[step])
        for link, shapes in primitives.items():
            if link not in chain.link_names:
                continue
            index = chain.link_index(link)
            for k, shape in enumerate(shapes):
                rotation = rotations[index] @ shape.rotation
                centre = positions[index] + rotations[index] @ shape.translation
                common = dict(centers=[centre], quaternions=[xyzw(rotation)], colors=[150, 150, 160],
                              fill_mode=rr.components.FillMode.Solid)
                if shape.kind == "mesh":  # its convex hull, what the spheres cover
                    vertices, triangles, _ = shape.hull
                    archetype = rr.Mesh3D(vertex_positions=vertices @ rotation.T + centre, triangle_indices=triangles,
                                          vertex_colors=np.tile([150, 150, 160], (len(vertices), 1)))
                elif shape.kind == "cylinder":
                    archetype = rr.Cylinders3D(radii=[shape.size[0]], lengths=[2 * shape.size[1]], **common)
                elif shape.kind == "box":
                    archetype = rr.Boxes3D(half_sizes=[shape.size], **common)
                else:
                    archetype = rr.Ellipsoids3D(half_sizes=[[shape.size[0]] * 3], **common)
                recording.log(f"primitives/{link}/{k}", archetype)
            own = links == index
            if own.any():
                recording.log(f"spheres/{link}", rr.Ellipsoids3D(
                    centers=centres[step][own], half_sizes=np.repeat(radii[own, None], 3, 1), colors=[220, 50, 50],
                    fill_mode=rr.components.FillMode.MajorWireframe))
    recording.flush()
    return path
