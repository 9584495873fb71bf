"""An Optuna study of controller settings, asked in batches and evaluated by an executor.

    space = SearchSpace(static=dict(particles=(64, 128), horizon=(10, 20), iterations=(1,), refine_steps=(0, 1)))
    study = optuna.create_study(directions=directions(("held_rate", "ms_per_step")), storage="sqlite:///s.db")
    with make_executor("local") as executor:                # storm_jax.bench.tune: in process or Ray
        run_study(study, executor, TuneProblem(), space, trials=32, batch=8)

Each round asks for `batch` trials; within a round, each run of `group` trials shares the static
settings of its first (the others are enqueued with them fixed and sample only the runtime
settings), so a group is one `TrialBatch`: one compiled loop, one executor task. Results are told
to the study as each group finishes. Optuna is not imported here: the study comes from the caller
(the `storm_jax[tune]` extra), and the trial states are read through it.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import Callable, Sequence

from storm_jax.bench.tune import OBJECTIVES, TrialSpec, TuneProblem, group_trials

STATIC_NAMES = ("particles", "horizon", "iterations", "refine_steps")
RESULT_ATTRS = ("held_rate", "median_time_to_reach_s", "median_jerk_rms", "ms_per_step", "compile_s", "wall_s",
                "compiled", "pid")


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """static: {name: choices} for STATIC_NAMES (categorical: each value compiles its own loop);
    runtime: {"beta" | "TERM.FIELD": (low, high)} log-uniform ranges of the temperature and of
    ReachTask weights (data: no compile)."""

    static: dict
    # about a factor of 3 either side of ReachTask's weights and MPCConfig's beta, the stop weight
    # reaching lower: in the first --tiny studies (x10 ranges) every trial with a stop weight above
    # ~140 stayed where it started, the small controllers of those trials did not move at all
    runtime: dict = dataclasses.field(default_factory=lambda: {
        "beta": (0.3, 3.0),
        "goal_pose.orientation_weight": (8.0, 75.0),
        "stop.weight": (10.0, 300.0),
        "manipulability.weight": (10.0, 90.0),
    })

    def __post_init__(self):
        if set(self.static) != set(STATIC_NAMES) or not all(self.static[name] for name in STATIC_NAMES):
            raise ValueError(f"SearchSpace.static needs choices for exactly {STATIC_NAMES}, got {sorted(self.static)}")
        for name, (low, high) in self.runtime.items():
            if name != "beta" and "." not in name:
                raise ValueError(f"runtime setting {name!r}: use beta or TERM.FIELD (a ReachTask weight)")
            if not 0 < low < high:
                raise ValueError(f"runtime range of {name!r} must be 0 < low < high (log-uniform), got {(low, high)}")

    def suggest(self, trial) -> dict:
        """The trial's settings (fixed ones, e.g. enqueued, come back as they were fixed)."""
        params = {name: trial.suggest_categorical(name, tuple(choices)) for name, choices in self.static.items()}
        for name, (low, high) in self.runtime.items():
            params[name] = trial.suggest_float(name, low, high, log=True)
        return params


def mpc_kwargs(params: dict) -> dict:
    """MPCConfig keyword arguments of a trial's settings, JSON-able (refine as RefineConfig's
    fields): `MPCConfig(**{**kw, "refine": RefineConfig(**kw["refine"])})`."""
    kwargs = dict(num_particles=params["particles"], horizon=params["horizon"], iterations=params["iterations"],
                  refine=dict(steps=params["refine_steps"]))
    if "beta" in params:
        kwargs["beta"] = params["beta"]
    return kwargs


def static_config(params: dict):
    """The MPCConfig a trial compiles: its static settings, the temperature left at the default
    (it is runtime data, TrialSpec.temperature, so trials that differ only in it share the compile)."""
    import storm_jax as sj

    kwargs = {k: v for k, v in mpc_kwargs(params).items() if k != "beta"}
    return sj.MPCConfig(**{**kwargs, "refine": sj.RefineConfig(**kwargs["refine"])})


def trial_weights(params: dict) -> dict:
    """{term: {field: value}} of a trial's TERM.FIELD settings."""
    weights: dict = {}
    for name, value in params.items():
        if "." in name:
            term, _, field = name.partition(".")
            weights.setdefault(term, {})[field] = value
    return weights


def trial_spec(number: int, params: dict, task) -> tuple:
    """(MPCConfig, task, TrialSpec) of a trial's settings: what group_trials batches."""
    return static_config(params), task, TrialSpec(number, trial_weights(params), params.get("beta"))


def directions(objectives: Sequence[str]) -> list[str]:
    """Optuna directions of objective names (OBJECTIVES, or "score": maximized)."""
    unknown = [name for name in objectives if name != "score" and name not in OBJECTIVES]
    if unknown:
        raise ValueError(f"unknown objective(s) {unknown}; known: {', '.join(OBJECTIVES)}, score")
    return ["maximize" if name == "score" else OBJECTIVES[name][1] for name in objectives]


def objective_function(objectives: Sequence[str], duration: float, budget_ms: float = 20.0) -> Callable:
    """result -> the study's values: the named objectives, or for ["score"] held_rate - 0.1 *
    time_to_reach / duration - max(0, ms_per_step / budget_ms - 1) (a latency budget as a penalty)."""
    directions(objectives)
    names = list(objectives)

    def values(result: dict) -> list[float]:
        if names == ["score"]:
            penalty = max(0.0, result["ms_per_step"] / budget_ms - 1.0)
            return [result["held_rate"] - 0.1 * result["median_time_to_reach_s"] / duration - penalty]
        return [float(result[name]) for name in names]

    return values


