"""The obstacle experiments' scenes: boxes on the table, the moving target's path into a block and
out, and the goals beyond the obstacles (experiments/obstacles.py, perceive.py and their tests).

    scene = scene_config("blocks")                           # the MJX plant's SceneConfig of a scene
    paths, hidden = moving_target_path(4, seed, 8.0, 0.02)   # [4, 401, 3] targets, [401] inside the block
"""

from __future__ import annotations

import numpy as np

import storm_jax as sj

# (centre [3], half size [3]) per box, metres.
SCENES = {
    "blocks": (((0.45, 0.05, 0.2), (0.07, 0.07, 0.2)), ((0.62, -0.12, 0.15), (0.06, 0.06, 0.15))),
    "wall": (((0.45, 0.0, 0.25), (0.3, 0.01, 0.25)),),
}


def scene_config(name: str):
    """The MJX plant's scene `name` of `SCENES`: its boxes as the scene's obstacles."""
    from storm_jax.sim import SceneConfig
    from storm_jax.world import Box, World

    return SceneConfig(obstacles=World(boxes=tuple(Box(center=c, half_size=h) for c, h in SCENES[name])))


# --moving-target timeline [s]: at A until `leave`, A -> C (inside the first block) by `inside`, at C
# until `back`, C -> A by `out`; A and C (metres, base frame) get U[-1, 1] x MOVING_SPREAD offsets.
MOVING_TARGET = dict(A=(0.45, 0.34, 0.25), C=(0.45, 0.05, 0.25), leave=1.5, inside=2.5, back=4.5, out=5.5)
MOVING_SPREAD = np.array([0.03, 0.0, 0.03])
# Goals beyond the obstacles (y < -0.3): GOAL_CENTRE + U[-1, 1] x GOAL_SPREAD, metres.
GOAL_CENTRE = np.array([0.45, -0.4, 0.25])
GOAL_SPREAD = np.array([0.08, 0.06, 0.06])


def start_quaternion(robot) -> np.ndarray:
    """The end-effector's orientation (w, x, y, z) at robot.json's "start", normalised (float64)."""
    _, rotation = sj.link_pose(robot.chain, robot.configuration("start"))
    quaternion = np.asarray(sj.matrix_to_quaternion(rotation), np.float64)
    return quaternion / np.linalg.norm(quaternion)


def moving_target_path(count: int, seed: int, duration: float, control_dt: float):
    """[count, steps + 1, 3] target positions at t_k = k control_dt (MOVING_TARGET's timeline) and
    the block-hidden stretch as a boolean [steps + 1]."""
    steps = int(round(duration / control_dt))
    times = np.arange(steps + 1) * control_dt
    m = MOVING_TARGET
    # share of the way from A to C at each time: 0, ramp up, 1, ramp down, 0
    share = np.interp(times, [0.0, m["leave"], m["inside"], m["back"], m["out"], max(duration, m["out"]) + 1.0],
                      [0.0, 0.0, 1.0, 1.0, 0.0, 0.0])
    rng = np.random.default_rng(seed)
    paths = []
    for _ in range(count):
        a = np.asarray(m["A"]) + rng.uniform(-1, 1, 3) * MOVING_SPREAD
        c = np.asarray(m["C"]) + rng.uniform(-1, 1, 3) * MOVING_SPREAD
        paths.append(a + share[:, None] * (c - a))
    return np.asarray(paths), (times >= m["inside"]) & (times <= m["back"])
