"""Tasks: cost terms + the per-call parameter pytree they read + its check + what is logged and measured.

    from storm_jax.tasks import ReachTask, make_goal
    controller = make_mpc(robot, MPCConfig(), task=ReachTask())

`Task` (base.py) is the interface; `ReachTask` (reach.py) reaches a `Goal` pose, optionally among
obstacles (its collision costs read the controller's world model, `MPCParams.world`, not the
goal). Composed parameters hold a Goal beside their own fields (tray.py: `TrayParams.goal`). A new
task is a new module.
`metrics.py`: the reach / hold / settle metrics of closed-loop episodes (`ReachTask.metrics`).
"""

from storm_jax.tasks.base import Task
from storm_jax.tasks.reach import Goal, ReachTask, check_goal, ik_posture, ik_postures, make_goal, reach_costs

__all__ = ["Goal", "ReachTask", "Task", "check_goal", "ik_posture", "ik_postures", "make_goal", "reach_costs"]
