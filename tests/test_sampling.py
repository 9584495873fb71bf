"""Tests for storm_jax.sampling (scipy is a test-only reference)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from scipy.interpolate import BSpline
from scipy.stats import qmc

from storm_jax import sampling as S

# --------------------------------------------------------------------------
# primes / Halton
# --------------------------------------------------------------------------


def test_first_primes():
    assert S.first_primes(0) == []
    assert S.first_primes(1) == [2]
    assert S.first_primes(10) == [2, 3, 5, 7, 11, 13, 17, 19, 23, 29]
    primes = S.first_primes(300)
    assert len(primes) == 300 and primes[-1] == 1987
    assert all(all(p % q for q in range(2, int(p**0.5) + 1)) for p in primes)


@pytest.mark.parametrize("dim", [1, 2, 7, 20])
def test_halton_matches_scipy(dim):
    ours = S.halton(257, dim)
    ref = qmc.Halton(d=dim, scramble=False).random(257)
    assert ours.shape == (257, dim) and ours.dtype == np.float64
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)
    assert np.all(ours[0] == 0.0)


@pytest.mark.parametrize("skip", [1, 100, 1000])
def test_halton_skip_matches_scipy(skip):
    ours = S.halton(257, 7, skip=skip)
    ref = qmc.Halton(d=7, scramble=False).random(skip + 257)[skip:]
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


def test_halton_permuted_basic():
    plain = S.halton(500, 10, skip=3)
    perm = S.halton(500, 10, skip=3, permute_seed=1)
    assert perm.shape == plain.shape
    assert np.all(perm >= 0.0) and np.all(perm < 1.0)
    assert not np.allclose(perm, plain)
    # Deterministic in the seed, different across seeds.
    np.testing.assert_array_equal(perm, S.halton(500, 10, skip=3, permute_seed=1))
    assert not np.allclose(perm, S.halton(500, 10, skip=3, permute_seed=2))
    # 0 is a fixed digit, so index 0 still maps to the origin.
    assert np.all(S.halton(1, 10, permute_seed=5) == 0.0)


@pytest.mark.parametrize("skip_blocks", [0, 3])
def test_halton_permuted_stratified(skip_blocks):
    # The first b^m points (or any aligned block of b^m indices) of each
    # coordinate hit every interval [j b^-m, (j+1) b^-m) exactly once.
    dim = 6
    primes = S.first_primes(dim)
    for d, b in enumerate(primes):
        m = {2: 8, 3: 5, 5: 3, 7: 3, 11: 2, 13: 2}[b]
        n = b**m
        pts = S.halton(n, dim, skip=skip_blocks * n, permute_seed=7)[:, d]
        # pts are (up to one rounding) j/n plus an offset in [0, 1/n); the
        # tiny shift absorbs that rounding so floor() picks the cell j.
        cells = np.floor(pts * n + 1e-9).astype(int)
        np.testing.assert_array_equal(np.sort(cells), np.arange(n))


def test_halton_permuted_low_discrepancy():
    n, dim = 512, 4
    perm = S.halton(n, dim, skip=100, permute_seed=0)
    d_halton = qmc.discrepancy(perm)
    rng = np.random.default_rng(0)
    d_random = np.median([qmc.discrepancy(rng.random((n, dim))) for _ in range(5)])
    assert d_halton < d_random


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(num_points=0, dim=2),
        dict(num_points=10, dim=0),
        dict(num_points=2.5, dim=2),
        dict(num_points=10, dim=2, skip=-1),
        dict(num_points=10, dim=2, permute_seed=-3),
        dict(num_points=True, dim=2),
    ],
)
def test_halton_invalid(kwargs):
    with pytest.raises(ValueError, match="must be an integer"):
        S.halton(**kwargs)


# --------------------------------------------------------------------------
# inverse normal CDF
# --------------------------------------------------------------------------


def test_uniform_to_normal_numpy_and_jax():
    u = np.concatenate(([0.0, 1.0], np.linspace(1e-6, 1 - 1e-6, 1001)))
    ref = scipy.special.ndtri(np.clip(u, 1e-6, 1 - 1e-6))
    host = S.uniform_to_normal(u)
    assert isinstance(host, np.ndarray) and host.dtype == np.float32
    assert np.all(np.isfinite(host))
    np.testing.assert_allclose(host, ref, rtol=1e-5, atol=1e-5)
    u32 = u.astype(np.float32)
    dev = jax.jit(S.uniform_to_normal)(jnp.asarray(u32))
    assert dev.dtype == jnp.float32
    # Compare with the exact ndtri of the float32-rounded input: the traced
    # path must not add error beyond the rounding of its own input.
    ref32 = scipy.special.ndtri(np.clip(u32.astype(np.float64), 1e-6, 1 - 1e-6))
    np.testing.assert_allclose(np.asarray(dev), ref32, rtol=1e-5, atol=1e-5)
    # Symmetry: x(u) = -x(1-u).
    np.testing.assert_allclose(host[2:], -host[2:][::-1], atol=1e-5)


# --------------------------------------------------------------------------
# B-spline / comb
# --------------------------------------------------------------------------


def _scipy_clamped_basis(n, horizon, degree):
    interior = np.linspace(0, 1, n - degree + 1)[1:-1]
    knots = np.r_[np.zeros(degree + 1), interior, np.ones(degree + 1)]
    x = np.linspace(0, 1, horizon)
    return BSpline(knots, np.eye(n), degree)(x)


@pytest.mark.parametrize(
    "num_knots,horizon,degree",
    [(4, 10, 3), (5, 30, 3), (8, 31, 3), (12, 50, 3), (3, 7, 2), (6, 20, 1), (4, 9, 0), (5, 1, 3), (6, 2, 3)],
)
def test_bspline_matches_scipy(num_knots, horizon, degree):
    ours = S.bspline_basis(num_knots, horizon, degree)
    ref = _scipy_clamped_basis(num_knots, horizon, degree)
    assert ours.shape == (horizon, num_knots)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(ours.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(ours >= 0)
    first = np.zeros(num_knots)
    first[0] = 1
    np.testing.assert_allclose(ours[0], first, atol=1e-12)
    if horizon > 1:
        last = np.zeros(num_knots)
        last[-1] = 1
        np.testing.assert_allclose(ours[-1], last, atol=1e-12)


def test_bspline_invalid():
    with pytest.raises(ValueError, match="num_knots"):
        S.bspline_basis(3, 10, degree=3)
    with pytest.raises(ValueError, match="horizon"):
        S.bspline_basis(5, 0)


@pytest.mark.parametrize("coeffs", [(0.5, 0.3, 0.2), (0.4, 0.3, 0.3), (1.0, -0.7, 0.25)])
def test_comb_filter_matches_loop(coeffs):
    horizon = 17
    c1, c2, c3 = coeffs
    mat = S.comb_filter_matrix(horizon, coeffs)
    assert mat.shape == (horizon, horizon)
    assert np.allclose(mat, np.tril(mat))
    rng = np.random.default_rng(3)
    for _ in range(5):
        u = rng.standard_normal(horizon)
        y = u.copy()
        for h in range(horizon):
            val = c1 * y[h]
            if h >= 1:
                val += c2 * y[h - 1]
            if h >= 2:
                val += c3 * y[h - 2]
            y[h] = val
        np.testing.assert_allclose(mat @ u, y, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------


def test_config_hashable_and_normalised():
    a = S.SamplerConfig(mixture=[["halton_bspline", 0.7], ("halton", 0.3)])
    b = S.SamplerConfig(mixture=(("halton_bspline", 0.7), ("halton", 0.3)))
    assert a == b and hash(a) == hash(b)
    assert S.SamplerConfig().components == (("halton_bspline", 1.0),)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(strategy="sobol"), "valid strategies are: halton_bspline, random_bspline"),
        (dict(mixture=(("halton", 0.5), ("nope", 0.5))), "unknown mixture strategy 'nope'"),
        (dict(mixture=(("halton", 0.5), ("random", 0.4))), "must sum to 1"),
        (dict(mixture=(("halton", 1.2), ("random", -0.2))), "positive"),
        (dict(mixture=(("halton", 0.5), ("halton", 0.5))), "more than once"),
        (dict(mixture=(("halton",),)), "pairs"),
        (dict(num_knots=3), "at least bspline_degree \\+ 1 = 4"),
        (dict(num_knots=0), "num_knots"),
        (dict(bspline_degree=-1), "bspline_degree"),
        (dict(halton_skip=-1), "halton_skip"),
        (dict(halton_permute_seed=1.5), "halton_permute_seed"),
        (dict(comb_coefficients=(0.5, 0.5)), "comb_coefficients"),
        (dict(strategy="halton_comb", comb_coefficients=(0.0, 0.5, 0.5)), "nonzero"),
    ],
)
def test_config_invalid(kwargs, match):
    with pytest.raises(ValueError, match=match):
        S.SamplerConfig(**kwargs)


def test_mixture_counts_exact():
    cfg = S.SamplerConfig(mixture=(("halton_bspline", 0.7), ("halton", 0.3)))
    assert S.mixture_counts(cfg, 10) == [("halton_bspline", 7), ("halton", 3)]
    assert S.mixture_counts(cfg, 1001) == [("halton_bspline", 701), ("halton", 300)]
    cfg4 = S.SamplerConfig(
        mixture=(("halton", 0.3), ("random", 0.3), ("halton_comb", 0.3), ("random_bspline", 0.1))
    )
    for n in [1, 5, 7, 99, 500]:
        counts = [c for _, c in S.mixture_counts(cfg4, n)]
        assert sum(counts) == n and min(counts) >= 0
        assert np.all(np.abs(np.array(counts) - n * np.array([0.3, 0.3, 0.3, 0.1])) <= 1)


# --------------------------------------------------------------------------
# smoothing matrices and noise bank
# --------------------------------------------------------------------------


@pytest.mark.parametrize("strategy,k", [("halton_bspline", 5), ("random_comb", 30), ("halton", 30)])
def test_normalized_smoothing_matrix(strategy, k):
    cfg = S.SamplerConfig()
    mat = S.normalized_smoothing_matrix(strategy, 30, cfg)
    assert mat.shape == (30, k)
    np.testing.assert_allclose(np.linalg.norm(mat, axis=1), 1.0, atol=1e-12)


def _second_diff_power(x):
    return float(np.mean(np.diff(x, n=2, axis=1) ** 2))


@pytest.mark.parametrize("strategy", S.STRATEGIES)
def test_noise_bank_unit_variance(strategy):
    n, horizon, dof = 2000, 30, 7
    bank = S.make_noise_bank(S.SamplerConfig(strategy=strategy), n, horizon, dof, seed=0)
    assert bank.shape == (n, horizon, dof) and bank.dtype == np.float32
    assert np.all(np.isfinite(bank))
    # Std of a variance estimate from n Gaussians is sqrt(2/n) ~ 0.032;
    # 0.15 is ~4.7 sigma per entry.
    np.testing.assert_allclose(bank.var(axis=0), 1.0, atol=0.15)
    np.testing.assert_allclose(bank.mean(axis=0), 0.0, atol=0.15)


def test_noise_bank_deterministic_and_seeded():
    cfg_r = S.SamplerConfig(strategy="random_bspline")
    a = S.make_noise_bank(cfg_r, 50, 20, 3, seed=1)
    np.testing.assert_array_equal(a, S.make_noise_bank(cfg_r, 50, 20, 3, seed=1))
    assert not np.allclose(a, S.make_noise_bank(cfg_r, 50, 20, 3, seed=2))
    cfg_h = S.SamplerConfig(strategy="halton_bspline")
    np.testing.assert_array_equal(
        S.make_noise_bank(cfg_h, 50, 20, 3, seed=1), S.make_noise_bank(cfg_h, 50, 20, 3, seed=2)
    )


def test_bspline_noise_is_smoother():
    n, horizon, dof = 1000, 30, 7
    plain = S.make_noise_bank(S.SamplerConfig(strategy="halton"), n, horizon, dof, seed=0)
    for strategy in ["halton_bspline", "random_bspline"]:
        smooth = S.make_noise_bank(S.SamplerConfig(strategy=strategy), n, horizon, dof, seed=0)
        assert _second_diff_power(smooth) < 0.05 * _second_diff_power(plain)
    comb = S.make_noise_bank(S.SamplerConfig(strategy="halton_comb"), n, horizon, dof, seed=0)
    assert _second_diff_power(comb) < _second_diff_power(plain)


def test_noise_bank_mixture():
    cfg = S.SamplerConfig(mixture=(("halton_bspline", 0.7), ("random", 0.3)))
    n, horizon, dof = 1001, 30, 7
    bank = S.make_noise_bank(cfg, n, horizon, dof, seed=0)
    assert bank.shape == (n, horizon, dof)
    # Blocks in component order: the first 701 are the B-spline samples.
    smooth = S.make_noise_bank(S.SamplerConfig(strategy="halton_bspline"), 701, horizon, dof, seed=0)
    np.testing.assert_array_equal(bank[:701], smooth)
    assert _second_diff_power(bank[701:]) > 20 * _second_diff_power(bank[:701])


# --------------------------------------------------------------------------
# jittable fresh samples
# --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "cfg",
    [
        S.SamplerConfig(strategy="halton_bspline", fixed_bank=False),
        S.SamplerConfig(strategy="random_bspline", fixed_bank=False),
        S.SamplerConfig(strategy="halton_comb", fixed_bank=False),
        S.SamplerConfig(strategy="random", fixed_bank=False),
        S.SamplerConfig(mixture=(("halton_bspline", 0.6), ("random_comb", 0.4)), fixed_bank=False),
    ],
    ids=lambda c: "+".join(s for s, _ in c.components),
)
def test_sample_noise_jit(cfg):
    n, horizon, dof = 2000, 30, 7
    traces = []

    def draw(key):
        traces.append(1)  # runs once per trace, not per call
        return S.sample_noise(cfg, key, n, horizon, dof)

    jitted = jax.jit(draw)
    outs = [np.asarray(jitted(jax.random.PRNGKey(i))) for i in range(5)]
    assert len(traces) == 1
    assert jitted._cache_size() == 1
    for out in outs:
        assert out.shape == (n, horizon, dof) and out.dtype == np.float32
        assert np.all(np.isfinite(out))
    for i in range(1, 5):
        assert not np.allclose(outs[0], outs[i])
    np.testing.assert_allclose(outs[0].var(axis=0), 1.0, atol=0.15)
    np.testing.assert_allclose(outs[0].mean(axis=0), 0.0, atol=0.15)
    # Same key, same output.
    np.testing.assert_array_equal(outs[2], np.asarray(jitted(jax.random.PRNGKey(2))))


def test_sample_noise_static_args_jit():
    cfg = S.SamplerConfig(strategy="halton_bspline", fixed_bank=False)
    f = jax.jit(S.sample_noise, static_argnums=(0, 2, 3, 4))
    a = f(cfg, jax.random.PRNGKey(0), 64, 12, 3)
    b = f(cfg, jax.random.PRNGKey(1), 64, 12, 3)
    assert a.shape == (64, 12, 3) and a.dtype == jnp.float32
    assert not np.allclose(a, b)
    assert f._cache_size() == 1
    # Cranley-Patterson rotation of the same Halton bank: smoothness kept.
    assert _second_diff_power(np.asarray(a)) < 0.1 * _second_diff_power(
        np.asarray(S.sample_noise(S.SamplerConfig(strategy="halton"), jax.random.PRNGKey(0), 64, 12, 3))
    )
