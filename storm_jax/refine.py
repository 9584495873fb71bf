"""Gradient refinement of the sampled plan: K optimiser steps on the MPPI mean, inside the step.

Sampling finds the basin, gradients finish: after the MPPI iterations the mean acceleration
sequence [horizon, dof] goes through `RefineConfig.steps` steps of Adam or L-BFGS (optax) on the
same discounted cost the particles were ranked by, differentiated through the rollout (the
cumulative-sum integrator, the FK and the cost terms). Each step is projected back onto the
acceleration limits (a clip). The plan returned is the iterate of lowest cost, the sampled mean
included; when terms are left out of the gradient (below) it replaces the sampled plan only if its
full cost is no higher. Refinement never makes the plan worse by the cost the particles were
ranked by.

What is differentiated: every active cost term whose class says `differentiable = True` (the
default). Hinges (joint bounds, the stop cost) have a gradient almost everywhere, which is what a
projected first-order step needs. A term that says `differentiable = False` is left out of the
gradient but not out of the decision: the refined plan replaces the sampled one only if its full
cost (`score`, every term) is no higher, so a plan that the other terms' gradient takes into, say,
an obstacle is not kept.
Opted out: a term that is a step function of the state (a classifier's verdict), and the exact
collision terms (`SelfCollisionCost` and the link-sphere terms: world primitives, voxel SDF,
learned scene collision). Their reverse-mode graphs, unrolled over shapes and link sphere groups,
were what XLA's CPU compiler choked on: one Panda step with a `WorldCollisionCost` and 10 L-BFGS
steps took 115 s to compile for a world of one sphere (2026-12-15, 2-core CPU, other jobs beside it;
no refinement, default world: 29 s) and
grew past 17 GB for the default world capacity (8 spheres, 8 boxes, 4 capsules). The sampled
update still ranks the particles by every term.

Batched problems (a vmapped step) agree with one-at-a-time steps in cost, not bitwise: L-BFGS's
curvature pairs and line search amplify the batched reductions' round-off in the cost's flat
directions (seen: plans up to 0.12 rad/s^2 apart with costs within 5e-4; tests/test_controller.py),
where the sampling alone agrees to 1e-4.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from storm_jax.validation import check_int

METHODS = ("adam", "lbfgs")


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Static settings of the gradient refinement (MPCConfig.refine). steps = 0: off (no cost).

    Default: 10 L-BFGS steps (MPCConfig's docstring has the measurements behind it).

    learning_rate is Adam's step [rad/s^2 per step and entry: Adam normalises the gradient's
    scale]; L-BFGS takes its own step from a zoom line search (optax.lbfgs), `learning_rate`
    unused.
    """

    steps: int = 10
    method: str = "lbfgs"
    learning_rate: float = 0.3

    def __post_init__(self):
        check_int("RefineConfig.steps", self.steps, 0)
        if self.method not in METHODS:
            raise ValueError(f"RefineConfig.method must be one of {METHODS}, got {self.method!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"RefineConfig.learning_rate must be > 0, got {self.learning_rate!r}")

    @property
    def enabled(self) -> bool:
        return self.steps > 0


class Refined(NamedTuple):
    """What `refine_plan` returns."""

    controls: jnp.ndarray  # [horizon, dof] the lowest-cost plan seen (the input included)
    initial_cost: jnp.ndarray  # [] the objective of the input plan
    cost: jnp.ndarray  # [] the objective of `controls`


def _finite(tree):
    """Replaces non-finite gradient entries by 0: a term's gradient can be NaN where its value is
    not differentiable (sqrt at 0); such an entry must not poison the step."""
    return jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), tree)


def refine_plan(objective: Callable[[jnp.ndarray], jnp.ndarray], controls: jnp.ndarray, limit: jnp.ndarray,
                config: RefineConfig, score: Callable[[jnp.ndarray], jnp.ndarray] | None = None) -> Refined:
    """`config.steps` projected optimiser steps on objective(controls [H, dof]) -> [] from `controls`.

    limit [dof]: the acceleration bound; every iterate is clipped to [-limit, limit]. Returns the
    iterate of lowest objective (a non-finite one never counts as better). score: None, or the full
    cost when the objective leaves terms out: then that iterate is returned only if its score is
    no higher than the input's (else the clipped input), and `initial_cost` / `cost` are scores.
    `score` runs once, outside the loop, on both plans at once (vmapped: one copy of its graph).
    """
    import optax  # on first use: `import storm_jax` stays light

    controls = jnp.clip(controls, -limit, limit)
    if not config.enabled:
        initial = (objective if score is None else score)(controls)
        return Refined(controls, initial, initial)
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
        optimiser = optax.lbfgs()

        def update(x, opt_state):
            value, grad = value_and_grad(x)
            grad = _finite(grad)
            updates, opt_state = optimiser.update(grad, opt_state, x, value=value, grad=grad, value_fn=objective)
            return optax.apply_updates(x, updates), opt_state, value

    def keep_better(best, best_cost, x, cost):
        better = jnp.isfinite(cost) & (cost < best_cost)
        return jnp.where(better, x, best), jnp.where(better, cost, best_cost)

    def body(i, carry):
        # the value at x comes with its gradient: each iterate is scored once, the last one after the loop
        x, opt_state, best, best_cost, initial = carry
        new_x, opt_state, value = update(x, opt_state)
        best, best_cost = keep_better(best, best_cost, x, value)
        return jnp.clip(new_x, -limit, limit), opt_state, best, best_cost, jnp.where(i == 0, value, initial)

    inf = jnp.asarray(jnp.inf, controls.dtype)
    start = (controls, optimiser.init(controls), controls, inf, inf)
    last, _, best, best_cost, initial = jax.lax.fori_loop(0, config.steps, body, start)
    best, best_cost = keep_better(best, best_cost, last, objective(last))
    if score is None:
        return Refined(best, initial, best_cost)
    initial_score, best_score = jax.vmap(score)(jnp.stack([controls, best]))  # one graph of the score
    keep = jnp.isfinite(best_score) & (best_score <= initial_score)
    return Refined(jnp.where(keep, best, controls), initial_score, jnp.where(keep, best_score, initial_score))
