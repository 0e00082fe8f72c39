"""The input checks of a compare run that need no model: counts, the env options of a task, a
config section, the evaluation sets. ``mvp_tr.study.compare`` re-exports them."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

from mvp_tr.core import keys
from mvp_tr.core.errors import UserError

__all__ = ["check_count", "check_env_inputs", "check_sections", "resolve_eval_sets"]


def check_count(name: str, value, *, low: int = 1, high: int | None = None, example: str = "") -> int:
    """``value`` as an int in ``[low, high]``, else a UserError naming the option (bools are refused).

    Example:
        >>> check_count("demos", 20)
        20
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value > high):
        rng = f"an integer in [{low}, {high}]" if high is not None else ("a positive integer" if low == 1
                                                                          else f"an integer >= {low}")
        hint = f": pass e.g. {example}" if example else ""
        raise UserError(f"{name} must be {rng}, got {value!r}{hint}")
    return value


def check_env_inputs(task: str, *, cameras, image_size: int, seed: int, max_steps: int | None = None,
                     env_cfg: Mapping | None = None) -> dict:
    """Check what a user asked of a task before any work: its name, cameras, frame size, seed, robot.

    Returns:
        The ``tasks.make_env`` options of ``env_cfg`` that change the env (``mvp_tr.data.env_options``).

    Raises:
        UserError: the first bad value, named with how to fix it.

    Example:
        >>> check_env_inputs("reach_block", cameras=["wrist"], image_size=224, seed=0, env_cfg={"robot": "builtin"})
        {}
    """
    import tasks

    from mvp_tr.data import env_options

    if not isinstance(task, str):
        raise UserError(f"unknown task {task!r}; available: {tasks.list_tasks()}")
    try:  # registered tasks, and external ones by prefix (metaworld/<name>: a clear error without the extra)
        tasks.task_class(task)
    except ValueError as e:
        raise UserError(str(e)) from None
    cams = [cameras] if isinstance(cameras, str) else list(cameras) if isinstance(cameras, Sequence) else None
    if not cams:
        raise UserError(f"cameras must be a non-empty list of camera names, got {cameras!r}: pass e.g. cameras=[wrist]")
    for cam in cams:
        if cam not in keys.CAMERAS:
            raise UserError(f"unknown camera {cam!r}; available: {list(keys.CAMERAS)}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise UserError(f"seed must be an integer, got {seed!r}")
    env = env_options(env_cfg, task)
    try:  # the task layer's config schema: pure validation of these values, no simulator is built
        tasks.config_class(task).from_kwargs(task, cameras=tuple(cams), image_size=image_size, max_steps=max_steps, **env)
    except ValueError as e:
        raise UserError(str(e)) from None
    if env.get("robot") == "menagerie":
        try:  # the robot's own Menagerie file (ufactory_xarm7 or wonik_allegro) is there
            tasks.task_class(task).menagerie_xml(env.get("menagerie_path"))
        except ValueError as e:
            raise UserError(str(e)) from None
    return env


def _check_section(section: str, cls, values: Mapping, **fixed) -> None:
    names = {f.name for f in dataclasses.fields(cls)} - set(fixed)
    unknown = sorted(set(values) - names)
    if unknown:
        raise UserError(f"{section} has unknown option(s) {unknown}; valid: {sorted(names)}")
    try:
        cls(**fixed, **values)
    except ValueError as e:  # the config's own __post_init__ checks
        raise UserError(f"{section}: {e}") from None


def check_sections(*, controller: Mapping, bc: Mapping | None = None, bc_end_to_end: Mapping | None = None,
                   augment: Mapping | None = None) -> None:
    """The ``controller`` (its sizes resolved), ``bc``, ``bc_end_to_end`` and ``augment`` sections of a
    compare config, each against its dataclass (``recipes.compare`` and ``dataset=`` alike).

    Raises:
        UserError: an unknown option or a value the dataclass refuses, named with its section.
    """
    from mvp_tr.config import BCConfig
    from mvp_tr.config import AugmentConfig
    from mvp_tr.config import ControllerConfig

    _check_section("controller", ControllerConfig, controller, feature_dim=1)
    _check_section("bc", BCConfig, bc or {})
    _check_section("bc_end_to_end", BCConfig, bc_end_to_end or {})
    _check_section("augment", AugmentConfig, augment or {})


def resolve_eval_sets(task: str, eval_sets: Mapping | None, *, env_cfg: Mapping, camera: str, image_size: int,
                      seed: int) -> dict[str, list[dict]]:
    """The held-out evaluation conditions of a compare run, checked: name -> the env options of each
    block of the protocol's variations (each block runs every model on the split's variations of the
    env built with ``env_cfg`` updated by the block; a set's success pools its blocks).

    ``None`` takes the task's own (``tasks.task_class(task).eval_sets``: allegro_reach's ``unseen``,
    three blocks over its 45 unseen objects); ``{}`` none; otherwise ``{name: options}`` or
    ``{name: [options, ...]}``, e.g. ``{"wood_cube": {"objects": "wood_cube"}}``.

    Example:
        >>> resolve_eval_sets("reach_block", None, env_cfg={}, camera="wrist", image_size=64, seed=0)
        {}
        >>> sorted(resolve_eval_sets("allegro_reach", None, env_cfg={}, camera="wrist", image_size=64, seed=0))
        ['unseen']

    Raises:
        UserError: a set that is not a mapping of env options or a non-empty list of them, or an
            option the task does not take (checked as ``make_env`` would, before any work).
    """
    import tasks

    if eval_sets is None:
        raw = {name: list(blocks) for name, blocks in tasks.task_class(task).eval_sets.items()}
    elif isinstance(eval_sets, Mapping):
        raw = dict(eval_sets)
    else:
        raise UserError(f"eval_sets must be a mapping name -> env options (e.g. {{wood_cube: {{objects: wood_cube}}}}), "
                        f"got {eval_sets!r}")
    sets = {}
    for name, blocks in raw.items():
        blocks = [blocks] if isinstance(blocks, Mapping) else blocks
        if (isinstance(blocks, (str, bytes)) or not isinstance(blocks, Sequence) or not blocks
                or not all(isinstance(b, Mapping) for b in blocks)):
            raise UserError(f"eval_sets.{name} must be env options like {{objects: unseen}} or a non-empty list of "
                            f"them, got {blocks!r}")
        sets[str(name)] = [dict(b) for b in blocks]
        for block in sets[str(name)]:
            check_env_inputs(task, cameras=[camera], image_size=image_size, seed=seed, env_cfg={**env_cfg, **block})
    return sets
