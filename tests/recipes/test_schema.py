"""The recipes' config schemas (recipes/schema.py): a value of the wrong type is one error naming the key
and the type, before any work; the compare config's library sections agree with the library's defaults."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from mvp_tr.core.errors import UserError
from recipes import schema
from recipes.cli import CONF_DIR, check_overrides

ROOT = Path(__file__).resolve().parents[2]


def _compose(name: str, *overrides: str, config_dir: Path = CONF_DIR):
    if name == "scale":
        import recipes.scale  # noqa: F401  (stores compare's config for recipes/conf/scale)
    with initialize_config_dir(config_dir=str(config_dir), version_base=None):
        return compose(name, overrides=list(overrides))


@pytest.mark.parametrize("name, config_dir, schema_cls", [
    ("compare", CONF_DIR, schema.Compare), ("probe", CONF_DIR, schema.Probe), ("ablate", CONF_DIR, schema.Ablate),
    ("sample_complexity", CONF_DIR, schema.SampleComplexity), ("scale", CONF_DIR / "scale", schema.Scale),
    ("collect", CONF_DIR, schema.Collect), ("deploy", CONF_DIR, schema.Deploy), ("record", CONF_DIR, schema.Record),
    ("convert", CONF_DIR, schema.Convert)])
def test_every_recipe_config_is_its_schema_with_every_key_given(name, config_dir, schema_cls):
    cfg = _compose(name, config_dir=config_dir)
    assert OmegaConf.get_type(cfg) is schema_cls
    assert not OmegaConf.missing_keys(cfg), f"{name}: keys of the schema the YAML leaves unset"
    assert isinstance(OmegaConf.to_object(cfg), schema_cls)


@pytest.mark.parametrize("name, config_dir, override, key, expected", [
    ("compare", CONF_DIR, "demos=abc", "demos", "could not be converted to Integer"),
    ("compare", CONF_DIR, "bc.warmup_epochs=soon", "bc.warmup_epochs", "could not be converted to Float"),
    ("compare", CONF_DIR, "controller.use_state=maybe", "controller.use_state", "is not a valid bool"),
    ("compare", CONF_DIR, "encoders=mae_sim", "encoders", "is not a ListConfig"),
    ("ablate", CONF_DIR, "demos=abc", "demos", "could not be converted to Integer"),
    ("sample_complexity", CONF_DIR, "seeds=3", "seeds", "is not a ListConfig"),
    ("scale", CONF_DIR / "scale", "seeds=3", "seeds", "is not a ListConfig"),
    ("collect", CONF_DIR, "cameras=wrist", "cameras", "is not a ListConfig"),
    ("deploy", CONF_DIR, "threads=x", "threads", "could not be converted to Integer"),
    ("record", CONF_DIR, "episodes=ten", "episodes", "could not be converted to Integer"),
    ("convert", CONF_DIR, "episodes=abc", "episodes", "could not be converted to Integer"),
    ("convert", CONF_DIR, "fsync=sometimes", "fsync", "is not a valid bool")])
def test_a_value_of_the_wrong_type_is_one_error_naming_the_key_and_the_type(name, config_dir, override, key, expected):
    if name == "scale":
        import recipes.scale  # noqa: F401
    with pytest.raises(UserError) as e:
        check_overrides(name, [override], config_dir=config_dir)
    msg = str(e.value)
    assert "\n" not in msg and f"override {override}" in msg and expected in msg
    assert f"(the type of {key} in recipes.schema." in msg


def test_demos_abc_on_the_command_line_is_one_error_line_and_exit_2_before_any_work(tmp_path):
    run = tmp_path / "run"
    out = subprocess.run([sys.executable, "-m", "recipes.compare", "demos=abc", f"hydra.run.dir={run}"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    assert out.stderr.strip() == ("error: Error merging override demos=abc; Value 'abc' of type 'str' could not be "
                                  "converted to Integer; (the type of demos in recipes.schema.Compare)")
    assert out.stdout == "" and not run.exists()


def test_right_values_of_the_declared_types_still_compose():
    c = _compose("compare", "demos=20", "bc.warmup_epochs=0.5", "variations=null", "encoders=[mae_sim]")
    assert (c.demos, c.bc.warmup_epochs, c.variations, list(c.encoders)) == (20, 0.5, None, ["mae_sim"])
    assert list(_compose("sample_complexity", "demos=[2,4]").demos) == [2, 4]
    assert _compose("sample_complexity", "demos=4").demos == 4  # one count: check_demo_list's, as before


def _defaults(cls) -> dict:
    return {f.name: (f.default if f.default_factory is dataclasses.MISSING else f.default_factory())
            for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING}


LIBRARY_SECTIONS = {"bc": "BCConfig", "bc_end_to_end": "BCConfig", "controller": "ControllerConfig", "augment": "AugmentConfig"}


def test_the_compare_configs_library_sections_take_the_library_defaults():
    """BCConfig, ControllerConfig and AugmentConfig are the one source of the bc, controller and augment
    values (MVP: 400 epochs, 40 warm-up): the composed config carries them, and the recipe's own departures
    (bc_end_to_end's CPU schedule, hidden = the task's width, the run's seed) are the only other values."""
    import mvp_tr.config as lib

    c = OmegaConf.to_container(_compose("compare", "seed=5"), resolve=True)
    departures = {"bc": {"seed": 5}, "bc_end_to_end": {"epochs": 40, "batch_size": 64, "warmup_epochs": 4, "seed": 5},
                  "controller": {"hidden": None}, "augment": {"seed": 5}}
    for section, cls in LIBRARY_SECTIONS.items():
        defaults = _defaults(getattr(lib, cls))
        assert set(c[section]) <= set(defaults), section
        assert c[section] == {**{k: defaults[k] for k in c[section]}, **departures[section]}, section
    assert (_defaults(lib.BCConfig)["epochs"], _defaults(lib.BCConfig)["warmup_epochs"]) == (400, 40.0)
    assert set(c["augment"]) == set(_defaults(lib.AugmentConfig)) and set(c["bc"]) == set(_defaults(lib.BCConfig))


@pytest.mark.parametrize("yaml_file", sorted(p.relative_to(CONF_DIR).as_posix() for p in CONF_DIR.rglob("*.yaml")
                                             if "preset" not in p.parts and "pretrain" not in p.parts))
def test_no_recipe_yaml_restates_a_library_default(yaml_file):
    """A library default is stated once, in mvp_tr.config; a recipe's YAML names only its departures
    (a preset may set a value back to the library's, as +preset=paper does for bc_end_to_end)."""
    import yaml

    import mvp_tr.config as lib

    doc = yaml.safe_load((CONF_DIR / yaml_file).read_text()) or {}
    for section, cls in LIBRARY_SECTIONS.items():
        stated = doc.get(section) or {}
        defaults = _defaults(getattr(lib, cls))
        same = {k: v for k, v in stated.items() if k in defaults and v == defaults[k]}
        assert not same, f"{yaml_file}: {section} restates the library default(s) {same}"


def test_the_sections_build_the_library_dataclasses():
    from mvp_tr.config import BCConfig
    from mvp_tr.config import AugmentConfig
    from mvp_tr.config import ControllerConfig

    cfg: schema.Compare = OmegaConf.to_object(_compose("compare", "seed=3", "controller.hidden=[32,16]"))
    bc = cfg.bc.build()
    assert isinstance(bc, BCConfig) and (bc.epochs, bc.warmup_epochs, bc.seed) == (400, 40.0, 3)
    end_to_end = cfg.bc_end_to_end.build()
    assert (end_to_end.epochs, end_to_end.warmup_epochs) == (40, 4.0)
    ctrl = cfg.controller.build(feature_dim=192)
    assert isinstance(ctrl, ControllerConfig) and (ctrl.feature_dim, ctrl.hidden) == (192, [32, 16])
    assert isinstance(cfg.augment.build(), AugmentConfig) and cfg.augment.build().seed == 3
    bad = OmegaConf.to_object(_compose("compare", "bc.epochs=2", "bc.warmup_epochs=4"))
    with pytest.raises(ValueError, match=r"warmup_epochs=4 must be in \[0, epochs=2\]"):
        bad.bc.build()


def _pretrain_restated(yaml_file: str) -> dict:
    """What a pre-training YAML states that the schema it merges onto already says (PretrainConfig's
    top level, DataConfig for ``data``, MAEConfig for a model file; a model's arch and size name it)."""
    import yaml

    from mvp_tr.mae.config import PretrainConfig
    from mvp_tr.mae.data import DataConfig
    from mvp_tr.mae.model import MAEConfig

    doc = yaml.safe_load((CONF_DIR / "pretrain" / yaml_file).read_text()) or {}
    doc.pop("defaults", None)
    if yaml_file.startswith("model/"):
        return {k: v for k, v in doc.items() if k not in ("arch", "img_size") and _defaults(MAEConfig).get(k, object()) == v}
    top = {k: v for k, v in doc.items() if k != "data" and _defaults(PretrainConfig).get(k, object()) == v}
    data = doc.get("data") if yaml_file.startswith("data/") and "data" in doc else (doc if yaml_file == "data/folder.yaml" else {})
    return {**top, **{f"data.{k}": v for k, v in (data or {}).items() if _defaults(DataConfig).get(k, object()) == v}}


@pytest.mark.parametrize("yaml_file", ["pretrain.yaml"] + sorted(f"{g}/{p.name}" for g in ("model", "data")
                                                                   for p in (CONF_DIR / "pretrain" / g).glob("*.yaml")))
def test_no_pretraining_yaml_restates_the_schemas_defaults(yaml_file):
    """The pre-training schedules are stated once: PretrainConfig's defaults, mae_sim_config (the project's
    own run, read by data/sim.yaml and the sim models through the mae_sim resolver) and PAPER_SCHEDULES
    (data/ego.yaml, data/hoi.yaml through mae_paper)."""
    assert _pretrain_restated(yaml_file) == {}


def test_the_resolvers_read_the_library_values():
    import recipes.pretrain  # noqa: F401  (registers pretrain_schema)
    from mvp_tr.mae.config import PAPER_SCHEDULES, mae_sim_config

    c = _compose("pretrain", config_dir=CONF_DIR / "pretrain")
    assert OmegaConf.to_object(c) == mae_sim_config()
    assert (c.epochs, c.model.img_size, c.data.num_workers) == (mae_sim_config().epochs, 112, 0)
    ego = _compose("pretrain", "model=vit_base", "data=ego", "data.base=/d", config_dir=CONF_DIR / "pretrain")
    assert (ego.epochs, ego.warmup_epochs, ego.blr) == tuple(PAPER_SCHEDULES["ego"][k] for k in ("epochs", "warmup_epochs", "blr"))


def test_converts_from_is_typed_beside_its_dataclass_fields():
    """``from`` is no Python name: convert's schema carries it as a typed optional string next to the fields."""
    c = _compose("convert", "from=rlds", "src=/x", "out=/y", "tasks=[a]")
    assert (c["from"], c.src, list(c.tasks)) == ("rlds", "/x", ["a"])
    assert _compose("convert", "from=lerobot", "tasks=push").tasks == "push"  # one task by name
    assert _compose("convert")["from"] is None
