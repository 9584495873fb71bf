"""Gradient refinement of the sampled plan: K optimiser steps on the MPPI mean, inside the step.

Sampling finds the basin, gradients finish: after the MPPI iterations the mean acceleration
sequence [horizon, dof] goes through `RefineConfig.steps` steps of L-BFGS (or Adam) on the same
discounted cost the particles were ranked by, differentiated through the rollout (the
cumulative-sum integrator, the FK and the cost terms). Every iterate is projected onto the
acceleration limits (a clip). The plan returned is the iterate of lowest cost, the sampled mean
included; when terms are left out of the gradient (below) it replaces the sampled plan only if its
full cost is no higher. Refinement never makes the plan worse by the cost the particles were
ranked by.

The L-BFGS step is one straight-line program (`line_search="grid"`, the default): the direction
from the two-loop recursion over the last `memory` curvature pairs, then every step size of
`step_sizes` evaluated in one batched call of the objective (`vmap` over the candidates, each
clipped to the limits: a projected path search) and the lowest kept. No data-dependent loop, so on
a GPU a refinement step is a fixed string of kernels with no device-to-host round trip; optax's
zoom line search (`line_search="zoom"`, the former default) is a `while_loop` of small kernels.
docs/decisions.md has the measurements behind the choice.

What is differentiated: every active cost term whose class says `differentiable = True` (the
default). Hinges (joint bounds, the stop cost) have a gradient almost everywhere, which is what a
projected first-order step needs. A term that says `differentiable = False` is left out of the
gradient but not out of the decision: the refined plan replaces the sampled one only if its full
cost (`score`, every term) is no higher, so a plan that the other terms' gradient takes into, say,
an obstacle is not kept. Opted out: a term that is a step function of the state (a classifier's
verdict), and the exact collision terms (their reverse-mode graphs, unrolled over shapes and link
sphere groups, are what XLA's CPU compiler chokes on; docs/decisions.md).

Batched problems (a vmapped step) agree with one-at-a-time steps in cost, not bitwise: the
curvature pairs and the step-size choice amplify the batched reductions' round-off in the cost's
flat directions (tests/test_controller.py), where the sampling alone agrees to 1e-4.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from storm_jax.validation import check_int

METHODS = ("adam", "lbfgs")
LINE_SEARCHES = ("grid", "zoom")
PRECONDITIONERS = ("integrator", "none")
# 2^1 ... 2^-8: the L-BFGS step of 1 (the quasi-Newton step), one extrapolation and eight halvings
DEFAULT_STEP_SIZES = tuple(2.0 ** -k for k in range(-1, 9))


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Static settings of the gradient refinement (MPCConfig.refine). steps = 0: off (no cost).

    method "lbfgs": limited-memory BFGS over the last `memory` curvature pairs; its step size is
    chosen by `line_search`: "grid" evaluates every entry of `step_sizes` (multiples of the
    L-BFGS direction; on the first step, of the gradient scaled to a largest entry of
    `first_step` rad/s^2) in one batched objective call and keeps the lowest; "zoom" is optax's
    zoom line search (a data-dependent loop). method "adam": optax's Adam with `learning_rate`
    [rad/s^2 per step and entry]. unroll: the steps as straight-line code instead of a
    `fori_loop` (longer compile; XLA can fuse across steps).

    exclude_from_gradient: names of cost terms left out of the gradient for its price (they
    still count in the full cost that picks the grid's step sizes and judges the result). The
    manipulability term by default: its gradient runs through the Jacobian's Gram determinant
    and cost more than all other reacher terms' together, while it is nonzero only near a
    singularity (docs/decisions.md).

    preconditioner (grid L-BFGS): "integrator" starts the inverse-Hessian estimate from
    `integrator_preconditioner` (a step then acts like one on the joint positions rather than on
    the accelerations); "none" from the identity. damping: its lambda, relative to the largest
    diagonal entry of A^T A (`integrator_preconditioner`): smaller trusts the integrator model
    more (faster steps, a jerkier command).
    """

    steps: int = 3
    method: str = "lbfgs"
    line_search: str = "grid"
    step_sizes: tuple[float, ...] = DEFAULT_STEP_SIZES
    first_step: float = 1.0
    memory: int = 5
    learning_rate: float = 0.3
    unroll: bool = False
    exclude_from_gradient: tuple[str, ...] = ("manipulability",)
    preconditioner: str = "integrator"
    damping: float = 1.0

    def __post_init__(self):
        check_int("RefineConfig.steps", self.steps, 0)
        check_int("RefineConfig.memory", self.memory, 1)
        if self.method not in METHODS:
            raise ValueError(f"RefineConfig.method must be one of {METHODS}, got {self.method!r}")
        if self.preconditioner not in PRECONDITIONERS:
            raise ValueError(f"RefineConfig.preconditioner must be one of {PRECONDITIONERS}, got {self.preconditioner!r}")
        if self.line_search not in LINE_SEARCHES:
            raise ValueError(f"RefineConfig.line_search must be one of {LINE_SEARCHES}, got {self.line_search!r}")
        try:
            sizes = tuple(float(size) for size in self.step_sizes)
        except (TypeError, ValueError):
            raise TypeError(f"RefineConfig.step_sizes must be a tuple of numbers > 0, got {self.step_sizes!r}") from None
        if not sizes or not all(size > 0 and size < float("inf") for size in sizes):
            raise ValueError(f"RefineConfig.step_sizes must be one or more finite numbers > 0, got {self.step_sizes!r}")
        object.__setattr__(self, "step_sizes", sizes)
        names = (self.exclude_from_gradient,) if isinstance(self.exclude_from_gradient, str) else self.exclude_from_gradient
        if not all(isinstance(name, str) for name in names):
            raise TypeError(f"RefineConfig.exclude_from_gradient must be cost term names, got {names!r}")
        object.__setattr__(self, "exclude_from_gradient", tuple(names))
        for name in ("learning_rate", "first_step", "damping"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RefineConfig.{name} must be > 0, got {getattr(self, name)!r}")

    @property
    def enabled(self) -> bool:
        return self.steps > 0


def integrator_preconditioner(dt, discount, relative_damping: float) -> np.ndarray:
    """[H, H] (A^T diag(discount) A + lambda I)^-1, A [H, H] the map from a joint's accelerations to
    its positions under storm_jax.integrate (q_h = sum_k A[h, k] u_k + terms of the start state).

    A cost of the positions has the gradient A^T dc/dq in the accelerations: an early acceleration
    moves every later position, a late one almost none, so a plain gradient step is dominated by
    the early controls (A^T A is ill-conditioned: its condition number is ~5e7 for STORM's
    schedule). This matrix undoes that structure, so a step acts like one on the positions.
    lambda = relative_damping x the largest diagonal entry keeps the late controls (which move
    no position within the horizon) from being amplified without bound.
    """
    dt = np.asarray(dt, np.float64)
    times = np.cumsum(dt)
    # u_k adds dt_k to the velocity from row k on, and q_h gains dt_j times that for j = k..h
    reach = np.tril(times[:, None] - np.concatenate([[0.0], times[:-1]])[None, :])  # sum_{j=k..h} dt_j
    matrix = reach * dt[None, :]  # A[h, k] = dt_k sum_{j=k..h} dt_j
    gram = matrix.T @ (np.asarray(discount, np.float64)[:, None] * matrix)
    gram += relative_damping * np.max(np.diag(gram)) * np.eye(dt.size)
    return np.linalg.inv(gram).astype(np.float32)


class Refined(NamedTuple):
    """What `refine_plan` returns."""

    controls: jnp.ndarray  # [horizon, dof] the lowest-cost plan seen (the input included)
    initial_cost: jnp.ndarray  # [] the objective of the input plan
    cost: jnp.ndarray  # [] the objective of `controls`


def _finite(tree):
    """Replaces non-finite gradient entries by 0: a term's gradient can be NaN where its value is
    not differentiable (sqrt at 0); such an entry must not poison the step."""
    return jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), tree)


