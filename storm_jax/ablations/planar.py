"""The planar reacher of the paper's Fig. 3: a 2-D holonomic point robot among grey obstacles.

    config = planar_reacher_config("halton_bspline")           # an MPCConfig (the same make_mpc)
    task = planar_reacher_task(FIG3_TASK)                       # a ReachTask with the obstacle cost
    episodes = run_planar(config, seeds=range(20))              # kinematic closed loop, batched
    print(planar_summary(episodes))                             # success, time, length, jerk

The robot is `storm_jax.load_robot("point_robot").chain`: two perpendicular slides x, y in [-1, 1] m, whose
end-effector "point" is at (x, y, 0). It is acceleration controlled through the same `make_mpc` /
`mpc_step` as the Panda, with the goal cost `GoalPoseCost(orientation_weight=0)` (goal position
[x, y, 0]) and an `EndEffectorObstacleCost` on the exact signed distance to the obstacles (discs and
rectangles in the plane z = 0, as spheres and boxes centred there: `PlanarTask.world()`).

The plant is the controller's own kinematic model: for a point mass under acceleration control
the double integrator is the exact dynamics, so the command (q + dt qd', qd' = qd + dt qdd, qdd)
*is* the next state; no physics simulator would add anything but its own integration error.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple, Sequence

import jax
import numpy as np

from storm_jax.config import MPCConfig
from storm_jax.controller import make_mpc
from storm_jax.costs.obstacles import EndEffectorObstacleCost
from storm_jax.costs.terms import GoalPoseCost, JointBoundsCost, StopCost
from storm_jax.robot.robot import load_robot
from storm_jax.sampling import SamplerConfig
from storm_jax.tasks.reach import ReachTask, make_goal
from storm_jax.world import Box, Sphere, World, world_signed_distance

__all__ = [
    "FIG3_TASK", "STRATEGY_LABELS", "PlanarEpisodes", "PlanarTask", "compare_planar_strategies", "plot_planar_episode",
    "planar_loop", "planar_reacher_config", "planar_reacher_task", "planar_summary", "run_planar", "sample_start_goal_pairs",
]

# The sampling strategies of Fig. 3 (plus plain Gaussian noise), with display names.
STRATEGY_LABELS = {
    "halton_bspline": "Halton + B-spline",
    "random_bspline": "Random + B-spline",
    "halton_comb": "Halton + comb filter",
    "random_comb": "Random + comb filter",
    "halton": "Halton (no smoothing)",
    "random": "Gaussian (no smoothing)",
}


@dataclasses.dataclass(frozen=True)
class PlanarTask:
    """Static description of a planar reaching scene (hashable).

    start / goal: (x, y) [m]; circles: ((cx, cy, r), ...); boxes: ((cx, cy, half_w, half_h), ...);
    goal_tolerance [m] and hold_time [s]: the goal counts as reached at the first time the point
    lies within the tolerance and stays there for hold_time (as `storm_jax.sim.time_to_reach`).
    """

    start: tuple[float, float] = (-0.8, -0.8)
    goal: tuple[float, float] = (0.8, 0.8)
    circles: tuple[tuple[float, float, float], ...] = ((-0.35, -0.3, 0.2), (0.42, 0.45, 0.15))
    boxes: tuple[tuple[float, float, float, float], ...] = (
        (0.05, 0.08, 0.25, 0.12),
        (-0.55, 0.5, 0.12, 0.25),
        (0.6, -0.45, 0.15, 0.25),
    )
    goal_tolerance: float = 0.02
    hold_time: float = 0.2

    def world(self) -> World:
        """The obstacles as a World: discs as spheres and rectangles as boxes centred in z = 0 (at
        z = 0 their signed distance is exactly the 2-D one; the boxes reach 1 m above and below)."""
        return World(spheres=tuple(Sphere((cx, cy, 0.0), r) for cx, cy, r in self.circles),
                     boxes=tuple(Box((cx, cy, 0.0), (hw, hh, 1.0)) for cx, cy, hw, hh in self.boxes))

    def signed_distance(self, points) -> np.ndarray:
        """Signed distance [m] of points [..., 2] (in the plane z = 0) to the obstacles (negative
        inside). numpy [...]"""
        points = np.asarray(points, np.float32)
        planar = np.concatenate([points, np.zeros(points.shape[:-1] + (1,), np.float32)], -1)
        world = self.world()
        if world.empty:
            return np.full(points.shape[:-1], np.inf)
        return np.asarray(world_signed_distance(world.arrays(), planar))


FIG3_TASK = PlanarTask()


def planar_reacher_config(strategy: str = "halton_bspline", *, sampler: SamplerConfig | None = None,
                          **overrides) -> MPCConfig:
    """The MPCConfig of the planar reacher with one sampling `strategy` (see sampling.STRATEGIES).

    200 particles, STORM's horizon of 30 steps (1.95 s), accelerations up to 2 m/s^2 with variance
    0.5. `overrides` are further MPCConfig fields; `sampler` replaces the sampler config (its
    strategy is then `strategy`). The costs are the task's: `planar_reacher_task`.
    """
    sampler = dataclasses.replace(sampler or SamplerConfig(), strategy=strategy)
    fields = dict(num_particles=200, horizon=30, max_acceleration=2.0, initial_covariance=0.5, sampler=sampler)
    fields.update(overrides)
    return MPCConfig(**fields)


def planar_reacher_task(scene: PlanarTask = FIG3_TASK, *, obstacle_weight: float = 1000.0,
                        obstacle_margin: float = 0.1, collision_weight: float = 1000.0,
                        stop_acceleration: float = 1.0) -> ReachTask:
    """The reaching task of the planar scene: a ReachTask (goal [x, y, 0]) with these costs.

    Goal position (weight 100 per metre, no orientation); stop (eq. 9) assuming the robot brakes at
    `stop_acceleration` (1 m/s^2, half the 2 m/s^2 it can: pinned here so the Panda's StopCost
    default does not move this task); joint bounds (keeps the point inside [-0.9, 0.9]^2 and below
    its speed limit); and the obstacles of `scene`: obstacle_weight * max(0, obstacle_margin - sd) +
    collision_weight * [sd < 0] (see EndEffectorObstacleCost).
    """
    return ReachTask(costs=(
        GoalPoseCost(orientation_weight=0.0),
        StopCost(max_acceleration=stop_acceleration),
        JointBoundsCost(),
        EndEffectorObstacleCost(weight=obstacle_weight, world=scene.world(), margin=obstacle_margin,
                                collision_weight=collision_weight),
    ))


def sample_start_goal_pairs(task: PlanarTask, count: int, seed: int = 0, *, clearance: float = 0.1,
                            start_box=((-0.88, -0.45), (-0.88, -0.45)), goal_box=((0.45, 0.88), (0.45, 0.88)),
                            include_task: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """`count` (start, goal) pairs, each [count, 2]: starts bottom-left, goals top-right.

    Uniform in start_box / goal_box ((x_min, x_max), (y_min, y_max)), kept when at least
    `clearance` [m] from every obstacle. With include_task the first pair is the task's own.
    """
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    rng = np.random.default_rng(seed)

    def draw(box):
        for _ in range(10_000):
            point = np.array([rng.uniform(*box[0]), rng.uniform(*box[1])])
            if task.signed_distance(point) >= clearance:
                return point
        raise RuntimeError(f"no point {clearance} m clear of the obstacles in {box}")

    starts, goals = [], []
    if include_task:
        starts.append(np.asarray(task.start, np.float64))
        goals.append(np.asarray(task.goal, np.float64))
    while len(starts) < count:
        starts.append(draw(start_box))
        goals.append(draw(goal_box))
    return np.asarray(starts, np.float32), np.asarray(goals, np.float32)


class PlanarEpisodes(NamedTuple):
    """Closed-loop planar episodes (numpy). E episodes, T control steps; row 0 of a path is the start.

    Per-episode metrics: time_to_goal [s] (inf if never reached), path_length [m] and jerk_rms
    [m/s^3] (RMS of the third finite difference of the path, both from the start to the time the
    goal was reached, or over the whole episode if never), min_signed_distance [m] over the
    executed path, collided (min_signed_distance < 0), success (reached and never collided).
    """

    positions: np.ndarray  # [E, T + 1, 2]
    velocities: np.ndarray  # [E, T + 1, 2]
    accelerations: np.ndarray  # [E, T, 2] commanded
    top_paths: np.ndarray | None  # [E, T, top, horizon, 2] the best particles' rollouts at each step
    mean_paths: np.ndarray | None  # [E, T, horizon, 2] the updated mean's rollout at each step
    signed_distance: np.ndarray  # [E, T + 1]
    starts: np.ndarray  # [E, 2]
    goals: np.ndarray  # [E, 2]
    control_dt: float
    time_to_goal: np.ndarray  # [E]
    reached: np.ndarray  # [E] bool
    path_length: np.ndarray  # [E]
    jerk_rms: np.ndarray  # [E]
    min_signed_distance: np.ndarray  # [E]
    collided: np.ndarray  # [E] bool
    success: np.ndarray  # [E] bool

    @property
    def num_episodes(self) -> int:
        return int(self.positions.shape[0])


@functools.lru_cache(maxsize=8)
def planar_loop(config: MPCConfig, reach_task: ReachTask, num_steps: int, keep_paths: bool):
    """The point robot's closed loop on its kinematic plant (exact for a double integrator), built
    once per (config, task, length): running the same settings again (other starts, goals or seeds)
    reuses the compiled loop."""
    from storm_jax.sim import LoopConfig, make_closed_loop, make_kinematic_plant

    chain = load_robot("point_robot").chain
    controller = make_mpc(chain, config, reach_task)
    plant = make_kinematic_plant(chain, config.control_dt)
    return make_closed_loop(controller, plant, LoopConfig(num_steps=num_steps, log_top_paths=keep_paths))


def run_planar(config: MPCConfig | None = None, starts=None, goals=None, seeds: int | Sequence[int] = 0, *,
               num_steps: int = 400, task: PlanarTask = FIG3_TASK, reach_task: ReachTask | None = None,
               keep_paths: bool = True) -> PlanarEpisodes:
    """Runs planar episodes in the kinematic closed loop (storm_jax.sim), all at once (vmap over episodes).

    config: an MPCConfig for the point robot (default `planar_reacher_config()`); reach_task: the
    costs (default `planar_reacher_task(task)`); starts, goals: [E, 2] (default: the scene's start
    and goal, repeated for every seed); seeds: an int or E ints, the PRNG seed of each episode's
    controller (jax.random.key(seed)). num_steps control steps of config.control_dt (400 x 0.02 s =
    8 s). keep_paths: also return the top particles' and the mean's rollouts at every step (for
    plots). The obstacles of the metrics are `task`'s.
    """
    config = planar_reacher_config() if config is None else config
    reach_task = planar_reacher_task(task) if reach_task is None else reach_task
    seeds = [int(seeds)] if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
    if starts is None:
        starts = np.repeat(np.asarray(task.start, np.float32)[None], len(seeds), 0)
    if goals is None:
        goals = np.repeat(np.asarray(task.goal, np.float32)[None], len(starts), 0)
    starts, goals = np.asarray(starts, np.float32), np.asarray(goals, np.float32)
    if len(seeds) == 1 and len(starts) > 1:
        seeds = [seeds[0] + i for i in range(len(starts))]
    if starts.shape != goals.shape or starts.ndim != 2 or starts.shape[1] != 2 or len(seeds) != len(starts):
        raise ValueError(f"need starts and goals [E, 2] and E seeds, got {starts.shape}, {goals.shape}, "
                         f"{len(seeds)} seeds")
    loop = planar_loop(config, reach_task, int(num_steps), bool(keep_paths))
    chain = loop.controller.chain
    log = loop.run(starts, [make_goal(chain, [g[0], g[1], 0.0]) for g in goals], [jax.random.key(s) for s in seeds])
    positions = np.concatenate([starts[:, None], log.joint_positions], 1)
    velocities = np.concatenate([np.zeros_like(starts)[:, None], log.joint_velocities], 1)
    top_paths, mean_paths = ((log.top_ee_paths[..., :2], log.mean_ee_paths[..., :2]) if keep_paths else (None, None))
    return _episodes(task, config.control_dt, positions, velocities, log.commanded_accelerations, top_paths,
                     mean_paths, starts, goals)


def _episodes(task, dt, positions, velocities, accelerations, top_paths, mean_paths, starts, goals):
    from storm_jax.tasks.metrics import finite_difference_jerk, time_to_reach

    error = np.linalg.norm(positions[:, 1:] - goals[:, None], axis=-1)  # rows at t = (k + 1) dt
    reach = time_to_reach(error, np.zeros_like(error), dt, task.goal_tolerance, np.inf, task.hold_time)
    reached = np.isfinite(reach)
    sd = task.signed_distance(positions)
    lengths, jerks = [], []
    for i in range(positions.shape[0]):
        end = int(round(reach[i] / dt)) + 1 if reached[i] else positions.shape[1]  # row of the reach
        path = positions[i, :end].astype(np.float64)
        lengths.append(np.linalg.norm(np.diff(path, axis=0), axis=-1).sum())
        jerk = finite_difference_jerk(path, dt)
        jerks.append(np.sqrt(np.mean(np.sum(jerk**2, -1))) if jerk.size else np.nan)
    min_sd = sd.min(-1)
    collided = min_sd < 0
    return PlanarEpisodes(positions=positions, velocities=velocities, accelerations=accelerations,
                          top_paths=top_paths, mean_paths=mean_paths, signed_distance=sd, starts=starts,
                          goals=goals, control_dt=float(dt), time_to_goal=reach, reached=reached,
                          path_length=np.asarray(lengths), jerk_rms=np.asarray(jerks),
                          min_signed_distance=min_sd, collided=collided, success=reached & ~collided)


def planar_summary(episodes: PlanarEpisodes) -> dict:
    """Scalars over episodes: success rate, collisions, and medians of time to goal, path length
    and RMS jerk over the successful episodes (NaN if none), plus the smallest clearance."""
    ok = episodes.success

    def median(values):
        values = np.asarray(values)[ok]
        return float(np.median(values)) if values.size else float("nan")

    return dict(
        episodes=episodes.num_episodes,
        success_rate=float(ok.mean()),
        reached=int(episodes.reached.sum()),
        collisions=int(episodes.collided.sum()),
        median_time_to_goal_s=median(episodes.time_to_goal),
        median_path_length_m=median(episodes.path_length),
        median_jerk_rms=median(episodes.jerk_rms),
        min_clearance_m=float(episodes.min_signed_distance.min()),
    )


def compare_planar_strategies(strategies: Sequence[str], num_pairs: int = 20, seed: int = 0, *,
                              num_steps: int = 400, task: PlanarTask = FIG3_TASK, keep_paths: bool = False,
                              **config_overrides) -> tuple[list[dict], dict[str, PlanarEpisodes]]:
    """Every strategy on the same `num_pairs` start/goal pairs (pair 0: the task's; pair i runs with
    controller seed `seed + i`). Returns (rows: one summary dict per strategy, {strategy: episodes})."""
    starts, goals = sample_start_goal_pairs(task, num_pairs, seed)
    rows, runs = [], {}
    for strategy in strategies:
        config = planar_reacher_config(strategy, **config_overrides)
        runs[strategy] = run_planar(config, starts, goals, [seed + i for i in range(num_pairs)],
                                    num_steps=num_steps, task=task, keep_paths=keep_paths)
        rows.append({"strategy": STRATEGY_LABELS.get(strategy, strategy), **planar_summary(runs[strategy])})
    return rows, runs


def plot_planar_episode(ax, episodes: PlanarEpisodes, index: int = 0, *, task: PlanarTask = FIG3_TASK,
                        every: int = 30, num_top: int = 5, title: str | None = None) -> Any:
    """Draws one episode as in Fig. 3 on a matplotlib axis: grey obstacles, start (green cross),
    goal (red cross), executed path (black dot-dashed), the robot every `every` steps (red circles)
    and, at those steps, the rollouts of the top `num_top` particles (blue)."""
    from matplotlib.patches import Circle, Rectangle

    for cx, cy, r in task.circles:
        ax.add_patch(Circle((cx, cy), r, color="0.6", zorder=1))
    for cx, cy, hw, hh in task.boxes:
        ax.add_patch(Rectangle((cx - hw, cy - hh), 2 * hw, 2 * hh, color="0.6", zorder=1))
    path = episodes.positions[index]
    if episodes.top_paths is not None:
        for k in range(0, episodes.top_paths.shape[1], every):
            for rollout in episodes.top_paths[index, k, :num_top]:
                ax.plot(rollout[:, 0], rollout[:, 1], color="tab:blue", lw=0.7, alpha=0.6, zorder=2)
    ax.plot(path[:, 0], path[:, 1], "k-.", lw=1.2, zorder=3)
    ax.plot(path[::every, 0], path[::every, 1], "o", mfc="none", mec="tab:red", ms=6, zorder=4)
    ax.plot(*episodes.starts[index], "x", color="tab:green", ms=10, mew=2.5, zorder=5)
    ax.plot(*episodes.goals[index], "x", color="tab:red", ms=10, mew=2.5, zorder=5)
    ax.set(xlim=(-1, 1), ylim=(-1, 1), aspect="equal", xticks=[], yticks=[])
    if title is not None:
        ax.set_title(title, fontsize=10)
    return ax
