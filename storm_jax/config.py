"""The controller's static configuration: frozen (hashable) dataclasses, STORM's Franka defaults."""

from __future__ import annotations

import dataclasses

from storm_jax.refine import RefineConfig
from storm_jax.sampling import SamplerConfig
from storm_jax.validation import check_int, finite_in_float32

COVARIANCE_TYPES = ("scalar", "per_joint")
# What `StepInfo` holds (MPCConfig.info): "full" everything; "costs" the costs (mean, best, per
# term), the covariance and the reach check; "none" nothing (the command and the params only).
INFO_LEVELS = ("none", "costs", "full")


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Everything static about the optimiser. Changing a field means a new compile.

    What is *optimised* (the cost terms) belongs to the task (storm_jax.tasks); `beta` is only the
    default of the runtime temperature (`MPCParams.temperature`, changeable without a recompile).
    Defaults start from STORM's Franka reacher: 500 particles, horizon 30 with dt 0.02 s rising to
    0.2 s, beta 1, gamma 0.98, 5 null particles, Halton + B-spline samples, max joint acceleration
    5 rad/s^2, mean step 0.98. Where they differ, the change was measured on the Panda reacher
    (docs/decisions.md, "Measured notes moved from the controller's docstrings"):

    - fresh randomly shifted Halton samples each call (STORM draws one bank: SamplerConfig.fixed_bank)
      and orientation weight 25 (STORM 15: GoalPoseCost);
    - feedback_position 0.2, feedback_velocity 0 (STORM's real-robot loop also blends its own
      command state with the measurement): planning from the measured state compounds any velocity
      execution error of the plant;
    - brake_times (0.1, 0.3) s: particles that bring the arm to rest, so that after reaching it
      does not coast away from the goal;
    - covariance floor 0.02 with 30 % of the particles at a tenth of the noise (noise_scales): the
      large noise moves the arm, the small noise finds the last millimetres;
    - 1 MPPI iteration + `refine=RefineConfig()`: 3 projected L-BFGS steps on the sampled mean
      through the rollout (storm_jax.refine), each step size picked from a fixed grid in one
      batched cost call, the first direction preconditioned by the integrator's structure; it
      replaced 10 L-BFGS steps with optax's zoom line search, which cost far more per step.
      `RefineConfig(steps=0)` is the sampling-only controller;
    - StopCost max_acceleration 2 rad/s^2 (it reaches sooner than 1).
    """

    num_particles: int = 500
    horizon: int = 30
    iterations: int = 1
    dt: float = 0.02  # first rollout step [s]
    max_dt: float = 0.2  # last rollout step [s]
    fixed_dt_steps: int | None = None  # steps at `dt` before the ramp; None: horizon // 2
    control_dt: float = 0.02  # period of the control loop: the command is integrated over it [s]

    beta: float = 1.0  # MPPI temperature: the default of MPCParams.temperature
    # beta in units of median(C) - min(C) over the particles (an ablation knob: it held fewer goals
    # than the absolute beta; docs/decisions.md)
    relative_temperature: bool = False
    gamma: float = 0.98  # discount per step
    step_size_mean: float = 0.98
    step_size_covariance: float = 0.7
    initial_covariance: float = 0.25  # variance of the accelerations [(rad/s^2)^2]
    covariance_type: str = "per_joint"
    adapt_covariance: bool = True
    covariance_floor: float = 0.02  # kappa

    num_null_particles: int = 5  # zero-acceleration particles
    # One particle per time T [s]: decelerate from the measured velocity to rest in T, then stay.
    brake_times: tuple[float, ...] = (0.1, 0.3)
    include_mean_particle: bool = True  # the current mean as one particle
    max_acceleration: float | None = 5.0  # clamp on sampled accelerations (and the chain's limits)
    shift_steps: int = 1
    shift_fill: str = "repeat"  # or "zero"
    # "index": drop the first shift_steps rows (STORM); "time": resample the plan in time
    # (policy.time_shift_matrix). The time shift keeps the plan's tail where it was planned but
    # reached the goals later (docs/decisions.md), so the index shift stays.
    shift_mode: str = "index"
    command_from: str = "mean"  # or "best": the first action of the lowest-cost particle
    num_top_paths: int = 5  # end-effector paths of the best particles in `info`
    # How much of StepInfo a step computes (static): "full" (every field), "costs" (total, best and
    # per-term costs, covariance, goal_beyond_reach: one extra rollout, of the mean) or "none" (no
    # diagnostics: every StepInfo field is None, nothing is re-rolled). The command and the new
    # params do not depend on it.
    info: str = "full"

    sampler: SamplerConfig = SamplerConfig()
    # gradient steps on the sampled mean after the MPPI iterations (storm_jax.refine); steps=0: off
    refine: RefineConfig = RefineConfig()
    state_limit_tolerance: float = 0.02  # how far [rad or m] a measured state may lie past its limits
    # Particles split between noise scales: ((scale, fraction), ...) multiplies the policy's standard
    # deviation for that fraction of the sampled particles; () = all at scale 1.
    noise_scales: tuple[tuple[float, float], ...] = ((1.0, 0.7), (0.1, 0.3))
    # The start state of each step is last_command + feedback * (measured - last_command), per
    # position and velocity: 1 plans from the measurement, 0 from the last command (open loop).
    feedback_position: float = 0.2
    feedback_velocity: float = 0.0
    # Integral action (off at 0): each step moves an estimate of the plant's steady position
    # offset (last command - measurement: a joint controller sagging under an unmodelled payload or
    # a wrong actuator gain) toward the newest residual by this fraction, and sends the planned
    # positions plus that estimate, so the plant settles where the plan is. The estimate moves at
    # most offset_rate rad/s per joint and stays within +-offset_limit rad (anti-windup). It learns
    # only near rest: a joint commanded at offset_speed rad/s or faster leaves its estimate alone
    # (the gain falls linearly from offset_gain at rest to 0 there), so the lag of a moving arm, a
    # late or a repeated report does not wind it up.
    offset_gain: float = 0.0
    offset_rate: float = 0.1
    offset_limit: float = 0.1
    offset_speed: float = 0.1

    def __post_init__(self):
        for name, minimum in (("horizon", 1), ("iterations", 1), ("num_null_particles", 0), ("shift_steps", 0),
                              ("num_top_paths", 0)):
            check_int(f"MPCConfig.{name}", getattr(self, name), minimum)
        object.__setattr__(self, "noise_scales", tuple((float(a), float(b)) for a, b in self.noise_scales))
        if self.noise_scales and (not all(a > 0 and b > 0 for a, b in self.noise_scales)
                                  or abs(sum(b for _, b in self.noise_scales) - 1.0) > 1e-6):
            raise ValueError(f"MPCConfig.noise_scales must be ((scale > 0, fraction > 0), ...) with fractions "
                             f"summing to 1, got {self.noise_scales!r}")
        object.__setattr__(self, "brake_times", tuple(float(t) for t in self.brake_times))
        if not all(t > 0 and t == t for t in self.brake_times):
            raise ValueError(f"MPCConfig.brake_times must be durations > 0 [s], got {self.brake_times!r}")
        reserved = self.num_null_particles + int(self.include_mean_particle) + len(self.brake_times)
        try:  # the real minimum: the reserved particles plus one sampled one
            check_int("MPCConfig.num_particles", self.num_particles, reserved + 1)
        except ValueError as error:
            raise ValueError(f"{error}: {reserved} are null, mean and brake particles (num_null_particles "
                             f"{self.num_null_particles}, include_mean_particle {self.include_mean_particle}, "
                             f"brake_times {self.brake_times}) and at least one must be sampled") from None
        if self.num_top_paths > self.num_particles:
            raise ValueError("num_top_paths cannot exceed num_particles")
        if self.shift_steps >= self.horizon:
            raise ValueError(f"MPCConfig.horizon must be > shift_steps ({self.shift_steps}; the warm start moves the "
                             f"plan on by that many steps per call), got horizon {self.horizon}")
        for name in ("dt", "max_dt", "control_dt", "beta", "initial_covariance", "covariance_floor"):
            if not (getattr(self, name) > 0 and finite_in_float32(getattr(self, name))):
                raise ValueError(f"MPCConfig.{name} must be finite and > 0, got {getattr(self, name)!r}")
        if not (self.state_limit_tolerance >= 0 and finite_in_float32(self.state_limit_tolerance)):
            raise ValueError(f"MPCConfig.state_limit_tolerance must be finite and >= 0, got {self.state_limit_tolerance!r}")
        if self.max_dt < self.dt:
            raise ValueError(f"max_dt ({self.max_dt}) must be >= dt ({self.dt})")
        for name in ("offset_rate", "offset_limit", "offset_speed"):
            if not (getattr(self, name) > 0 and finite_in_float32(getattr(self, name))):
                raise ValueError(f"MPCConfig.{name} must be finite and > 0, got {getattr(self, name)!r}")
        for name in ("gamma", "step_size_mean", "step_size_covariance", "feedback_position", "feedback_velocity",
                     "offset_gain"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"MPCConfig.{name} must be in [0, 1], got {getattr(self, name)!r}")
        if self.covariance_type not in COVARIANCE_TYPES:
            raise ValueError(f"covariance_type must be one of {COVARIANCE_TYPES}, got {self.covariance_type!r}")
        if self.shift_fill not in ("repeat", "zero"):
            raise ValueError(f"shift_fill must be 'repeat' or 'zero', got {self.shift_fill!r}")
        if self.shift_mode not in ("index", "time"):
            raise ValueError(f"shift_mode must be 'index' or 'time', got {self.shift_mode!r}")
        if self.info not in INFO_LEVELS:
            raise ValueError(f"MPCConfig.info must be one of {INFO_LEVELS} (how much of StepInfo a step computes), "
                             f"got {self.info!r}")
        if self.command_from not in ("mean", "best"):
            raise ValueError(f"command_from must be 'mean' or 'best', got {self.command_from!r}")
        if self.max_acceleration is not None and not (self.max_acceleration > 0 and finite_in_float32(self.max_acceleration)):
            raise ValueError(f"max_acceleration must be finite and > 0, or None, got {self.max_acceleration!r}")
        if not isinstance(self.refine, RefineConfig):
            raise TypeError(f"MPCConfig.refine must be a RefineConfig, got {type(self.refine).__name__}")
        if not isinstance(self.sampler, SamplerConfig):
            raise TypeError(f"MPCConfig.sampler must be a SamplerConfig, got {type(self.sampler).__name__}")

    def particle_noise_scales(self):
        """[num_sampled_particles] the noise scale of each sampled particle (numpy float32)."""
        import numpy as np

        n = self.num_sampled_particles
        if not self.noise_scales:
            return np.ones(n, np.float32)
        counts = [int(round(fraction * n)) for _, fraction in self.noise_scales]
        counts[-1] = n - sum(counts[:-1])
        return np.concatenate([np.full(c, scale, np.float32) for (scale, _), c in zip(self.noise_scales, counts)])

    @property
    def num_sampled_particles(self) -> int:
        return self.num_particles - self.num_null_particles - int(self.include_mean_particle) - len(self.brake_times)

    def replace(self, **changes) -> "MPCConfig":
        return dataclasses.replace(self, **changes)
