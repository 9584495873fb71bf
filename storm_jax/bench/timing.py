"""Timing a jitted function: percentile summaries, timed calls, the compile split, XLA's view of it.

    stats = summarize_ms(seconds)                        # median_ms, p10_ms, p90_ms, min_ms, max_ms, mean_ms
    result = time_calls(jax.jit(f), [(x,)], calls=100, warmup=5)
    split, compiled = timed_compile(jitted, *args)       # trace_s / lower_s / xla_compile_s
    facts = compiled_facts(compiled)                     # temp_bytes, flops, HLO op counts

Every timed call is waited for with `jax.block_until_ready` (JAX dispatches asynchronously).
"""

from __future__ import annotations

import time

from storm_jax.bench.profiling import hlo_summary


def summarize_ms(seconds, percentiles=(10, 90)) -> dict:
    """median_ms, p<q>_ms for each q in `percentiles`, min_ms, max_ms and mean_ms in milliseconds of
    a sequence of durations in seconds (all None for an empty one)."""
    import numpy as np

    ms = 1e3 * np.asarray(seconds, dtype=np.float64)
    keys = ["median_ms"] + [f"p{q:g}_ms" for q in percentiles] + ["min_ms", "max_ms", "mean_ms"]
    if ms.size == 0:
        return dict.fromkeys(keys)
    values = [np.median(ms)] + [np.percentile(ms, q) for q in percentiles] + [ms.min(), ms.max(), ms.mean()]
    return {key: float(value) for key, value in zip(keys, values)}


def time_calls(fn, arg_sets, calls: int, warmup: int) -> dict:
    """compile_s (the first call: trace + compile + one run), calls, and `summarize_ms` of `calls`
    timed calls of fn(*args) after `warmup` more untimed ones, cycling through `arg_sets`; every
    call is waited for with `jax.block_until_ready`."""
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


def timed_compile(jitted, *args) -> tuple[dict, object]:
    """({trace_s, lower_s, xla_compile_s}, the compiled function) of `jitted` (a `jax.jit`
    function) for `args`: jit(...).trace, .lower, .compile, each timed. trace_s is None where the
    function has no `.trace` (then lower_s holds the tracing too)."""
    begin = time.perf_counter()
    traced = jitted.trace(*args) if hasattr(jitted, "trace") else None
    traced_at = time.perf_counter()
    lowered = traced.lower() if traced is not None else jitted.lower(*args)
    lowered_at = time.perf_counter()
    compiled = lowered.compile()
    compiled_at = time.perf_counter()
    split = dict(trace_s=(traced_at - begin) if traced is not None else None, lower_s=lowered_at - traced_at,
                 xla_compile_s=compiled_at - lowered_at)
    return split, compiled


def compiled_facts(compiled) -> dict:
    """XLA's view of a compiled step: scratch memory, flops and bytes (when it reports them) and the
    optimized module's op counts (`storm_jax.bench.profiling.hlo_summary`)."""
    facts = dict(temp_bytes=None, flops=None, bytes_accessed=None)
    try:
        memory = compiled.memory_analysis()
        facts["temp_bytes"] = int(memory.temp_size_in_bytes)
    except Exception:
        pass
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        facts["flops"] = float(cost.get("flops")) if cost.get("flops") is not None else None
        facts["bytes_accessed"] = float(cost["bytes accessed"]) if "bytes accessed" in cost else None
    except Exception:
        pass
    try:
        counts = hlo_summary(compiled.as_text())
        facts.update(hlo_entry_fusions=counts["entry"]["fusions"], hlo_fusions=counts["module"]["fusions"],
                     hlo_whiles=counts["module"]["whiles"], hlo_instructions=counts["module"]["instructions"],
                     hlo_entry_copies=counts["entry"]["copies"])
    except Exception:
        pass
    return facts


def cache_size(fn) -> int | None:
    """How many executables the jitted `fn` holds (1 after a loop that never recompiled); None
    where `fn` does not say."""
    size = getattr(fn, "_cache_size", None)
    return None if size is None else int(size())


def classify_error(error: BaseException) -> str:
    """"oom" for a device out of memory, else "error": a benchmark row's status after `error`."""
    text = f"{type(error).__name__}: {error}"
    if "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower():
        return "oom"
    return "error"
