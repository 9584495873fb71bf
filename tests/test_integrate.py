"""Tests for storm_jax.integrate: semi-implicit Euler over a variable-dt horizon (eq. 7).

Oracle: an explicit per-step float64 numpy loop (velocity first, then position from the new
velocity). Our integrator runs in float32 with cumulative sums, so positions are compared with
atol 1e-4 (rad) for horizons of ~2 s and accelerations of O(1) rad/s^2; the float32 rounding of a
cumulative sum of 30 terms of size O(1) is ~1e-6 relative, far below that.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from storm_jax.integrate import dt_schedule, integrate
from storm_jax.types import JointState

ATOL = 1e-4
RTOL = 1e-5


def euler_loop(q0, qd0, qdd, dt):
    """Plain float64 loop: qd_{h} = qd_{h-1} + dt_h qdd_h;  q_h = q_{h-1} + dt_h qd_h."""
    q = np.asarray(q0, np.float64).copy()
    qd = np.asarray(qd0, np.float64).copy()
    positions, velocities = [], []
    for h in range(qdd.shape[0]):
        qd = qd + dt[h] * np.asarray(qdd[h], np.float64)
        q = q + dt[h] * qd
        positions.append(q.copy())
        velocities.append(qd.copy())
    return np.stack(positions), np.stack(velocities)


@pytest.mark.parametrize("horizon,dof,schedule", [(30, 7, (0.02, 0.2)), (12, 3, (0.05, 0.05)), (1, 2, (0.1, 0.1))])
def test_integrate_matches_numpy_loop(horizon, dof, schedule):
    rng = np.random.default_rng(horizon * 10 + dof)
    dt = dt_schedule(horizon, *schedule)
    q0 = rng.uniform(-1, 1, dof).astype(np.float32)
    qd0 = rng.uniform(-0.5, 0.5, dof).astype(np.float32)
    qdd = rng.normal(0, 2.0, (horizon, dof)).astype(np.float32)
    traj = integrate(jnp.asarray(q0), jnp.asarray(qd0), jnp.asarray(qdd), dt)
    assert isinstance(traj, JointState)
    ref_q, ref_qd = euler_loop(q0, qd0, qdd, np.asarray(dt, np.float64))
    assert traj.joint_positions.shape == (horizon, dof)
    assert traj.joint_positions.dtype == jnp.float32
    np.testing.assert_allclose(traj.joint_velocities, ref_qd, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(traj.joint_positions, ref_q, rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(traj.joint_accelerations, qdd)


def test_integrate_is_semi_implicit_not_explicit():
    """One step with a constant acceleration: q_1 = q_0 + dt (qd_0 + dt a), not q_0 + dt qd_0."""
    dt = np.array([0.1], np.float32)
    traj = integrate(jnp.zeros(1), jnp.zeros(1), jnp.ones((1, 1)), dt)
    np.testing.assert_allclose(traj.joint_velocities[0, 0], 0.1, rtol=1e-6)
    np.testing.assert_allclose(traj.joint_positions[0, 0], 0.01, rtol=1e-5)  # explicit Euler would give 0


def test_integrate_batched_matches_loop():
    """Batched accelerations [N, H, dof] with a batched start state [N, dof]."""
    rng = np.random.default_rng(3)
    n, horizon, dof = 5, 30, 7
    dt = dt_schedule(horizon, 0.02, 0.2)
    q0 = rng.uniform(-1, 1, (n, dof)).astype(np.float32)
    qd0 = rng.uniform(-0.5, 0.5, (n, dof)).astype(np.float32)
    qdd = rng.normal(0, 2.0, (n, horizon, dof)).astype(np.float32)
    traj = integrate(jnp.asarray(q0), jnp.asarray(qd0), jnp.asarray(qdd), dt)
    assert traj.joint_positions.shape == (n, horizon, dof)
    for i in range(n):
        ref_q, ref_qd = euler_loop(q0[i], qd0[i], qdd[i], np.asarray(dt, np.float64))
        np.testing.assert_allclose(traj.joint_velocities[i], ref_qd, rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(traj.joint_positions[i], ref_q, rtol=RTOL, atol=ATOL)


def test_integrate_batched_controls_shared_state():
    """The controller's case: one state [dof], many particles [N, H, dof] (state broadcast)."""
    rng = np.random.default_rng(4)
    n, horizon, dof = 4, 10, 3
    dt = dt_schedule(horizon, 0.02, 0.2)
    q0 = rng.uniform(-1, 1, dof).astype(np.float32)
    qd0 = rng.uniform(-0.5, 0.5, dof).astype(np.float32)
    qdd = rng.normal(0, 2.0, (n, horizon, dof)).astype(np.float32)
    traj = jax.vmap(integrate, in_axes=(None, None, 0, None))(jnp.asarray(q0), jnp.asarray(qd0), jnp.asarray(qdd), dt)
    for i in range(n):
        ref_q, _ = euler_loop(q0, qd0, qdd[i], np.asarray(dt, np.float64))
        np.testing.assert_allclose(traj.joint_positions[i], ref_q, rtol=RTOL, atol=ATOL)


