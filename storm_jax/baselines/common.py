"""What the operational-space baselines share: task-space error, damped least squares, the
null-space projector, joint-limit terms, limit scaling, and the controller object the closed loop
takes.

Every function here is written for one robot (vectors [dof], Jacobians [6, dof]); the closed loop
vmaps the controller's step over worlds. All arrays are float32.

The controller object (`BaselineController`) has the fields `storm_jax.sim.make_closed_loop` reads
of a controller: `chain`, `task`, `config` (with `control_dt` and `info`), `init(state,
task_params, key, weights=None, temperature=None)` and the jitted `mpc_step(state, params) ->
(JointState, params, StepInfo)` (the name is the loop's; a baseline plans nothing). Its params
(`BaselineParams`) hold the goal and the gains as data, so a new goal or new gains never
recompile.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from storm_jax.geometry import matrix_to_quaternion, quaternion_to_matrix
from storm_jax.robot.chain import KinematicChain
from storm_jax.tasks.base import concrete
from storm_jax.tasks.reach import ReachTask
from storm_jax.validation import check_finite


@struct.dataclass
class BaselineParams:
    """What a baseline's step reads and carries (all data: none of it recompiles when it changes).

    task_params: the ReachTask's Goal; gains: the controller's gains pytree (ResolvedRateGains or
    OSCGains, [] float32 leaves); key: a PRNG key the baseline never draws from, kept because the
    closed loop derives each world's measurement-noise and sensor keys from `params.key`.
    """

    task_params: Any
    gains: Any
    key: jax.Array


class BaselineController(NamedTuple):
    """A built baseline: pure functions closed over a chain, a ReachTask and a static config.

    The fields the closed loop reads are those of the MPC's `Controller` (chain, task, config,
    init, mpc_step); `step` and `with_gains` are the checked entry points for a user's own loop.
    """

    init: Callable  # (state, goal, key, weights=None, temperature=None) -> BaselineParams (checked)
    step: Callable  # (state, params) -> (JointState, BaselineParams, StepInfo): checks, then mpc_step
    mpc_step: Callable  # the same, jitted, no checks (vmap it over worlds)
    with_gains: Callable  # (params, gains={name: value} or a gains pytree) -> BaselineParams (checked)
    default_gains: Callable  # () -> the config's gains as a float32 pytree
    config: Any  # ResolvedRateConfig or OSCConfig
    task: ReachTask
    chain: KinematicChain
    name: str  # "resolved_rate" or "osc"
    mass_matrix: Callable | None = None  # the OSC's q [dof] -> M(q) [dof, dof] (jittable); None for resolved rate


def gain_fields(gains) -> tuple[str, ...]:
    """The field names of a gains dataclass, in order."""
    return tuple(field.name for field in dataclasses.fields(gains))


def check_gain_values(gains, positive: tuple[str, ...] = ()):
    """Host-side check of a gains dataclass: every field a finite number >= 0 (those in `positive`
    > 0). Returns the gains with Python floats; a ValueError names the first bad field."""
    values = {}
    for name in gain_fields(gains):
        value = getattr(gains, name)
        if not concrete(value):
            raise TypeError(f"{type(gains).__name__}.{name} is traced: gains are checked on the host, before jit")
        array = np.asarray(value)
        if array.shape != ():
            raise ValueError(f"{type(gains).__name__}.{name} must be a scalar, got shape {array.shape}")
        number = check_finite(f"{type(gains).__name__}.{name}", float(array))
        if number < 0 or (name in positive and number == 0):
            bound = "> 0" if name in positive else ">= 0"
            raise ValueError(f"{type(gains).__name__}.{name} must be {bound}, got {number!r}")
        values[name] = number
    return type(gains)(**values)


def merge_gains(base, changes, positive: tuple[str, ...] = ()):
    """`base` (a gains dataclass) with `changes` ({name: value}, or a gains object of the same type)
    applied, checked; returns float32 arrays (the pytree a step reads)."""
    if changes is None:
        merged = base
    elif isinstance(changes, type(base)):
        merged = changes
    elif isinstance(changes, dict):
        unknown = sorted(set(changes) - set(gain_fields(base)))
        if unknown:
            raise ValueError(f"unknown {type(base).__name__} field(s) {', '.join(unknown)}; the gains are "
                             f"{', '.join(gain_fields(base))}")
        merged = base.replace(**changes)
    else:
        raise TypeError(f"gains must be a dict {{name: value}} or a {type(base).__name__}, "
                        f"got {type(changes).__name__}")
    checked = check_gain_values(merged, positive)
    return jax.tree.map(lambda value: jnp.asarray(value, jnp.float32), checked)


def check_limit_fields(config) -> None:
    """The limit fields shared by both baseline configs (a ValueError naming the bad one)."""
    name = type(config).__name__
    control_dt = check_finite(f"{name}.control_dt", config.control_dt)
    if control_dt <= 0:
        raise ValueError(f"{name}.control_dt must be > 0, got {control_dt!r}")
    fraction = check_finite(f"{name}.velocity_fraction", config.velocity_fraction)
    if not 0 < fraction <= 1:
        raise ValueError(f"{name}.velocity_fraction must be in (0, 1], got {fraction!r}")
    if config.max_acceleration is not None:
        if check_finite(f"{name}.max_acceleration", config.max_acceleration) <= 0:
            raise ValueError(f"{name}.max_acceleration must be > 0 or None, got {config.max_acceleration!r}")
    margin = check_finite(f"{name}.limit_margin", config.limit_margin)
    if not 0 < margin < 0.5:
        raise ValueError(f"{name}.limit_margin must be in (0, 0.5) (a share of each joint's range), got {margin!r}")
    tolerance = check_finite(f"{name}.state_limit_tolerance", config.state_limit_tolerance)
    if tolerance < 0:
        raise ValueError(f"{name}.state_limit_tolerance must be >= 0, got {tolerance!r}")
    if config.info != "none":
        raise ValueError(f"{name}.info must be 'none': a baseline has no costs or plans to report "
                         f"(StepInfo's fields are None), got {config.info!r}")


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The static settings both baselines share (a change means a new compile); a subclass adds
    its `gains` field and names their type and the gains that must be > 0.

    velocity_fraction: share of the chain's velocity limits the command may use.
    max_acceleration [rad/s^2]: cap on the chain's acceleration limits (None: the chain's alone);
        5 like MPCConfig.max_acceleration, so the MPC and the baselines accelerate within one bound.
    limit_margin: share of each joint's range, next to each limit, where the limit push acts.
    state_limit_tolerance: how far [rad] a measured state may lie past its limits (`step`'s check).
    info: "none" only (the loop reads config.info; a baseline has no costs).
    """

    control_dt: float = 0.02
    velocity_fraction: float = 0.95
    max_acceleration: float | None = 5.0
    limit_margin: float = 0.1
    state_limit_tolerance: float = 0.02
    info: str = "none"
    gains_type: ClassVar[type] = type(None)
    positive_gains: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self):
        gains = getattr(self, "gains", None)
        if not isinstance(gains, self.gains_type):
            raise TypeError(f"{type(self).__name__}.gains must be {self.gains_type.__name__}, "
                            f"got {type(gains).__name__}")
        object.__setattr__(self, "gains", check_gain_values(gains, self.positive_gains))
        check_limit_fields(self)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


