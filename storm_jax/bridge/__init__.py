"""Bridges from the controller to real robots (floor 4, beside the plants).

    from storm_jax.bridge import BridgeConfig, FrankaBridge   # pip install 'storm_jax[franka]'

`FrankaBridge` runs the controller in its own thread at a fixed rate against a Franka arm (or the
franky-sim server) through franky; `storm_jax.bridge.plant.FrankaPlant` is the same arm behind the
`Plant` interface (it needs the [sim] extra for that interface). Importing this package imports
neither franky nor MuJoCo: the first connection imports franky.
"""

from storm_jax.bridge.franka import (
    BridgeConfig,
    BridgeError,
    FrankaBridge,
    JointLimits,
    LatencyLog,
    LimitViolation,
    arm_limits,
    check_reachable,
    connect_arm,
    within_arm_limits,
)

__all__ = ["BridgeConfig", "BridgeError", "FrankaBridge", "JointLimits", "LatencyLog", "LimitViolation",
           "arm_limits", "check_reachable", "connect_arm", "within_arm_limits"]
