"""The simulation core: :class:`TaskSim` (MuJoCo + numpy, no torch), rendering, grasp helpers.

``tasks.make_sim(name)`` builds a registered task's core; the env adapters in :mod:`tasks.envs`
wrap it for torchrl and gymnasium.
"""

from tasks.sim.core import (PARKED_GROUP, SimConfig, SimTask, TaskConfig, TaskSim, ViewConfig,  # noqa: F401
                            check_variation, grid_point, val_point)

__all__ = ["SimTask", "TaskSim", "ViewConfig", "SimConfig", "TaskConfig", "check_variation", "grid_point", "val_point", "PARKED_GROUP"]