def clip_norm(vector: jnp.ndarray, max_norm) -> jnp.ndarray:
    """`vector` [n] scaled down (direction kept) to a Euclidean norm of at most `max_norm` []."""
    norm = jnp.linalg.norm(vector)
    return vector * jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-12))


def rotation_vector(rotation: jnp.ndarray) -> jnp.ndarray:
    """[3] axis * angle of a rotation matrix [3, 3] (angle in [0, pi]), through its quaternion: the
    half-angle form stays accurate at 0 and at pi, where the skew part of the matrix vanishes."""
    quaternion = matrix_to_quaternion(rotation)  # w >= 0
    w, vector = quaternion[0], quaternion[1:]
    sine = jnp.linalg.norm(vector)  # sin(angle / 2)
    angle = 2.0 * jnp.arctan2(sine, w)
    # angle / sin(angle / 2) -> 2 / w as the angle -> 0 (the series limit; avoids 0 / 0)
    factor = jnp.where(sine > 1e-6, angle / jnp.maximum(sine, 1e-6), 2.0 / jnp.maximum(w, 1e-6))
    return factor * vector


def pose_error(position: jnp.ndarray, rotation: jnp.ndarray, goal_position: jnp.ndarray,
               goal_quaternion: jnp.ndarray) -> jnp.ndarray:
    """[6] task-space error of the end-effector pose (position [3], rotation [3, 3]) toward a goal
    (position [3], quaternion (w, x, y, z) [4]), base frame, in the Jacobian's row order:
    (p_goal - p, the rotation vector r with R_goal = exp(r) R).

    |error[:3]| is the reach metrics' position error and |error[3:]| their orientation error (the
    geodesic angle of R_goal^T R), so the controller drives exactly what the benchmark measures.
    """
    goal_rotation = quaternion_to_matrix(goal_quaternion)
    return jnp.concatenate([goal_position - position, rotation_vector(goal_rotation @ rotation.T)])


