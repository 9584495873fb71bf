"""Shared helpers of the experiment scripts: XLA flags, run metadata, timing summaries, JSON output.

Scripts run as `python experiments/<name>.py` (so this folder is on sys.path) and start with

    from common import set_xla_flags
    set_xla_flags()          # before the first `import jax`
    import jax

Importing this module has no side effects: it imports neither jax nor numpy at module level and
touches no environment variable; every function does its own imports.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
# Names the scripts' argument parsers offer before jax is imported (so --help answers at once);
# tests/test_experiments.py checks them against storm_jax.bench.goals.GOAL_SETS and tasks.track.PATHS.
GOAL_SET_NAMES = ("local", "global", "hard")
TARGET_PATH_NAMES = ("circle", "circle_fast", "figure_eight", "random_walk", "steps")


def set_xla_flags(*flags: str) -> str:
    """Appends each flag (default: `CPU_FLAG`) to XLA_FLAGS unless already there; returns XLA_FLAGS.

    XLA reads XLA_FLAGS when JAX initialises its first backend, so call this before importing jax
    (at the latest before the first computation). CPU_FLAG makes MJX and the controller compile
    ~20x faster on the CPU (README: "XLA flag on the CPU") and is ignored by the GPU backend.
    """
    if not flags:
        # XLA aborts on a flag it does not know: jaxlib 0.11.2 (the GPU machine's) dropped this
        # one. Add it only where it is known to exist (jaxlib 0.9, which pyproject pins here).
        flags = (CPU_FLAG,) if _jaxlib_version() < (0, 10) else ()
    before = current = os.environ.get("XLA_FLAGS", "")
    for flag in flags:
        name = flag.split("=", 1)[0]
        if not any(item.split("=", 1)[0] == name for item in current.split()):
            current = (current + " " + flag).strip()
    os.environ["XLA_FLAGS"] = current
    if current != before and "jax" in sys.modules:  # flags already there (e.g. set by the tests) are fine
        _warn_if_backend_started()
    return current


def _jaxlib_version() -> tuple[int, int]:
    from importlib import metadata

    try:
        major, minor = metadata.version("jaxlib").split(".")[:2]
        return int(major), int(minor)
    except (metadata.PackageNotFoundError, ValueError):
        return (0, 0)


def _warn_if_backend_started() -> None:
    try:
        from jax._src import xla_bridge

        started = bool(getattr(xla_bridge, "_backends", None))
    except Exception:  # private API: never fail because of it
        started = False
    if started:
        print("warning: set_xla_flags() called after JAX initialised its backend: XLA_FLAGS has no effect now",
              file=sys.stderr)


def config_record(value):
    """JSON-able view of (nested) frozen config dataclasses; cost terms keep their names, tasks their type."""
    import dataclasses

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        record = {f.name: config_record(getattr(value, f.name)) for f in dataclasses.fields(value)}
        name = getattr(type(value), "name", None)  # a CostTerm's ClassVar name
        if isinstance(name, str):
            record = {"name": name, **record}
        from storm_jax.tasks import Task

        if isinstance(value, Task):
            record = {"type": type(value).__name__, **record}
        return record
    if isinstance(value, (tuple, list)):
        return [config_record(v) for v in value]
    return value


def time_series_plot(path, curves: dict, dt: float, ylabel: str, *, scale: float = 1.0, title: str | None = None,
                     line: tuple | None = None) -> None:
    """PNG of {label: values [steps]} against time (row k at (k + 1) dt), values x scale; `line`:
    (value, label) of a dashed horizontal reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    figure, axis = plt.subplots(figsize=(7, 3.5))
    for label, values in curves.items():
        axis.plot((np.arange(np.size(values)) + 1) * dt, scale * np.asarray(values), label=label, lw=1)
    if line is not None:
        axis.axhline(scale * line[0], color="0.5", ls="--", lw=0.8, label=line[1])
    axis.set_xlabel("time [s]")
    axis.set_ylabel(ylabel)
    if title:
        axis.set_title(title)
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def nonnegative_int(text: str) -> int:
    """argparse type: an int >= 0."""
    import argparse

    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def add_mpc_arguments(parser) -> None:
    """The controller-size flags every MPC script shares: --particles / --horizon / --iterations /
    --refine-steps (None: MPCConfig's default; read by `mpc_overrides`)."""
    parser.add_argument("--particles", type=int, default=None, help="MPC particles (default: MPCConfig's, 500)")
    parser.add_argument("--horizon", type=int, default=None, help="MPC horizon steps (default: MPCConfig's, 30)")
    parser.add_argument("--iterations", type=int, default=None, help="MPPI iterations (default: MPCConfig's, 1)")
    parser.add_argument("--refine-steps", dest="refine_steps", type=nonnegative_int, default=None,
                        help="L-BFGS steps on the sampled plan, MPCConfig.refine = RefineConfig(steps=N) "
                             "(default: MPCConfig's, 3; 0: sampling only)")


