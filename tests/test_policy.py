"""Tests for storm_jax.policy: MPPI weights (eq. 6), mean / covariance update (eqs. 4-5), shift.

Oracles: float64 numpy re-implementations written from the paper's equations. The library runs
in float32: weights are compared with atol 1e-6 (they sum to 1), means with atol 1e-5 for O(1)
controls, covariances with rtol 1e-4 (sums of 64 squared terms).
"""

import jax.numpy as jnp
import numpy as np
import pytest

from storm_jax.integrate import dt_schedule, integrate
from storm_jax.policy import GaussianPolicy, mppi_weights, shift_policy, time_shift_matrix, update_policy


def np_softmax_weights(costs, beta):
    """w_i = exp(-C_i / beta) / sum_j exp(-C_j / beta), stabilised by the minimum cost (float64)."""
    costs = np.asarray(costs, np.float64)
    e = np.exp(-(costs - costs.min()) / beta)
    return e / e.sum()


@pytest.mark.parametrize("beta", [0.1, 1.0, 10.0])
def test_mppi_weights_match_softmax(beta):
    rng = np.random.default_rng(0)
    costs = rng.uniform(0, 5, 64).astype(np.float32)
    w = np.asarray(mppi_weights(jnp.asarray(costs), beta))
    np.testing.assert_allclose(w, np_softmax_weights(costs, beta), atol=1e-6, rtol=1e-4)
    np.testing.assert_allclose(w.sum(), 1.0, atol=1e-5)
    # lower cost => larger weight
    order = np.argsort(costs)
    assert np.all(np.diff(w[order]) <= 1e-7)


def test_mppi_weights_large_costs_are_stable():
    """Costs ~1e4 with beta 1: a naive exp(-C) underflows to 0/0; softmax must not."""
    costs = np.array([1.0e4, 1.0e4 + 0.5, 1.2e4, 3.0e4, 1.0e4 + 2.0], np.float32)
    w = np.asarray(mppi_weights(jnp.asarray(costs), 1.0))
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(w.sum(), 1.0, atol=1e-6)
    np.testing.assert_allclose(w, np_softmax_weights(costs, 1.0), atol=1e-6)
    assert w[0] > w[1] > w[4] > 0 and w[2] == 0.0 and w[3] == 0.0


def np_update(mean, cov, controls, costs, beta, a_mu, a_sigma, cov_type, adapt, floor):
    """Eq. 4 (mean) and eq. 5 (covariance around the new mean), float64 loops."""
    controls = np.asarray(controls, np.float64)
    n, horizon, dof = controls.shape
    w = np_softmax_weights(costs, beta)
    weighted = np.zeros((horizon, dof))
    for i in range(n):
        weighted += w[i] * controls[i]
    weighted /= w.sum()
    new_mean = (1 - a_mu) * np.asarray(mean, np.float64) + a_mu * weighted
    if not adapt:
        return new_mean, np.asarray(cov, np.float64)
    # eq. 5 per step h: diagonal of sum_i w_i (u_ih - mu_h)(u_ih - mu_h)^T / sum_i w_i
    per_step = np.zeros((horizon, dof))
    for h in range(horizon):
        for i in range(n):
            d = controls[i, h] - new_mean[h]
            per_step[h] += w[i] * np.diag(np.outer(d, d))
    per_step /= w.sum()
    spread = per_step.mean(axis=0)  # one covariance for the whole horizon
    if cov_type == "scalar":
        spread = np.full(dof, spread.mean())
    new_cov = (1 - a_sigma) * np.asarray(cov, np.float64) + a_sigma * spread
    return new_mean, np.maximum(new_cov, floor)


