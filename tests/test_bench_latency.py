"""The step benchmarks (experiments/bench_step.py, bench_stages.py, profile_step.py, bench_default.py)
run end to end (tiny sizes) and write the JSON they promise; storm_jax.bench.profiling reads traces.

No timing thresholds: only that the timings exist, are finite and positive.
"""

import ast
import gzip
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "experiments"
TINY_ROWS = {(16, 6, 1, "pose", 1), (16, 6, 1, "full", 3)}  # bench_step.TINY_ROWS
ROW_KEYS = {"particles", "horizon", "iterations", "cost_stack", "batch", "status", "calls", "median_ms", "p10_ms",
            "p90_ms", "compile_s", "per_problem_us", "peak_memory_bytes", "cache_size", "device", "jax_version",
            "jaxlib_version", "date", "cpu_count"}


def run_script(script, *args):
    # no wall-clock timeout: a loaded CI machine may be slow, never wrong
    return subprocess.run([sys.executable, str(EXPERIMENTS / script), *args], cwd=ROOT, capture_output=True,
                          text=True, env=dict(os.environ))


def positive_finite(value):
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def test_tiny_grid_writes_rows_with_timings(tmp_path):
    output = tmp_path / "latency.json"
    result = run_script("bench_step.py", "--tiny", "--calls", "4", "--output", str(output), "--plot")
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "latency.png").stat().st_size > 1000
    rows = json.loads(output.read_text())
    assert {(r["particles"], r["horizon"], r["iterations"], r["cost_stack"], r["batch"]) for r in rows} == TINY_ROWS
    assert len(rows) == len(TINY_ROWS)
    for row in rows:
        assert ROW_KEYS <= set(row), sorted(ROW_KEYS - set(row))
        assert row["status"] == "ok", row
        assert row["calls"] == 4
        assert row["cache_size"] == 1  # no recompilation in the loop
        for key in ("median_ms", "p10_ms", "p90_ms", "compile_s", "per_problem_us", "trace_s", "lower_s",
                    "xla_compile_s", "first_run_s", "flops", "bytes_accessed", "hlo_fusions", "hlo_instructions"):
            assert positive_finite(row[key]), (key, row[key])
        assert row["compile_s"] == pytest.approx(row["trace_s"] + row["lower_s"] + row["xla_compile_s"]
                                                 + row["first_run_s"], rel=1e-6)
        assert row["info"] == "full" and row["temp_bytes"] >= 0
        assert row["p10_ms"] <= row["median_ms"] <= row["p90_ms"]
        assert row["per_problem_us"] == pytest.approx(1e3 * row["median_ms"] / row["batch"])
        assert row["peak_memory_bytes"] is None or row["peak_memory_bytes"] > 0
        assert row["jax_version"] and row["device"] and row["date"][:2] == "20"
        assert "--xla_cpu_use_fusion_emitters=false" in row["xla_flags"]
    assert "median ms" in result.stdout  # the printed table


def test_budget_skips_rows_and_still_writes_json(tmp_path):
    output = tmp_path / "skipped.json"
    result = run_script("bench_step.py", "--tiny", "--max-seconds", "0", "--output", str(output))
    assert result.returncode == 0, result.stdout + result.stderr
    rows = json.loads(output.read_text())
    assert len(rows) == len(TINY_ROWS)
    assert all(r["status"] == "skipped" and r["median_ms"] is None for r in rows)
    assert "skipped" in result.stdout


def test_common_is_importable_without_side_effects_and_set_xla_flags_appends_once(monkeypatch):
    # experiments/common.py (the scripts' flags, before JAX) imports no jax and touches no variable
    code = ("import os, sys; sys.path.insert(0, 'experiments'); before = dict(os.environ); import common; "
            "assert dict(os.environ) == before; assert 'jax' not in sys.modules")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    from storm_jax.bench import runner

    monkeypatch.setenv("XLA_FLAGS", "--foo=1")
    assert runner.set_xla_flags() == "--foo=1 " + runner.CPU_FLAG
    assert runner.set_xla_flags() == "--foo=1 " + runner.CPU_FLAG and os.environ["XLA_FLAGS"] == "--foo=1 " + runner.CPU_FLAG


