"""The gymnasium ids of the project's tasks, registered without importing a task.

``import mvp_tr`` (hence ``import tasks``, which imports :mod:`mvp_tr.core` first) calls
:func:`register_builtin_ids`; :func:`tasks.register_task` registers each task through
:func:`register_gym_id` too, which checks that a task's id, entry point and step limit are the ones
registered here. gymnasium 1.4 has no plugin entry points, so the ids exist once something has
imported ``mvp_tr``. Every entry point is the string :data:`ENTRY_POINT`: registering imports
gymnasium (0.25 s on a shared 2-core machine, 0.2 s of it numpy) and nothing of ours; ``gymnasium.make``
imports the task.

Each id carries the task's step limit as ``max_episode_steps`` (gymnasium's ``TimeLimit``), the same
limit at which the task itself truncates. To change it, give both:
``gymnasium.make(id, max_steps=80, max_episode_steps=80)``.
"""

from __future__ import annotations

__all__ = ["ENTRY_POINT", "BUILTIN_TASKS", "default_gym_id", "register_gym_id", "register_builtin_ids"]

#: what every task's gymnasium id makes: ``tasks.envs.as_gymnasium.TaskGymEnv(task=name, **kwargs)``
ENTRY_POINT = "tasks.envs.as_gymnasium:TaskGymEnv"

#: the tasks of the ``tasks`` package, in its import order: name (also its module, ``tasks.<name>``) ->
#: episode step limit (the task class's ``default_max_steps``; ``tasks.register_task`` refuses a
#: mismatch). A new task is one file in ``tasks/`` plus its line here.
BUILTIN_TASKS = {"reach_block": 50, "close_fridge": 60, "pick_cube": 60, "push_cube": 60, "pick_fruit": 60,
                 "pick_sink": 60, "allegro_reach": 50, "allegro_flip": 50,
                 "allegro_reach_wide": 50, "allegro_flip_wide": 50, "close_fridge_wide": 60,
                 "allegro_flip_target": 50}


def default_gym_id(name: str) -> str:
    """The gymnasium id of a task: ``mvp_tr/<CamelName>-v0``.

    Example:
        >>> default_gym_id("reach_block")
        'mvp_tr/ReachBlock-v0'
    """
    return f"mvp_tr/{''.join(part.capitalize() for part in name.split('_'))}-v0"


def register_gym_id(name: str, *, max_episode_steps: int, gym_id: str | None = None) -> str:
    """Register task ``name`` as a gymnasium id (default :func:`default_gym_id`) whose ``TimeLimit`` is
    ``max_episode_steps``; returns the id. Registering it again with the same values is a no-op.

    Raises:
        ValueError: the id is already registered with another entry point, task or step limit.

    Example:
        >>> import gymnasium
        >>> gymnasium.spec(register_gym_id("reach_block", max_episode_steps=50)).max_episode_steps
        50
    """
    import gymnasium

    gid = gym_id or default_gym_id(name)
    want = (ENTRY_POINT, {"task": name}, max_episode_steps)
    spec = gymnasium.registry.get(gid)
    if spec is None:
        gymnasium.register(id=gid, entry_point=ENTRY_POINT, kwargs={"task": name}, max_episode_steps=max_episode_steps)
    elif (spec.entry_point, spec.kwargs, spec.max_episode_steps) != want:
        raise ValueError(f"gymnasium id {gid!r} is registered as (entry point, kwargs, max_episode_steps) = "
                         f"{(spec.entry_point, spec.kwargs, spec.max_episode_steps)}, not {want} (task {name!r}); "
                         "a built-in task's step limit is listed in mvp_tr.core.gym_ids.BUILTIN_TASKS")
    return gid


def register_builtin_ids() -> list[str]:
    """Register every task of :data:`BUILTIN_TASKS` (what ``import mvp_tr`` does); returns the ids.

    Example:
        >>> register_builtin_ids()[:2]
        ['mvp_tr/ReachBlock-v0', 'mvp_tr/CloseFridge-v0']
    """
    return [register_gym_id(name, max_episode_steps=steps) for name, steps in BUILTIN_TASKS.items()]