def clear_stale_trials(study) -> int:
    """Marks failed the trials a killed run left RUNNING or WAITING (their settings are asked
    again by later rounds); returns how many."""
    from optuna.trial import TrialState

    stale = 0
    for frozen in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        study.tell(frozen.number, state=TrialState.FAIL)
        stale += 1
    while study.get_trials(deepcopy=False, states=(TrialState.WAITING,)):
        study.tell(study.ask(), state=TrialState.FAIL)
        stale += 1
    return stale


def ask_round(study, size: int, group: int, space: SearchSpace) -> list:
    """`size` asked (trial, settings) pairs; each run of `group` shares its first one's static settings."""
    asked = []
    while len(asked) < size:
        first = study.ask()
        params = space.suggest(first)
        asked.append((first, params))
        for _ in range(min(group - 1, size - len(asked))):
            study.enqueue_trial({name: params[name] for name in STATIC_NAMES}, skip_if_exists=False)
            trial = study.ask()
            asked.append((trial, space.suggest(trial)))
    return asked


def run_study(study, executor, problem: TuneProblem, space: SearchSpace, *, trials: int, batch: int,
              group: int | None = None, values: Callable | None = None, task=None, log=print,
              max_fruitless_rounds: int = 3) -> dict:
    """Asks, evaluates and tells rounds of `batch` trials until the study holds `trials` complete
    ones (a resumed study counts the ones it has). values: result -> the study's objective values
    (default: held_rate, ms_per_step). A batch that fails (an error, or a worker lost more often
    than the executor retries) fails its trials, which later rounds replace; after
    `max_fruitless_rounds` rounds in a row without a complete trial a RuntimeError says why. Each told trial
    keeps RESULT_ATTRS, "summary" and "backend" (executor.name) as user attributes. Returns
    counts of rounds, batches, failed and stale trials."""
    from optuna.trial import TrialState

    import storm_jax as sj

    if trials < 1 or batch < 1:
        raise ValueError(f"trials and batch must be >= 1, got {trials}, {batch}")
    group = min(group or batch, batch)
    values = values or objective_function(("held_rate", "ms_per_step"), problem.duration)
    task = sj.ReachTask() if task is None else task
    complete = lambda: len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))  # noqa: E731
    counts = dict(rounds=0, batches=0, failed=0, stale=clear_stale_trials(study))
    fruitless, last_error = 0, None  # rounds in a row without a complete trial, and why
    while complete() < trials:
        if fruitless >= max_fruitless_rounds:
            raise RuntimeError(f"{fruitless} rounds in a row completed no trial; the last error: {last_error!r}")
        before = complete()
        asked = ask_round(study, min(batch, trials - complete()), group, space)
        by_number = {trial.number: trial for trial, _ in asked}
        specs = [trial_spec(t.number, p, task) for t, p in asked]
        for done, results in executor.map_unordered(group_trials(problem, specs, slots=group)):
            counts["batches"] += 1
            if isinstance(results, BaseException):
                print(f"a batch failed ({type(results).__name__}: {results}); its trials are marked failed",
                      file=sys.stderr)
                for spec in done.trials:
                    study.tell(by_number[spec.number], state=TrialState.FAIL)
                counts["failed"] += len(done.trials)
                last_error = results
                continue
            for result in results:
                trial = by_number[result["number"]]
                for key in RESULT_ATTRS:
                    trial.set_user_attr(key, result[key])
                trial.set_user_attr("backend", executor.name)
                trial.set_user_attr("summary", {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                                for k, v in result["summary"].items()})
                study.tell(trial, values(result))
            if log is not None:
                log(f"trials {[s.number for s in done.trials]} ({complete()}/{trials} complete): held "
                    f"{[round(r['held_rate'], 2) for r in results]}, {results[0]['ms_per_step']:.2f} ms/step")
        counts["rounds"] += 1
        fruitless = 0 if complete() > before else fruitless + 1
    return counts


HELD_OUT_METRICS = ("held_rate", "median_time_to_reach_s", "median_jerk_rms")


def evaluate_held_out(executor, problem: TuneProblem, trials: Sequence, task=None) -> dict:
    """Study trials (optuna FrozenTrials, e.g. study.best_trials) run again on `problem`: another
    goal seed than the study's, so the chosen settings are judged on goals they were not tuned on.
    Trials sharing static settings run as one batch (one compile each). Returns {trial number:
    {held_rate, median_time_to_reach_s, median_jerk_rms}} ({"error": ...} for a batch that failed)."""
    import storm_jax as sj

    task = sj.ReachTask() if task is None else task
    specs = [trial_spec(t.number, t.params, task) for t in trials]
    measured = {}
    for done, results in executor.map_unordered(group_trials(problem, specs)):
        if isinstance(results, BaseException):
            measured.update({spec.number: dict(error=f"{type(results).__name__}: {results}") for spec in done.trials})
            continue
        measured.update({result["number"]: {key: result[key] for key in HELD_OUT_METRICS} for result in results})
    return measured


def trial_record(trial, objectives: Sequence[str]) -> dict:
    """A trial as results.json lists it: number, state, params, values {objective: value},
    backend and the evaluation's attributes."""
    return dict(number=trial.number, state=trial.state.name, params=trial.params,
                values=None if trial.values is None else dict(zip(objectives, trial.values)),
                backend=trial.user_attrs.get("backend"),
                **{k: v for k, v in trial.user_attrs.items() if k != "backend"})


def best_record(trial, objectives: Sequence[str]) -> dict:
    """A best / Pareto-optimal trial as what builds its controller: mpc_config (MPCConfig keyword
    arguments, beta the trial's temperature), weights (for make_mpc's task or
    Controller.with_weights), temperature."""
    return dict(number=trial.number, values=dict(zip(objectives, trial.values)), mpc_config=mpc_kwargs(trial.params),
                weights=trial_weights(trial.params), temperature=trial.params.get("beta"))
