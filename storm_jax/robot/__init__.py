"""Robot models: kinematic chains from URDF files, kinematics, collision spheres, and `Robot` (the
chain plus the facts a URDF has no field for: named configurations, plant gains, sphere files)."""

from storm_jax.robot.robot import SHIPPED_ROBOTS, Robot, load_robot

__all__ = ["Robot", "SHIPPED_ROBOTS", "load_robot"]
