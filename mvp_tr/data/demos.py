"""Where a task's demonstrations live, and collecting them with the task's scripted expert.

``demo_dir`` is the one place the path is computed, so ``recipes.collect`` and
``recipes.compare`` find the same dataset for the same (task, cameras, image size, seed).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from mvp_tr.core.errors import UserError
from mvp_tr.core.paths import cache_dir

from .episodes import ATTEMPT_SEEDS, EpisodeDataset, check_demos, collect_demos

__all__ = ["demo_dir", "collect_task_demos", "task_settings"]


def _cameras(cameras) -> list[str]:
    if isinstance(cameras, str):
        cameras = [cameras]
    try:
        cams = list(cameras)
    except TypeError:
        cams = None
    if not cams or not all(isinstance(c, str) and c for c in cams):
        raise ValueError(f"cameras must be a non-empty list of camera names, got {cameras!r}: pass e.g. cameras=[wrist]")
    return sorted(set(cams))


def env_options(env_cfg: Mapping | None, task: str | None = None) -> dict:
    """The ``tasks.make_env`` options of ``env_cfg`` that change the env: ``None`` values and values
    equal to their default dropped, sorted by name. The defaults are the task's config class's
    (``tasks.config_class(task)``: the hand's differ from the arm's), over the shared
    :class:`tasks.sim.SimConfig` ones (so ``robot="builtin"`` is dropped for any task).

    Example:
        >>> env_options({"robot": "builtin", "menagerie_path": None, "max_delta": 0.05})
        {'max_delta': 0.05}
        >>> env_options({"robot_noise": 0.1}, "reach_block"), env_options({"robot_noise": 0.1}, "allegro_reach")
        ({}, {'robot_noise': 0.1})
    """
    import dataclasses

    import tasks  # the task layer's config schema (no simulator is built)

    def defaults_of(cls) -> dict:
        return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}

    defaults = {**defaults_of(tasks.SimConfig), **defaults_of(tasks.config_class(task) if task else tasks.ArmConfig)}
    return {k: v for k, v in sorted((env_cfg or {}).items()) if v is not None and not (k in defaults and v == defaults[k])}


def _env_suffix(env_cfg: Mapping | None, task: str | None = None) -> str:
    cfg = env_options(env_cfg, task)
    if not cfg:
        return ""
    blob = json.dumps(cfg, sort_keys=True, default=str)
    return "-env" + hashlib.sha256(blob.encode()).hexdigest()[:8]


def demo_dir(task: str, cameras: Sequence[str], image_size: int, seed: int,
             data_root: str | os.PathLike | None = None, env_cfg: Mapping | None = None) -> Path:
    """Dataset folder of a task's expert demos: ``<data_root>/demos/<task>-<cams>-<size>px-seed<seed>``.

    Args:
        task: task name (``reach_block``; an external one's ``/`` becomes ``.``: ``metaworld.drawer-open``).
        cameras: camera names; order does not matter.
        image_size: frame height = width in pixels.
        seed: collection seed.
        data_root: the project's data folder (demos go to its ``demos/``, the feature cache to
            its ``features/``); default ``$MVP_TR_HOME`` or ``~/.cache/mvp_tr``.
        env_cfg: extra ``tasks.make_env`` options (``robot="menagerie"``, ``max_delta`` ...); a
            non-default set adds a short hash to the folder name so datasets never mix.

    Example:
        >>> demo_dir("reach_block", ["wrist"], 224, 0, data_root="/data").as_posix()
        '/data/demos/reach_block-wrist-224px-seed0'
        >>> demo_dir("metaworld/drawer-open", ["wrist"], 224, 0, data_root="/data").name
        'metaworld.drawer-open-wrist-224px-seed0'
    """
    parts = task.split("/") if isinstance(task, str) else []
    if not parts or len(parts) > 2 or not all(parts) or any(p in (".", "..") or "\\" in p for p in parts):
        raise ValueError(f"task must be a task name like 'reach_block' or 'metaworld/drawer-open', got {task!r}")
    if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size <= 0:
        raise ValueError(f"image_size must be a positive int (pixels), got {image_size!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an int, got {seed!r}")
    parent = Path(data_root).expanduser() / "demos" if data_root is not None else cache_dir("demos")
    folder = task.replace("/", ".")  # an external benchmark's task (metaworld/drawer-open): one folder
    return parent / f"{folder}-{'+'.join(_cameras(cameras))}-{image_size}px-seed{seed}{_env_suffix(env_cfg, task)}"


def task_settings(task: str, cameras: Sequence[str], image_size: int, max_steps: int | None = None,
                  env_cfg: Mapping | None = None) -> dict:
    """Every setting of the env the demos come from: the task's config class (``tasks.config_class``)
    filled with these options and its own defaults, as JSON-able values. Recorded in a demo
    dataset's ``meta.json`` (``task_settings``), so that demos recorded under other defaults are
    never reused in silence (:func:`collect_task_demos`).

    Example:
        >>> task_settings("allegro_flip_target", ["wrist"], 224)["marker"]
        0.008
    """
    import dataclasses

    import tasks  # the task layer's config schema (no simulator is built)

    cfg = tasks.config_class(task)(cameras=tuple(_cameras(cameras)), image_size=image_size, max_steps=max_steps,
                                   **dict(env_cfg or {}))
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def collect_task_demos(task: str, demos: int, *, cameras: Sequence[str] = ("wrist",), image_size: int = 224,
                       seed: int = 0, data_root: str | os.PathLike | None = None, max_steps: int | None = None,
                       only_success: bool = True, max_attempts: int | None = None,
                       progress: bool = True, env_cfg: Mapping | None = None,
                       num_envs: int | None = None) -> EpisodeDataset:
    """Make ``tasks.make_env(task)``, run its expert and fill :func:`demo_dir` up to ``demos`` episodes.

    Arguments are checked before the simulator is built; a dataset already holding ``demos``
    episodes is returned without building it. Episodes use random resets
    (``set_variation(None)``), never the evaluation variations.

    Args:
        task: registered task name.
        demos: number of successful episodes wanted (> 0).
        cameras, image_size: rendering of the recorded frames.
        seed: env seed; attempt ``a`` runs after ``env.set_seed(attempt_seed(seed, a))`` (``seed * 10**6 + a``).
        data_root: parent of the dataset folder (see :func:`demo_dir`).
        max_steps: episode step limit (default: the task's).
        only_success, max_attempts: as in :func:`collect_demos`.
        progress: tqdm bar.
        env_cfg: extra ``tasks.make_env`` options, e.g. ``{"robot": "menagerie",
            "menagerie_path": "/src/mujoco_menagerie"}``.
        num_envs: ``None`` or 1: one env in this process (the reference dataset); N > 1: N
            simulator worker processes (``tasks.make_env(num_envs=N, expert_actions=True)``), N
            episodes per round. The episodes then depend on N (see :func:`collect_demos`), so
            they go to their own folder, :func:`demo_dir` + ``-envs<N>``.

    Example:
        >>> ds = collect_task_demos("reach_block", 20)          # doctest: +SKIP
        >>> len(ds), ds.root.name                                 # doctest: +SKIP
        (20, 'reach_block-wrist-224px-seed0')
    """
    demos = check_demos(demos)
    cams = _cameras(cameras)
    env_cfg = env_options(env_cfg, task)
    batched = num_envs is not None and num_envs != 1
    root = demo_dir(task, cams, image_size, seed, data_root, env_cfg)
    if batched:  # its episodes depend on N: never mixed with the reference (serial) dataset
        root = root.with_name(f"{root.name}-envs{num_envs}")
    meta = {"task": task, "cameras": cams, "image_size": image_size, "source": "scripted expert"}
    if env_cfg:
        meta["env_cfg"] = {k: str(v) for k, v in env_cfg.items()}
    settings = task_settings(task, cams, image_size, max_steps, env_cfg)
    if (root / "meta.json").exists():
        try:
            ds = EpisodeDataset(root)
        except ValueError:
            ds = None
        stored = ds.meta.get("task_settings") if ds is not None else None
        if stored is not None and stored != settings:  # a dataset from before task_settings has none: not checked
            diff = ", ".join(f"{k}={stored.get(k)!r} there, {settings.get(k)!r} now"
                             for k in sorted(set(stored) | set(settings)) if stored.get(k) != settings.get(k))
            raise UserError(f"{root} holds demos of {task} recorded with other settings ({diff}): the task's defaults "
                            "changed since; delete the folder to record them again, or pass data_root=<another folder>")
        want = {**meta, "only_success": only_success, "seed": seed}
        if seed:  # seed 0's attempt seeds are the same in both schemes; others were shared with seed +- 1
            want["attempt_seeds"] = ATTEMPT_SEEDS
        if max_steps is not None:
            want["max_steps"] = max_steps
        if ds is not None and len(ds) >= demos and all(ds.meta.get(k) == v for k, v in want.items()):
            return EpisodeDataset(root, num_episodes=demos, verify=False)
    import tasks  # the task layer, reached through its registry only

    env = tasks.make_env(task, cameras=tuple(cams), image_size=image_size, max_steps=max_steps, seed=seed,
                         num_envs=num_envs if batched else None, expert_actions=batched, **env_cfg)
    try:
        env.set_variation(None)
        if batched:  # a ParallelEnv dispatches attributes to its workers: the step limit comes from the task
            from tasks.envs.expert_actions import copy_expert_action as policy

            max_steps = max_steps or tasks.task_class(task).default_max_steps
        else:
            policy = tasks.expert(task)(env)
        return collect_demos(env, policy, root, demos, max_steps=max_steps, only_success=only_success,
                             progress=progress, max_attempts=max_attempts, seed=seed,
                             meta={**meta, "task_settings": settings})
    finally:
        env.close()