class _History(NamedTuple):
    """The L-BFGS memory: the last m curvature pairs, newest last."""

    steps: jnp.ndarray  # [m, n] s_i = x_{i+1} - x_i
    gradient_changes: jnp.ndarray  # [m, n] y_i = g_{i+1} - g_i
    valid: jnp.ndarray  # [m] bool: pair i holds a pair with s_i . y_i > 0


def lbfgs_direction(gradient: jnp.ndarray, history: _History, first_scale: jnp.ndarray,
                    precondition: Callable[[jnp.ndarray], jnp.ndarray] | None = None) -> jnp.ndarray:
    """The L-BFGS descent direction [n]: -H g, H the inverse-Hessian estimate of the two-loop
    recursion (Nocedal & Wright, alg. 7.4 and 7.5) with the initial estimate gamma P (P =
    `precondition`, a symmetric positive definite map; None: the identity) and gamma = s.y / y.P y
    of the newest pair. Without a pair: -P g scaled to a largest entry of `first_scale`. Invalid
    pairs are skipped (their terms multiplied by 0)."""
    s, y, valid = history
    apply = (lambda v: v) if precondition is None else precondition
    curvature = jnp.sum(s * y, -1)  # [m]
    rho = jnp.where(valid, 1.0 / jnp.where(valid, curvature, 1.0), 0.0)
    q = gradient
    alphas = []
    for i in reversed(range(s.shape[0])):  # newest to oldest (m is small and static)
        alpha = rho[i] * jnp.dot(s[i], q)
        q = q - alpha * y[i]
        alphas.append(alpha)
    # the newest valid pair sets the scale of the initial estimate
    newest = jnp.maximum(jnp.max(jnp.where(valid, jnp.arange(s.shape[0]), -1)), 0)
    preconditioned_y = apply(y[newest])
    r = apply(q)
    gamma = jnp.where(valid.any(), curvature[newest] / jnp.maximum(jnp.dot(y[newest], preconditioned_y), 1e-30),
                      first_scale / jnp.maximum(jnp.max(jnp.abs(r)), 1e-30))
    r = gamma * r
    for i, alpha in zip(range(s.shape[0]), reversed(alphas)):  # oldest to newest
        beta = rho[i] * jnp.dot(y[i], r)
        r = r + s[i] * (alpha - beta)
    return -r


