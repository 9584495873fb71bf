"""`import storm_jax` has no side effects: no XLA flags or JAX config, no plotting/logging imports."""

import json
import os
import subprocess
import sys

import pytest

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


def test_the_mjx_plant_does_not_print_the_missing_warp_lines():
    """mujoco-mjx prints 'Failed to import warp' twice when its optional backend is absent; our
    import of MJX drops exactly those lines (the raw import shows they are there to drop)."""
    raw = subprocess.run([sys.executable, "-c", "from mujoco import mjx"], capture_output=True, text=True)
    ours = subprocess.run([sys.executable, "-c", "from storm_jax.sim.plant import _import_mjx; _import_mjx(); "
                           "print('imported')"], capture_output=True, text=True)
    assert raw.returncode == 0 and ours.returncode == 0, raw.stderr + ours.stderr
    if "Failed to import warp" not in raw.stdout:
        pytest.skip("this mujoco-mjx prints no warp message (Warp installed, or a newer mjx)")
    assert ours.stdout == "imported\n" and "warp" not in ours.stderr


def test_the_public_api_is_declared_and_has_one_name_per_idea():
    import ast
    from pathlib import Path

    import storm_jax

    # every name the package root imports is declared, and every declared name resolves
    tree = ast.parse(Path(storm_jax.__file__).read_text())
    imported = {alias.asname or alias.name for node in tree.body if isinstance(node, ast.ImportFrom)
                for alias in node.names}
    assert set(storm_jax.__all__) == imported
    assert len(storm_jax.__all__) == len(set(storm_jax.__all__))
    objects = {}
    for name in storm_jax.__all__:
        objects.setdefault(id(getattr(storm_jax, name)), []).append(name)
    assert [names for names in objects.values() if len(names) > 1] == []  # no aliases
    # the spellings the API had before it declared one name per idea are gone
    for removed in ("RobotState", "JointCommand", "JointTrajectory", "load_panda", "load_planar_arm",
                    "load_point_robot", "reacher_costs"):
        assert not hasattr(storm_jax, removed), removed
