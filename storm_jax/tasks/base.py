"""What a task is: its cost terms, the per-call parameter pytree they read, the check of that pytree,
and what the closed loop logs and measures of it.

    class ReachTask(Task): ...                     # storm_jax/tasks/reach.py
    controller = make_mpc(robot, MPCConfig(), task=ReachTask())
    params = controller.init(state, make_goal(robot, ...), key)   # task parameters: data, not config

The controller never looks inside the task parameters: it hands them to the task's cost terms
(`term(rollout, task_params, world, chain)`, with the world model of `MPCParams.world`), carries
them from call to call in `MPCParams.task_params`,
and lets the task check them before tracing. A new task is one module with a `Task` subclass (and a
parameter pytree type); no controller change. Task parameters may change every call (a moving
target) without a recompile as long as their shapes and dtypes stay the same.
"""

from __future__ import annotations

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from storm_jax.costs.base import CostTerm, check_cost_terms
from storm_jax.robot.chain import KinematicChain

TERMINAL_PREFIX = "terminal_"


def concrete(value) -> bool:
    """True outside a trace: checks that read values run only then."""
    return not isinstance(value, jax.core.Tracer)


@dataclasses.dataclass(frozen=True)
class Task:
    """Base of all tasks: a frozen (static, hashable) description.

    costs: terms evaluated at every step of the horizon; terminal_costs: terms evaluated on the last
    state only and added at step H-1 (named "terminal_<name>" in the diagnostics and the weights).
    Subclasses add their static settings as fields and override `check_params` (and, if they
    have something to show, `log` and `metrics`).
    """

    costs: tuple[CostTerm, ...] = ()
    terminal_costs: tuple[CostTerm, ...] = ()

    def __post_init__(self):
        for name in ("costs", "terminal_costs"):
            try:
                terms = check_cost_terms(getattr(self, name))
            except (TypeError, ValueError) as error:
                raise type(error)(f"{type(self).__name__}.{name}: {error}") from None
            object.__setattr__(self, name, terms)
        if not any(term.active for term in self.costs + self.terminal_costs):
            raise ValueError(f"{type(self).__name__}.costs (with terminal_costs) needs at least one term with a "
                             "weight > 0")

    def bind(self, robot) -> "Task":
        """This task with every cost term bound to `robot` (`CostTerm.bind`: the spheres and nets
        its terms read, taken in once); make_mpc calls it. A copy: the fields stay as they are."""
        bound = copy.copy(self)  # not dataclasses.replace: a subclass's __post_init__ may rebuild costs
        for name in ("costs", "terminal_costs"):
            object.__setattr__(bound, name, tuple(term.bind(robot) for term in getattr(self, name)))
        return bound

    def weighted_terms(self) -> dict[str, CostTerm]:
        """{name in the weights pytree: term} for every active term (terminal ones prefixed)."""
        terms = {term.name: term for term in self.costs if term.active}
        terms.update({TERMINAL_PREFIX + term.name: term for term in self.terminal_costs if term.active})
        return terms

    def check_params(self, chain: KinematicChain, params):
        """Checks the task parameters before tracing (clear errors) and returns them as the jitted step
        wants them (float32 arrays). The base accepts any pytree of finite floating-point arrays."""
        def leaf(value):
            array = np.asarray(value) if concrete(value) else value
            if not jnp.issubdtype(array.dtype, jnp.floating):
                raise TypeError(f"{type(self).__name__} parameters must be floating point, got dtype {array.dtype}")
            if concrete(array) and not np.all(np.isfinite(array)):
                raise ValueError(f"{type(self).__name__} parameters contain NaN or inf")
            return jnp.asarray(array, jnp.float32)

        return jax.tree.map(leaf, params)

    def init_state(self, params, joint_positions, chain: KinematicChain):
        """What the task carries from step to step beside its parameters (`MPCParams.task_state`, a
        pytree; a caller who replaces the parameters keeps it), from the checked parameters and
        the start joints [dof]. The base: None (nothing)."""
        return None

    def step_params(self, params, task_state, joint_positions, chain: KinematicChain):
        """(the task parameters this step's costs read, the next task_state), given the joints
        [dof] the step plans from; traced, inside the step. The carried parameters stay the
        caller's. The base: both unchanged."""
        return params, task_state

    def target_position(self, params):
        """The base-frame point [3] the end-effector is sent to (the controller reports how far it
        lies beyond the arm's reach: StepInfo.goal_beyond_reach), or None (the base: no such point)."""
        return None

    def log(self, params) -> dict:
        """{name: array} recorded by the closed loop at every step (e.g. the current target)."""
        return {}

    def metrics(self, log, chain: KinematicChain) -> dict:
        """Per-episode metrics of a closed-loop log ({name: [worlds]}); the base has none."""
        return {}
