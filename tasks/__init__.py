"""Simulated xArm7 tasks: a registry, torchrl envs, gymnasium ids and scripted experts.

Each task is one file in this package that registers itself with :func:`register_task`; every
registered task is also a gymnasium id ``mvp_tr/<CamelName>-v0``.

Example:
    >>> from tasks import list_tasks, make_env, expert
    >>> "reach_block" in list_tasks()
    True
    >>> env = make_env("reach_block", cameras=("wrist",), seed=0)
    >>> env.set_variation(3)
    >>> td = env.rollout(50, policy=expert("reach_block")(env))
"""

from __future__ import annotations

import mvp_tr.core  # noqa: F401  (first: the project's MUJOCO_GL default, before mujoco loads)
from mvp_tr.core.gym_ids import BUILTIN_TASKS, register_gym_id
from tasks.sim import SimConfig, TaskCore, ArmConfig, ArmTask
from tasks.sim.random_scene import SCENE_VERSION as RANDOM_SCENE_VERSION

__all__ = ["register_task", "list_tasks", "task_class", "make_env", "make_sim", "expert", "gym_id", "ArmTask",
           "TaskCore", "SimConfig", "ArmConfig", "config_class", "random_scene_renderer", "RANDOM_SCENE_VERSION"]

_TASKS: dict[str, type[TaskCore]] = {}
_GYM_IDS: dict[str, str] = {}
# external benchmarks, resolved lazily by name prefix ("metaworld/drawer-open"): the adapter module's
# task_class(name) builds the class (and says which extra to install when the benchmark is missing)
_EXTERNAL = {"metaworld": "tasks.envs.metaworld"}


def register_task(name: str, *, gym_id: str | None = None):
    """Class decorator registering a :class:`tasks.sim.TaskCore` subclass (an xArm7 :class:`ArmTask`,
    an Allegro :class:`tasks.sim.hand.HandTask` ...) under ``name``.

    Args:
        name: registry name (snake_case), e.g. ``"reach_block"``.
        gym_id: gymnasium id; default ``mvp_tr/<CamelName>-v0``. It is registered with the class's
            ``default_max_steps`` as ``max_episode_steps`` (:func:`mvp_tr.core.gym_ids.register_gym_id`;
            the built-in tasks' ids exist from ``import mvp_tr`` on, with the limits listed there).

    Example:
        >>> @register_task("my_task")          # doctest: +SKIP
        ... class MyTask(ArmTask): ...
    """

    def deco(cls: type[TaskCore]) -> type[TaskCore]:
        if not (isinstance(cls, type) and issubclass(cls, TaskCore)):
            raise TypeError(f"register_task({name!r}) decorates a tasks.sim.TaskCore subclass, got {cls!r}")
        if name in _TASKS and _TASKS[name] is not cls:
            raise ValueError(f"task {name!r} is already registered by {_TASKS[name].__module__}")
        cls.name = name
        _TASKS[name] = cls
        _GYM_IDS[name] = register_gym_id(name, gym_id=gym_id, max_episode_steps=cls.default_max_steps)
        return cls

    return deco


def list_tasks() -> list[str]:
    """Names of all registered tasks, sorted.

    Example:
        >>> "reach_block" in list_tasks() and list_tasks() == sorted(list_tasks())
        True
    """
    return sorted(_TASKS)


def task_class(name: str) -> type[TaskCore]:
    """The registered :class:`tasks.sim.TaskCore` subclass of ``name`` (its class attributes without building it).

    Example:
        >>> task_class("pick_sink").controller_hidden
        (512, 256, 128)
    """
    if isinstance(name, str) and "/" in name and name.partition("/")[0] in _EXTERNAL:
        import importlib

        return importlib.import_module(_EXTERNAL[name.partition("/")[0]]).task_class(name)
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; available tasks: {list_tasks()} "
                         f"(and {', '.join(p + '/<name>' for p in _EXTERNAL)}: docs/external.md)")
    return _TASKS[name]


def config_class(name: str) -> type[SimConfig]:
    """The config dataclass of a task's embodiment (:class:`tasks.sim.ArmConfig` for the xArm7
    tasks, :class:`tasks.sim.hand.HandConfig` for the hand): what ``make_env(name, **cfg)`` accepts.

    Example:
        >>> config_class("reach_block").__name__
        'ArmConfig'
    """
    return task_class(name).config_class


def gym_id(name: str) -> str:
    """Gymnasium id of a task, e.g. ``gym_id("reach_block") == "mvp_tr/ReachBlock-v0"``."""
    cls = task_class(name)
    return _GYM_IDS.get(name) or cls.gym_id  # external tasks carry their own id


def make_sim(name: str, *, seed: int | None = None, **cfg) -> TaskCore:
    """The bare MuJoCo/numpy task (no torch), shared by the torchrl and gymnasium adapters.

    Args:
        name: task name from :func:`list_tasks`.
        seed: seed of the random resets.
        **cfg: fields of the task's config class (:func:`config_class`; :class:`tasks.sim.ArmConfig`
            for the xArm7 tasks: cameras, image_size, max_steps, max_delta, ...).

    Example:
        >>> core = make_sim("reach_block", cameras=("table",), image_size=64)
        >>> core.reset()["image"]["table"].shape
        (64, 64, 3)
    """
    cls = task_class(name)
    return cls(cls.config_class.from_kwargs(name, **cfg), seed=seed)


