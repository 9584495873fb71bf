"""The plumbing every experiment script shares: XLA flags, run metadata, JSON output, tables, the
Panda controller of a script's size flags.

A script parses its arguments first (so --help answers before JAX starts), then

    from storm_jax.bench.runner import set_xla_flags
    set_xla_flags()          # before the first computation: XLA reads XLA_FLAGS when its backend starts

and ends with `write_json(path, dict(metadata=run_metadata(), ...))`. Nothing here imports a
viewer or matplotlib (the scripts' figures stay in experiments/); importing this module touches no
environment variable.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def set_xla_flags(*flags: str) -> str:
    """Appends each flag (default: `CPU_FLAG`) to XLA_FLAGS unless already there; returns XLA_FLAGS.

    XLA reads XLA_FLAGS when JAX initialises its first backend (at the first computation, not at
    `import jax`), so call this before anything runs; a later call warns that it has no effect.
    CPU_FLAG makes MJX and the controller compile ~20x faster on the CPU (README: "XLA flag on the
    CPU") and is ignored by the GPU backend.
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


def mpc_overrides(args) -> dict:
    """MPCConfig fields from a script's --particles / --horizon / --iterations / --refine-steps /
    --offset-gain (None: MPCConfig's default)."""
    pairs = (("num_particles", args.particles), ("horizon", args.horizon), ("iterations", args.iterations),
             ("offset_gain", getattr(args, "offset_gain", None)))
    overrides = {name: value for name, value in pairs if value is not None}
    if getattr(args, "refine_steps", None) is not None:
        import storm_jax as sj

        overrides["refine"] = sj.RefineConfig(steps=args.refine_steps)
    return overrides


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


def enable_persistent_cache(folder) -> None:
    """JAX's persistent compilation cache in `folder`, for every compile of this run (a script's
    choice for itself: storm_jax sets no JAX option)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", os.fspath(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def metadata_line(meta: dict) -> str:
    """One line of `run_metadata()`: date, jax, device, host CPUs, XLA_FLAGS (what a log starts with)."""
    return (f"{meta['date']} | jax {meta['jax_version']} (jaxlib {meta['jaxlib_version']}) | device {meta['device']} "
            f"({meta['platform']} x{meta['device_count']}) | {meta['cpu_count']} host cpus "
            f"({meta['cpus_available']} available) | XLA_FLAGS={meta['xla_flags']}")


def run_benchmark(args, measure, robot_name: str = "franka_panda") -> list[dict]:
    """A benchmark script's run: loads the robot, prints the metadata line, turns on the persistent
    compilation cache where `args.persistent_cache` names a folder, calls `measure(robot, meta)`
    (-> a list of JSON-able rows), writes them to `args.output` (when given) and prints the total
    time; returns the rows."""
    import time

    import storm_jax as sj

    begin = time.monotonic()
    robot = sj.load_robot(robot_name)
    meta = run_metadata()
    print(metadata_line(meta), flush=True)
    if hasattr(args, "persistent_cache"):
        if args.persistent_cache:
            enable_persistent_cache(args.persistent_cache)
        meta["persistent_cache"] = args.persistent_cache
    rows = measure(robot, meta)
    if args.output:
        write_json(args.output, rows)
        print(f"wrote {len(rows)} rows to {args.output}")
    print(f"total {time.monotonic() - begin:.1f} s")
    return rows
