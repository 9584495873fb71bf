"""The joint-space types every stage shares, in one place.

A state, a command and a planned trajectory all carry the same three arrays; they are one
NamedTuple, `JointState`, under the names that say which role a value plays:

    RobotState       the measured state,          fields [dof]
    JointCommand     the next command to execute,  fields [dof]
    JointTrajectory  a state along the horizon,    fields [horizon, dof]

(each may carry leading batch axes: [worlds, ...] under vmap, [particles, ...] in the rollouts).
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


RobotState = JointState
JointCommand = JointState
JointTrajectory = JointState
