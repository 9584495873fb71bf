"""Static collision checks of joint configurations in plain (C) MuJoCo: no MJX, no compile.

    checker = ConfigurationChecker(load_robot("franka_panda"), SceneConfig())
    depths = checker.penetrations(q)      # CollisionDepths: self / scene penetration [m], [] or [n]
    checker.in_collision(q)               # bool, or [n] bool: either depth above the tolerance
    checker.penetrating_contacts(q)       # [(body, body, depth)] of one configuration, deepest first

The model is the plant's own scene (`build_model`), so a configuration counts as colliding
exactly when the simulator would report penetrating contacts there: same spheres, same floor /
table / obstacles, same contact filtering (parent/child bodies and collision_spheres.json's
"skip_pairs" excluded; no self-contacts at all when `SceneConfig.self_collision` is off).

`link_pair_contact_rates(urdf)`: how often two links' own collision geoms touch over random
configurations (experiments/add_robot.py skips the pairs that overlap by construction).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import mujoco
import numpy as np

from storm_jax.robot.chain import KinematicChain
from storm_jax.robot.robot import Robot
from storm_jax.sim.scene import SceneConfig, build_model

DEFAULT_COLLISION_TOLERANCE = 1e-3  # [m] penetration depth below which a contact is not a collision


class CollisionDepths(NamedTuple):
    """Penetration depths [m] (0 without a penetrating contact), each [] or [n].

    self_penetration: robot vs robot (both geoms on robot bodies); scene_penetration: robot vs the
    floor, table and obstacles (geoms on the world body).
    """

    self_penetration: np.ndarray
    scene_penetration: np.ndarray


class ConfigurationChecker:
    """Collision checks of joint configurations in the MuJoCo scene of `robot`.

    Built once (model compile ~5 ms); each check sets qpos and runs mj_forward (~10 us). The
    checker owns one MjData that every call overwrites: not safe to share between threads.

    robot: the robot (`load_robot(...)`); the scene is its URDF driving its chain's joints in its
        order, with its limits (as `make_plant` checks). Contacts do not depend on the actuator
        gains, so a robot that ships none is checked with zero gains.
    scene: the SceneConfig (floor, table, obstacles, self_collision) to check against.
    tolerance: [m] a configuration is in collision when either penetration depth exceeds it.
    """

    def __init__(self, robot: Robot, scene: SceneConfig | None = None, *,
                 tolerance: float = DEFAULT_COLLISION_TOLERANCE):
        if isinstance(robot, KinematicChain):
            raise TypeError("ConfigurationChecker takes a Robot, not a bare KinematicChain: "
                            "storm_jax.load_robot(name), or Robot.from_chain(chain, urdf_path)")
        if not isinstance(robot, Robot):
            raise TypeError(f"robot must be a storm_jax Robot (load_robot(...)), got {type(robot).__name__}")
        chain = robot.chain
        scene = SceneConfig() if scene is None else scene
        if not isinstance(scene, SceneConfig):
            raise TypeError(f"scene must be a SceneConfig, got {type(scene).__name__}")
        if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not math.isfinite(tolerance) \
                or tolerance < 0:
            raise ValueError(f"tolerance must be a finite number >= 0 (metres), got {tolerance!r}")
        # The actuators play no part in mj_forward's contacts: zero gains stand in for missing ones.
        gains = {name: (0.0,) * robot.dof for name in ("stiffness", "damping")
                 if getattr(scene, name) is None and getattr(robot, name) is None}
        model = build_model(robot, scene.replace(**gains) if gains else scene)
        names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt))
        # qpos is set directly from q: the joint order must be the chain's.
        if names != tuple(chain.joint_names) or model.nq != chain.dof:
            raise ValueError(f"the scene's joints {names} do not match the chain's {chain.joint_names}")
        limits = np.stack([np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)], -1)
        if not np.allclose(model.jnt_range, limits, atol=1e-5):
            raise ValueError("the scene's joint ranges differ from the chain's limits (different URDFs?)")
        self.robot = robot
        self.chain = chain
        self.scene = scene
        self.tolerance = float(tolerance)
        self.model = model
        self.data = mujoco.MjData(model)
        self.robot_geoms = model.geom_bodyid != 0  # [ngeom] geoms on robot bodies (as the plant splits them)

    @property
    def dof(self) -> int:
        return self.chain.dof

    def _configurations(self, joint_positions) -> tuple[np.ndarray, bool]:
        """q as float64 [n, dof] and whether the input was one configuration [dof]."""
        q = np.asarray(joint_positions)
        if not np.issubdtype(q.dtype, np.number) or np.issubdtype(q.dtype, np.complexfloating):
            raise TypeError(f"joint_positions must be real numbers, got dtype {q.dtype}")
        if q.ndim not in (1, 2) or q.shape[-1] != self.dof:
            raise ValueError(f"joint_positions must have shape [{self.dof}] or [n, {self.dof}] "
                             f"(joints {', '.join(self.chain.joint_names)}), got {q.shape}")
        q = q.astype(np.float64)
        if not np.all(np.isfinite(q)):
            raise ValueError("joint_positions contains NaN or inf")
        return q.reshape(-1, self.dof), q.ndim == 1

    def _forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Contacts of one configuration: (dist [ncon], is_self [ncon])."""
        self.data.qpos[:] = q
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        n = self.data.ncon
        contact = self.data.contact
        dist = np.asarray(contact.dist[:n], np.float64)
        is_self = self.robot_geoms[contact.geom1[:n]] & self.robot_geoms[contact.geom2[:n]]
        return dist, is_self

    def penetrations(self, joint_positions) -> CollisionDepths:
        """Deepest self and scene penetration [m] of q [dof] (-> [] each) or [n, dof] (-> [n] each):
        max of -dist over the contacts with dist < 0, split by whether both geoms are robot's."""
        configurations, single = self._configurations(joint_positions)
        depths = np.zeros((len(configurations), 2))
        for row, q in enumerate(configurations):
            dist, is_self = self._forward(q)
            depth = np.maximum(-dist, 0.0)
            if depth.size:
                depths[row] = np.max(np.where(is_self, depth, 0.0)), np.max(np.where(is_self, 0.0, depth))
        if single:
            return CollisionDepths(depths[0, 0], depths[0, 1])
        return CollisionDepths(depths[:, 0], depths[:, 1])

    def in_collision(self, joint_positions):
        """Whether either penetration depth exceeds `tolerance`: bool for q [dof], [n] bool for [n, dof]."""
        depths = self.penetrations(joint_positions)
        colliding = np.maximum(depths.self_penetration, depths.scene_penetration) > self.tolerance
        return bool(colliding) if np.ndim(colliding) == 0 else colliding

    def penetrating_contacts(self, joint_positions) -> list[tuple[str, str, float]]:
        """(body 1, body 2, depth [m]) of every contact with dist < 0 at one q [dof], deepest first.
        Scene geoms belong to the body "world"."""
        configurations, single = self._configurations(joint_positions)
        if not single:
            raise ValueError(f"penetrating_contacts takes one configuration [{self.dof}], got {configurations.shape}")
        dist, _ = self._forward(configurations[0])
        contact = self.data.contact

        def body_name(geom) -> str:
            return mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, int(self.model.geom_bodyid[geom]))

        found = [(body_name(contact.geom1[i]), body_name(contact.geom2[i]), float(-dist[i]))
                 for i in range(len(dist)) if dist[i] < 0]
        return sorted(found, key=lambda item: -item[2])


