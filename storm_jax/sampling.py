"""Noise sampling for sampling-based MPC (STORM, Bhardwaj et al. 2021, Sec. 3.3).

The controller perturbs its mean control sequence with unit-variance noise of
shape ``[particles, horizon, dof]`` and scales it by the policy's standard
deviation. This module produces that noise:

* base samples are either pseudo-random Gaussians or Halton points (a low
  discrepancy sequence) pushed through the inverse normal CDF;
* they are optionally smoothed along the horizon with a clamped cubic
  B-spline (STORM's choice) or a recursive comb filter;
* every smoothing matrix is row-normalised so the smoothed noise keeps unit
  variance at every step, leaving the magnitude entirely to the covariance.

Host-side (numpy, run once at setup): ``halton``, ``bspline_basis``,
``comb_filter_matrix``, ``normalized_smoothing_matrix``, ``make_noise_bank``.
Per-call (jax, jittable): ``sample_noise``. ``uniform_to_normal`` works for
both.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from storm_jax.validation import check_int
from jax.scipy.special import ndtri

__all__ = [
    "STRATEGIES",
    "SamplerConfig",
    "bspline_basis",
    "comb_filter_matrix",
    "first_primes",
    "halton",
    "make_noise_bank",
    "mixture_counts",
    "normalized_smoothing_matrix",
    "sample_noise",
    "uniform_to_normal",
]

STRATEGIES = (
    "halton_bspline",
    "random_bspline",
    "halton_comb",
    "random_comb",
    "halton",
    "random",
)

# Default clip for the inverse normal CDF: keeps the Halton point 0 (and a
# rotated point landing on 0) finite; ndtri(1e-6) ~ -4.75.
_EPS = 1e-6




# --------------------------------------------------------------------------
# Halton sequence
# --------------------------------------------------------------------------


def first_primes(n: int) -> list[int]:
    """The first ``n`` prime numbers, e.g. ``first_primes(4) == [2, 3, 5, 7]``."""
    n = check_int("n", n, 0)
    if n == 0:
        return []
    # Sieve up to an upper bound on the n-th prime (Rosser's theorem:
    # p_n < n (ln n + ln ln n) for n >= 6).
    if n < 6:
        limit = 15
    else:
        limit = int(n * (math.log(n) + math.log(math.log(n)))) + 1
    is_prime = np.ones(limit + 1, dtype=bool)
    is_prime[:2] = False
    for p in range(2, math.isqrt(limit) + 1):
        if is_prime[p]:
            is_prime[p * p :: p] = False
    return [int(p) for p in np.flatnonzero(is_prime)[:n]]


def halton(
    num_points: int,
    dim: int,
    *,
    skip: int = 0,
    permute_seed: int | None = None,
) -> np.ndarray:
    """Halton points with indices ``skip .. skip + num_points - 1``.

    Coordinate ``d`` of point ``i`` is the radical inverse of ``i`` in base
    ``p_d`` (the d-th prime): the base-``p_d`` digits of ``i`` mirrored about
    the radix point. With ``skip=0`` the first point is the origin, matching
    ``scipy.stats.qmc.Halton(dim, scramble=False)``.

    If ``permute_seed`` is given, each dimension gets its own random
    permutation of the digits ``{0..b-1}`` that keeps 0 fixed (so an index's
    finite digit expansion stays finite and the trailing zeros do not turn
    into an infinite tail), applied to every digit position. A digit
    permutation is a bijection on digit strings, so the stratification of
    the sequence (the first ``b^m`` points hit each interval of width
    ``b^-m`` once) is preserved while the strong correlations between
    high-base dimensions of the plain sequence are broken up.

    Returns:
        ``[num_points, dim]`` float64 array with values in ``[0, 1)``.
    """
    num_points = check_int("num_points", num_points, 1)
    dim = check_int("dim", dim, 1)
    skip = check_int("skip", skip, 0)
    if permute_seed is not None:
        permute_seed = check_int("permute_seed", permute_seed, 0)
        rng = np.random.default_rng(permute_seed)

    primes = first_primes(dim)
    # The exact fractions below need base^(digits) <= base * max index to fit
    # in int64.
    if (skip + num_points) * primes[-1] >= 2**62:
        raise ValueError(
            f"skip + num_points = {skip + num_points} is too large for exact "
            f"radical inverses in {dim} dimensions"
        )
    indices = np.arange(skip, skip + num_points, dtype=np.int64)
    out = np.zeros((num_points, dim), dtype=np.float64)
    for d, base in enumerate(primes):
        if permute_seed is not None:
            perm = np.concatenate(([0], 1 + rng.permutation(base - 1)))
        else:
            perm = np.arange(base)
        # Build the mirrored digits as an exact integer fraction
        # numerator / base^(number of digits) and divide once at the end, so
        # each coordinate is the correctly rounded radical inverse.
        remaining = indices.copy()
        numerator = np.zeros(num_points, dtype=np.int64)
        denominator = np.ones(num_points, dtype=np.int64)
        # Loop over digit positions (at most log_b(max index) + 1 of them),
        # vectorised over points; finished indices keep their fraction.
        while np.any(remaining > 0):
            active = remaining > 0
            numerator = np.where(active, numerator * base + perm[remaining % base], numerator)
            denominator = np.where(active, denominator * base, denominator)
            remaining //= base
        out[:, d] = numerator / denominator
    # Guard against a float sum of all-(b-1) digits rounding up to 1.0.
    return np.minimum(out, np.nextafter(1.0, 0.0))


def uniform_to_normal(u, eps: float = _EPS):
    """Map uniforms in [0, 1] to standard normals via the inverse normal CDF.

    ``u`` is first clipped to ``[eps, 1 - eps]`` so the endpoints map to
    finite values (about +-4.75 for the default ``eps``). The upper half is
    computed as ``-ndtri(1 - u)``: jax evaluates ndtri in float32, where the
    relative precision of ``1 - u`` near 1 would otherwise be lost.

    Accepts a numpy array (host side, computed in float64 up to the ndtri
    call, returns a float32 ``np.ndarray``) or a jax array/tracer (jittable,
    returns a float32 jax array). Shape is preserved.
    """
    if isinstance(u, jax.Array):
        u = jnp.asarray(u, jnp.float32)
        tail = jnp.clip(jnp.minimum(u, 1.0 - u), eps, 0.5)
        x = ndtri(tail)
        return jnp.where(u > 0.5, -x, x)
    u = np.asarray(u, dtype=np.float64)
    tail = np.clip(np.minimum(u, 1.0 - u), eps, 0.5)
    x = np.asarray(ndtri(jnp.asarray(tail, jnp.float32)), dtype=np.float32)
    return np.where(u > 0.5, -x, x).astype(np.float32)


# --------------------------------------------------------------------------
# Smoothing matrices (host side)
# --------------------------------------------------------------------------


def bspline_basis(num_knots: int, horizon: int, degree: int = 3) -> np.ndarray:
    """Clamped uniform B-spline basis sampled at ``horizon`` parameters.

    The curve has ``num_knots`` control points over the parameter range
    [0, 1], knot vector ``[0]*(degree+1) + uniform interior + [1]*(degree+1)``
    (so it starts/ends exactly at the first/last control point), and is
    evaluated at ``linspace(0, 1, horizon)``. Computed with the Cox-de Boor
    recursion.

    Returns:
        ``[horizon, num_knots]`` float64; ``basis @ control_points`` samples
        the curve, and each row is a non-negative partition of unity.
    """
    degree = check_int("degree", degree, 0)
    num_knots = check_int("num_knots", num_knots, degree + 1)
    horizon = check_int("horizon", horizon, 1)

    n, p = num_knots, degree
    interior = np.linspace(0.0, 1.0, n - p + 1)[1:-1]
    knots = np.concatenate((np.zeros(p + 1), interior, np.ones(p + 1)))
    x = np.linspace(0.0, 1.0, horizon)[:, None]  # [horizon, 1]

    # Degree 0: indicator of the half-open span [t_i, t_{i+1}).
    basis = ((knots[:-1] <= x) & (x < knots[1:])).astype(np.float64)
    # Half-open spans leave x == 1 uncovered; assign it to the last
    # non-empty span [t_{n-1}, t_n) so the curve ends on the last control
    # point instead of collapsing to 0.
    basis[x[:, 0] == 1.0, :] = 0.0
    basis[x[:, 0] == 1.0, n - 1] = 1.0

    for k in range(1, p + 1):
        # N_{i,k} = (x - t_i)/(t_{i+k} - t_i) N_{i,k-1}
        #         + (t_{i+k+1} - x)/(t_{i+k+1} - t_{i+1}) N_{i+1,k-1},
        # with 0/0 := 0 at repeated knots.
        m = basis.shape[1] - 1  # number of degree-k functions
        i = np.arange(m)
        left_den = knots[i + k] - knots[i]
        right_den = knots[i + k + 1] - knots[i + 1]
        left = np.divide(
            x - knots[i], left_den, out=np.zeros((horizon, m)), where=left_den > 0
        )
        right = np.divide(
            knots[i + k + 1] - x,
            right_den,
            out=np.zeros((horizon, m)),
            where=right_den > 0,
        )
        basis = left * basis[:, :-1] + right * basis[:, 1:]
    return basis


def comb_filter_matrix(
    horizon: int, coefficients: tuple[float, float, float] = (0.5, 0.3, 0.2)
) -> np.ndarray:
    """Linear map of the recursive comb filter along the horizon.

    For ``h = 0..H-1`` (in order) the filter sets
    ``u_h <- c1 * u_h + c2 * u_{h-1} + c3 * u_{h-2}``, where ``u_{h-1}`` and
    ``u_{h-2}`` are the already filtered values and terms with a negative
    index are dropped. ``coefficients = (c1, c2, c3)`` = (current, one back,
    two back), taken as given.

    Returns:
        ``[horizon, horizon]`` float64 lower-triangular ``M`` with
        ``filtered = M @ u`` for a sequence ``u`` of shape ``[horizon]``.
    """
    horizon = check_int("horizon", horizon, 1)
    if len(coefficients) != 3:
        raise ValueError(f"coefficients must be (c1, c2, c3), got {coefficients!r}")
    c1, c2, c3 = (float(c) for c in coefficients)
    # Running the recursion on the rows of the identity runs it on every unit
    # impulse at once; by linearity the rows then form the filter's matrix.
    m = np.eye(horizon)
    for h in range(horizon):
        row = c1 * m[h]
        if h >= 1:
            row = row + c2 * m[h - 1]
        if h >= 2:
            row = row + c3 * m[h - 2]
        m[h] = row
    return m


# --------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """Static sampling choices (hashable, usable as a jit static argument).

    Particle count and horizon belong to the controller config; this holds
    only how the noise is generated.

    Attributes:
        strategy: one of ``STRATEGIES``. ``"<base>_<smoothing>"`` with base
            ``halton`` (low discrepancy) or ``random`` (pseudo-random) and
            smoothing ``bspline`` or ``comb``; plain ``"halton"`` /
            ``"random"`` draw an independent Gaussian per step.
        num_knots: B-spline control points per joint.
        bspline_degree: B-spline degree (STORM uses 3).
        comb_coefficients: ``(c1, c2, c3)`` for the comb filter, weights of
            the current, previous and two-back (filtered) values.
        fixed_bank: draw the noise once at init and reuse it (STORM's
            choice; see ``make_noise_bank``) rather than fresh samples each
            call (``sample_noise``: for Halton strategies a randomly shifted
            Halton set). Read by the controller. Off by default: on the
            kinematic Panda reacher a fixed bank stalled short of goals
            that fresh shifted Halton samples reached (docs/decisions.md).
        halton_skip: index of the first Halton point used (skips the origin
            and the most regular initial points).
        halton_permute_seed: seed of the Halton digit scramble, or None for
            the plain sequence.
        mixture: optional ``((strategy, ratio), ...)`` split of the particles
            between strategies; ratios positive and summing to 1. Empty means
            ``strategy`` alone.
    """

    strategy: str = "halton_bspline"
    num_knots: int = 5
    bspline_degree: int = 3
    comb_coefficients: tuple[float, float, float] = (0.5, 0.3, 0.2)
    fixed_bank: bool = False
    halton_skip: int = 100
    halton_permute_seed: int | None = 0
    mixture: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        _check_strategy("strategy", self.strategy)
        degree = check_int("bspline_degree", self.bspline_degree, 0)
        try:
            check_int("num_knots", self.num_knots, 1)
            check_int("num_knots", self.num_knots, degree + 1)
        except ValueError as err:
            raise ValueError(
                f"{err} (a degree-{degree} B-spline needs at least "
                f"bspline_degree + 1 = {degree + 1} control points)"
            ) from None
        check_int("halton_skip", self.halton_skip, 0)
        if self.halton_permute_seed is not None:
            check_int("halton_permute_seed", self.halton_permute_seed, 0)
        if not isinstance(self.fixed_bank, (bool, np.bool_)):
            raise ValueError(f"fixed_bank must be a bool, got {self.fixed_bank!r}")

        coeffs = tuple(self.comb_coefficients)
        if len(coeffs) != 3 or not all(
            isinstance(c, numbers.Real) and math.isfinite(c) for c in coeffs
        ):
            raise ValueError(
                f"comb_coefficients must be three finite numbers (c1, c2, c3), "
                f"got {self.comb_coefficients!r}"
            )
        # Normalise sequences to tuples so the config stays hashable even if
        # built from lists.
        object.__setattr__(self, "comb_coefficients", tuple(float(c) for c in coeffs))

        mixture = []
        for entry in tuple(self.mixture):
            if not (isinstance(entry, (tuple, list)) and len(entry) == 2):
                raise ValueError(
                    f"mixture entries must be (strategy, ratio) pairs, got {entry!r}"
                )
            name, ratio = entry
            _check_strategy("mixture strategy", name)
            if not (
                isinstance(ratio, numbers.Real)
                and math.isfinite(ratio)
                and ratio > 0
            ):
                raise ValueError(
                    f"mixture ratio for {name!r} must be a positive number, "
                    f"got {ratio!r}"
                )
            mixture.append((name, float(ratio)))
        names = [name for name, _ in mixture]
        if len(set(names)) != len(names):
            raise ValueError(f"mixture lists a strategy more than once: {names}")
        if mixture:
            total = math.fsum(r for _, r in mixture)
            if abs(total - 1.0) > 1e-6:
                raise ValueError(
                    f"mixture ratios must sum to 1 (+-1e-6), got {total!r} "
                    f"from {tuple(mixture)}"
                )
        object.__setattr__(self, "mixture", tuple(mixture))

        # The comb matrix has c1 on its diagonal; c1 == 0 makes row 0 zero
        # and the row normalisation undefined.
        if any(s.endswith("_comb") for s, _ in self.components) and coeffs[0] == 0:
            raise ValueError(
                "comb_coefficients[0] (c1, weight of the current value) must be "
                "nonzero for comb strategies"
            )

    @property
    def components(self) -> tuple[tuple[str, float], ...]:
        """``((strategy, ratio), ...)`` actually used: the mixture or the
        single strategy with ratio 1."""
        return self.mixture if self.mixture else ((self.strategy, 1.0),)


def _check_strategy(name: str, value) -> None:
    if value not in STRATEGIES:
        raise ValueError(
            f"unknown {name} {value!r}; valid strategies are: {', '.join(STRATEGIES)}"
        )


# --------------------------------------------------------------------------
# Noise generation
# --------------------------------------------------------------------------


def normalized_smoothing_matrix(
    strategy: str, horizon: int, config: SamplerConfig
) -> np.ndarray:
    """Row-normalised map from base Gaussians to noise along the horizon.

    A step of the smoothed noise is ``row_h @ z`` with ``z`` i.i.d. unit
    Gaussians, whose variance is ``||row_h||^2``; dividing every row by its
    L2 norm therefore gives unit variance at every step, so smoothing changes
    only the correlation along the horizon and the policy covariance alone
    sets the magnitude.

    Returns:
        ``[horizon, K]`` float64 with K base variables per joint:
        ``config.num_knots`` for ``*_bspline``, ``horizon`` for ``*_comb``
        and plain ``halton``/``random`` (identity).
    """
    _check_strategy("strategy", strategy)
    horizon = check_int("horizon", horizon, 1)
    if strategy.endswith("_bspline"):
        mat = bspline_basis(config.num_knots, horizon, config.bspline_degree)
    elif strategy.endswith("_comb"):
        mat = comb_filter_matrix(horizon, config.comb_coefficients)
    else:
        return np.eye(horizon)
    return mat / np.linalg.norm(mat, axis=1, keepdims=True)


def mixture_counts(config: SamplerConfig, num_samples: int) -> list[tuple[str, int]]:
    """Number of samples per strategy, in ``config.components`` order.

    Counts come from rounding the cumulative ratios (the last strategy takes
    the remainder), so they are non-negative and sum exactly to
    ``num_samples``; e.g. ratios (0.7, 0.3) with 10 samples give 7 and 3.
    """
    num_samples = check_int("num_samples", num_samples, 1)
    comps = config.components
    # Rounding the cumulative ratios (monotone) rather than each ratio keeps
    # counts non-negative even when several round-ups would overshoot.
    cumulative = np.cumsum([r for _, r in comps])[:-1]
    bounds = [0] + [min(num_samples, round(c * num_samples)) for c in cumulative]
    bounds.append(num_samples)
    return [(name, bounds[j + 1] - bounds[j]) for j, (name, _) in enumerate(comps)]


def _halton_uniforms(config: SamplerConfig, n: int, k: int, dof: int) -> np.ndarray:
    """Halton bank ``[n, k, dof]`` (dimension index = knot * dof + joint)."""
    pts = halton(
        n, k * dof, skip=config.halton_skip, permute_seed=config.halton_permute_seed
    )
    return pts.reshape(n, k, dof)


def make_noise_bank(
    config: SamplerConfig, num_samples: int, horizon: int, dof: int, seed: int
) -> np.ndarray:
    """Fixed bank of unit-variance smoothed Gaussian noise (host side, once).

    Samples are split between ``config.components`` with ``mixture_counts``
    and stacked in that order. Halton strategies use points of dimension
    ``K * dof`` (skip and scramble from the config, ``seed`` unused) mapped
    through the inverse normal CDF; random strategies draw from
    ``np.random.default_rng(seed)`` (one generator shared by all of them, so
    two random strategies do not reuse the same draws). Base samples
    ``[n, K, dof]`` are then mapped through
    ``normalized_smoothing_matrix`` to ``[n, horizon, dof]``.

    Returns:
        ``[num_samples, horizon, dof]`` float32 np.ndarray.
    """
    num_samples = check_int("num_samples", num_samples, 1)
    horizon = check_int("horizon", horizon, 1)
    dof = check_int("dof", dof, 1)
    seed = check_int("seed", seed, 0)
    rng = np.random.default_rng(seed)
    parts = []
    for strategy, count in mixture_counts(config, num_samples):
        if count == 0:
            continue
        smooth = normalized_smoothing_matrix(strategy, horizon, config)  # [H, K]
        k = smooth.shape[1]
        if strategy.startswith("halton"):
            z = uniform_to_normal(_halton_uniforms(config, count, k, dof))
        else:
            z = rng.standard_normal((count, k, dof))
        parts.append(np.einsum("hk,nkd->nhd", smooth, z.astype(np.float64)))
    return np.concatenate(parts, axis=0).astype(np.float32)


def sample_noise(
    config: SamplerConfig, key: jax.Array, num_samples: int, horizon: int, dof: int
) -> jax.Array:
    """Fresh unit-variance smoothed noise (jittable; for ``fixed_bank=False``).

    ``config``, ``num_samples``, ``horizon`` and ``dof`` must be static under
    jit; ``key`` is traced, so new keys do not recompile. Random strategies
    use ``jax.random.normal``. Halton strategies reuse a Halton uniform bank
    (a numpy constant built at trace time) with a random Cranley-Patterson
    rotation ``(u + shift) mod 1``, ``shift ~ U[0, 1)^(K*dof)``: every
    rotation is again a low-discrepancy set, while the randomisation makes
    each call an unbiased new draw. The mixture split matches
    ``make_noise_bank``.

    Returns:
        ``[num_samples, horizon, dof]`` float32 jax array.
    """
    comps = mixture_counts(config, num_samples)
    keys = jax.random.split(key, len(comps))
    parts = []
    for (strategy, count), sub in zip(comps, keys):
        if count == 0:
            continue
        smooth = normalized_smoothing_matrix(strategy, horizon, config)
        k = smooth.shape[1]
        if strategy.startswith("halton"):
            bank = jnp.asarray(_halton_uniforms(config, count, k, dof), jnp.float32)
            shift = jax.random.uniform(sub, (1, k, dof), jnp.float32)
            z = uniform_to_normal(jnp.mod(bank + shift, 1.0))
        else:
            z = jax.random.normal(sub, (count, k, dof), jnp.float32)
        # HIGHEST keeps the float32 matmul exact-ish on GPUs (no TF32/bf16).
        parts.append(
            jnp.einsum(
                "hk,nkd->nhd",
                jnp.asarray(smooth, jnp.float32),
                z,
                precision=jax.lax.Precision.HIGHEST,
            )
        )
    return jnp.concatenate(parts, axis=0)
