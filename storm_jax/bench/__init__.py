"""Benchmark helpers: what experiments and ablations share above the controller and the plants.

`storm_jax.bench.goals`: reaching goals by construction, and the named, collision-free goal sets
(their collision check runs the MuJoCo scene of `storm_jax.sim.checks`, imported when a set is
drawn). This layer may import the controller, the plants and the tasks; nothing below it imports
this package (tests/test_imports.py).
"""
