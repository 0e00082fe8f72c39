"""The recipes' config schemas: one dataclass per recipe, registered in Hydra's ConfigStore.

Each recipe's YAML (``recipes/conf/<recipe>.yaml``) starts its defaults list with its schema
(``defaults: [{schema: compare}, _self_]``), so OmegaConf checks the type of every key and every
override while Hydra composes the config: ``demos=abc`` (an int expected) or ``seeds=3`` (a list
expected) is one error naming the key and the type, before any work (``recipes.cli.check_overrides``).

Where a value is stated, once: a recipe's own values are its YAML's (the file is their documentation,
shown by ``--help``), the schema states the type of each key. The ``bc`` / ``bc_end_to_end``,
``controller`` and ``augment`` sections are the library's configuration (:mod:`mvp_tr.config`, plain
dataclasses that import no torch): each schema field's default is read from
:class:`~mvp_tr.config.BCConfig`, :class:`~mvp_tr.config.ControllerConfig` or
:class:`~mvp_tr.config.AugmentConfig` (:func:`library_section`), and a YAML names only where its recipe
departs from them (compare's ``bc_end_to_end``: 40 epochs, 4 of warm-up, batch 64 on a CPU; the seeds
from ``seed``). ``tests/recipes/test_schema.py`` checks that no YAML restates a library default.

The compare config's sections (the base of every study recipe):

* ``bc``, ``bc_end_to_end``: :class:`BC` -> :class:`mvp_tr.config.BCConfig` (:meth:`BC.build`)
* ``controller``: :class:`Controller` -> :class:`mvp_tr.config.ControllerConfig` (:meth:`Controller.build`)
* ``augment``: :class:`Augment` -> :class:`mvp_tr.config.AugmentConfig` (:meth:`Augment.build`)
* the evaluation: the top-level ``split``, ``variations``, ``eval_sets``, ``eval_envs`` and
  ``offline`` (:class:`Offline`, the evaluation of a recorded ``dataset=``).

Python use: ``OmegaConf.to_object(cfg)`` of a composed config is a :class:`Compare` (or a study's
subclass); ``Compare.bc.build()`` is the run's :class:`~mvp_tr.config.BCConfig`.
"""

from __future__ import annotations

import copy
import dataclasses
import typing
from dataclasses import dataclass, field, fields
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf, open_dict

from mvp_tr.config import AugmentConfig, BCConfig, ControllerConfig

__all__ = ["BC", "Controller", "Augment", "Offline", "Ray", "Logger", "Compare", "Ablate", "SampleComplexity",
           "Scale", "Collect", "Deploy", "Record", "Convert", "convert_schema", "SCHEMAS", "section_values", "library_default", "library_section", "mae_sim", "mae_paper"]


def section_values(section) -> dict:
    """The fields of a section dataclass instance as a dict (what the library dataclass takes)."""
    return {f.name: getattr(section, f.name) for f in fields(section)}


# ----------------------------------------------------------------------------- compare's sections
def library_default(cls, name: str):
    """The default of field ``name`` of the library dataclass ``cls``: where the schema takes it from."""
    f = {f.name: f for f in fields(cls)}[name]
    return f.default if f.default_factory is dataclasses.MISSING else f.default_factory()


def library_section(cls, name: str, doc: str, *, omit=(), recipe_defaults=None):
    """A schema section made of the library dataclass ``cls``'s fields: its types and defaults
    (:func:`library_default`), so a field added to ``cls`` is in the schema at once; ``omit``: fields the
    recipe fills from the data; ``recipe_defaults``: ``name -> (type, default)`` where the recipe's meaning
    differs. Its ``build(**extra)`` is ``cls`` of the section's values (None: left to ``cls`` or ``extra``),
    which runs ``cls``'s checks."""
    hints, recipe_defaults = typing.get_type_hints(cls), recipe_defaults or {}
    spec = [(f.name, *recipe_defaults.get(f.name, (hints[f.name], library_default(cls, f.name))))
            for f in fields(cls) if f.name not in omit]

    def build(self, **extra):
        return cls(**{**{k: v for k, v in section_values(self).items() if v is not None}, **extra})

    build.__doc__ = f"The :class:`{cls.__module__}.{cls.__name__}` of this section (its checks run)."

    def default(d):  # a list or dict default (hidden's, say) is made fresh per instance, as dataclasses require
        return field(default_factory=lambda: copy.deepcopy(d)) if isinstance(d, (list, dict)) else field(default=d)

    return dataclasses.make_dataclass(name, [(n, typ, default(d)) for n, typ, d in spec],
                                      namespace={"build": build, "__doc__": doc, "__module__": __name__})


BC = library_section(BCConfig, "BC", """``bc`` (frozen encoders, on cached features) and ``bc_end_to_end``
    (scratch / finetune on pixels): :class:`mvp_tr.config.BCConfig`'s fields, with its defaults (MVP's schedule).""")
