"""Env adapters over a task core: torchrl (:class:`TaskEnv`) and gymnasium (:class:`TaskGymEnv`), and
external-benchmark cores with the same surface (:mod:`tasks.envs.metaworld`, :mod:`tasks.envs.from_gymnasium`)."""
