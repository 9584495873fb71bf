"""The faults of a soak: what each does to a batch of reaching episodes, and how a run is judged.

    plan = soak_plan(robot, controller, names, goals, configurations, seed, num_steps)   # one world per name
    loop = make_closed_loop(controller, plant, LoopConfig(num_steps), world_update=plan.world_update)
    log = loop.simulate(starts, params, plan.schedule, loop.perturbations(plan.settings, worlds))
    checks = judge(log, controller, plan)                       # per world: NaN commands, limits, penetration

A fault sits where it happens: the plant-side ones (late, stale, dropped, noisy, non-finite
measurements; velocity / torque saturation, actuator gain, payload) are `PerturbedPlant` errors
(`settings`, storm_jax.sim.perturbed); the task-side ones are the goals (a jump across the
workspace halfway: the `schedule`; a goal beyond the arm's reach); the world-side one is an
obstacle that appears inside the arm's path (`world_update` unmasks it). Every world also gets a
random obstacle scene (spheres clear of its start and goal configurations) that the controller
knows; penetration is measured against it with the robot's collision spheres. Worlds with
different faults run through one compiled loop.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from storm_jax.costs.collision import moving_spheres
from storm_jax.robot.kinematics import frames, link_pose
from storm_jax.robot.spheres import posed_spheres
from storm_jax.tasks.reach import ik_posture
from storm_jax.world.model import WorldModel
from storm_jax.world.primitives import FAR, make_world, world_signed_distance

# fault name -> how its worlds' plant errors are drawn (rng -> PerturbedPlant setting)
PLANT_FAULTS: dict[str, Callable] = {
    "none": lambda rng: {},
    # 1, 2, 3, 1, ... periods in the order of the fault's worlds (soak_plan): any 3 of them in a row
    # have the longest delay, 3, so chunks of worlds share one compile
    "measurement_delay": lambda rng: {"measurement_delay": 1},
    "stale": lambda rng: {"stale_probability": 0.2},
    "dropout": lambda rng: {"dropout_probability": 0.02, "dropout_steps": int(rng.integers(3, 11))},
    "noise": lambda rng: {"position_noise": 0.002, "velocity_noise": 0.02},
    "velocity_saturation": lambda rng: {"velocity_saturation": 0.5},
    "torque_saturation": lambda rng: {"torque_saturation": 0.6},
    "actuator_gain": lambda rng: {"actuator_gain": float(rng.choice([0.9, 1.1]))},
    "payload": lambda rng: {"payload": float(rng.uniform(0.5, 2.0))},
    "nonfinite": lambda rng: {"nonfinite_probability": 0.05},
}
TASK_FAULTS = ("goal_jump", "unreachable_goal", "obstacle_appears")
FAULTS = tuple(PLANT_FAULTS) + TASK_FAULTS
MJX_FAULTS = ("torque_saturation", "actuator_gain", "payload")  # need the MJX plant
SCENE_SPHERES = 3  # random obstacles per world (0 to this many)
APPEARING_RADIUS = 0.05  # [m] the obstacle that appears
CLEARANCE = 0.05  # [m] between a random obstacle and the robot's spheres at the start and the goal
UNREACHABLE_BEYOND = (0.2, 0.5)  # [m] how far beyond the reach sphere an unreachable goal lies
LIMIT_TOLERANCE = 1e-4  # relative: float32 rounding of a command exactly at a limit


@dataclasses.dataclass(frozen=True, eq=False)
class SoakPlan:
    """One soak batch: per world its fault, plant errors, goals, scene; plus what the loop needs.

    names: [W] fault names; settings: [W] PerturbedPlant settings; goals: [W] the first goals;
    schedule: the goals of every step ([W, steps, ...] leaves); worlds: [W] WorldModels (the
    random scene, the appearing obstacle masked until `appear_step`); appear_step: the control
    step it appears; world_update: the loop's hook that unmasks it; switch_step: the control step
    the goal_jump worlds' goal changes (`held` judges them from there on).
    """

    names: tuple
    settings: list
    goals: list
    schedule: object
    worlds: list
    appear_step: int
    world_update: Callable
    switch_step: int


def _sphere_centres(robot, configurations) -> np.ndarray:
    """[N, spheres, 3] the robot's moving collision spheres at joint configurations [N, dof]; and [spheres] radii."""
    spheres = moving_spheres(robot.chain, robot.collision_model, robot.static_links)

    def one(q):
        rotations, positions = frames(robot.chain, q)
        return posed_spheres(spheres, jnp.stack(positions), jnp.stack(rotations))

    return np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(configurations, jnp.float32))), np.asarray(spheres.radii)


