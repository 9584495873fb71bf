"""The controller's model: joint-acceleration control integrated over a variable-dt horizon.

Semi-implicit Euler (eq. 7 of the paper): velocities first, then positions from the new
velocities. The sums over time are cumulative sums, so a whole horizon is a few vector
operations: no `lax.scan` and no Python loop over time.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from storm_jax.types import JointState


def dt_schedule(horizon: int, dt: float = 0.02, max_dt: float = 0.2, fixed_steps: int | None = None) -> np.ndarray:
    """Time steps [horizon] of the rollout: `fixed_steps` of `dt`, then rising linearly to `max_dt`.

    STORM's Franka default: horizon 30, 15 steps of 0.02 s, then 0.02 -> 0.2 s: 1.95 s in all.
    Small steps first give a fine cost near the current state; long ones reach further ahead.
    `fixed_steps` defaults to half the horizon; max_dt == dt gives a uniform schedule.
    """
    if not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    if not (dt > 0 and max_dt >= dt):
        raise ValueError(f"need 0 < dt <= max_dt, got dt={dt}, max_dt={max_dt}")
    fixed = horizon // 2 if fixed_steps is None else int(fixed_steps)
    if not 0 <= fixed <= horizon:
        raise ValueError(f"fixed_steps must be in [0, {horizon}], got {fixed_steps}")
    rising = np.linspace(dt, max_dt, horizon - fixed) if horizon > fixed else np.zeros(0)
    return np.concatenate([np.full(fixed, dt), rising]).astype(np.float32)


def integrate(joint_positions, joint_velocities, joint_accelerations, dt) -> JointState:
    """Integrates accelerations [..., horizon, dof] from the state (q, qd) [..., dof].

    qd_h = qd_0 + sum_{k<=h} dt_k qdd_k,  q_h = q_0 + sum_{k<=h} dt_k qd_k  (eq. 7);
    dt: [horizon]. Row h is the state after step h (the current state itself is not included).
    """
    dt = jnp.asarray(dt, dtype=joint_accelerations.dtype)[:, None]
    velocities = joint_velocities[..., None, :] + jnp.cumsum(dt * joint_accelerations, axis=-2)
    positions = joint_positions[..., None, :] + jnp.cumsum(dt * velocities, axis=-2)
    return JointState(positions, velocities, joint_accelerations)