def test_profile_mode_writes_a_kernel_table_and_hlo_counts(tmp_path):
    folder = tmp_path / "profile"
    result = run_script("profile_step.py", str(folder), "--tiny", "--info", "none", "--cost-stack", "pose", "--calls",
                        "2", "--output", str(tmp_path / "profile.json"))
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((folder / "kernels.json").read_text())
    assert report["hlo"]["entry"]["fusions"] > 0 and report["hlo"]["module"]["instructions"] > 0
    assert "error" not in report["summary"], report["summary"]
    kernels = report["kernels"]
    assert kernels and all(k["count"] >= 1 and k["total_us"] >= 0 for k in kernels)
    assert report["summary"]["kernels_per_step"] == pytest.approx(sum(k["count"] for k in kernels) / 2)
    assert any(k["source"] for k in kernels)  # fusions traced back to source lines
    assert (folder / "kernels.md").read_text().count("\n|") == len(kernels) + 2
    assert "HloModule" in (folder / "step_hlo.txt").read_text()
    row = json.loads((tmp_path / "profile.json").read_text())[0]
    assert row["info"] == "none" and row["status"] == "ok" and positive_finite(row["xla_compile_s"])


def test_info_choices_are_the_config_levels():
    # the scripts offer them before importing jax (instant --help): their copy must be the library's
    def constant(path, name):
        values = [node.value for node in ast.parse(path.read_text()).body if isinstance(node, ast.Assign)
                  and getattr(node.targets[0], "id", None) == name]
        assert len(values) == 1, (path, name)
        return ast.literal_eval(values[0])

    assert constant(EXPERIMENTS / "common.py", "INFO_CHOICES") == constant(ROOT / "storm_jax" / "config.py", "INFO_LEVELS")


def test_profiling_parses_nested_cpu_events_and_gpu_device_streams(tmp_path):
    from storm_jax.bench import profiling

    def write(name, events):
        run = tmp_path / name / "plugins" / "profile" / "run"
        run.mkdir(parents=True)
        with gzip.open(run / "host.trace.json.gz", "wt") as handle:
            json.dump({"traceEvents": events}, handle)
        return tmp_path / name

    # CPU: a while loop's event contains its body's op; ops of another module are filtered out
    cpu = write("cpu", [
        {"ph": "X", "pid": 1, "tid": 1, "ts": 0, "dur": 10, "name": "while.1", "args": {"hlo_op": "while.1", "hlo_module": "jit_mpc_step"}},
        {"ph": "X", "pid": 1, "tid": 1, "ts": 2, "dur": 6, "name": "fusion.3", "args": {"hlo_op": "fusion.3", "hlo_module": "jit_mpc_step"}},
        {"ph": "X", "pid": 1, "tid": 1, "ts": 20, "dur": 5, "name": "add", "args": {"hlo_op": "add", "hlo_module": "jit_other"}},
        {"ph": "X", "pid": 1, "tid": 2, "ts": 0, "dur": 3, "name": "PjitFunction(step)"},
    ])
    rows, summary = profiling.kernel_table(cpu, steps=1, module="mpc_step")
    own = {row["name"]: row["total_us"] for row in rows}
    assert own == {"while.1": 4.0, "fusion.3": 6.0} and summary["kernels_per_step"] == 2
    # GPU: kernels on the device process, names need not be HLO names; no hlo_op on some
    gpu = write("gpu", [
        {"ph": "M", "pid": 7, "name": "process_name", "args": {"name": "/device:GPU:0"}},
        {"ph": "M", "pid": 8, "name": "process_name", "args": {"name": "/host:CPU"}},
        {"ph": "M", "pid": 7, "tid": 3, "name": "thread_name", "args": {"name": "Stream #13(Compute)"}},
        {"ph": "M", "pid": 7, "tid": 4, "name": "thread_name", "args": {"name": "XLA Ops"}},
        {"ph": "X", "pid": 7, "tid": 4, "ts": 0, "dur": 2.5, "name": "add_fusion.2", "args": {"hlo_op": "add_fusion.2"}},
        {"ph": "X", "pid": 7, "tid": 3, "ts": 0, "dur": 2.5, "name": "loop_add_fusion_2", "args": {"hlo_op": "add_fusion.2"}},
        {"ph": "X", "pid": 7, "tid": 3, "ts": 5, "dur": 1.5, "name": "void cub::DeviceRadixSort<...>", "args": {}},
        {"ph": "X", "pid": 8, "tid": 1, "ts": 0, "dur": 50, "name": "ExecuteHelper", "args": {"hlo_op": "x"}},
    ])
    rows, summary = profiling.kernel_table(gpu, steps=2)
    assert sorted(row["name"] for row in rows) == ["loop_add_fusion_2", "void cub::DeviceRadixSort<...>"]
    assert summary["us_per_step"] == pytest.approx(2.0)
    # no trace, or a file that is not a trace: reported, not raised
    assert "error" in profiling.kernel_table(tmp_path / "nothing")[1]
    broken = tmp_path / "broken" / "x.trace.json.gz"
    broken.parent.mkdir()
    broken.write_bytes(b"not gzip")
    assert "could not parse" in profiling.kernel_table(broken.parent)[1]["error"]


