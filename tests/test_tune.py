"""Batched tuning (storm_jax.bench.tune / study): one compiled loop per static setting, Optuna
studies in process and on a local Ray instance, resuming from SQLite, a worker killed mid-study.

Every study here has one static setting (16 particles, horizon 4) and 1-episode trials of 5
control steps, so a process compiles one closed loop; the Ray instance (one CPU) is started once
for the module by a fixture with a start timeout and shut down after.
"""

from __future__ import annotations

import os
import signal

import numpy as np
import optuna
import pytest

import storm_jax as sj
from storm_jax.bench.study import SearchSpace, directions, evaluate_held_out, run_study, static_config, trial_weights
from storm_jax.bench.tune import InProcessExecutor, RayExecutor, TrialBatch, TrialSpec, TuneProblem, evaluate_batch

PROBLEM = TuneProblem(episodes=1, duration=0.1, timing_calls=1)
SPACE = SearchSpace(static=dict(particles=(16,), horizon=(4,), iterations=(1,), refine_steps=(0,)))
CONFIG = static_config(dict(particles=16, horizon=4, iterations=1, refine_steps=0))
RAY_START_TIMEOUT_S = 180.0

optuna.logging.set_verbosity(optuna.logging.WARNING)


def new_study(storage=None, seed: int = 0):
    sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=4, constant_liar=True)
    return optuna.create_study(study_name="test", storage=storage, sampler=sampler, load_if_exists=True,
                               directions=directions(("held_rate", "ms_per_step")))


def complete_trials(study):
    return study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))


@pytest.fixture(scope="module")
def in_process():
    with InProcessExecutor() as executor:
        yield executor


@pytest.fixture(scope="module")
def ray_executor():
    """A local Ray instance of one CPU, shut down after the module. A start that hangs fails after
    RAY_START_TIMEOUT_S (an alarm: ray.init must run in the main thread, since Ray's processes die
    with the thread that started them)."""

    def give_up(signum, frame):
        raise TimeoutError(f"Ray did not start within {RAY_START_TIMEOUT_S:.0f} s")

    previous = signal.signal(signal.SIGALRM, give_up)
    signal.setitimer(signal.ITIMER_REAL, RAY_START_TIMEOUT_S)
    try:
        executor = RayExecutor("local", num_cpus=1)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    yield executor
    executor.close()
    import ray

    assert not ray.is_initialized()


def test_a_batch_is_its_trials_run_alone_and_compiles_once(in_process):
    trials = (TrialSpec(0, {"goal_pose": {"orientation_weight": 60.0}}, 3.0), TrialSpec(1, {}, 0.2),
              TrialSpec(2, {"stop": {"weight": 10.0}}, 1.0))
    batch = TrialBatch(PROBLEM, CONFIG, sj.ReachTask(), trials, slots=3)  # the studies below: batches of 3
    first = evaluate_batch(batch, in_process.cache)
    assert [r["number"] for r in first] == [0, 1, 2]
    # the same program for a batch of one trial (the same slots): the padded batch runs each trial
    # on its own world, so a trial's result does not depend on the trials beside it
    alone = evaluate_batch(TrialBatch(PROBLEM, CONFIG, sj.ReachTask(), trials[1:2], slots=3), in_process.cache)
    assert len(in_process.cache) == 1 and not alone[0]["compiled"]
    for key in ("held_rate", "median_jerk_rms", "median_time_to_reach_s"):
        assert alone[0][key] == first[1][key]
    # the weights are the trials' own: different settings give different motions
    assert len({r["median_jerk_rms"] for r in first}) == 3
    assert all(r["ms_per_step"] > 0 for r in first)


def test_groups_that_drew_the_same_static_settings_stay_within_their_slots():
    # two groups of a round may sample the same static settings: their trials share one program
    # (one compile) but run as batches of at most `slots` trials, never one batch too large for it
    from storm_jax.bench.tune import group_trials

    other = static_config(dict(particles=32, horizon=4, iterations=1, refine_steps=0))
    specs = [(config, sj.ReachTask(), TrialSpec(n)) for n, config in enumerate([CONFIG] * 5 + [other] * 2)]
    batches = group_trials(PROBLEM, specs, slots=2)
    assert [[t.number for t in b.trials] for b in batches] == [[0, 1], [2, 3], [4], [5, 6]]
    assert all(b.num_slots == 2 for b in batches) and batches[0].config == batches[2].config