def _push(history: _History, step, gradient_change) -> _History:
    """The history with (s, y) appended (the oldest pair dropped) if s . y > 0, else unchanged."""
    accept = jnp.dot(step, gradient_change) > 1e-10 * jnp.maximum(jnp.dot(step, step), 1e-30)

    def appended(old, new):
        return jnp.where(accept, jnp.concatenate([old[1:], new[None]], 0), old)

    return _History(appended(history.steps, step), appended(history.gradient_changes, gradient_change),
                    appended(history.valid, jnp.asarray(True)))


def _keep_better(best, best_cost, x, cost):
    better = jnp.isfinite(cost) & (cost < best_cost)
    return jnp.where(better, x, best), jnp.where(better, cost, best_cost)


def _grid_lbfgs(objective, score, controls, limit, config: RefineConfig, preconditioner=None):
    """(best plan, its score, the input's score): `config.steps` L-BFGS steps on `objective`'s
    gradient, each with its step size chosen among `config.step_sizes` by one batched call of
    `score` (the full cost): a step is taken only if it lowers the score, so the plan never gets
    worse by it, whatever terms the gradient leaves out."""
    shape, n = controls.shape, controls.size
    gradient_of = jax.grad(lambda flat: objective(flat.reshape(shape)))
    batched_score = jax.vmap(lambda flat: score(flat.reshape(shape)))
    sizes = jnp.asarray(config.step_sizes, controls.dtype)[:, None]  # [K, 1]
    flat_limit = jnp.broadcast_to(limit, shape).reshape(-1)
    first_scale = jnp.asarray(config.first_step, controls.dtype)
    m = config.memory
    precondition = None
    if preconditioner is not None:  # [H, H] acting on the time axis of the plan, the same for every joint
        matrix = jnp.asarray(preconditioner, controls.dtype)

        def precondition(flat):
            return (matrix @ flat.reshape(shape)).reshape(-1)
    x = controls.reshape(-1)
    value = score(controls)
    history = _History(jnp.zeros((m, n), x.dtype), jnp.zeros((m, n), x.dtype), jnp.zeros(m, bool))

    def body(_, carry):
        x, value, gradient, history = carry
        direction = lbfgs_direction(gradient, history, first_scale, precondition)
        candidates = jnp.clip(x + sizes * direction, -flat_limit, flat_limit)  # [K, n]
        costs = batched_score(candidates)
        costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
        pick = jnp.argmin(costs)
        improved = costs[pick] < value
        new_x = jnp.where(improved, candidates[pick], x)
        new_gradient = _finite(gradient_of(new_x))
        # no improvement: x stays, the pair (0, 0) fails _push's curvature test and the next
        # direction is the same (an exhausted search stays where it is, at no risk)
        history = _push(history, new_x - x, new_gradient - gradient)
        return new_x, jnp.where(improved, costs[pick], value), new_gradient, history

    start = (x, value, _finite(gradient_of(x)), history)
    if config.unroll:
        carry = start
        for i in range(config.steps):
            carry = body(i, carry)
    else:
        carry = jax.lax.fori_loop(0, config.steps, body, start)
    return carry[0].reshape(shape), carry[1], value