def test_hlo_summary_counts_entry_and_module_ops():
    from storm_jax.bench import profiling

    text = "\n".join([
        "HloModule jit_f, entry_computation_layout={(f32[4]{0})->f32[4]{0}}",
        "%fused_computation (p: f32[4]) -> f32[4] {",
        "  %p = f32[4]{0} parameter(0)",
        "  ROOT %add = f32[4]{0} add(f32[4]{0} %p, f32[4]{0} %p)",
        "}",
        "ENTRY %main.3 (x: f32[4]) -> (f32[4], s32[]) {",
        "  %x = f32[4]{0} parameter(0)",
        "  %add_fusion = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_computation",
        "  %w = (s32[], f32[4]{0}, /*index=2*/f32[4]{0}) while(%t), condition=%c, body=%b",
        "  %copy.1 = f32[4]{0} copy(%add_fusion)",
        "  ROOT %tuple = (f32[4]{0}, s32[]) tuple(%copy.1, %i)",
        "}",
    ])
    counts = profiling.hlo_summary(text)
    assert counts["entry"]["fusions"] == 1 and counts["entry"]["whiles"] == 1 and counts["entry"]["copies"] == 1
    assert counts["entry"]["instructions"] == 5 and counts["module"]["instructions"] == 7
    assert counts["computations"] == 2


def test_stages_mode_writes_its_rows(tmp_path):
    output = tmp_path / "stages.json"
    result = run_script("bench_stages.py", "--tiny", "--calls", "2", "--output", str(output))
    assert result.returncode == 0, result.stdout + result.stderr
    rows = json.loads(output.read_text())
    names = [r["stage"] for r in rows]
    assert "full mpc_step (feedback loop)" in names and any(n.startswith("cost: ") for n in names)
    assert all(r["info"] == "full" and positive_finite(r["median_ms"]) for r in rows)


def test_bench_default_times_the_variants_side_by_side(tmp_path):
    # experiments/bench_default.py: the default and sampling-only rows from one interleaved loop,
    # with the compile split and the batch row
    import dataclasses

    import storm_jax as sj

    output = tmp_path / "default.json"
    script = str(ROOT / "experiments" / "bench_default.py")
    result = subprocess.run([sys.executable, script, "--particles", "16", "--horizon", "6", "--calls", "6",
                             "--warmup", "1", "--batch", "2", "--batch-calls", "2", "--loop-steps", "3",
                             "--batch-variants", "default", "--output", str(output)],
                            cwd=ROOT, capture_output=True, text=True, env=dict(os.environ))
    assert result.returncode == 0, result.stdout + result.stderr
    rows = {row["variant"]: row for row in json.loads(output.read_text())["rows"]}
    assert set(rows) == {"default", "sampling"}
    assert rows["sampling"]["refine"]["steps"] == 0 and rows["sampling"]["ratio_to_sampling"] == 1.0
    assert rows["default"]["refine"] == json.loads(json.dumps(dataclasses.asdict(sj.RefineConfig())))
    for row in rows.values():
        assert row["calls"] == 6 and row["cache_size"] == 1 and row["finite"]
        assert row["p50_ms"] <= row["p90_ms"] <= row["p99_ms"] <= row["max_ms"]
        for key in ("compile_s", "trace_s", "xla_compile_s", "loop_compile_s", "loop_xla_compile_s", "ratio_to_sampling"):
            assert positive_finite(row[key]), (key, row[key])
    assert positive_finite(rows["default"]["batch_p50_ms"]) and rows["default"]["batch"] == 2
    assert "batch_p50_ms" not in rows["sampling"]  # --batch-variants default
    assert "x sampling" in result.stdout


def test_bench_default_rejects_an_unknown_refine_field():
    # the variant specs are parsed before JAX starts: a typo is an argparse error, not a traceback
    result = subprocess.run([sys.executable, str(ROOT / "experiments" / "bench_default.py"), "--variant",
                             "fast=steps=2,dampng=1"], cwd=ROOT, capture_output=True, text=True, env=dict(os.environ))
    assert result.returncode == 2 and "unknown RefineConfig / ReachTask field 'dampng'" in result.stderr