def test_bad_batches_are_refused_before_anything_runs():
    with pytest.raises(ValueError, match="slots"):
        TrialBatch(PROBLEM, CONFIG, sj.ReachTask(), (TrialSpec(0), TrialSpec(1)), slots=1)
    with pytest.raises(ValueError, match="plant"):
        TuneProblem(plant="real")
    with pytest.raises(ValueError, match="static"):
        SearchSpace(static=dict(particles=(16,)))


def test_the_scripts_names_are_the_librarys():
    """experiments/tune.py lists its objectives and search spaces before it imports the library
    (so --help answers at once): they must be what the library takes."""
    import importlib.util
    from pathlib import Path

    from storm_jax.bench.tune import OBJECTIVES

    path = Path(__file__).resolve().parent.parent / "experiments" / "tune.py"
    spec = importlib.util.spec_from_file_location("experiment_tune", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.OBJECTIVE_NAMES == tuple(OBJECTIVES)
    for choices in script.STATIC_CHOICES.values():
        SearchSpace(static=choices)  # raises on a missing or unknown static setting


def test_tiny_study_in_process(in_process):
    study = new_study()
    counts = run_study(study, in_process, PROBLEM, SPACE, trials=6, batch=3, log=None)
    trials = complete_trials(study)
    assert len(trials) == 6 and counts["rounds"] == 2 and counts["batches"] == 2 and counts["failed"] == 0
    assert {t.user_attrs["backend"] for t in trials} == {"inprocess"}
    assert len(in_process.cache) == 1  # every batch of the study ran through the one compiled loop
    assert len({t.params["beta"] for t in trials}) == 6  # each trial its own runtime settings
    for trial in trials:
        assert 0.0 <= trial.values[0] <= 1.0 and trial.values[1] == trial.user_attrs["ms_per_step"] > 0


def test_held_out_goals_rerun_the_best_trials(in_process):
    """evaluate_held_out: the best trials again on another seed's goals, equal to evaluating each
    trial directly on that problem (the oracle), and not the study's own numbers."""
    import dataclasses

    study = new_study()
    run_study(study, in_process, PROBLEM, SPACE, trials=3, batch=3, log=None)
    best = study.best_trials
    held_out_problem = dataclasses.replace(PROBLEM, seed=9001, timing_calls=0)
    measured = evaluate_held_out(in_process, held_out_problem, best)
    assert set(measured) == {t.number for t in best}
    for trial in best:
        spec = TrialSpec(trial.number, trial_weights(trial.params), trial.params["beta"])
        direct = evaluate_batch(TrialBatch(held_out_problem, static_config(trial.params), sj.ReachTask(), (spec,)))[0]
        for key in ("held_rate", "median_time_to_reach_s", "median_jerk_rms"):
            assert measured[trial.number][key] == direct[key], key
    # other goals, another motion: the study's jerk is not what the held-out goals give
    assert any(measured[t.number]["median_jerk_rms"] != t.user_attrs["median_jerk_rms"] for t in best)


def test_resume_from_the_sqlite_file(in_process, tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    study = new_study(storage)
    run_study(study, in_process, PROBLEM, SPACE, trials=3, batch=3, log=None)
    before = {t.number: (t.params, t.values) for t in complete_trials(study)}
    # what a run killed mid-round leaves behind: a trial asked and never told, one enqueued
    study.ask()
    study.enqueue_trial({"particles": 16})
    del study
    resumed = new_study(storage)  # a new process would open the file the same way
    counts = run_study(resumed, in_process, PROBLEM, SPACE, trials=6, batch=3, log=None)
    assert counts["stale"] == 2
    states = [t.state for t in resumed.get_trials(deepcopy=False)]
    assert states.count(optuna.trial.TrialState.COMPLETE) == 6
    assert states.count(optuna.trial.TrialState.FAIL) == 2
    assert not [s for s in states if s in (optuna.trial.TrialState.RUNNING, optuna.trial.TrialState.WAITING)]
    after = {t.number: (t.params, t.values) for t in complete_trials(resumed)}
    assert {n: after[n] for n in before} == before


def test_ray_study_gives_the_same_trials_as_in_process(in_process, ray_executor):
    local, remote = new_study(seed=3), new_study(seed=3)
    run_study(local, in_process, PROBLEM, SPACE, trials=6, batch=3, log=None)
    run_study(remote, ray_executor, PROBLEM, SPACE, trials=6, batch=3, log=None)
    local_trials, remote_trials = complete_trials(local), complete_trials(remote)
    assert {t.user_attrs["backend"] for t in remote_trials} == {"ray"}
    assert {t.user_attrs["pid"] for t in remote_trials}.isdisjoint({os.getpid()})
    assert [t.params for t in remote_trials] == [t.params for t in local_trials]
    for key in ("held_rate", "median_jerk_rms", "median_time_to_reach_s"):
        assert [t.user_attrs[key] for t in remote_trials] == [t.user_attrs[key] for t in local_trials]


@pytest.mark.slow  # a second compile in a fresh worker (~50 s on 2 cores): the slow tier, also run by CI
def test_a_killed_worker_is_retried_and_the_study_completes(ray_executor, tmp_path):
    marker = tmp_path / "killed_pid"

    def evaluate_or_die_once(batch, cache):
        """Kills its own worker process the first time it runs (a machine lost mid-task)."""
        if not marker.exists():
            marker.write_text(str(os.getpid()))
            os._exit(1)
        return evaluate_batch(batch, cache)

    study = new_study(seed=5)
    batches = []

    class Recording:  # the Ray executor with the dying evaluation
        name = ray_executor.name

        def map_unordered(self, work):
            for batch, results in ray_executor.map_unordered(work, evaluate=evaluate_or_die_once):
                batches.append(results)
                yield batch, results

    counts = run_study(study, Recording(), PROBLEM, SPACE, trials=4, batch=2, log=None)
    assert marker.exists()
    killed = int(marker.read_text())
    assert counts["failed"] == 0 and len(complete_trials(study)) == 4
    assert not [r for r in batches if isinstance(r, BaseException)]
    assert killed not in {t.user_attrs["pid"] for t in complete_trials(study)}
    assert np.all([0.0 <= t.values[0] <= 1.0 for t in complete_trials(study)])


@pytest.mark.slow  # the script end to end on a local Ray instance, then resumed: the slow tier
def test_the_script_on_ray_writes_its_outputs_and_resumes(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    out = tmp_path / "tune"
    command = [sys.executable, "experiments/tune.py", "--tiny", "--episodes", "1", "--duration", "0.2",
               "--batch", "2", "--ray", "local", "--num-cpus", "1", "--output", str(out)]

    def run(trials: int) -> dict:
        result = subprocess.run([*command, "--trials", str(trials)], cwd=root, capture_output=True, text=True)
        assert result.returncode == 0, f"{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
        return json.loads((out / "results.json").read_text())

    first = run(4)
    assert first["backend"] == "ray" and first["objectives"] == ["held_rate", "ms_per_step"]
    complete = [t for t in first["trials"] if t["state"] == "COMPLETE"]
    assert len(complete) == 4 and {t["backend"] for t in complete} == {"ray"}
    for name in ("study.db", "best.json", "pareto.png", "importances.png", "history.png"):
        assert (out / name).stat().st_size > 0, name
    best = json.loads((out / "best.json").read_text())
    assert best and {b["number"] for b in best} <= {t["number"] for t in complete}
    kwargs = best[0]["mpc_config"]
    config = sj.MPCConfig(**{**kwargs, "refine": sj.RefineConfig(**kwargs["refine"])})
    assert config.num_particles in (32, 64, 128) and config.beta == best[0]["temperature"]
    # the chosen trials ran again on goals the study never saw (seed 9001, on the Ray workers too)
    assert first["holdout_seed"] == 9001 and first["holdout_problem"]["seed"] == 9001
    assert all(0.0 <= b["held_out"]["held_rate"] <= 1.0 for b in best)
    again = run(6)  # the same folder: the study in study.db goes on
    assert [t for t in again["trials"] if t["number"] < 4] == first["trials"]
    assert len([t for t in again["trials"] if t["state"] == "COMPLETE"]) == 6