def _optax_steps(objective, controls, limit, config: RefineConfig):
    """(best plan, its objective, the input's objective): Adam or optax's L-BFGS with its zoom line search."""
    import optax  # on first use: `import storm_jax` stays light

    # scored where each iterate is (not optax.value_and_grad_from_state: the line search's stored
    # value is of the point before the projection)
    value_and_grad = jax.value_and_grad(objective)
    if config.method == "adam":
        optimiser = optax.adam(config.learning_rate)

        def update(x, opt_state):
            value, grad = value_and_grad(x)
            updates, opt_state = optimiser.update(_finite(grad), opt_state, x)
            return optax.apply_updates(x, updates), opt_state, value
    else:
        optimiser = optax.lbfgs(memory_size=config.memory)

        def update(x, opt_state):
            value, grad = value_and_grad(x)
            grad = _finite(grad)
            updates, opt_state = optimiser.update(grad, opt_state, x, value=value, grad=grad, value_fn=objective)
            return optax.apply_updates(x, updates), opt_state, value

    def body(i, carry):
        # the value at x comes with its gradient: each iterate is scored once, the last one after the loop
        x, opt_state, best, best_cost, initial = carry
        new_x, opt_state, value = update(x, opt_state)
        best, best_cost = _keep_better(best, best_cost, x, value)
        return jnp.clip(new_x, -limit, limit), opt_state, best, best_cost, jnp.where(i == 0, value, initial)

    inf = jnp.asarray(jnp.inf, controls.dtype)
    start = (controls, optimiser.init(controls), controls, inf, inf)
    last, _, best, best_cost, initial = jax.lax.fori_loop(0, config.steps, body, start, unroll=config.unroll)
    best, best_cost = _keep_better(best, best_cost, last, objective(last))
    return best, best_cost, initial


def refine_plan(objective: Callable[[jnp.ndarray], jnp.ndarray], controls: jnp.ndarray, limit: jnp.ndarray,
                config: RefineConfig, score: Callable[[jnp.ndarray], jnp.ndarray] | None = None,
                preconditioner=None) -> Refined:
    """`config.steps` projected optimiser steps on objective(controls [H, dof]) -> [] from `controls`.

    limit [dof]: the acceleration bound; every iterate is clipped to [-limit, limit]. Returns the
    iterate of lowest objective (a non-finite one never counts as better). score: None, or the full
    cost when the objective leaves terms out; then `initial_cost` / `cost` are scores and the plan
    returned is never worse by it than the (clipped) input. The grid L-BFGS chooses every step
    size by the score (a step is taken only if it lowers it); Adam and the zoom L-BFGS optimise
    the objective and keep their best iterate only if its score is no higher than the input's
    (`score` then runs once, on both plans at once). preconditioner: None, or [H, H] symmetric
    positive definite, the grid L-BFGS's initial inverse-Hessian estimate over the time axis
    (`integrator_preconditioner`).
    """
    controls = jnp.clip(controls, -limit, limit)
    if not config.enabled:
        initial = (objective if score is None else score)(controls)
        return Refined(controls, initial, initial)
    if config.method == "lbfgs" and config.line_search == "grid":
        # the step sizes are chosen by the full score: no separate check at the end
        best, best_cost, initial = _grid_lbfgs(objective, objective if score is None else score, controls, limit,
                                               config, preconditioner)
        return Refined(best, initial, best_cost)
    best, best_cost, initial = _optax_steps(objective, controls, limit, config)
    if score is None:
        return Refined(best, initial, best_cost)
    initial_score, best_score = jax.vmap(score)(jnp.stack([controls, best]))  # one graph of the score
    keep = jnp.isfinite(best_score) & (best_score <= initial_score)
    return Refined(jnp.where(keep, best, controls), initial_score, jnp.where(keep, best_score, initial_score))