def make_env(name: str, *, num_envs: int | None = None, cameras=("wrist",), image_size: int = 224,
             max_steps: int | None = None, seed: int | None = None, render_quality: str = "fast", device="cpu",
             expert_actions: bool = False, **cfg):
    """Build a task as a torchrl env: one :class:`tasks.envs.torchrl_env.TaskEnv` (batch size ``[]``),
    or ``num_envs`` copies in spawned worker processes (torchrl's ``ParallelEnv``, batch size
    ``[num_envs]``; scripts that use it need an ``if __name__ == "__main__":`` guard).

    Args:
        name: task name from :func:`list_tasks`.
        num_envs: ``None`` for one env in this process; N >= 1 for N worker processes.
        cameras: cameras to render, any of ``("wrist", "table")``.
        image_size: square image side (pixels).
        max_steps: episode step limit (``None``: the task's default, 50 for reach_block).
        seed: seed for random resets (``env.set_seed``; the workers of a ParallelEnv get distinct seeds
            derived from it, torchrl's seed chain).
        render_quality: ``"fast"`` (no shadows/multisampling/reflections/skybox) or ``"high"``.
        device: torch device of the output tensors.
        expert_actions: also emit the scripted expert's next action as ``"expert_action"``
            (:class:`tasks.envs.expert_actions.ExpertActions`, computed where the simulator runs, so
            it works in ParallelEnv workers); the policy is then ``copy_expert_action``.
        **cfg: further :class:`tasks.sim.ArmConfig` fields: ``max_delta`` (0.1 rad/step),
            ``gripper_max_delta`` (0.25/step), ``joint_margin`` (0.05 rad), ``joint_table`` ("X4"),
            ``control_dt`` (0.2 s), ``timestep`` (0.004 s), ``robot_noise`` (0.1 rad).

    Example:
        >>> env = make_env("reach_block", cameras=("wrist", "table"), image_size=128, seed=0)
        >>> env.reset()["observation", "image", "table"].shape
        torch.Size([128, 128, 3])
    """
    kwargs = dict(cameras=tuple(cameras), image_size=image_size, max_steps=max_steps, render_quality=render_quality,
                  device=device, expert_actions=bool(expert_actions), **cfg)
    if num_envs is not None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} must be None or a positive int")
        import functools

        from torchrl.envs import ParallelEnv

        # config errors here, not in a worker: the options are validated without building a simulator
        task_class(name)
        config_class(name).from_kwargs(name, **{k: v for k, v in kwargs.items() if k not in ("device", "expert_actions")})
        from mvp_tr.core.runtime import start_workers

        env = start_workers(ParallelEnv(num_envs, functools.partial(_make_single_env, name, **kwargs),
                                        mp_start_method="spawn"))
    else:
        env = _make_single_env(name, **kwargs)
    if seed is not None:
        env.set_seed(seed)
    return env


def _make_single_env(name: str, *, device="cpu", expert_actions: bool = False, **cfg):
    """One :class:`TaskEnv` (module level, so spawned ParallelEnv workers can pickle it)."""
    from tasks.envs.torchrl_env import TaskEnv

    env = TaskEnv(make_sim(name, **cfg), device=device)
    if expert_actions:
        from torchrl.envs import TransformedEnv

        from tasks.envs.expert_actions import ExpertActions

        env = TransformedEnv(env, ExpertActions(expert(name)))
    return env


def random_scene_renderer(size: int = 112, seed: int = 0):
    """A :class:`tasks.sim.random_scene.RandomSceneRenderer`: random table-top scenes around the
    project's xArm7, ``frame(i) -> uint8 [size, size, 3]`` (the sim MAE's pre-training frames);
    frames of a seed change only with :data:`RANDOM_SCENE_VERSION`."""
    from tasks.sim.random_scene import RandomSceneRenderer

    return RandomSceneRenderer(size=size, seed=seed)


def expert(name: str) -> type:
    """The scripted expert class of a task; ``expert(name)(env)`` is a policy ``TensorDict -> TensorDict``.

    Args:
        name: task name from :func:`list_tasks`.

    Example:
        >>> env = make_env("reach_block", seed=0)
        >>> policy = expert("reach_block")(env)
        >>> td = env.rollout(50, policy=policy)
    """
    cls = task_class(name)
    if cls.expert_class is None:
        raise ValueError(f"task {name!r} has no scripted expert")
    return cls.expert_class


def _import_tasks() -> None:
    """Each task file registers itself on import; a new task is one file plus its name and step limit
    in :data:`mvp_tr.core.gym_ids.BUILTIN_TASKS` (its gymnasium id exists from ``import mvp_tr`` on)."""
    import importlib

    for module in BUILTIN_TASKS:
        importlib.import_module(f"tasks.{module}")


_import_tasks()
