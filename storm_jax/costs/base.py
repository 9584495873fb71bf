"""What every cost term sees (`Rollout`), what it is (`CostTerm`), and how terms are combined.

A cost term is a frozen dataclass (static, hashable: it lives in a task, see storm_jax.tasks) that
maps one rollout, the task's parameter pytree, the world model (a storm_jax.world.WorldModel, or
None: no obstacles) and the robot's chain to a weighted cost per horizon step, `[horizon]`:
`term(rollout, params, world, chain)`, the one call signature of every term. The controller sums
the terms the task gives it; adding a term never touches it.

Static vs runtime: *which* terms exist and their non-weight fields are static (a change means a new
compile). The fields whose names end in "weight" are also runtime data: the controller carries them
in its params (`MPCParams.weights`, a {term name: {field: value}} pytree) and calls each term through
`term.with_weights(values)`, so a sweep over weights (vmap over params) compiles once. A term's
weights in its static config are the defaults of that pytree; a weight that is 0 there switches the
term (or that part of it) off statically: it is not computed, and cannot be raised at runtime.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any, ClassVar, NamedTuple

import jax.numpy as jnp

from storm_jax.robot.chain import KinematicChain


class Rollout(NamedTuple):
    """One particle's predicted trajectory and what the kinematics say about it.

    The controller fills every field; XLA drops the ones no active cost reads.
    """

    joint_positions: jnp.ndarray  # [horizon, dof]
    joint_velocities: jnp.ndarray  # [horizon, dof]
    joint_accelerations: jnp.ndarray  # [horizon, dof]
    dt: jnp.ndarray  # [horizon] step lengths [s]
    ee_positions: jnp.ndarray  # [horizon, 3]
    ee_rotations: jnp.ndarray  # [horizon, 3, 3]
    ee_jacobians: jnp.ndarray  # [horizon, 6, dof]
    link_positions: jnp.ndarray  # [horizon, links, 3]
    link_rotations: jnp.ndarray  # [horizon, links, 3, 3]
    start_accelerations: jnp.ndarray  # [dof] the state's acceleration before step 0


@dataclasses.dataclass(frozen=True)
class CostTerm:
    """Base of all cost terms: `weight` scales the term; a term whose weight is 0 is not computed."""

    name: ClassVar[str] = "cost"
    # whether MPCConfig.refine's gradient steps may differentiate the term (storm_jax.refine): False
    # for a term that is a step function of the state, whose gradient says nothing
    differentiable: ClassVar[bool] = True
    weight: float = 1.0

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, list):
                # Lists would make the config unhashable (it is a static jit argument).
                object.__setattr__(self, field.name, tuple(value))
            if field.name.endswith("weight"):
                if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 <= value < float("inf"):
                    raise ValueError(f"{type(self).__name__}.{field.name} must be a finite number >= 0, got {value!r}")
                object.__setattr__(self, field.name, float(value))

    @property
    def active(self) -> bool:
        return self.static.weight > 0

    @classmethod
    def weight_fields(cls) -> tuple[str, ...]:
        """The names of the fields that are runtime weights (those ending in "weight")."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.name.endswith("weight"))

    def default_weights(self) -> dict[str, float]:
        """{field: value} of this term's weights as configured (the runtime defaults)."""
        return {name: float(getattr(self, name)) for name in self.weight_fields()}

    @property
    def static(self) -> "CostTerm":
        """The term as configured: static decisions (is a part computed at all?) read this, never
        the runtime weights of a term returned by `with_weights`."""
        return self.__dict__.get("_static", self)

    def with_weights(self, values: dict) -> "CostTerm":
        """A copy whose weight fields hold `values` (scalars, possibly traced; missing: configured).

        The copy skips validation (its weights may be tracers) and remembers the configured term
        as `static`.
        """
        bound = object.__new__(type(self))
        bound.__dict__.update(self.__dict__)
        bound.__dict__.update(values)
        bound.__dict__["_static"] = self.static
        return bound

    def bind(self, robot) -> "CostTerm":
        """This term with the robot data it reads (a `storm_jax.robot.Robot`: its collision
        spheres, its learned net) taken in now, once; make_mpc binds every term of its task.
        The base reads none: itself. A term that needs data the robot lacks raises a ValueError."""
        return self

    def __call__(self, rollout: Rollout, params: Any, world: Any, chain: KinematicChain) -> jnp.ndarray:
        """Weighted cost per step, [horizon]; `params` is the task's parameter pytree, `world` the
        controller's storm_jax.world.WorldModel (`MPCParams.world`) or None."""
        raise NotImplementedError


def check_cost_terms(terms) -> tuple[CostTerm, ...]:
    """Validates a sequence of cost terms (types, unique names) and returns it as a tuple."""
    terms = tuple(terms)
    names = []
    for term in terms:
        if not isinstance(term, CostTerm):
            raise TypeError(f"cost terms must be CostTerm instances, got {type(term).__name__}: {term!r}")
        names.append(term.name)
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"cost terms must have unique names; repeated: {', '.join(duplicates)}")
    return terms


def evaluate_terms(terms, rollout: Rollout, params, world, chain: KinematicChain, weights: dict | None = None
                   ) -> dict[str, jnp.ndarray]:
    """{name: weighted cost [horizon]} for every active term, each called as
    `term(rollout, params, world, chain)`.

    weights: {name: {field: value}} runtime weights (missing names or fields: as configured).
    """
    weights = weights or {}
    return {term.name: (term.with_weights(weights[term.name]) if term.name in weights else term)(
        rollout, params, world, chain) for term in terms if term.active}