def link_pair_contact_rates(urdf_path: str | Path, samples: int = 2000, seed: int = 0) -> dict[tuple[str, str], float]:
    """{(link, link): fraction of configurations with a contact between the two links' collision
    geoms}, over `samples` configurations uniform in the joint limits ([-pi, pi] where unlimited).

    Plain MuJoCo on the URDF with its own contact filter: geoms of one rigid body (links welded by
    fixed joints) and of a body and its parent body are never tested, so those pairs never appear
    (but a link's pairs with the root link, which MuJoCo welds to the world, do). Every link is
    kept a MuJoCo body of its own name (fusestatic off).
    """
    spec = mujoco.MjSpec.from_file(str(urdf_path))
    spec.compiler.fusestatic = False
    model = spec.compile()
    data = mujoco.MjData(model)
    limited = model.jnt_limited.astype(bool)
    lower = np.where(limited, model.jnt_range[:, 0], -np.pi)
    upper = np.where(limited, model.jnt_range[:, 1], np.pi)
    rng = np.random.default_rng(seed)
    counts: dict[tuple[str, str], int] = {}
    for q in rng.uniform(lower, upper, (samples, model.njnt)):
        data.qpos[model.jnt_qposadr] = q  # hinge and slide joints: one qpos each
        mujoco.mj_forward(model, data)
        pairs = set()
        for contact in data.contact[: data.ncon]:
            if contact.dist < 0:
                bodies = sorted((model.body(model.geom_bodyid[contact.geom[0]]).name,
                                 model.body(model.geom_bodyid[contact.geom[1]]).name))
                pairs.add(tuple(bodies))
        for pair in pairs:
            counts[pair] = counts.get(pair, 0) + 1
    return {pair: count / samples for pair, count in sorted(counts.items())}