def damped_least_squares(jacobian: jnp.ndarray, twist: jnp.ndarray, damping) -> jnp.ndarray:
    """[dof] joint velocity J^T (J J^T + damping^2 I)^-1 twist for J [6, dof], twist [6].

    The minimiser of |J qd - twist|^2 + damping^2 |qd|^2: near a singularity it gives up accuracy
    along the lost direction instead of commanding huge joint speeds (damping 0: the pseudo-inverse
    solution of a full-row-rank J).
    """
    rows = jacobian.shape[0]
    gram = jacobian @ jacobian.T + jnp.square(damping) * jnp.eye(rows, dtype=jacobian.dtype)
    return jacobian.T @ jnp.linalg.solve(gram, twist)


def null_space_projector(jacobian: jnp.ndarray, damping) -> jnp.ndarray:
    """[dof, dof] I - J+ J with the damped pseudo-inverse J+ = V diag(s / (s^2 + damping^2)) U^T.

    Built from the SVD of J [6, dof] (not from (J J^T + damping^2 I)^-1): with a small damping
    that matrix is too ill-conditioned for float32. J (I - J+ J) = U diag(s damping^2 / (s^2 +
    damping^2)) V^T, at most damping / 2 in norm: a null-space velocity moves the end effector only
    that much (exactly not at all with damping 0 and J of full rank).
    """
    dof = jacobian.shape[1]
    _, singular, vt = jnp.linalg.svd(jacobian, full_matrices=True)  # singular [min(6, dof)], vt [dof, dof]
    share = jnp.square(singular) / (jnp.square(singular) + jnp.square(damping) + 1e-30)
    share = jnp.concatenate([share, jnp.zeros(dof - share.shape[0], share.dtype)])
    return jnp.eye(dof, dtype=jacobian.dtype) - (vt.T * share) @ vt


def limit_repulsion(q: jnp.ndarray, lower: jnp.ndarray, upper: jnp.ndarray, margin: float) -> jnp.ndarray:
    """[dof] the negative gradient of 1/2 sum max(0, m - distance to a limit)^2 with m = margin x
    the joint's range [rad]: zero in the middle of the range, pointing away from a limit within m
    of it (growing linearly to m at the limit). Joints without finite limits get 0."""
    finite = jnp.isfinite(lower) & jnp.isfinite(upper)
    span = jnp.where(finite, upper - lower, 1.0)
    band = margin * span
    below = jnp.maximum(0.0, band - (q - jnp.where(finite, lower, q)))
    above = jnp.maximum(0.0, band - (jnp.where(finite, upper, q) - q))
    return jnp.where(finite, below - above, 0.0)


def scale_into_box(vector: jnp.ndarray, lower: jnp.ndarray, upper: jnp.ndarray) -> jnp.ndarray:
    """`vector` [n] times the largest s in [0, 1] with lower <= s vector <= upper (bounds [n], lower
    <= 0 <= upper): one factor for all components, so the direction is kept (clipping each
    component would turn it). The component that binds ends exactly on its bound."""
    up = jnp.where(vector > 0, upper / jnp.where(vector > 0, vector, 1.0), jnp.inf)
    down = jnp.where(vector < 0, lower / jnp.where(vector < 0, vector, -1.0), jnp.inf)
    return vector * jnp.clip(jnp.minimum(up, down).min(), 0.0, 1.0)


