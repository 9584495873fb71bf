"""The MPC step's benchmark problems: named cost stacks, moving goals, and the feedback loop that
times one controller step after another.

    loop = FeedbackLoop(robot, start, 500, 30, 1, "full", 1, "full", num_goals=206, seed=0, goal_seed=0,
                        refine=RefineConfig(steps=0))
    split, compiled = loop.compile_split()      # the first call: trace / lower / XLA compile / run
    seconds = [loop.call(k) for k in range(1, 206)]

Shared by experiments/bench_step.py (the latency grid), bench_stages.py, profile_step.py and
bench_default.py, so every one of them times the same program on the same problems.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

import storm_jax as sj
from storm_jax.bench.timing import timed_compile
from storm_jax.costs.terms import (
    EndEffectorVelocityCost,
    GoalPoseCost,
    JointBoundsCost,
    ManipulabilityCost,
    PostureCost,
    SmoothnessCost,
    StopCost,
    storm_reacher_costs,
)
from storm_jax.sim.kinematic import make_kinematic_plant

COST_STACKS = ("pose", "full", "reacher", "collision", "collision_exact", "all")
# The sizes of the scripts' --tiny runs (the tests'): particles, horizon, iterations, worlds, loop steps.
TINY_SIZES = dict(particles=16, horizon=6, iterations=1, worlds=2, loop_steps=3)
GOAL_RADIUS = 0.05  # [m] the goal circles this far from its base position ...
GOAL_PERIOD = 100  # ... once every this many calls (~3 mm per call)


def cost_stack(name: str) -> tuple:
    """The cost terms of a named stack (`COST_STACKS`): "pose" = GoalPoseCost only; "full" = every
    built-in term with a nonzero weight; "reacher" = STORM's reacher set (MPCConfig's default);
    "collision" / "collision_exact" = reacher + learned / exact self-collision + a primitive world
    (2 boxes and the table); "all" = full + the learned self-collision net + that world."""
    if name == "pose":
        return (GoalPoseCost(),)
    if name == "full":
        return (GoalPoseCost(), StopCost(), JointBoundsCost(), ManipulabilityCost(), PostureCost(weight=1.0),
                SmoothnessCost(weight=0.01), EndEffectorVelocityCost(weight=1.0))
    if name == "reacher":
        return storm_reacher_costs()
    if name in ("collision", "collision_exact", "all"):
        # Self-collision (the learned net, or the exact sphere check) and the table-top scene of
        # experiments/obstacles.py as a primitive world, on top of STORM's set ("collision*") or of
        # the full stack ("all": every cost term with a nonzero weight, collision included).
        from storm_jax.costs import SelfCollisionCost, WorldCollisionCost
        from storm_jax.learned import LearnedSelfCollisionCost

        from storm_jax.world import Box, World

        self_collision = SelfCollisionCost() if name == "collision_exact" else LearnedSelfCollisionCost()
        world = WorldCollisionCost(world=World(boxes=(Box((0.45, -0.25, 0.15), (0.08, 0.08, 0.15)),
                                                      Box((0.45, 0.25, 0.15), (0.08, 0.08, 0.15))),
                                               table_height=0.0))
        base = cost_stack("full") if name == "all" else storm_reacher_costs()
        return base + (self_collision, world)
    raise ValueError(f"unknown cost stack {name!r}: pose, full, reacher, collision, collision_exact or all")


# [n, dof] -> [n, 3] positions, [n, 3, 3] rotations; jitted once for every chain of one structure
_batched_link_pose = jax.jit(jax.vmap(sj.link_pose, in_axes=(None, 0)))


def base_goals(chain, start, count, seed):
    """`count` reachable goal poses: FK of configurations within 0.5 rad of `start`, as float64
    numpy (positions [count, 3], quaternions [count, 4])."""
    rng = np.random.default_rng(seed)
    lower, upper = np.asarray(chain.lower_limits), np.asarray(chain.upper_limits)
    qs = np.clip(start + rng.uniform(-0.5, 0.5, (count, chain.dof)), lower + 0.1, upper - 0.1).astype(np.float32)
    positions, rotations = _batched_link_pose(chain, jnp.asarray(qs))
    quaternions = jax.vmap(sj.matrix_to_quaternion)(rotations)
    return np.asarray(positions, np.float64), np.asarray(quaternions, np.float64)


def goal_sequence(chain, start, batch, num_calls, seed, base=None):
    """One device-resident Goal per call (fields [3] etc., or [batch, 3] etc. for batch > 1).

    Every problem's goal position moves along a horizontal circle of GOAL_RADIUS through its base
    position (one turn per GOAL_PERIOD calls, each problem with its own phase); orientation and
    posture stay. Built before timing, so selecting a call's goal is a Python list lookup. base:
    the `base_goals(chain, start, batch, seed)` to move (computed here when None).
    """
    positions, quaternions = base_goals(chain, start, batch, seed) if base is None else base
    posture = np.asarray(sj.make_goal(chain, positions[0], quaternions[0]).posture, np.float32)
    phase = np.random.default_rng(seed + 1).uniform(0, 2 * np.pi, batch)
    angle = 2 * np.pi * np.arange(num_calls)[:, None] / GOAL_PERIOD + phase  # [calls, batch]
    offset = GOAL_RADIUS * np.stack([np.cos(angle) - np.cos(phase), np.sin(angle) - np.sin(phase),
                                     np.zeros_like(angle)], axis=-1)
    moving = (positions[None] + offset).astype(np.float32)  # [calls, batch, 3]
    quaternion = jnp.asarray(quaternions, jnp.float32)
    posture = jnp.asarray(np.broadcast_to(posture, (batch, chain.dof)))
    posture_weight = jnp.zeros(batch, jnp.float32)  # the joint-range middle: no posture target (as make_goal's)
    if batch == 1:
        quaternion, posture, posture_weight = quaternion[0], posture[0], posture_weight[0]
        moving = moving[:, 0]
    return [sj.Goal(position=jax.device_put(moving[k]), quaternion=quaternion, posture=posture,
                    posture_weight=posture_weight) for k in range(num_calls)]


def initial_problem(controller, start, goal, batch, seed):
    """(state, params) for one problem or a stacked batch (params checked by controller.init)."""
    chain = controller.chain
    state = sj.make_state(start)
    first_goal = goal if batch == 1 else jax.tree.map(lambda x: x[0], goal)
    params = controller.init(state, sj.make_goal(chain, np.asarray(first_goal.position),
                                                 np.asarray(first_goal.quaternion),
                                                 np.asarray(first_goal.posture)), jax.random.key(seed))
    if batch == 1:
        return state, params.replace(task_params=goal)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), state)
    params = sj.stack_problems([params] * batch)
    keys = jax.random.split(jax.random.key(seed), batch)
    return sj.JointState(*states), params.replace(task_params=goal, key=keys)


class FeedbackLoop:
    """One controller in a feedback loop: `call` runs a step on a goal, waits for every output, lets
    the kinematic plant execute the command and returns the step's wall time. base: the base goals
    of `goal_sequence` (None: drawn from goal_seed). robot: a storm_jax Robot (load_robot).
    task_options: more ReachTask keyword arguments (e.g. tracked_posture_steps)."""

    def __init__(self, robot, start, particles, horizon, iterations, stack, batch, info, num_goals, seed, goal_seed,
                 refine, base=None, task_options=None):
        self.config = sj.MPCConfig(num_particles=particles, horizon=horizon, iterations=iterations, info=info,
                                   refine=refine)
        chain = robot.chain
        self.controller = sj.make_mpc(robot, self.config, sj.ReachTask(costs=cost_stack(stack), **(task_options or {})))
        self.step = self.controller.mpc_step if batch == 1 else jax.jit(jax.vmap(self.controller.mpc_step))
        self.goals = goal_sequence(chain, start, batch, num_goals, goal_seed, base)
        self.state, self.params = initial_problem(self.controller, start, self.goals[0], batch, seed)
        # the controller's own model executes each command (no tracking error): its state is the next measurement
        plant = make_kinematic_plant(chain, self.config.control_dt)
        self.advance = jax.jit(plant.step if batch == 1 else plant.step_batch)
        self.plant_state = plant.reset(start) if batch == 1 else plant.reset_batch(np.tile(start, (batch, 1)))

    def compile_split(self) -> tuple[dict, object]:
        """The first call as trace / lower / XLA compile / one run of the compiled step (seconds),
        and the compiled step; the jitted step reuses that executable afterwards."""
        params = self.params.replace(task_params=self.goals[0])
        split, compiled = timed_compile(self.step, self.state, params)
        begin = time.perf_counter()
        command, self.params, info = compiled(self.state, params)
        jax.block_until_ready((command, self.params, info))
        split["first_run_s"] = time.perf_counter() - begin
        self._execute(command)
        split["compile_s"] = sum(value for value in split.values() if value is not None)
        return split, compiled

    def _execute(self, command):
        self.plant_state = self.advance(self.plant_state, command)
        self.state = sj.JointState(self.plant_state.qpos, self.plant_state.qvel, command.joint_accelerations)

    def call(self, k: int) -> float:
        """Step k of the loop (goal k); returns its wall time [s] (the step and the wait only)."""
        params = self.params.replace(task_params=self.goals[k])
        begin = time.perf_counter()
        command, self.params, info = self.step(self.state, params)
        jax.block_until_ready((command, self.params, info))
        seconds = time.perf_counter() - begin
        self._execute(command)
        self.command = command
        return seconds
