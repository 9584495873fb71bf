"""Small argument checks shared by the configs and constructors (clear errors before any tracing)."""

from __future__ import annotations

import math
import numbers


def check_int(name: str, value, minimum: int) -> int:
    """`value` as a Python int >= minimum, or a ValueError naming it (bool is never a count)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_finite(name: str, value, size: int | None = None):
    """`value` as a finite Python float (size None) or a tuple of `size` finite floats, or a
    ValueError naming it (bool is never a number)."""
    what = "a finite number" if size is None else f"{size} finite numbers"
    try:
        values = tuple(float(v) for v in value) if size is not None else (float(value),)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {what}, got {value!r}") from None
    if isinstance(value, bool) or (size is not None and len(values) != size) or \
            not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return values if size is not None else values[0]


def finite_in_float32(values) -> bool:
    """Whether every value (a real array or number) is finite once stored as float32: 1e39 is
    finite as a Python float but overflows to inf in float32, where the controller computes."""
    import numpy as np  # here, not at import: the configs above need no numpy

    with np.errstate(over="ignore"):
        return bool(np.all(np.isfinite(np.asarray(values).astype(np.float32))))