def position_limit_box(q: jnp.ndarray, lower: jnp.ndarray, upper: jnp.ndarray, acceleration_limits: jnp.ndarray,
                       dt: float) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(lowest, highest) joint velocity [dof] at q from which each joint still stops before its
    position limits, braking at its acceleration limit a in steps of dt: v with v dt + v^2 / (2 a)
    = d, the distance to the limit (the first term: the step that runs at v before braking
    starts). Both contain 0, also at or past a limit (no velocity further out)."""
    def brake_speed(distance):
        distance = jnp.maximum(distance, 0.0)
        return acceleration_limits * (jnp.sqrt(dt * dt + 2.0 * distance / acceleration_limits) - dt)

    finite_upper = jnp.where(jnp.isfinite(upper), upper - q, jnp.inf)
    finite_lower = jnp.where(jnp.isfinite(lower), q - lower, jnp.inf)
    return -brake_speed(finite_lower), brake_speed(finite_upper)


def limited_velocity(velocity: jnp.ndarray, target: jnp.ndarray, position_box: tuple[jnp.ndarray, jnp.ndarray],
                     velocity_limits: jnp.ndarray, max_change: jnp.ndarray) -> jnp.ndarray:
    """The next joint velocity [dof] toward `target` [dof] from `velocity` [dof] within the limits:

    1. the target clipped per joint into `position_box` (`position_limit_box`): a joint at its
       position limit stops there while the others go on (with one factor for all joints, 10 of
       the 32 global goals of seed 0 ended with the whole arm stopped against a joint limit);
    2. the target scaled into +-velocity_limits by one factor for all joints (direction kept);
    3. the change from `velocity` scaled so no joint changes by more than its `max_change`
       (acceleration limit x control_dt), one factor for all joints (direction of the change kept);
    4. the result clipped per joint into `position_box` again: a joint that has to brake for its
       limit does so even when step 3's shared factor is small (with that box, braking needs no
       more than max_change).

    Steps 2 and 3 keep the directions; 1 and 4 act only next to a position limit.
    """
    target = jnp.clip(target, *position_box)
    target = scale_into_box(target, -velocity_limits, velocity_limits)
    change = scale_into_box(target - velocity, -max_change, max_change)
    return jnp.clip(velocity + change, *position_box)


def acceleration_limits(chain: KinematicChain, max_acceleration: float | None) -> np.ndarray:
    """[dof] the chain's acceleration limits, each capped at `max_acceleration` (None: uncapped)."""
    limits = np.asarray(chain.acceleration_limits, np.float32)
    if max_acceleration is not None:
        limits = np.minimum(limits, np.float32(max_acceleration))
    return limits


def check_reach_task(task) -> ReachTask:
    """The baselines take their goal from a ReachTask (its Goal check and log); its costs are unused."""
    if not isinstance(task, ReachTask):
        raise TypeError(f"task must be a ReachTask (the baselines reach its Goal), got {type(task).__name__}")
    return task


def check_key(key) -> jax.Array:
    if not (isinstance(key, jax.Array) and (jnp.issubdtype(key.dtype, jax.dtypes.prng_key) or key.shape == (2,))):
        raise TypeError("key must be a JAX PRNG key, e.g. jax.random.key(0)")
    return key


def make_entry_points(name: str, chain: KinematicChain, task: ReachTask, config, default_gains_object,
                      positive_gains: tuple[str, ...], raw_step: Callable) -> BaselineController:
    """The BaselineController around a controller's unchecked per-world step
    `raw_step(state, goal, gains) -> (JointState)`: init / with_gains / step with their checks,
    and the jitted mpc_step."""
    from storm_jax.controller import StepInfo, check_state, traced_inputs

    def default_gains():
        return merge_gains(default_gains_object, None, positive_gains)

    def with_gains(params: BaselineParams, gains=None) -> BaselineParams:
        """params with some gains replaced ({name: value} or a whole gains object), checked."""
        if not isinstance(params, BaselineParams):
            raise TypeError(f"params must be the BaselineParams returned by init, got {type(params).__name__}")
        if not isinstance(params.gains, type(default_gains_object)):
            raise TypeError(f"params.gains must be {type(default_gains_object).__name__}, got "
                            f"{type(params.gains).__name__} (use the params init returns)")
        current = type(default_gains_object)(**{field: np.asarray(getattr(params.gains, field)).item()
                                                for field in gain_fields(default_gains_object)})
        return params.replace(gains=merge_gains(current, gains, positive_gains))

    def init(state, task_params, key, weights=None, temperature=None) -> BaselineParams:
        """Checked params: the goal, the config's gains updated by `weights` ({gain name: value},
        so a gain sweep is a batch of worlds like the MPC's weight sweep) and the key."""
        if temperature is not None:
            raise ValueError(f"the {name} baseline has no temperature (that is the MPC's); got {temperature!r}")
        check_state(chain, state, config.state_limit_tolerance)
        goal = task.check_params(chain, task_params)
        return BaselineParams(task_params=goal, gains=merge_gains(default_gains_object, weights, positive_gains),
                              key=check_key(key))

    def mpc_step(state, params: BaselineParams):
        command = raw_step(traced_inputs(state, params, BaselineParams), params.task_params, params.gains)
        return command, params, StepInfo(level="none")

    jitted = jax.jit(mpc_step)

    def step(state, params: BaselineParams):
        """Checks the state, the goal and the gains (clear errors before tracing), then runs the jitted step."""
        state = check_state(chain, state, config.state_limit_tolerance)
        if not isinstance(params, BaselineParams):
            raise TypeError(f"params must be the BaselineParams returned by init, got {type(params).__name__}")
        params = with_gains(params.replace(task_params=task.check_params(chain, params.task_params)), None)
        return jitted(state, params)

    return BaselineController(init=init, step=step, mpc_step=jitted, with_gains=with_gains,
                              default_gains=default_gains, config=config, task=task, chain=chain, name=name)
