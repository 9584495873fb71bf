"""What every cost term sees (`Rollout`), what it is (`CostTerm`), and how terms are combined.

A cost term is a frozen dataclass (static, hashable: it lives in the controller's config) that
maps one rollout, the goal pytree and the robot's chain to a weighted cost per horizon step,
`[horizon]`. The controller sums the terms it is given; adding a term never touches it.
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
        return self.weight > 0

    def __call__(self, rollout: Rollout, goal: Any, chain: KinematicChain) -> jnp.ndarray:
        """Weighted cost per step, [horizon]."""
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


def evaluate_terms(terms, rollout: Rollout, goal, chain: KinematicChain) -> dict[str, jnp.ndarray]:
    """{name: weighted cost [horizon]} for every active term."""
    return {term.name: term(rollout, goal, chain) for term in terms if term.active}
