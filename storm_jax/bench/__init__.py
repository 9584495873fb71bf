"""Benchmark helpers: what experiments and tests share above the controller and the plants.

- `goals`: reaching goals by construction, and the named, collision-free goal sets (their collision
  check runs the MuJoCo scene of `storm_jax.sim.checks`, imported when a set is drawn);
- `runner`: a script's plumbing: XLA flags, run metadata, JSON, tables, `run_benchmark`;
- `timing`: percentile summaries, timed calls, the compile split, XLA's view of a compiled step;
- `latency`: the step benchmarks' cost stacks, moving goals and feedback loop;
- `profiling`: kernel tables from `jax.profiler` traces, op counts of HLO text (standard library);
- `scenes`: the obstacle experiments' scenes, moving target and goals;
- `tune`: batches of trials that share their static settings, each through one compiled closed
  loop, and the executors that run them (in process, or Ray tasks: the `tune` extra);
- `study`: the batched Optuna study over them (experiments/tune.py; the `tune` extra).

The scripts in experiments/ are thin command lines over these (args -> run -> JSON + figures).
This layer may import the controller, the plants and the tasks, never a viewer or matplotlib;
nothing below it imports this package (tests/test_imports.py).
"""
