"""The joint-space type every stage shares: `JointState`, joint positions, velocities and
accelerations. One type for every role: the measured state and the next command (fields [dof]),
a planned trajectory (fields [horizon, dof]); each may carry leading batch axes ([worlds, ...]
under vmap, [particles, ...] in the rollouts). Variable names say which role a value plays.
"""

from __future__ import annotations

from typing import NamedTuple, Union

import jax
import jax.numpy as jnp
import numpy as np

# A JAX array inside jitted code, a numpy array after `.to_numpy()` (logs) or on the host.
Array = Union[jax.Array, np.ndarray]


class JointState(NamedTuple):
    """Joint positions, velocities and accelerations: each [dof] or [..., dof]."""

    joint_positions: jnp.ndarray
    joint_velocities: jnp.ndarray
    joint_accelerations: jnp.ndarray

