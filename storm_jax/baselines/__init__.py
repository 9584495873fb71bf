"""Operational-space baselines for the MPC, run through the same closed loop and plants.

    rr = make_resolved_rate(robot, ResolvedRateConfig())     # DLS velocity control + null-space posture / limits
    osc = make_osc(robot, storm_jax.sim.mass_matrix_function(plant), OSCConfig())   # torque-level OSC, M(q) of the MJX plant
    loop = storm_jax.sim.make_closed_loop(rr, plant, LoopConfig(num_steps=200))

Both take a ReachTask's Goal, carry their gains as data (`BaselineParams.gains`: no recompile when
the goal or the gains change) and return StepInfo(level="none"). Importing this package imports
neither MuJoCo nor MJX: the OSC is handed its mass matrix by the plant layer.
"""

from storm_jax.baselines.common import (
    BaselineController,
    BaselineParams,
    damped_least_squares,
    limited_velocity,
    null_space_projector,
    pose_error,
    scale_into_box,
)
from storm_jax.baselines.osc import OSCConfig, OSCGains, make_osc, osc_torque
from storm_jax.baselines.resolved_rate import (ResolvedRateConfig, ResolvedRateGains, make_resolved_rate,
                                               resolved_rate_velocity)

__all__ = [
    "BaselineController", "BaselineParams", "OSCConfig", "OSCGains", "ResolvedRateConfig", "ResolvedRateGains",
    "damped_least_squares", "limited_velocity", "make_osc", "make_resolved_rate",
    "null_space_projector", "osc_torque", "pose_error", "resolved_rate_velocity", "scale_into_box",
]
