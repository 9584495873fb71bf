"""Test configuration: XLA flags must be set before JAX initialises its CPU backend."""

import os

# MJX and our FK compile ~20x faster on the CPU with XLA's fusion emitters off
# (README: "XLA flag on the CPU"); the library itself never sets flags.
_FLAG = "--xla_cpu_use_fusion_emitters=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()


import gc  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drops JAX's compiled executables after each test module. A worker runs many modules; with
    the refining controller's larger executables the retained ones grew one worker past 20 GB (the
    CI machine has 23 GB); each module on its own stays below ~2.5 GB."""
    yield
    import jax

    jax.clear_caches()
    gc.collect()
