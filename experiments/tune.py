"""Tune the controller for a latency budget: an Optuna study over static settings (particles,
horizon, iterations, refinement steps) and runtime ones (the MPPI temperature, cost weights), on
the Panda's reaching goals, batched and optionally distributed on Ray.

    python experiments/tune.py --trials 64 --batch 16 --output results/tune          # held rate vs ms/step
    python experiments/tune.py --tiny --trials 16 --batch 8 --ray local --output DIR # minutes on 2 CPUs
    python experiments/tune.py --objective score --budget-ms 10 --output DIR         # one scalar
    python experiments/tune.py --ray auto --storage postgresql://host/db --study panda --output DIR

Each round asks the study for --batch trials (`study.ask`); the trials of a group of --group
share their static settings (the group's first trial samples them, the others are enqueued with
them fixed and sample only the runtime settings), so a group runs as ONE vmapped batch of worlds
through one compiled closed loop (storm_jax.bench.tune.evaluate_batch) and costs one compile.
Groups run in this process or as Ray tasks (--ray local: a Ray instance on this machine; --ray
ADDRESS: an existing cluster), each group's results told to the study as it finishes.

Objectives (--objectives, default held_rate ms_per_step; multi-objective): held_rate (held to
the end of the episode, up), median_time_to_reach_s (down; an episode's duration when none
reached), median_jerk_rms (down), ms_per_step (the median single-world controller step, down).
--objective score: one scalar, held_rate - 0.1 * time_to_reach / duration - max(0, ms_per_step /
budget - 1) (--budget-ms, default 20 ms: the control period).

The study lives in a database: DIR/study.db (SQLite) unless --storage gives a SQLAlchemy URL
(`optuna-dashboard sqlite:///DIR/study.db` shows it); a killed run resumes where it stopped when
started again with the same DIR (trials left running are marked failed and asked again). The
run writes DIR/results.json (every trial: params, objectives, state, backend), DIR/best.json
(the best or Pareto-optimal trials as MPCConfig keyword arguments, weights and temperature, ready
for make_mpc / Controller.with_weights) and the figures DIR/pareto.png (multi-objective),
DIR/importances.png and DIR/history.png.

The sampler (TPE, --seed) sees the trials in the same order in process and on Ray, so both give
the same trials while its proposals depend only on reproducible objectives: held rate, time to
reach and jerk are (same goals, PRNG keys, program), ms_per_step is a timing. Its first
--startup trials (default max(10, 2 x batch)) are drawn at random and are identical either way.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import warnings
from pathlib import Path

OBJECTIVE_NAMES = ("held_rate", "median_time_to_reach_s", "median_jerk_rms", "ms_per_step")
# the search spaces' static choices (each value compiles its own loop); the runtime ranges are
# SearchSpace's defaults (the temperature and ReachTask weights, log-uniform)
STATIC_CHOICES = {
    "full": dict(particles=(64, 128, 256, 500), horizon=(10, 20, 30), iterations=(1, 2), refine_steps=(0, 1, 3)),
    "tiny": dict(particles=(32, 64, 128), horizon=(10, 20), iterations=(1,), refine_steps=(0, 1)),
}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=32, help="complete trials the study should hold (default 32)")
    parser.add_argument("--batch", type=int, default=8, help="trials asked per round (default 8)")
    parser.add_argument("--group", type=int, default=None,
                        help="trials per static setting within a round, one compiled loop and one task each "
                             "(default: the batch; 1: every trial its own static setting)")
    parser.add_argument("--objectives", nargs="+", choices=OBJECTIVE_NAMES, default=["held_rate", "ms_per_step"])
    parser.add_argument("--objective", choices=("pareto", "score"), default="pareto",
                        help="pareto (default): the --objectives; score: one scalar (see above)")
    parser.add_argument("--budget-ms", type=float, default=20.0, help="the latency budget of --objective score [ms]")
    parser.add_argument("--episodes", type=int, default=None, help="goals per trial (default 8; --tiny 3)")
    parser.add_argument("--duration", type=float, default=None, help="seconds per episode (default 3)")
    parser.add_argument("--plant", choices=("kinematic", "mjx"), default="kinematic")
    parser.add_argument("--goal-set", dest="goal_set", choices=("spread", "local", "global", "hard"), default="spread",
                        help="the trials' goals: 'spread' (default: random joint configurations within 1 rad of the "
                             "start) or one of benchmark.py's collision-free goal sets")
    parser.add_argument("--tiny", action="store_true",
                        help="small problems: 32-128 particles, horizons 10-20, 3 goals, 5 timed steps")
    parser.add_argument("--seed", type=int, default=0, help="seed of the goals, the controllers' keys and the sampler")
    parser.add_argument("--holdout-seed", dest="holdout_seed", default="9001", metavar="SEED|none",
                        help="re-run the best / Pareto trials on goals of this seed, which the study never saw "
                             "(default 9001; 'none': skip); results.json and best.json keep both")
    parser.add_argument("--startup", type=int, default=None,
                        help="random trials before TPE models the objectives (default max(10, 2 x batch))")
    parser.add_argument("--ray", default=None, metavar="local|ADDRESS",
                        help="run the groups on Ray: 'local' starts an instance here, else a cluster address")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of --ray local (default: this machine's)")
    parser.add_argument("--gpus-per-task", type=float, default=0.0, help="GPUs per Ray task (1: one worker per GPU)")
    parser.add_argument("--storage", default=None, help="SQLAlchemy URL of the study (default sqlite:///DIR/study.db)")
    parser.add_argument("--study", default="storm_jax_tune", help="study name in the storage")
    parser.add_argument("--output", type=Path, default=Path("results/tune"))
    args = parser.parse_args(argv)
    if args.trials < 1 or args.batch < 1 or (args.group is not None and args.group < 1):
        parser.error("--trials, --batch and --group must be >= 1")
    args.group = min(args.group or args.batch, args.batch)
    if args.objective == "score":
        args.objectives = ["score"]
    if not args.budget_ms > 0:
        parser.error("--budget-ms must be > 0")
    if args.startup is None:
        args.startup = max(10, 2 * args.batch)
    if args.holdout_seed.lower() == "none":
        args.holdout_seed = None
    else:
        try:
            args.holdout_seed = int(args.holdout_seed)
        except ValueError:
            parser.error(f"--holdout-seed takes an integer seed or 'none', got {args.holdout_seed!r}")
        if args.holdout_seed == args.seed:
            parser.error("--holdout-seed must differ from --seed: held-out goals are ones the study did not tune on")
    args.episodes = args.episodes or (3 if args.tiny else 8)
    args.duration = args.duration or 3.0
    return args


if __name__ == "__main__":
    parse_args()  # --help and bad arguments answer at once, before the slow imports below

from storm_jax.bench.runner import set_xla_flags  # noqa: E402

set_xla_flags()

from storm_jax.bench.runner import config_record, run_metadata, write_json  # noqa: E402
from storm_jax.bench.study import (STATIC_NAMES, SearchSpace, best_record, directions,  # noqa: E402
                                   evaluate_held_out, objective_function, run_study, trial_record)
from storm_jax.bench.tune import TuneProblem, make_executor  # noqa: E402


def plot(study, names: list[str], folder: Path) -> list[Path]:
    """pareto.png (the first two objectives, the front marked; multi-objective only),
    importances.png (each parameter's importance for each objective) and history.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna

    trials = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    best = {t.number for t in study.best_trials}
    written = []
    if len(names) > 1:
        figure, axis = plt.subplots(figsize=(5.5, 4))
        x, y = [[t.values[i] for t in trials] for i in (1, 0)]
        axis.scatter(x, y, c="lightgray", edgecolors="gray", label="trials")
        front = sorted((t for t in trials if t.number in best), key=lambda t: t.values[1])
        axis.plot([t.values[1] for t in front], [t.values[0] for t in front], "o-", color="tab:red", label="Pareto front")
        for t in front:
            axis.annotate(f"{t.params['particles']}x{t.params['horizon']} r{t.params['refine_steps']}",
                          (t.values[1], t.values[0]), fontsize=7, xytext=(3, 3), textcoords="offset points")
        axis.set_xlabel(names[1])
        axis.set_ylabel(names[0])
        axis.legend(fontsize=8)
        figure.tight_layout()
        written.append(folder / "pareto.png")
        figure.savefig(written[-1], dpi=110)
        plt.close(figure)
    def panels(filename: str, draw) -> None:  # a figure of one panel per objective, draw(axis, index, name)
        figure, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.4), squeeze=False)
        for index, (axis, name) in enumerate(zip(axes[0], names)):
            draw(axis, index, name)
        figure.tight_layout()
        written.append(folder / filename)
        figure.savefig(written[-1], dpi=110)
        plt.close(figure)

    signs = [1.0 if d == "minimize" else -1.0 for d in directions(names)]  # PED-ANOVA ranks low values as good

    def importances(axis, index, name):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                # the step time depends on the static settings alone (the runtime ones are data
                # in the same program): importances of the others would be noise
                values = optuna.importance.get_param_importances(
                    study, target=lambda t: signs[index] * t.values[index],
                    params=list(STATIC_NAMES) if name == "ms_per_step" else None,
                    evaluator=optuna.importance.PedAnovaImportanceEvaluator())
        except Exception as error:  # too few trials, or an objective constant over them
            axis.text(0.5, 0.5, f"no importances:\n{type(error).__name__}", ha="center", va="center", fontsize=8)
            values = {}
        axis.barh(list(values)[::-1], list(values.values())[::-1])
        axis.set_title(f"importance for {name}", fontsize=9)
        axis.tick_params(labelsize=7)

    def history(axis, index, name):
        axis.plot([t.number for t in trials], [t.values[index] for t in trials], "o", markersize=4)
        axis.set_xlabel("trial")
        axis.set_title(name, fontsize=9)

    panels("importances.png", importances)
    panels("history.png", history)
    return written


