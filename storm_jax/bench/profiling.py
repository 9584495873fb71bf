"""Reading what one compiled step does: the kernels of a `jax.profiler` trace, the ops of an HLO module.

    rows, summary = kernel_table(trace_dir, steps=20)    # per-kernel counts and times of a trace
    counts = hlo_summary(compiled.as_text())             # fusions, loops, custom calls of a module
    sources = hlo_sources(compiled.as_text())            # {instruction: its main source lines}
    write_report(folder, rows, summary, counts)          # kernels.json and kernels.md

    python experiments/profile_step.py DIR --reread --steps 20     # the same from the shell

`jax.profiler.trace(folder)` (jax 0.9) writes `plugins/profile/<run>/<host>.trace.json.gz` (Chrome
trace events, gzipped JSON: readable with the standard library, no TensorBoard) next to
`<host>.xplane.pb` (a protobuf this module does not read); with create_perfetto_trace=True also
`perfetto_trace.json.gz` (the same events), the fallback where a jax version writes no
.trace.json.gz. On the CPU each executed HLO op (a
thunk: a fusion, a dot, a while loop's body op ...) is an event with `args.hlo_op` and
`args.hlo_module`; on a GPU the kernels are events on the device's stream threads (names are
kernel names, usually with `hlo_op` too). What cannot be parsed is reported, not raised: a GPU
trace may name things differently. Imports only the standard library (no jax).
"""

from __future__ import annotations

import collections
import gzip
import json
import os
import re


def find_traces(folder) -> list[str]:
    """The Chrome-trace files below `folder`, newest last: `<host>.trace.json.gz`, or where a run
    has none, its `perfetto_trace.json.gz` (jax.profiler.trace(..., create_perfetto_trace=True):
    the same events)."""
    found = []
    for root, _, files in os.walk(os.fspath(folder)):
        names = [name for name in files if name.endswith("trace.json.gz")]
        preferred = [name for name in names if name.endswith(".trace.json.gz")] or names
        found.extend(os.path.join(root, name) for name in preferred)
    return sorted(found, key=os.path.getmtime)


def _process_names(events) -> dict:
    return {e.get("pid"): (e.get("args") or {}).get("name", "") for e in events
            if e.get("ph") == "M" and e.get("name") == "process_name"}


