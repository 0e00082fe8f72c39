"""The simulation core: :class:`ArmTask` (MuJoCo + numpy, no torch), rendering, grasp helpers.

``tasks.make_sim(name)`` builds a registered task's core; the env adapters in :mod:`tasks.envs`
wrap it for torchrl and gymnasium.
"""

from tasks.sim.arm import ArmTask
from tasks.sim.config import SimConfig, ArmConfig, ViewConfig
from tasks.sim.core import PARKED_GROUP, TaskCore, check_variation, grid_point, val_point

__all__ = ["TaskCore", "ArmTask", "ViewConfig", "SimConfig", "ArmConfig", "check_variation", "grid_point", "val_point", "PARKED_GROUP"]