Controller = library_section(ControllerConfig, "Controller", """``controller``:
    :class:`mvp_tr.config.ControllerConfig`'s fields but the sizes, which come from the data
    (``build(feature_dim=..., state_dim=..., action_dim=...)``); ``hidden`` null (the recipes' default) is
    the task's own width (``tasks.task_class(task).controller_hidden``).""",
                             omit=("feature_dim", "state_dim", "action_dim"),
                             recipe_defaults={"hidden": (Optional[List[int]], None)})
Augment = library_section(AugmentConfig, "Augment", """``augment``: :class:`mvp_tr.config.AugmentConfig`'s
    fields, with its defaults (all off).""")


@dataclass
class Offline:
    """``offline``: the offline evaluation of a recorded ``dataset=`` (``mvp_tr.study.offline.run_offline``)."""

    heldout: float = MISSING
    split_seed: int = MISSING
    draws: int = MISSING


@dataclass
class Ray:
    workers: Optional[int] = MISSING
    address: Optional[str] = MISSING


@dataclass
class Logger:
    backend: str = MISSING
    video: bool = MISSING


# ----------------------------------------------------------------------------- the recipes
@dataclass
class Compare:
    """``recipes.compare`` (``recipes/conf/compare.yaml``, where every key is documented)."""

    task: str = MISSING
    encoders: List[str] = MISSING
    demos: int = MISSING
    split: str = MISSING
    variations: Optional[int] = MISSING
    seed: int = MISSING
    camera: str = MISSING
    image_size: Optional[int] = MISSING  # null with dataset=: the dataset's frame size
    data_root: Optional[str] = MISSING
    data: Any = MISSING                     # a recorded dataset's folder (recipes.scale: its pre-training datasets)
    dataset: Optional[str] = MISSING        # the same as data (its older name)
    offline: Offline = field(default_factory=Offline)
    progress: bool = MISSING
    collect_envs: Optional[int] = MISSING
    eval_envs: Optional[int] = MISSING
    ray: Ray = field(default_factory=Ray)
    device: str = MISSING
    resume: bool = MISSING
    overwrite: bool = MISSING
    robot: str = MISSING
    menagerie_path: Optional[str] = MISSING
    env: Dict[str, Any] = MISSING            # free-form: the task's env options (tasks.config_class)
    # null (the task's own), {} or name -> env options; Any, not Optional[Dict]: '+eval_sets={...}' adds to
    # the null the YAML has, which OmegaConf refuses for a typed optional dict
    eval_sets: Any = MISSING
    encoder_defs: Dict[str, Any] = MISSING   # alias -> encoders.create_encoder arguments
    controller: Controller = field(default_factory=Controller)
    bc: BC = field(default_factory=BC)
    bc_end_to_end: BC = field(default_factory=BC)
    logger: Logger = field(default_factory=Logger)
    augment: Augment = field(default_factory=Augment)


@dataclass
class Probe(Compare):
    """``recipes.probe``: compare's keys (``recipes/conf/probe.yaml`` sets the task, env and eval_sets)."""


@dataclass
class Ablate(Compare):
    """``recipes.ablate``: compare's keys, one demo count, a list of seeds and the studies."""

    study: Optional[str] = MISSING
    seeds: List[int] = MISSING
    studies: Dict[str, Any] = MISSING        # name -> condition -> dotted compare overrides


@dataclass
class SampleComplexity(Compare):
    """``recipes.sample_complexity``: compare's keys with a list of demo counts and of seeds. ``demos``
    is one count or a strictly increasing list (``recipes.studies.check_demo_list``, before any work):
    compare's one count is merged into it first, so its type is the check's, not OmegaConf's."""

    demos: Any = MISSING
    seeds: List[int] = MISSING


@dataclass
class Scale(Compare):
    """``recipes.scale`` (``recipes/conf/scale/scale.yaml``): compare's keys and the study's grid.
    ``model`` and ``data`` take one name or a list (``model=vitl``, ``'model=[vits,vitb]'``)."""

    cells: Optional[List[str]] = MISSING
    model: Any = MISSING
    data: Any = MISSING
    beside: str = MISSING
    weights: Dict[str, Optional[str]] = MISSING
    pretrain: bool = MISSING
    data_base: Optional[str] = MISSING
    pretrain_overrides: List[str] = MISSING
    figure: List[str] = MISSING
    axis_names: Dict[str, str] = MISSING
    seeds: List[int] = MISSING
    models: Dict[str, Any] = MISSING
    datasets: Dict[str, Any] = MISSING


@dataclass
class Collect:
    """``recipes.collect`` (``recipes/conf/collect.yaml``)."""

    task: str = MISSING
    demos: int = MISSING
    seed: int = MISSING
    cameras: List[str] = MISSING
    image_size: int = MISSING
    max_steps: Optional[int] = MISSING
    only_success: bool = MISSING
    max_attempts: Optional[int] = MISSING
    data_root: Optional[str] = MISSING
    num_envs: Optional[int] = MISSING
    progress: bool = MISSING
    robot: str = MISSING
    menagerie_path: Optional[str] = MISSING


