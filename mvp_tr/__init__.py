"""mvp_tr: real-world robot learning with masked visual pre-training, torchrl-native.

The Python API (docs/api.md), each name imported on first use (PEP 562)::

    from mvp_tr import create_encoder, EncoderTransform, make_env, compare, train_bc, evaluate, report

* ``create_encoder``, ``EncoderTransform`` — :mod:`encoders` (a visual encoder; it as a torchrl transform);
* ``make_env`` — :func:`tasks.make_env` (a task as a torchrl env);
* ``compare`` — :func:`mvp_tr.study.compare.compare` (what ``recipes.compare`` / ``mvp-compare`` runs);
* ``train_bc`` — :func:`mvp_tr.bc.train.train_bc` (BC on demos, as compare trains every policy);
* ``evaluate`` — :func:`mvp_tr.evaluate.evaluate` (the fixed-variation protocol);
* ``report`` — :func:`mvp_tr.reports.study.report` (what ``recipes.report`` / ``mvp-report`` runs).

``mvp_tr.evaluate`` is this function even though a module of that name exists: import from the module by
its dotted name (``from mvp_tr.evaluate import Trial``).

Kept deliberately light: importing ``mvp_tr`` (or a base module such as ``mvp_tr.core.keys``) pulls in
nothing of ours but :mod:`mvp_tr.core`, so every layer may use the base, and none of torch, torchrl,
mujoco or timm. It registers the tasks' gymnasium ids (:mod:`mvp_tr.core.gym_ids`: string entry points,
no task imported), so ``gymnasium.make("mvp_tr/ReachBlock-v0")`` works after ``import mvp_tr`` alone;
that imports gymnasium (with numpy), most of the import's time (docs/api.md).

Example:
    >>> import gymnasium, mvp_tr
    >>> gymnasium.spec("mvp_tr/ReachBlock-v0").max_episode_steps
    50
    >>> from mvp_tr import evaluate
    >>> evaluate.__module__
    'mvp_tr.evaluate'
"""

from mvp_tr.core.gym_ids import register_builtin_ids
from mvp_tr.core.lazy import lazy_exports

__version__ = "0.1.0"

register_builtin_ids()
__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "encoders": ("create_encoder", "EncoderTransform"),
    "tasks": ("make_env",),
    "mvp_tr.study.compare": ("compare",),
    "mvp_tr.bc.train": ("train_bc",),
    "mvp_tr.evaluate": ("evaluate",),
    "mvp_tr.reports.study": ("report",),
}, over_submodules=("evaluate",))
