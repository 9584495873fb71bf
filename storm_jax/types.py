"""The types every layer shares.

`JointState`: joint positions, velocities and accelerations. One type for every role: the measured
state and the next command (fields [dof]), a planned trajectory (fields [horizon, dof]); each may
carry leading batch axes ([worlds, ...] under vmap, [particles, ...] in the rollouts). Variable
names say which role a value plays.

`Goal`: a pose target and a posture, what the pose and posture cost terms read (ReachTask's
parameters; a piece of composed task parameters such as the tray's, `TrayParams.goal`).
"""

from __future__ import annotations

from typing import NamedTuple, Union

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# A JAX array inside jitted code, a numpy array after `.to_numpy()` (logs) or on the host.
Array = Union[jax.Array, np.ndarray]


class JointState(NamedTuple):
    """Joint positions, velocities and accelerations: each [dof] or [..., dof]."""

    joint_positions: jnp.ndarray
    joint_velocities: jnp.ndarray
    joint_accelerations: jnp.ndarray



@struct.dataclass
class Goal:
    """A pose target: end-effector position [3], orientation (w, x, y, z) [4], posture [dof].

    `posture_weight` (a scalar, data) multiplies the PostureCost: 1 for a posture that was given or
    solved by IK (make_goal's `posture_near`), 0 when make_goal filled in the joint-range middle
    because none was given (that filler is no target to pull toward).
    `velocity` [3] (m/s, optional) makes it a moving target: GoalPoseCost predicts it at constant
    velocity over the horizon. Like the rest of the controller's params a goal can change every
    call without a recompile (as long as its shapes stay the same; having a velocity or not is
    part of the structure). Build one with `storm_jax.make_goal` (checked).
    """

    position: jnp.ndarray
    quaternion: jnp.ndarray
    posture: jnp.ndarray
    velocity: jnp.ndarray | None = None
    posture_weight: jnp.ndarray | float = 1.0