def main(argv=None) -> int:
    import optuna

    args = parse_args(argv)
    began = time.perf_counter()
    load_before = os.getloadavg()  # the machine's load: trials per hour on a shared host depend on it
    args.output.mkdir(parents=True, exist_ok=True)
    storage = args.storage or f"sqlite:///{(args.output / 'study.db').resolve()}"
    problem = TuneProblem(episodes=args.episodes, duration=args.duration, seed=args.seed, plant=args.plant,
                          goal_set=args.goal_set,
                          timing_calls=5 if args.tiny else 20)
    space = SearchSpace(static=STATIC_CHOICES["tiny" if args.tiny else "full"])
    sampler = optuna.samplers.TPESampler(seed=args.seed, n_startup_trials=args.startup, constant_liar=True)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name=args.study, storage=storage, sampler=sampler,
                                directions=directions(args.objectives), load_if_exists=True)
    with warnings.catch_warnings():  # experimental in Optuna 3.2-5: names for the dashboard and the plots
        warnings.simplefilter("ignore")
        study.set_metric_names(list(args.objectives))
    options = {}
    if args.ray == "local":
        options["num_cpus"] = args.num_cpus
    if args.ray is not None:
        options["gpus_per_task"] = args.gpus_per_task
    with make_executor(args.ray, **options) as executor:
        print(f"study {args.study!r} in {storage}: {len(study.trials)} trial(s) so far; running on {executor.name}",
              flush=True)
        counts = run_study(study, executor, problem, space, trials=args.trials, batch=args.batch, group=args.group,
                           values=objective_function(args.objectives, args.duration, args.budget_ms))
        elapsed = time.perf_counter() - began  # the study's time (trials per hour), not the held-out runs'
        held_out, holdout_problem = {}, None
        if args.holdout_seed is not None:
            # the goals the study was tuned on flatter its choice: judge the chosen settings on others
            holdout_problem = dataclasses.replace(problem, seed=args.holdout_seed, timing_calls=0)
            held_out = evaluate_held_out(executor, holdout_problem, study.best_trials)
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    best = [dict(best_record(t, args.objectives), held_out=held_out.get(t.number)) for t in study.best_trials]
    holdout_s = time.perf_counter() - began - elapsed
    write_json(args.output / "results.json", dict(
        metadata=run_metadata(), study=args.study, storage=storage, backend=executor.name,
        objectives=args.objectives, directions=directions(args.objectives), budget_ms=args.budget_ms,
        problem=config_record(problem), holdout_seed=args.holdout_seed,
        holdout_problem=None if holdout_problem is None else config_record(holdout_problem), search_space=dict(static=space.static, runtime=space.runtime),
        batch=args.batch, group=args.group, seed=args.seed, counts=counts, elapsed_s=elapsed, holdout_s=holdout_s,
        load_average_1_5_15min=dict(start=load_before, end=os.getloadavg()),
        trials=[trial_record(t, args.objectives) for t in trials], best=best))
    write_json(args.output / "best.json", best)
    figures = plot(study, args.objectives, args.output)
    print(f"{len(complete)} complete trial(s) of {len(trials)} in {elapsed:.0f} s; {len(best)} best: "
          + "; ".join(f"#{b['number']} {b['values']}" for b in best))
    if held_out:
        print(f"on the held-out goals (seed {args.holdout_seed}): "
              + "; ".join(f"#{b['number']} held {b['held_out'].get('held_rate', b['held_out'])}" for b in best))
    print(f"wrote {args.output / 'results.json'}, {args.output / 'best.json'}, {', '.join(str(f) for f in figures)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