@dataclass
class Deploy:
    """``recipes.deploy`` (``recipes/conf/deploy.yaml``); ``policy`` is one folder or a list of them."""

    policy: Any = MISSING
    robot: str = MISSING
    dry_run: bool = MISSING
    mode: str = MISSING
    alias: Optional[str] = MISSING
    models: Optional[List[str]] = MISSING
    variations: Optional[int] = MISSING
    split: str = MISSING
    max_steps: Optional[int] = MISSING
    device: str = MISSING
    threads: Optional[int] = MISSING
    preview: bool = MISSING
    verbose: Optional[bool] = MISSING
    cameras: Optional[List[str]] = MISSING
    image_size: Optional[int] = MISSING
    env: Dict[str, Any] = MISSING


@dataclass
class Record:
    """``recipes.record`` (``recipes/conf/record.yaml``)."""

    robot: str = MISSING
    device: str = MISSING
    task: str = MISSING
    episodes: int = MISSING
    mode: str = MISSING
    episode: Optional[int] = MISSING
    out: Optional[str] = MISSING
    data_root: Optional[str] = MISSING
    dry_run: bool = MISSING
    dry_run_steps: int = MISSING
    max_steps: Optional[int] = MISSING
    force_fps: bool = MISSING
    cameras: List[str] = MISSING
    image_size: int = MISSING
    progress: bool = MISSING
    env: Dict[str, Any] = MISSING
    device_options: Dict[str, Any] = MISSING
    teleop: Dict[str, Any] = MISSING


@dataclass
class Convert:
    """``recipes.convert`` (``recipes/conf/convert.yaml``). Its key ``from`` (``from=rlds``) is no Python
    name, so no dataclass field can carry it: :func:`convert_schema` adds it to this one as a typed
    optional string, and every other key is a field here."""

    to: Optional[str] = MISSING
    src: Optional[str] = MISSING
    out: Optional[str] = MISSING
    image_size: Optional[int] = MISSING
    episodes: Optional[int] = MISSING
    tasks: Any = MISSING                     # from=rlds: a list; from=lerobot: one name (or a list of one)
    gripper_action: str = MISSING
    cameras: Optional[Dict[str, str]] = MISSING
    crop: str = MISSING
    state_key: str = MISSING
    action_key: str = MISSING
    vcodec: str = MISSING
    crf: int = MISSING
    gop: int = MISSING
    fsync: bool = MISSING
    progress: bool = MISSING


def convert_schema():
    """:class:`Convert` with the key ``from`` (a typed optional string) beside its fields."""
    from omegaconf import StringNode

    node = OmegaConf.structured(Convert)
    with open_dict(node):
        node["from"] = StringNode(value=MISSING, is_optional=True, key="from")
    return node


# The name each is registered under, in the config group ``schema`` at the config's root: a YAML's
# defaults list names it first (``- schema: compare``); a study built on compare's config replaces
# compare's with its own (``- override schema: ablate``), so the study's keys and types (``demos``, a
# list in recipes.sample_complexity) are one schema, merged before compare's values.
SCHEMAS = {"compare": Compare, "probe": Probe, "ablate": Ablate, "sample_complexity": SampleComplexity,
           "scale": Scale, "collect": Collect, "deploy": Deploy, "record": Record}

for _name, _node in {**SCHEMAS, "convert": convert_schema()}.items():
    ConfigStore.instance().store(group="schema", name=_name, node=_node, package="_global_")


# ----------------------------------------------------------------------------- the pre-training schedules
def _attribute(obj, path: str):
    for part in path.split("."):
        obj = obj[part] if isinstance(obj, dict) else getattr(obj, part)
    return obj


def mae_sim(path: str):
    """``${mae_sim:epochs}`` in a YAML: a value of the project's own MAE run,
    :func:`mvp_tr.mae.config.mae_sim_config` (the one place its schedule, data and model are stated;
    ``recipes/conf/pretrain/data/sim.yaml`` and ``model/vit_tiny_sim.yaml`` read it through this resolver)."""
    from mvp_tr.mae.config import mae_sim_config

    return _attribute(mae_sim_config(), path)


def mae_paper(path: str):
    """``${mae_paper:ego.epochs}``: the paper's pre-training schedule of a dataset,
    :data:`mvp_tr.mae.config.PAPER_SCHEDULES` (read by ``recipes/conf/pretrain/data/{ego,hoi}.yaml``)."""
    from mvp_tr.mae.config import PAPER_SCHEDULES

    return _attribute(PAPER_SCHEDULES, path)


# resolved when a value is read (Hydra composes first), so the library is imported only by the recipes that
# read these values (pre-training), never by --help or a refused override
for _name, _fn in {"mae_sim": mae_sim, "mae_paper": mae_paper}.items():
    if not OmegaConf.has_resolver(_name):
        OmegaConf.register_new_resolver(_name, _fn)
