"""Small argument checks shared by the configs and constructors (clear errors before any tracing)."""

from __future__ import annotations

import numbers


def check_int(name: str, value, minimum: int) -> int:
    """`value` as a Python int >= minimum, or a ValueError naming it (bool is never a count)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)
