"""Robot models: kinematic chains from URDF files, kinematics, collision spheres."""
