"""experiments/bench_latency.py runs end to end (tiny sizes) and writes the JSON it promises.

No timing thresholds: only that the timings exist, are finite and positive.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "experiments" / "bench_latency.py"
TINY_ROWS = {(16, 6, 1, "pose", 1), (16, 6, 1, "full", 3)}  # bench_latency.TINY_ROWS
ROW_KEYS = {"particles", "horizon", "iterations", "cost_stack", "batch", "status", "calls", "median_ms", "p10_ms",
            "p90_ms", "compile_s", "per_problem_us", "peak_memory_bytes", "cache_size", "device", "jax_version",
            "jaxlib_version", "date", "cpu_count"}


def run_script(*args):
    # no wall-clock timeout: a loaded CI machine may be slow, never wrong
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=ROOT, capture_output=True, text=True,
                          env=dict(os.environ))


def positive_finite(value):
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def test_tiny_grid_writes_rows_with_timings(tmp_path):
    output = tmp_path / "latency.json"
    result = run_script("--tiny", "--calls", "4", "--output", str(output))
    assert result.returncode == 0, result.stdout + result.stderr
    rows = json.loads(output.read_text())
    assert {(r["particles"], r["horizon"], r["iterations"], r["cost_stack"], r["batch"]) for r in rows} == TINY_ROWS
    assert len(rows) == len(TINY_ROWS)
    for row in rows:
        assert ROW_KEYS <= set(row), sorted(ROW_KEYS - set(row))
        assert row["status"] == "ok", row
        assert row["calls"] == 4
        assert row["cache_size"] == 1  # no recompilation in the loop
        for key in ("median_ms", "p10_ms", "p90_ms", "compile_s", "per_problem_us"):
            assert positive_finite(row[key]), (key, row[key])
        assert row["p10_ms"] <= row["median_ms"] <= row["p90_ms"]
        assert row["per_problem_us"] == pytest.approx(1e3 * row["median_ms"] / row["batch"])
        assert row["peak_memory_bytes"] is None or row["peak_memory_bytes"] > 0
        assert row["jax_version"] and row["device"] and row["date"][:2] == "20"
        assert "--xla_cpu_use_fusion_emitters=false" in row["xla_flags"]
    assert "median ms" in result.stdout  # the printed table


def test_budget_skips_rows_and_still_writes_json(tmp_path):
    output = tmp_path / "skipped.json"
    result = run_script("--tiny", "--max-seconds", "0", "--output", str(output))
    assert result.returncode == 0, result.stdout + result.stderr
    rows = json.loads(output.read_text())
    assert len(rows) == len(TINY_ROWS)
    assert all(r["status"] == "skipped" and r["median_ms"] is None for r in rows)
    assert "skipped" in result.stdout


def test_common_is_importable_without_side_effects():
    code = ("import os, sys; sys.path.insert(0, 'experiments'); before = dict(os.environ); import common; "
            "assert dict(os.environ) == before; assert 'jax' not in sys.modules; "
            "os.environ['XLA_FLAGS'] = '--foo=1'; assert common.set_xla_flags() == '--foo=1 ' + common.CPU_FLAG; "
            "assert common.set_xla_flags() == '--foo=1 ' + common.CPU_FLAG")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
