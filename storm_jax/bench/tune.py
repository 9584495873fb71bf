"""Batches of controller settings evaluated through one compiled closed loop, in this process or on Ray.

    problem = TuneProblem(episodes=8, duration=3.0)                 # goals, plant, episode length
    batch = TrialBatch(problem, MPCConfig(num_particles=128, horizon=20), ReachTask(),
                       trials=(TrialSpec(0, {"goal_pose": {"orientation_weight": 40.0}}, 2.0),
                               TrialSpec(1, {}, 0.5)))
    results = evaluate_batch(batch, ProgramCache())                # [per trial: held_rate, ms_per_step, ...]

    with make_executor("local") as executor:                        # or None (in process), or "ray://host:10001"
        for batch, results in executor.map_unordered(batches):      # each batch as it finishes
            ...

A batch is a set of trials that share their static settings (the `MPCConfig` and the task: what
compiles); each trial brings its runtime settings (cost weights {term: {field: value}} and the
MPPI temperature), which are data in the controller's params. The batch runs as trials x episodes
worlds through ONE compiled closed loop, every trial on the same goals and PRNG keys, so a batch
of 16 weight settings costs one compile. `TrialBatch.slots` fixes the number of trial slots of the
compiled program (a shorter batch is padded with its last trial), so batches of one study reuse it.

Executors run batches: `InProcessExecutor` one after another in this process; `RayExecutor` one
Ray task per batch (one CPU, or one GPU with `gpus_per_task=1`: one worker per device), results
streamed back as tasks finish (`ray.wait`), a task whose worker died retried (`max_retries`). Each
worker process keeps its compiled programs (`ProgramCache`) across tasks. Ray is imported only
when a `RayExecutor` is made (the `storm_jax[tune]` extra); this module imports no Optuna.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

from storm_jax.config import MPCConfig
from storm_jax.tasks import ReachTask, Task

PLANTS = ("kinematic", "mjx")
# per-trial objectives: name -> (summary key, direction); time to reach of a trial whose episodes
# never reached counts as the episode's duration (a number the study can compare, never NaN)
OBJECTIVES = {
    "held_rate": ("success_rate", "maximize"),
    "median_time_to_reach_s": ("median_time_to_reach", "minimize"),
    "median_jerk_rms": ("median_jerk_rms", "minimize"),
    "ms_per_step": (None, "minimize"),
}


@dataclasses.dataclass(frozen=True)
class TuneProblem:
    """What every trial of a study is evaluated on (hashable: it keys the compiled programs).

    robot: a shipped robot name; plant: "kinematic" (the controller's own model, cheap to compile)
    or "mjx" (the physics); episodes: goals per trial, drawn with `seed`: goal_set "spread"
    (sample_reaching_goals with `spread` [rad] around the "start" configuration) or a named,
    collision-free set (sample_goal_set: local, global, hard), above `min_manipulability`;
    duration [s] of an episode; ik_posture: give each goal the IK posture nearest to the start
    (the task's posture term on); timing_calls: timed single-world controller steps per static
    setting for ms_per_step (0: not measured, ms_per_step None); chunk_size: worlds per call of
    the loop (None: the whole batch; results do not depend on it).
    """

    robot: str = "franka_panda"
    plant: str = "kinematic"
    episodes: int = 8
    duration: float = 3.0
    seed: int = 0
    spread: float = 1.0
    goal_set: str = "spread"
    min_manipulability: float = 0.0
    ik_posture: bool = False
    timing_calls: int = 20
    chunk_size: int | None = None

    def __post_init__(self):
        if self.plant not in PLANTS:
            raise ValueError(f"TuneProblem.plant must be one of {PLANTS}, got {self.plant!r}")
        if not (isinstance(self.episodes, int) and self.episodes >= 1):
            raise ValueError(f"TuneProblem.episodes must be an int >= 1, got {self.episodes!r}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"TuneProblem.duration must be > 0 s, got {self.duration!r}")
        from storm_jax.bench.goals import GOAL_SETS

        if self.goal_set != "spread" and self.goal_set not in GOAL_SETS:
            raise ValueError(f"TuneProblem.goal_set must be 'spread' or one of {tuple(GOAL_SETS)}, got {self.goal_set!r}")
        if not (isinstance(self.timing_calls, int) and self.timing_calls >= 0):
            raise ValueError(f"TuneProblem.timing_calls must be an int >= 0, got {self.timing_calls!r}")


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    """One trial's runtime settings: number (the study's trial number), weights {term: {field:
    value}} (the task's for the terms left out), temperature (None: MPCConfig.beta)."""

    number: int
    weights: dict = dataclasses.field(default_factory=dict)
    temperature: float | None = None


@dataclasses.dataclass(frozen=True)
class TrialBatch:
    """Trials that share `config` and `task` (one compiled loop); slots: trial slots of the
    compiled program (default: len(trials); a batch with fewer trials is padded)."""

    problem: TuneProblem
    config: MPCConfig
    task: Task
    trials: tuple
    slots: int | None = None

    def __post_init__(self):
        if not isinstance(self.config, MPCConfig) or not isinstance(self.task, Task):
            raise TypeError("TrialBatch needs an MPCConfig and a storm_jax Task")
        if not self.trials or not all(isinstance(t, TrialSpec) for t in self.trials):
            raise ValueError("TrialBatch.trials must be a non-empty tuple of TrialSpec")
        if self.slots is not None and self.slots < len(self.trials):
            raise ValueError(f"TrialBatch.slots ({self.slots}) is less than its {len(self.trials)} trials")

    @property
    def num_slots(self) -> int:
        return len(self.trials) if self.slots is None else self.slots


@dataclasses.dataclass
class _Program:
    """A compiled closed loop and what its runs share: goals, starts, keys, the measured step time."""

    chain: object
    loop: object
    goals: list
    starts: np.ndarray
    keys: list
    ms_per_step: dict | None
    compile_s: float = 0.0  # of the loop (its first run), 0 until it ran


class ProgramCache:
    """Compiled closed loops of this process, keyed by (problem, config, task, slots): one compile
    per static setting per process, reused by every later batch with the same key."""

    def __init__(self):
        self._programs: dict = {}
        self._parts: dict = {}  # robots, goals and plants, each built once for every program that shares it

    def __len__(self) -> int:
        return len(self._programs)

    def get(self, batch: TrialBatch) -> tuple[_Program, bool]:
        """(the program of `batch`, whether it was built now)."""
        key = (batch.problem, batch.config, batch.task, batch.num_slots)
        if key in self._programs:
            return self._programs[key], False
        self._programs[key] = _build_program(batch, self)
        return self._programs[key], True

    def part(self, key: tuple, build: Callable):
        """build() the first time `key` is asked for, the same object after."""
        if key not in self._parts:
            self._parts[key] = build()
        return self._parts[key]


def _goals(problem: TuneProblem, robot) -> list:
    import storm_jax as sj
    from storm_jax.bench.goals import sample_goal_set, sample_reaching_goals

    start = robot.configuration("start")
    if problem.goal_set == "spread":
        goals, _ = sample_reaching_goals(robot.chain, problem.episodes, problem.seed, start, spread=problem.spread,
                                         min_manipulability=problem.min_manipulability)
    else:
        goals = sample_goal_set(robot, problem.goal_set, problem.episodes, problem.seed, start,
                                min_manipulability=problem.min_manipulability).goals
    return list(sj.ik_postures(robot, list(goals), start, problem.seed) if problem.ik_posture else goals)


def _build_program(batch: TrialBatch, cache: ProgramCache) -> _Program:
    import jax

    import storm_jax as sj
    from storm_jax.bench.timing import time_calls
    from storm_jax.sim import LoopConfig, make_closed_loop, make_kinematic_plant, make_plant

    problem, config = batch.problem, batch.config
    robot = cache.part(("robot", problem.robot), lambda: sj.load_robot(problem.robot))
    start = robot.configuration("start")
    goals = cache.part(("goals", problem), lambda: _goals(problem, robot))
    controller = sj.make_mpc(robot, config, batch.task)
    plant = cache.part(("plant", problem.robot, problem.plant, config.control_dt), lambda: (
        make_plant(robot, config.control_dt) if problem.plant == "mjx"
        else make_kinematic_plant(robot.chain, config.control_dt)))
    loop = make_closed_loop(controller, plant, LoopConfig(num_steps=max(1, int(round(problem.duration / config.control_dt)))))
    keys = list(jax.random.split(jax.random.key(problem.seed), problem.episodes))
    timing = None
    if problem.timing_calls:
        # the latency of one world's controller step (what a robot's control period must hold);
        # weights are data, so it is the same for every trial of this static setting
        params = controller.init(sj.make_state(start), goals[0], keys[0])
        timing = time_calls(controller.mpc_step, [(sj.make_state(start), params)], calls=problem.timing_calls,
                            warmup=2)
    return _Program(robot.chain, loop, list(goals), np.asarray(start, np.float32)[None].repeat(problem.episodes, 0),
                    keys, timing)


def evaluate_batch(batch: TrialBatch, cache: ProgramCache | None = None, progress: bool = False) -> list[dict]:
    """Runs every trial of `batch` on the problem's episodes as one vmapped batch of worlds
    (trials x episodes) through one compiled closed loop; one result per trial, in order:

    number; held_rate, median_time_to_reach_s, median_jerk_rms (rad/s^3), ms_per_step (median of
    the timed single-world steps, None when not measured); summary (`storm_jax.sim.summarize` of
    the trial's episodes); compiled (whether this call built the loop), compile_s, wall_s (the
    batch's run time shared out over its trials), pid (the process that ran it). progress: report
    the compile and the episodes while they run (as run_episodes does).
    """
    import jax

    from storm_jax.sim import episode_metrics, summarize
    from storm_jax.sim.episodes import run_episodes

    cache = ProgramCache() if cache is None else cache
    program, built = cache.get(batch)
    episodes = batch.problem.episodes
    padded = list(batch.trials) + [batch.trials[-1]] * (batch.num_slots - len(batch.trials))
    weights = [(trial.weights, trial.temperature) for trial in padded for _ in range(episodes)]
    began = time.perf_counter()
    log = run_episodes(program.loop, np.tile(program.starts, (len(padded), 1)), program.goals * len(padded),
                       batch.problem.seed, keys=program.keys * len(padded), weights=weights,
                       chunk_size=batch.problem.chunk_size, progress=progress)
    wall = time.perf_counter() - began
    if built:
        program.compile_s = wall  # the first run compiles: its time is compile + run
    results = []
    for index, trial in enumerate(batch.trials):
        part = jax.tree.map(lambda x, i=index: x[i * episodes:(i + 1) * episodes], log)
        summary = summarize(episode_metrics(part, program.chain))
        reach = summary["median_time_to_reach"]
        results.append(dict(
            number=trial.number,
            held_rate=summary["success_rate"],
            median_time_to_reach_s=batch.problem.duration if math.isnan(reach) else reach,
            median_jerk_rms=summary["median_jerk_rms"],
            ms_per_step=None if program.ms_per_step is None else program.ms_per_step["median_ms"],
            summary=summary,
            compiled=built,
            compile_s=program.compile_s if built else 0.0,
            wall_s=wall / len(batch.trials),
            pid=os.getpid(),
        ))
    return results


Evaluate = Callable[[TrialBatch, ProgramCache], list]


class InProcessExecutor:
    """Runs batches one after another in this process (its ProgramCache lives as long as it does)."""

    name = "inprocess"

    def __init__(self, evaluate: Evaluate = evaluate_batch):
        self._evaluate = evaluate
        self.cache = ProgramCache()

    def map_unordered(self, batches: Iterable[TrialBatch], evaluate: Evaluate | None = None
                      ) -> Iterator[tuple[TrialBatch, list | BaseException]]:
        """(batch, its results) for each batch, or (batch, the exception it raised); evaluate:
        instead of the executor's function."""
        evaluate = evaluate or self._evaluate
        for batch in batches:
            try:
                yield batch, evaluate(batch, self.cache)
            except Exception as error:  # a failed batch fails its trials, not the study
                yield batch, error

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# The compiled programs of a Ray worker process: a worker runs many tasks one after another, and
# each task finds the programs the earlier ones compiled. Owned by the worker process, never read
# in the driver (InProcessExecutor holds its own cache).
_worker_cache: ProgramCache | None = None


def _run_on_worker(evaluate: Evaluate, batch: TrialBatch) -> list:
    global _worker_cache
    if _worker_cache is None:
        _worker_cache = ProgramCache()
    return evaluate(batch, _worker_cache)


class RayExecutor:
    """One Ray task per batch.

    address: "local" starts a Ray instance on this machine (num_cpus: default the CPUs this process
    may use) and shuts it down in `close`; anything else (e.g. "auto", "ray://head:10001") joins
    that cluster. max_retries: how often a task whose worker process died is run again (an
    exception inside the evaluation is not retried: it fails the batch's trials). cpus_per_task /
    gpus_per_task: what one task holds (gpus_per_task=1: one worker per GPU). The workers get this
    process's PYTHONPATH and XLA_FLAGS (runtime_env), so they import the same storm_jax.
    """

    name = "ray"

    def __init__(self, address: str = "local", *, num_cpus: int | None = None, max_retries: int = 3,
                 cpus_per_task: float = 1, gpus_per_task: float = 0, evaluate: Evaluate = evaluate_batch):
        import ray

        self._ray = ray
        env_vars = {name: os.environ[name] for name in ("XLA_FLAGS", "JAX_PLATFORMS") if name in os.environ}
        package_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env_vars["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, os.environ.get("PYTHONPATH", "")) if p)
        self._owns = address == "local"
        if self._owns:
            if num_cpus is None:
                from storm_jax.bench.runner import cpu_counts

                num_cpus = cpu_counts()[1] or 1
            ray.init(num_cpus=num_cpus, include_dashboard=False, runtime_env={"env_vars": env_vars},
                     log_to_driver=False)
        else:
            ray.init(address=address, runtime_env={"env_vars": env_vars}, log_to_driver=False)
        self._evaluate = evaluate
        self._task = ray.remote(num_cpus=cpus_per_task, num_gpus=gpus_per_task, max_retries=max_retries,
                                retry_exceptions=False)(_run_on_worker)

    def map_unordered(self, batches: Iterable[TrialBatch], evaluate: Evaluate | None = None
                      ) -> Iterator[tuple[TrialBatch, list | BaseException]]:
        """(batch, its results) as each task finishes (ray.wait), or (batch, the error it ended
        with); evaluate: instead of the executor's function (shipped to the workers with the task)."""
        ray = self._ray
        evaluate = evaluate or self._evaluate
        pending = {self._task.remote(evaluate, batch): batch for batch in batches}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            batch = pending.pop(done[0])
            try:
                yield batch, ray.get(done[0])
            except Exception as error:  # RayTaskError, or a worker that died more than max_retries times
                yield batch, error

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_executor(ray_address: str | None = None, **options):
    """InProcessExecutor() for None, else RayExecutor(ray_address, **options)."""
    if ray_address is None:
        return InProcessExecutor(**{k: v for k, v in options.items() if k == "evaluate"})
    return RayExecutor(ray_address, **options)


def group_trials(problem: TuneProblem, trials: Sequence[tuple[MPCConfig, Task, TrialSpec]],
                 slots: int | None = None) -> list[TrialBatch]:
    """Batches of (config, task, trial) triples: one per distinct (config, task), in first-seen
    order, each with `slots` trial slots (default: its own size). More trials of one (config, task)
    than `slots` (two groups of a round that drew the same static settings) make several batches
    of that program."""
    groups: dict = {}
    for config, task, trial in trials:
        groups.setdefault((config, task), []).append(trial)
    batches = []
    for (config, task), members in groups.items():
        size = slots or len(members)
        batches += [TrialBatch(problem, config, task, tuple(members[i:i + size]), slots)
                    for i in range(0, len(members), size)]
    return batches