def kernel_events(events, module: str | None = None) -> tuple[list[dict], str]:
    """(the op / kernel events of a trace, how they were recognised).

    An event is a kernel when it carries `args.hlo_op` (CPU thunks, most GPU kernels) or lies on a
    device process ('/device:GPU:0' ...) other than the host's. `module`: keep only the events of
    HLO modules whose name contains it (events without a module name are kept).
    """
    processes = _process_names(events)
    threads = {(e.get("pid"), e.get("tid")): (e.get("args") or {}).get("name", "") for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    complete = [e for e in events if e.get("ph") == "X" and isinstance(e.get("dur"), (int, float))
                and not str(e.get("name", "")).startswith("end: ")]
    with_op = [e for e in complete if "hlo_op" in (e.get("args") or {})]
    device_pids = {pid for pid, name in processes.items() if name.startswith("/device:") and "CPU" not in name}
    on_device = [e for e in complete if e.get("pid") in device_pids]
    if on_device:  # a GPU trace: the device timeline is the truth, with or without hlo_op
        # A device process may also carry derived lines ("XLA Modules", "XLA Ops": the same work
        # again as module / op spans): count the stream lines (the kernels) where there are any.
        names = sorted({threads.get((e.get("pid"), e.get("tid")), "") for e in on_device})
        streams = [e for e in on_device if threads.get((e.get("pid"), e.get("tid")), "").lower().startswith("stream")]
        chosen = streams or on_device
        how = (f"events on device processes {sorted(processes[p] for p in device_pids)}, "
               f"{'stream lines only' if streams else 'all lines'} (lines there: {names[:12]})")
    else:
        chosen, how = with_op, "events with args.hlo_op (host-executed HLO ops)"
    if module:
        chosen = [e for e in chosen if module in str((e.get("args") or {}).get("hlo_module", module))]
        how += f", module containing {module!r}"
    return chosen, how


def self_times(events) -> list[float]:
    """Each event's own time [us]: its duration less that of the events nested in it on the same
    thread (on the CPU a while loop's event contains its body's ops; GPU kernels do not nest)."""
    own = [float(e["dur"]) for e in events]
    by_thread = collections.defaultdict(list)
    for index, e in enumerate(events):
        by_thread[(e.get("pid"), e.get("tid"))].append(index)
    for indices in by_thread.values():
        indices.sort(key=lambda i: (float(events[i]["ts"]), -float(events[i]["dur"])))
        open_events = []  # (end time, index) of the enclosing events
        for i in indices:
            begin = float(events[i]["ts"])
            while open_events and open_events[-1][0] <= begin:
                open_events.pop()
            if open_events:
                own[open_events[-1][1]] -= float(events[i]["dur"])
            open_events.append((begin + float(events[i]["dur"]), i))
    return [max(value, 0.0) for value in own]


def kernel_table(folder, steps: int | None = None, module: str | None = None) -> tuple[list[dict], dict]:
    """Per-kernel rows (name, hlo_op, module, count, per_step, total_us and mean_us of own time,
    inclusive_us, share) of the newest trace below `folder`, most own time first, and a summary
    (file, how, kernels per step, microseconds of kernels per step, or `error`). `steps`: the
    number of profiled steps (for per-step values)."""
    traces = find_traces(folder)
    summary = {"trace_file": traces[-1] if traces else None, "steps": steps}
    if not traces:
        files = [os.path.join(r, n) for r, _, names in os.walk(os.fspath(folder)) for n in names]
        summary["error"] = f"no *.trace.json.gz below {folder} (files: {files[:20]})"
        return [], summary
    try:
        with gzip.open(traces[-1], "rt") as handle:
            data = json.load(handle)
        events = data.get("traceEvents", []) if isinstance(data, dict) else list(data)
        chosen, how = kernel_events(events, module)
    except Exception as error:  # a format this parser does not know: say so, keep the run going
        summary["error"] = f"could not parse {traces[-1]}: {type(error).__name__}: {error}"
        return [], summary
    exclusive = self_times(chosen)
    groups = collections.defaultdict(list)
    for e, own in zip(chosen, exclusive):
        args = e.get("args") or {}
        groups[(str(e.get("name")), str(args.get("hlo_op", "")), str(args.get("hlo_module", "")))].append(
            (float(e["dur"]), own))
    total = sum(own for v in groups.values() for _, own in v)
    rows = []
    for (name, op, mod), times in groups.items():
        inclusive, own = sum(t for t, _ in times), sum(o for _, o in times)
        rows.append(dict(name=name, hlo_op=op or None, module=mod or None, count=len(times),
                         per_step=None if not steps else len(times) / steps, total_us=own, mean_us=own / len(times),
                         inclusive_us=inclusive, share=own / total if total else None))
    rows.sort(key=lambda row: -row["total_us"])
    summary.update(how=how, events=len(chosen), distinct=len(rows), total_us=total)
    if steps:
        summary.update(kernels_per_step=len(chosen) / steps, us_per_step=total / steps)
    return rows, summary


_COMMENT = re.compile(r"/\*.*?\*/")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*(?:\([^=]*?\)|\S+)\s+([a-z][a-z0-9\-]*)\(")
_COMPUTATION = re.compile(r"^\s*(ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")


def hlo_summary(text: str) -> dict:
    """Op counts of an (optimized) HLO module's text (`compiled.as_text()`): for the entry
    computation and for the whole module, the number of instructions and of fusions, while loops,
    conditionals, custom calls (cuBLAS / cuDNN / library calls on a GPU), dots and copies, plus the
    number of computations. Unknown lines are skipped."""
    entry, module = collections.Counter(), collections.Counter()
    computations, in_entry = 0, False
    for raw in text.splitlines():
        line = _COMMENT.sub("", raw)
        header = _COMPUTATION.match(line)
        if header and " = " not in line.split("{")[0]:
            computations += 1
            in_entry = bool(header.group(1))
            continue
        match = _INSTRUCTION.match(line)
        if not match:
            continue
        opcode = match.group(1)
        module[opcode] += 1
        if in_entry:
            entry[opcode] += 1

    def counts(counter):
        return dict(instructions=sum(counter.values()), fusions=counter["fusion"], whiles=counter["while"],
                    conditionals=counter["conditional"], custom_calls=counter["custom-call"], dots=counter["dot"],
                    copies=counter["copy"])

    return dict(entry=counts(entry), module=counts(module), computations=computations,
                entry_opcodes=dict(entry.most_common()))


def _numbered_section(lines, title) -> dict:
    """{id: rest of line} of an HLO text section such as `FileNames` (lines `<id> <value>`)."""
    try:
        begin = lines.index(title)
    except ValueError:
        return {}
    out = {}
    for line in lines[begin + 1:]:
        match = re.match(r"^(\d+) (.*)$", line)
        if not match:
            break
        out[match.group(1)] = match.group(2)
    return out


def hlo_sources(text: str, top: int = 3) -> dict:
    """{instruction name: ["file:line", ...]}: for every fusion (and other instruction) of an
    optimized HLO module, the source lines most of its fused ops come from (the module's
    FileNames / FileLocations / StackFrames sections, innermost frame). Empty when the text has
    no such sections (other jax versions may print them differently)."""
    lines = text.splitlines()
    files = {k: v.strip('"') for k, v in _numbered_section(lines, "FileNames").items()}
    locations = {}
    for key, value in _numbered_section(lines, "FileLocations").items():
        match = re.search(r"file_name_id=(\d+).*?\bline=(\d+)", value)
        if match:
            path = files.get(match.group(1), "?")
            locations[key] = f"{path.split('storm_jax/')[-1] if 'storm_jax/' in path else os.path.basename(path)}:{match.group(2)}"
    frames = {}
    for key, value in _numbered_section(lines, "StackFrames").items():
        match = re.search(r"file_location_id=(\d+)", value)
        if match and match.group(1) in locations:
            frames[key] = locations[match.group(1)]
    if not frames:
        return {}
    bodies, current = {}, None
    for line in lines:
        header = _COMPUTATION.match(_COMMENT.sub("", line))
        if header and " = " not in line.split("{")[0]:
            current = header.group(2)
            bodies[current] = []
        elif current is not None:
            bodies[current].append(line)
    sources = {}
    for body in bodies.values():
        for line in body:
            match = re.match(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=", line)
            if not match:
                continue
            called = re.search(r"calls=%?([\w.\-]+)", line)
            inner = bodies.get(called.group(1), []) if called else [line]
            counts = collections.Counter(frames[i] for text_line in inner
                                         for i in re.findall(r"stack_frame_id=(\d+)", text_line) if i in frames)
            if counts:
                sources[match.group(1)] = [where for where, _ in counts.most_common(top)]
    return sources


def write_report(folder, rows: list[dict], summary: dict, hlo: dict | None = None, title: str = "") -> list[str]:
    """kernels.json (everything) and kernels.md (the table) in `folder`; returns their paths."""
    os.makedirs(os.fspath(folder), exist_ok=True)
    json_path, md_path = os.path.join(folder, "kernels.json"), os.path.join(folder, "kernels.md")
    with open(json_path, "w") as handle:
        json.dump(dict(title=title, summary=summary, hlo=hlo, kernels=rows), handle, indent=1)
        handle.write("\n")
    lines = [f"# {title or 'kernels'}", ""]
    for key in ("trace_file", "how", "steps", "kernels_per_step", "us_per_step", "error"):
        if summary.get(key) is not None:
            value = summary[key]
            lines.append(f"- {key}: {value:.1f}" if isinstance(value, float) else f"- {key}: {value}")
    if hlo:
        lines.append(f"- optimized HLO, entry computation: {hlo['entry']}")
        lines.append(f"- optimized HLO, whole module: {hlo['module']} in {hlo['computations']} computations")
    lines += ["", "| kernel | hlo op | count | per step | total us | mean us | share | source |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        per_step = "-" if row["per_step"] is None else f"{row['per_step']:.2f}"
        share = "-" if row["share"] is None else f"{100 * row['share']:.1f} %"
        lines.append(f"| {row['name'][:80]} | {row['hlo_op'] or '-'} | {row['count']} | {per_step} | "
                     f"{row['total_us']:.1f} | {row['mean_us']:.2f} | {share} | {', '.join(row.get('source') or []) or '-'} |")
    with open(md_path, "w") as handle:
        handle.write("\n".join(lines) + "\n")
    return [json_path, md_path]
