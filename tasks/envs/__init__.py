"""Env adapters over :class:`tasks.sim.TaskSim`: torchrl (:class:`TaskEnv`) and gymnasium (:class:`TaskGymEnv`)."""