def random_scene(rng, avoid: np.ndarray, radii: np.ndarray, reach_centre, reach_radius) -> list:
    """Up to SCENE_SPHERES spheres (x, y, z, r) in the arm's reach, above the floor, clear of the
    robot spheres `avoid` [K, 3] (radii [K]) by CLEARANCE."""
    spheres = []
    for _ in range(int(rng.integers(0, SCENE_SPHERES + 1))):
        for _ in range(50):
            radius = rng.uniform(0.03, 0.08)
            direction = rng.normal(size=3)
            centre = np.asarray(reach_centre) + direction / np.linalg.norm(direction) * rng.uniform(0.3, 0.9) * reach_radius
            gaps = np.linalg.norm(avoid - centre, axis=-1) - radii - radius
            if centre[2] > radius + 0.05 and gaps.min() > CLEARANCE:
                spheres.append((*centre, radius))
                break
    return spheres


def soak_plan(robot, controller, names, goals, configurations, seed: int, num_steps: int) -> SoakPlan:
    """The batch of len(names) worlds: world i has fault names[i], reaching goals[i] (a Goal whose
    IK configuration is configurations[i]) from robot.json's start."""
    names = tuple(names)
    unknown = sorted(set(names) - set(FAULTS))
    if unknown:
        raise ValueError(f"unknown fault(s) {unknown}; known: {', '.join(FAULTS)}")
    worlds = len(names)
    if len(goals) != worlds or len(configurations) != worlds:
        raise ValueError(f"{len(goals)} goals and {len(configurations)} configurations for {worlds} worlds")
    rng = np.random.default_rng(seed)
    chain, setup = robot.chain, controller.setup
    start = np.asarray(robot.configuration("start"), np.float32)
    centres, radii = _sphere_centres(robot, np.concatenate([start[None], np.asarray(configurations)]))
    start_ee = np.asarray(link_pose(chain, start)[0])
    appear_step = num_steps // 4
    settings, first_goals, second_goals, models = [], [], [], []
    for index, name in enumerate(names):
        setting = PLANT_FAULTS[name](rng) if name in PLANT_FAULTS else {}
        if name == "measurement_delay":
            setting["measurement_delay"] = 1 + sum(n == name for n in names[:index]) % 3
        settings.append(setting)
        goal = goals[index]
        later = goal
        if name == "goal_jump":  # halfway, the goal of another world: across the workspace, its IK
            # posture solved near the first goal's (where the arm is when it jumps), as a user would
            # make it (make_goal's posture_near = the current joints)
            later = ik_posture(robot, goals[(index + worlds // 2 + 1) % worlds], np.asarray(goal.posture),
                               jax.random.fold_in(jax.random.key(seed), index))
        if name == "unreachable_goal":  # straight out from the reach sphere's centre, no posture to pull to
            direction = np.asarray(goal.position) - setup.reach_centre
            direction = direction / max(np.linalg.norm(direction), 1e-6)
            position = setup.reach_centre + direction * (setup.reach_radius + rng.uniform(*UNREACHABLE_BEYOND))
            position[2] = max(position[2], 0.1)
            goal = later = goal.replace(position=jnp.asarray(position, jnp.float32),
                                        posture_weight=jnp.zeros_like(goal.posture_weight))
        first_goals.append(goal)
        second_goals.append(later)
        avoid = np.concatenate([centres[0], centres[1 + index]])
        scene = random_scene(rng, avoid, np.concatenate([radii, radii]), setup.reach_centre, setup.reach_radius)
        # the last sphere slot: the appearing obstacle, halfway along the straight line start -> goal
        # (where the arm sweeps through); far away in the other worlds
        middle = 0.5 * (start_ee + np.asarray(goal.position)) if name == "obstacle_appears" else np.full(3, FAR / 2)
        primitives = make_world(spheres=scene, table_height=0.0, max_spheres=SCENE_SPHERES + 1)
        primitives = primitives.replace(
            sphere_centres=primitives.sphere_centres.at[SCENE_SPHERES].set(jnp.asarray(middle, jnp.float32)),
            sphere_radii=primitives.sphere_radii.at[SCENE_SPHERES].set(APPEARING_RADIUS))
        models.append(WorldModel(primitives=primitives))
    switch = num_steps // 2
    schedule = jax.tree.map(lambda a, b: jnp.concatenate([jnp.repeat(a[:, None], switch, 1),
                                                          jnp.repeat(b[:, None], num_steps - switch, 1)], 1),
                            _stack(first_goals), _stack(second_goals))

    def world_update(step, state, world):
        primitives = world.primitives
        mask = primitives.sphere_mask.at[SCENE_SPHERES].set(step >= appear_step)
        return world.replace(primitives=primitives.replace(sphere_mask=mask))

    return SoakPlan(names, settings, first_goals, schedule, models, appear_step, world_update, switch)


def held(metrics: dict, names, switch_step: int, control_dt: float) -> np.ndarray:
    """[W] success per world: held to the end (`episode_metrics`' held_to_end), except that a
    goal_jump world is judged on its second goal alone, from `switch_step` on (reached after the
    jump and kept to the end): over the whole episode, leaving the first goal when it jumped
    would count as a failure."""
    from storm_jax.tasks.metrics import reach_metrics

    success = np.asarray(metrics["held_to_end"], bool).copy()
    jumped = np.asarray([name == "goal_jump" for name in names])
    if jumped.any():
        after = reach_metrics(np.asarray(metrics["position_error"])[jumped, switch_step:],
                              np.asarray(metrics["orientation_error"])[jumped, switch_step:], control_dt)
        success[jumped] = after["held_to_end"]
    return success


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def make_penetration(robot, appear_step: int):
    """A jitted (joint positions [W, steps, dof], stacked WorldModels) -> ([W] deepest, [W] last)
    penetration [m] of the robot's moving spheres into the obstacles over each episode / at its
    end (the appearing obstacle from its step on, the floor included): an obstacle that appears
    around a link is penetrated at once; the last row says whether the arm got out."""
    spheres = moving_spheres(robot.chain, robot.collision_model, robot.static_links)
    radii = jnp.asarray(spheres.radii, jnp.float32)

    def depth(q, primitives, appeared):
        rotations, positions = frames(robot.chain, q)
        centres = posed_spheres(spheres, jnp.stack(positions), jnp.stack(rotations))
        mask = primitives.sphere_mask.at[SCENE_SPHERES].set(appeared)
        distance = world_signed_distance(primitives.replace(sphere_mask=mask), centres)
        return jnp.maximum(radii - distance, 0.0).max()

    def episode(qs, primitives):
        appeared = jnp.arange(qs.shape[0]) + 1 >= appear_step  # log row k is the state after step k
        depths = jax.vmap(depth, in_axes=(0, None, 0))(qs, primitives, appeared)
        return depths.max(), depths[-1]

    return jax.jit(jax.vmap(lambda qs, world: episode(qs, world.primitives)))


def judge(log, controller) -> dict:
    """Per world [W] checks of a soak log: NaN / inf commands, commands outside the position,
    velocity and acceleration limits (by LIMIT_TOLERANCE of each limit), the plant's joints
    outside their position limits."""
    chain, setup = controller.chain, controller.setup
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    velocity, acceleration = np.asarray(chain.velocity_limits), np.asarray(setup.acceleration_limit)
    q, qd, qdd = log.commanded_positions, log.commanded_velocities, log.commanded_accelerations
    span = np.maximum(upper - lower, 1e-6)
    slack = LIMIT_TOLERANCE * span

    def count(bad):
        return bad.reshape(bad.shape[0], -1).sum(-1)

    finite = np.isfinite(q) & np.isfinite(qd) & np.isfinite(qdd)
    return dict(
        nonfinite_commands=count(~finite.all(-1)),
        position_violations=count(((q < lower - slack) | (q > upper + slack)).any(-1)),
        velocity_violations=count((np.abs(qd) > velocity * (1 + LIMIT_TOLERANCE)).any(-1)),
        acceleration_violations=count((np.abs(qdd) > acceleration * (1 + LIMIT_TOLERANCE)).any(-1)),
        plant_position_violations=count(((log.joint_positions < lower - slack)
                                         | (log.joint_positions > upper + slack)).any(-1)),
    )


def fault_summary(name: str, rows: dict, held: np.ndarray, steps: int) -> dict:
    """The results.json entry of one fault from the per-world arrays of its worlds."""
    worlds = int(held.size)
    depths = ("penetration", "final_penetration")
    total = {key: int(np.sum(value)) for key, value in rows.items() if key not in depths}
    deepest = {f"max_{key}": float(np.max(rows[key])) if worlds else 0.0 for key in depths}
    return dict(fault=name, episodes=worlds, control_steps=worlds * steps,
                held_rate=float(held.mean()) if worlds else math.nan, **deepest, **total)
