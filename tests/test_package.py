"""`import storm_jax` has no side effects: no XLA flags or JAX config, no plotting/logging imports."""

import json
import os
import subprocess
import sys

PROBE = """
import json, os, sys
before = os.environ.get("XLA_FLAGS")
import storm_jax, jax
print(json.dumps({
    "heavy": [m for m in ("rerun", "matplotlib", "tqdm", "mujoco", "yourdfpy") if m in sys.modules],
    "xla_flags_changed": os.environ.get("XLA_FLAGS") != before,
    "x64": bool(jax.config.jax_enable_x64),
}))
"""


def test_import_has_no_side_effects():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    result = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report == {"heavy": [], "xla_flags_changed": False, "x64": False}