def test_integrate_has_no_scan_or_while():
    dt = dt_schedule(30)
    jaxpr = jax.make_jaxpr(integrate)(jnp.zeros(7), jnp.zeros(7), jnp.zeros((30, 7)), dt)

    def primitives(jaxpr):
        """Primitive names, recursing into sub-jaxprs (pjit, custom_jvp, ...)."""
        names = set()
        for eqn in jaxpr.eqns:
            names.add(eqn.primitive.name)
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else (value,):
                    if hasattr(sub, "eqns"):
                        names |= primitives(sub)
                    elif hasattr(sub, "jaxpr") and hasattr(sub.jaxpr, "eqns"):
                        names |= primitives(sub.jaxpr)
        return names

    # the detector itself finds a scan hidden inside a jit (so the assertion below can fail)
    scanned = jax.make_jaxpr(jax.jit(lambda x: jax.lax.scan(lambda c, a: (c + a, c), 0.0, x)))(jnp.zeros(3))
    assert "scan" in primitives(scanned.jaxpr)

    names = primitives(jaxpr.jaxpr)
    text = str(jaxpr)
    assert not names & {"scan", "while"}, names
    assert "scan" not in text and "while" not in text
    assert "cumsum" in names  # the sums over time are cumulative sums


# --------------------------------------------------------------------------
# dt_schedule
# --------------------------------------------------------------------------


def test_dt_schedule_storm_default():
    dt = dt_schedule(30, 0.02, 0.2)
    assert dt.shape == (30,) and dt.dtype == np.float32
    np.testing.assert_allclose(dt[:15], 0.02, rtol=1e-6)
    # the ramp: linear from 0.02 to 0.2 over the last 15 steps (hand-written endpoints and slope)
    ramp = dt[15:].astype(np.float64)
    np.testing.assert_allclose(ramp[0], 0.02, rtol=1e-6)
    np.testing.assert_allclose(ramp[-1], 0.2, rtol=1e-6)
    np.testing.assert_allclose(np.diff(ramp), (0.2 - 0.02) / 14, rtol=1e-4)
    # total by hand: 15 * 0.02 + 15 * (0.02 + 0.2) / 2 = 0.3 + 1.65 = 1.95 s
    np.testing.assert_allclose(dt.astype(np.float64).sum(), 1.95, rtol=1e-6)
    np.testing.assert_allclose(dt.astype(np.float64).sum(), 15 * 0.02 + np.linspace(0.02, 0.2, 15).sum(), rtol=1e-6)
    # the default arguments are STORM's
    np.testing.assert_array_equal(dt_schedule(30), dt)


def test_dt_schedule_fixed_steps_default_is_half_horizon():
    dt = dt_schedule(9, 0.01, 0.1)
    # 9 // 2 = 4 fixed steps, then linspace(0.01, 0.1, 5)
    np.testing.assert_allclose(dt, [0.01] * 4 + [0.01, 0.0325, 0.055, 0.0775, 0.1], rtol=1e-6)
    dt = dt_schedule(6, 0.01, 0.05, fixed_steps=1)
    np.testing.assert_allclose(dt, [0.01, 0.01, 0.02, 0.03, 0.04, 0.05], rtol=1e-6)


@pytest.mark.parametrize("horizon,fixed", [(1, None), (10, None), (10, 0), (10, 10)])
def test_dt_schedule_uniform(horizon, fixed):
    dt = dt_schedule(horizon, 0.05, 0.05, fixed_steps=fixed)
    assert dt.shape == (horizon,)
    np.testing.assert_allclose(dt, 0.05, rtol=1e-6)


@pytest.mark.parametrize("kwargs", [
    dict(horizon=0), dict(horizon=-3), dict(horizon=2.5),
    dict(horizon=10, dt=0.0), dict(horizon=10, dt=-0.01), dict(horizon=10, dt=float("nan")),
    dict(horizon=10, dt=0.1, max_dt=0.05),
    dict(horizon=10, fixed_steps=-1), dict(horizon=10, fixed_steps=11),
])
def test_dt_schedule_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        dt_schedule(**kwargs)
