"""Test configuration: XLA flags must be set before JAX initialises its CPU backend."""

import os

# MJX and our FK compile ~20x faster on the CPU with XLA's fusion emitters off
# (README: "XLA flag on the CPU"); the library itself never sets flags.
_FLAG = "--xla_cpu_use_fusion_emitters=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()


# One persistent XLA compilation cache for the whole run, the test processes and every script or
# notebook kernel they start (they inherit the environment): many test files compile the same
# controllers and plants, and each module drops its in-memory executables (below). Entries are
# keyed by the program, the flags and the jax version, so a stale entry is never used.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".pytest_cache",
                                   "jax_compilation_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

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