def add_episode_arguments(parser, output: str) -> None:
    """The experiment scripts' shared flags: --seed, the controller size (`add_mpc_arguments`),
    --rerun and --output (default results/<output>)."""
    from pathlib import Path

    parser.add_argument("--seed", type=int, default=0)
    add_mpc_arguments(parser)
    parser.add_argument("--rerun", action="store_true", help="also write DIR/episodes.rrd")
    parser.add_argument("--output", type=Path, default=Path("results") / output)


def record_rerun(path, robot, episodes, dt: float):
    """The rerun recording of `episodes` (storm_jax.viz.rerun_log.record_episodes dicts) with the
    robot's collision spheres; rerun is imported only here."""
    from storm_jax.robot.spheres import load_spheres
    from storm_jax.viz.rerun_log import record_episodes

    return record_episodes(path, robot.chain, load_spheres(robot.chain, robot.spheres_file), episodes, dt)


def random_waypoints(centre, count: int, rng, low: float = 0.10, high: float = 0.20, z_limit: float = 0.08):
    """[count, 3] points `low`-`high` m from `centre` [3] in random directions, z within +-z_limit
    (the experiments' target sequences: numpy `rng`, nothing global)."""
    import numpy as np

    points = []
    while len(points) < count:
        offset = rng.normal(size=3) * np.array([1.0, 1.0, 0.4])
        offset *= rng.uniform(low, high) / np.linalg.norm(offset)
        if abs(offset[2]) <= z_limit:
            points.append(np.asarray(centre, np.float64) + offset)
    return np.asarray(points)


def panda_controller(args, task):
    """(robot, chain, start configuration, config, controller) of the Panda for a script's
    --particles / --horizon / --iterations and a task."""
    import storm_jax as sj

    robot = sj.load_robot("franka_panda")
    config = sj.MPCConfig(**mpc_overrides(args))
    return robot, robot.chain, robot.configuration("start"), config, sj.make_mpc(robot, config, task)


def run_reporting(loop, description: str, *args, **kwargs):
    """loop.run(*args, **kwargs), saying while it runs (with the elapsed time) whether it compiles
    the loop first: a compile on a 2-core CPU takes minutes with nothing else to show."""
    from storm_jax.sim.episodes import elapsed_report

    what = "running" if loop.simulate._cache_size() else "compiling the closed loop, then running"
    with elapsed_report(f"{what} {description}"):
        return loop.run(*args, **kwargs)


def mpc_overrides(args) -> dict:
    """MPCConfig fields from a script's --particles / --horizon / --iterations / --refine-steps
    (None: MPCConfig's default)."""
    pairs = (("num_particles", args.particles), ("horizon", args.horizon), ("iterations", args.iterations))
    overrides = {name: value for name, value in pairs if value is not None}
    if getattr(args, "refine_steps", None) is not None:
        import storm_jax as sj

        overrides["refine"] = sj.RefineConfig(steps=args.refine_steps)
    return overrides


def now_iso() -> str:
    """Local date and time, ISO 8601 with the UTC offset, to the second."""
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


def cpu_counts() -> tuple[int | None, int | None]:
    """(CPUs of the host, CPUs this process may run on)."""
    try:
        available = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        available = os.cpu_count()
    return os.cpu_count(), available