@pytest.mark.parametrize("covariance_type", ["scalar", "per_joint"])
@pytest.mark.parametrize("steps", [(1.0, 1.0), (0.98, 0.7), (0.3, 0.1), (0.0, 0.0)])
def test_update_policy_matches_equations(covariance_type, steps):
    a_mu, a_sigma = steps
    rng = np.random.default_rng(int(a_mu * 100) + len(covariance_type))
    n, horizon, dof = 64, 6, 4
    # joints with very different spreads, so per-joint and scalar differ
    scales = np.array([0.1, 0.5, 1.0, 2.0])
    controls = (rng.normal(0, 1, (n, horizon, dof)) * scales).astype(np.float32)
    costs = rng.uniform(0, 3, n).astype(np.float32)
    mean = rng.normal(0, 0.3, (horizon, dof)).astype(np.float32)
    cov = rng.uniform(0.1, 0.4, dof).astype(np.float32)
    if covariance_type == "scalar":  # a scalar policy's covariance is sigma_u I
        cov = np.full(dof, cov[0], np.float32)
    policy = GaussianPolicy(mean=jnp.asarray(mean), covariance=jnp.asarray(cov))
    kwargs = dict(beta=0.5, step_size_mean=a_mu, step_size_covariance=a_sigma, covariance_type=covariance_type,
                  adapt_covariance=True, covariance_floor=1e-3)
    new = update_policy(policy, jnp.asarray(controls), jnp.asarray(costs), **kwargs)
    ref_mean, ref_cov = np_update(mean, cov, controls, costs, 0.5, a_mu, a_sigma, covariance_type, True, 1e-3)
    np.testing.assert_allclose(new.mean, ref_mean, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(new.covariance, ref_cov, rtol=1e-4, atol=1e-7)
    assert new.covariance.shape == (dof,)
    if covariance_type == "scalar":
        assert np.ptp(np.asarray(new.covariance)) < 1e-6  # stays sigma_u I
    elif a_sigma > 0:
        assert np.ptp(np.asarray(new.covariance)) > 0.1  # the joints adapted independently


def test_covariance_is_around_the_new_mean_not_the_old():
    """With a_mu = 1 and two particles at +-1 of equal cost, the spread around the new mean is 1.

    Around the old mean (here 5) it would be 1 + 25: eq. 5 uses mu_t, the updated mean.
    """
    controls = np.zeros((2, 3, 1), np.float32)
    controls[0] = 1.0
    controls[1] = -1.0
    policy = GaussianPolicy(mean=jnp.full((3, 1), 5.0), covariance=jnp.full((1,), 0.2))
    new = update_policy(policy, jnp.asarray(controls), jnp.zeros(2), beta=1.0, step_size_mean=1.0,
                        step_size_covariance=1.0, covariance_type="per_joint", adapt_covariance=True,
                        covariance_floor=1e-3)
    np.testing.assert_allclose(new.mean, 0.0, atol=1e-6)
    np.testing.assert_allclose(new.covariance, 1.0, rtol=1e-6)


def test_covariance_floor():
    """All particles equal: the spread is 0 and the covariance is floored at kappa."""
    controls = np.ones((8, 4, 3), np.float32)
    policy = GaussianPolicy(mean=jnp.zeros((4, 3)), covariance=jnp.full((3,), 0.2))
    new = update_policy(policy, jnp.asarray(controls), jnp.arange(8.0), beta=1.0, step_size_mean=1.0,
                        step_size_covariance=1.0, covariance_type="per_joint", adapt_covariance=True,
                        covariance_floor=0.05)
    np.testing.assert_allclose(new.covariance, 0.05, rtol=1e-6)
    np.testing.assert_allclose(new.mean, 1.0, rtol=1e-6)


@pytest.mark.parametrize("covariance_type", ["scalar", "per_joint"])
def test_adapt_off_keeps_covariance(covariance_type):
    rng = np.random.default_rng(7)
    controls = rng.normal(0, 2, (16, 5, 3)).astype(np.float32)
    costs = rng.uniform(0, 1, 16).astype(np.float32)
    cov = np.array([0.3, 0.01, 0.7], np.float32)  # 0.01 is below the floor: still unchanged
    policy = GaussianPolicy(mean=jnp.zeros((5, 3)), covariance=jnp.asarray(cov))
    new = update_policy(policy, jnp.asarray(controls), jnp.asarray(costs), beta=1.0, step_size_mean=0.5,
                        step_size_covariance=0.7, covariance_type=covariance_type, adapt_covariance=False,
                        covariance_floor=0.05)
    np.testing.assert_array_equal(new.covariance, cov)
    ref_mean, _ = np_update(np.zeros((5, 3)), cov, controls, costs, 1.0, 0.5, 0.7, covariance_type, False, 0.05)
    np.testing.assert_allclose(new.mean, ref_mean, atol=1e-5)


# --------------------------------------------------------------------------
# shift
# --------------------------------------------------------------------------


def _policy(horizon=6, dof=2):
    mean = np.arange(horizon * dof, dtype=np.float32).reshape(horizon, dof) + 1.0
    return GaussianPolicy(mean=jnp.asarray(mean), covariance=jnp.asarray([0.3, 0.4])), mean


@pytest.mark.parametrize("steps", [1, 3])
def test_shift_repeat(steps):
    policy, mean = _policy()
    shifted = shift_policy(policy, steps, "repeat")
    expected = np.concatenate([mean[steps:]] + [mean[-1:]] * steps)
    np.testing.assert_array_equal(shifted.mean, expected)
    np.testing.assert_array_equal(shifted.covariance, policy.covariance)
    assert shifted.mean.shape == mean.shape


@pytest.mark.parametrize("steps", [1, 3])
def test_shift_zero(steps):
    policy, mean = _policy()
    shifted = shift_policy(policy, steps, "zero")
    expected = np.concatenate([mean[steps:], np.zeros((steps, 2), np.float32)])
    np.testing.assert_array_equal(shifted.mean, expected)
    np.testing.assert_array_equal(shifted.covariance, policy.covariance)


@pytest.mark.parametrize("fill", ["repeat", "zero"])
def test_shift_zero_steps_is_identity(fill):
    policy, mean = _policy()
    shifted = shift_policy(policy, 0, fill)
    np.testing.assert_array_equal(shifted.mean, mean)
    np.testing.assert_array_equal(shifted.covariance, policy.covariance)


def test_shift_bad_arguments():
    policy, _ = _policy()
    with pytest.raises(ValueError, match="fill"):
        shift_policy(policy, 1, "repeats")  # a typo must not silently fill with zeros
    for steps in (-1, 6, 7):
        with pytest.raises(ValueError, match="steps"):
            shift_policy(policy, steps, "repeat")


def test_relative_temperature_scales_beta_by_the_cost_spread():
    rng = np.random.default_rng(1)
    costs = rng.uniform(20, 400, 101).astype(np.float32)
    spread = np.median(costs.astype(np.float64)) - costs.min()
    w = np.asarray(mppi_weights(jnp.asarray(costs), 0.1, relative=True))
    np.testing.assert_allclose(w, np_softmax_weights(costs, 0.1 * spread), atol=1e-6, rtol=1e-4)
    # the same share of the particles whatever the cost units
    np.testing.assert_allclose(np.asarray(mppi_weights(jnp.asarray(1000 * costs), 0.1, relative=True)), w, atol=1e-5)


def _average_on_grid(accelerations, dt, start, stop):
    """Oracle: the mean over [start, stop] of the piecewise-constant acceleration of a plan (float64,
    fine-grid integration; past the plan's end the last acceleration continues)."""
    ends = np.cumsum(dt)
    times = np.linspace(start, stop, 4001)[:-1] + (stop - start) / 8000
    index = np.minimum(np.searchsorted(ends, times, side="right"), len(dt) - 1)
    return accelerations[index].mean(0)


@pytest.mark.parametrize("steps", [1, 2])
def test_time_shift_matrix_resamples_the_plan_in_time(steps):
    dt = dt_schedule(30, 0.02, 0.2).astype(np.float64)
    rng = np.random.default_rng(4)
    plan = rng.normal(size=(30, 3))
    shifted = time_shift_matrix(dt, steps) @ plan
    ends = np.cumsum(dt)
    delta = ends[steps - 1]
    for h in range(30):
        expected = _average_on_grid(plan, dt, delta + ends[h] - dt[h], delta + ends[h])
        np.testing.assert_allclose(shifted[h], expected, atol=2e-3)
    # the velocity the shifted plan reaches at each of its step ends is the old plan's at the same time
    velocities = np.asarray(integrate(np.zeros(3), np.zeros(3), jnp.asarray(plan, jnp.float32), dt).joint_velocities)
    new = np.asarray(integrate(np.zeros(3), np.asarray(velocities[steps - 1]), jnp.asarray(shifted, jnp.float32),
                               dt).joint_velocities)
    inside = delta + ends <= ends[-1] + 1e-9
    old_at = np.array([np.interp(t, np.concatenate([[0.0], ends]), np.concatenate([[0.0], velocities[:, j]]))
                       for j in range(3) for t in (delta + ends)[inside]]).reshape(3, -1).T
    np.testing.assert_allclose(new[inside], old_at, atol=1e-4)


def test_time_shift_matrix_is_the_index_shift_on_a_uniform_grid():
    dt = np.full(8, 0.02)
    policy, mean = _policy(8)
    for fill in ("repeat", "zero"):
        np.testing.assert_allclose(time_shift_matrix(dt, 2, fill) @ mean, shift_policy(policy, 2, fill).mean, atol=1e-6)
    with pytest.raises(ValueError, match="fill"):
        time_shift_matrix(dt, 1, "repeats")
    with pytest.raises(ValueError, match="steps"):
        time_shift_matrix(dt, 8)
