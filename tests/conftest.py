"""Test configuration: XLA flags must be set before JAX initialises its CPU backend."""

import os

# MJX and our FK compile ~20x faster on the CPU with XLA's fusion emitters off
# (README: "XLA flag on the CPU"); the library itself never sets flags.
_FLAG = "--xla_cpu_use_fusion_emitters=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