def package_versions() -> dict:
    """Versions of jax, jaxlib and installed jax plugins (e.g. jax-cuda13-plugin)."""
    import importlib.metadata

    import jax

    versions = {"jax_version": jax.__version__, "jaxlib_version": None}
    try:
        import jaxlib

        versions["jaxlib_version"] = getattr(jaxlib, "__version__", None) or importlib.metadata.version("jaxlib")
    except Exception:
        pass
    plugins = {}
    for dist in importlib.metadata.distributions():
        name = (dist.metadata["Name"] or "").lower()
        if name.startswith("jax-cuda") or name.startswith("jax-rocm") or name.startswith("jax_cuda"):
            plugins[name] = dist.version
    versions["jax_plugins"] = plugins
    return versions


def device_info(device=None) -> dict:
    """The first (or given) JAX device: kind (e.g. 'NVIDIA H100 80GB HBM3', 'cpu'), platform, count."""
    import jax

    device = device or jax.devices()[0]
    return {"device": device.device_kind, "platform": device.platform, "device_count": jax.device_count()}


def peak_memory_bytes(device=None) -> int | None:
    """The device allocator's peak bytes in use so far in this process, or None (e.g. on the CPU).

    The peak is not reset between measurements: in a sweep it is the maximum over every row so far.
    """
    import jax

    device = device or jax.devices()[0]
    try:
        stats = device.memory_stats()
    except Exception:
        return None
    if not stats:
        return None
    value = stats.get("peak_bytes_in_use")
    return None if value is None else int(value)


def run_metadata() -> dict:
    """Device, versions, date, host CPUs, Python, platform and XLA_FLAGS: the context of a timing."""
    total, available = cpu_counts()
    meta = dict(device_info())
    meta.update(package_versions())
    meta.update(
        date=now_iso(),
        cpu_count=total,
        cpus_available=available,
        host_machine=platform.machine(),
        python_version=platform.python_version(),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
    )
    return meta


def summarize_ms(seconds) -> dict:
    """median / p10 / p90 / min / mean in milliseconds of a sequence of durations in seconds."""
    import numpy as np

    ms = 1e3 * np.asarray(seconds, dtype=np.float64)
    if ms.size == 0:
        return {"median_ms": None, "p10_ms": None, "p90_ms": None, "min_ms": None, "mean_ms": None}
    return {
        "median_ms": float(np.median(ms)),
        "p10_ms": float(np.percentile(ms, 10)),
        "p90_ms": float(np.percentile(ms, 90)),
        "min_ms": float(ms.min()),
        "mean_ms": float(ms.mean()),
    }


def time_calls(fn, arg_sets, calls: int, warmup: int) -> dict:
    """compile_s (the first call: trace + compile + one run), calls, and `summarize_ms` of `calls`
    timed calls of fn(*args) after `warmup` more untimed ones, cycling through `arg_sets`; every
    call is waited for with `jax.block_until_ready`."""
    import time

    import jax

    begin = time.perf_counter()
    jax.block_until_ready(fn(*arg_sets[0]))
    compile_s = time.perf_counter() - begin
    for k in range(warmup):
        jax.block_until_ready(fn(*arg_sets[k % len(arg_sets)]))
    times = []
    for k in range(calls):
        args = arg_sets[k % len(arg_sets)]
        begin = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - begin)
    return dict(compile_s=compile_s, calls=calls, **summarize_ms(times))


def write_json(path, data) -> None:
    """Writes `data` as indented JSON, atomically (a partial file never replaces a complete one)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    temporary = path + ".tmp"
    with open(temporary, "w") as handle:
        json.dump(data, handle, indent=1, default=_json_default)
        handle.write("\n")
    os.replace(temporary, path)


def _json_default(value):
    try:
        import numpy as np

        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
    except ImportError:
        pass
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def format_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """A plain-text table: columns are (key, header, format spec); None prints as '-'."""
    cells = [[header for _, header, _ in columns]]
    for row in rows:
        line = []
        for key, _, spec in columns:
            value = row.get(key)
            if value is None:
                line.append("-")
            elif spec:
                line.append(format(value, spec))
            else:
                line.append(str(value))
        cells.append(line)
    widths = [max(len(line[i]) for line in cells) for i in range(len(columns))]
    out = []
    for index, line in enumerate(cells):
        out.append("  ".join(cell.rjust(width) for cell, width in zip(line, widths)))
        if index == 0:
            out.append("  ".join("-" * width for width in widths))
    return "\n".join(out)
