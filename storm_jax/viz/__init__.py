"""Visualisation at the edges (rerun recordings). Not imported by `import storm_jax`."""
