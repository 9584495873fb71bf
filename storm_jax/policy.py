"""The Gaussian policy over acceleration sequences and its MPPI update (eqs. 4-6), plus shift."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class GaussianPolicy:
    """Time-independent Gaussians over controls: mean [horizon, dof], diagonal covariance [dof].

    With the scalar parameterisation every entry of `covariance` is the same (sigma_u I); with the
    per-joint one each joint has its own (sigma_u = [sigma_1 .. sigma_d]).
    """

    mean: jnp.ndarray  # [horizon, dof]
    covariance: jnp.ndarray  # [dof]


def mppi_weights(total_costs: jnp.ndarray, beta: float) -> jnp.ndarray:
    """w = softmax(-C / beta) over particles (eq. 6), [particles]; softmax subtracts the minimum."""
    return jax.nn.softmax(-total_costs / beta)


def update_policy(policy: GaussianPolicy, controls: jnp.ndarray, total_costs: jnp.ndarray, *, beta: float,
                  step_size_mean: float, step_size_covariance: float, covariance_type: str,
                  adapt_covariance: bool, covariance_floor: float) -> GaussianPolicy:
    """One sample-based update of mean (eq. 4) and covariance (eq. 5).

    controls: [particles, horizon, dof]; total_costs: [particles]. The covariance is the weighted
    spread of the controls around the *new* mean, averaged over the horizon (the policy's
    covariance is shared by all steps) and, for "scalar", over the joints; floored at
    `covariance_floor` so exploration never dies out.
    """
    weights = mppi_weights(total_costs, beta)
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
