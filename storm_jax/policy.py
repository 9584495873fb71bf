"""The Gaussian policy over acceleration sequences and its MPPI update (eqs. 4-6), plus shift."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class GaussianPolicy:
    """Time-independent Gaussians over controls: mean [horizon, dof], diagonal covariance [dof].

    With the scalar parameterisation every entry of `covariance` is the same (sigma_u I); with the
    per-joint one each joint has its own (sigma_u = [sigma_1 .. sigma_d]).
    """

    mean: jnp.ndarray  # [horizon, dof]
    covariance: jnp.ndarray  # [dof]


def mppi_weights(total_costs: jnp.ndarray, beta: float, relative: bool = False) -> jnp.ndarray:
    """w = softmax(-C / beta) over particles (eq. 6), [particles]; softmax subtracts the minimum.

    relative: beta is in units of the particles' own cost spread, median(C) - min(C), rather than
    of the cost: the weights then cover a similar share of the particles however large the costs
    are (with absolute costs of O(10-100) and beta = 1 they are one-hot).
    """
    if relative:
        spread = jnp.median(total_costs) - jnp.min(total_costs)
        beta = beta * jnp.maximum(spread, 1e-6)
    return jax.nn.softmax(-total_costs / beta)


def update_policy(policy: GaussianPolicy, controls: jnp.ndarray, total_costs: jnp.ndarray, *, beta: float,
                  step_size_mean: float, step_size_covariance: float, covariance_type: str,
                  adapt_covariance: bool, covariance_floor: float, relative_temperature: bool = False) -> GaussianPolicy:
    """One sample-based update of mean (eq. 4) and covariance (eq. 5).

    controls: [particles, horizon, dof]; total_costs: [particles]. The covariance is the weighted
    spread of the controls around the *new* mean, averaged over the horizon (the policy's
    covariance is shared by all steps) and, for "scalar", over the joints; floored at
    `covariance_floor` so exploration never dies out.
    """
    weights = mppi_weights(total_costs, beta, relative_temperature)
    weighted_mean = jnp.einsum("n,nhd->hd", weights, controls)
    mean = (1.0 - step_size_mean) * policy.mean + step_size_mean * weighted_mean
    covariance = policy.covariance
    if adapt_covariance:
        spread = jnp.einsum("n,nhd->d", weights, (controls - mean) ** 2) / controls.shape[1]
        if covariance_type == "scalar":
            spread = jnp.full_like(spread, spread.mean())
        covariance = (1.0 - step_size_covariance) * covariance + step_size_covariance * spread
        covariance = jnp.maximum(covariance, covariance_floor)
    return GaussianPolicy(mean=mean, covariance=covariance)


def shift_policy(policy: GaussianPolicy, steps: int = 1, fill: str = "repeat") -> GaussianPolicy:
    """Warm start: drop the first `steps` actions and fill the tail by repeating the last or zeros."""
    if fill not in ("repeat", "zero"):
        raise ValueError(f"fill must be 'repeat' or 'zero', got {fill!r}")
    if not 0 <= steps < policy.mean.shape[0]:
        raise ValueError(f"steps must be in [0, horizon={policy.mean.shape[0]}), got {steps}")
    if steps == 0:
        return policy
    mean = policy.mean
    tail = jnp.repeat(mean[-1:], steps, axis=0) if fill == "repeat" else jnp.zeros((steps, mean.shape[1]), mean.dtype)
    return policy.replace(mean=jnp.concatenate([mean[steps:], tail], axis=0))


def time_shift_matrix(dt, steps: int = 1, fill: str = "repeat") -> np.ndarray:
    """[horizon, horizon] map from a plan's accelerations to the same plan `steps` steps later in time.

    Row h of a plan is the acceleration held during step h of the horizon, which lasts dt[h]
    (`integrate`). After one control step the plan starts Delta = dt[0] + ... + dt[steps - 1] later;
    the new step h covers [Delta + E_{h-1}, Delta + E_h] of the old plan's time (E: the cumulative
    dt). Its acceleration is the old plan's average over that interval, so every step of the new
    plan changes the velocity as the old plan did over the same time. On a uniform grid this is
    the index shift of `shift_policy`; on STORM's grid (0.02 s rising to 0.2 s) the index shift
    instead pulls the plan's tail up to 0.2 s earlier per 0.02 s control step. Time past the old
    horizon is filled by repeating its last acceleration ("repeat") or with zero ("zero").
    """
    if fill not in ("repeat", "zero"):
        raise ValueError(f"fill must be 'repeat' or 'zero', got {fill!r}")
    dt = np.asarray(dt, np.float64)
    horizon = dt.shape[0]
    if not 0 <= steps < horizon:
        raise ValueError(f"steps must be in [0, horizon={horizon}), got {steps}")
    ends = np.cumsum(dt)
    starts = ends - dt
    shift = ends[steps - 1] if steps else 0.0
    new_starts, new_ends = starts + shift, ends + shift
    overlap = np.clip(np.minimum(new_ends[:, None], ends[None, :]) - np.maximum(new_starts[:, None], starts[None, :]),
                      0.0, None)  # [new step, old step] seconds in common
    matrix = overlap / dt[:, None]
    if fill == "repeat":
        beyond = np.clip(new_ends - np.maximum(new_starts, ends[-1]), 0.0, None)
        matrix[:, -1] += beyond / dt
    return matrix.astype(np.float32)
