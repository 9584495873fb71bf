"""Ready-made ablation runners for the notebooks: the planar reacher of the paper's Fig. 3, the Panda
reaching benchmark on the MJX plant, and small table helpers.

    from storm_jax.ablations import planar_reacher_config, run_planar
    episodes = run_planar(planar_reacher_config("halton_bspline"), seeds=0)

Importing this package imports neither matplotlib nor `mujoco.mjx` (the plotting and Panda
functions import what they need when called).
"""

from storm_jax.ablations.planar import (
    FIG3_TASK,
    STRATEGY_LABELS,
    PlanarEpisodes,
    PlanarTask,
    compare_planar_strategies,
    planar_reacher_config,
    plot_planar_episode,
    planar_summary,
    run_planar,
    sample_start_goal_pairs,
)
from storm_jax.ablations.controllers import PLANT_NAMES, compare_controllers, controller_builders, goal_set_problem
from storm_jax.ablations.panda import PandaReachingProblem, compare_panda_configs, panda_reaching_problem, without_cost
from storm_jax.ablations.tables import markdown_table, save_table

__all__ = [
    "FIG3_TASK", "PLANT_NAMES", "PandaReachingProblem", "compare_controllers", "controller_builders",
    "goal_set_problem", "PlanarEpisodes", "PlanarTask", "STRATEGY_LABELS", "compare_panda_configs",
    "compare_planar_strategies", "markdown_table", "panda_reaching_problem", "planar_reacher_config",
    "planar_summary", "plot_planar_episode", "run_planar", "sample_start_goal_pairs", "save_table", "without_cost",
]
