"""recipes.scale: the study's cells (named, or a cross product that leaves out the cells without a
source), their sources and errors before any work (offline: in seconds, before torch), the paper's
pre-training schedules, the configs as Hydra composes them, the report, and one tiny end-to-end run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from mvp_tr.study import scale
from mvp_tr.core.errors import UserError
from recipes.scale import compose_pretrain
from tests import ROOT

MODELS = {"vits": {"encoder": "mae_vit_small"}, "vitl": {"encoder": "mae_vit_large_256"}}
DATA = {"hoi": {"published": {"vits": "mae_vit_small.mvp_hoi"}}, "ego": {"published": {}}}


@pytest.mark.parametrize("model, data, overrides", [
    ("vit_tiny_sim", "sim", []), ("vit_small_sim", "sim", ["data.sim_frames=3000"]),
    ("vit_base", "ego", ["data.base=/datasets"]), ("vit_small", "hoi", ["data.base=/d", "epochs=3", "warmup_epochs=1"])])
def test_pretrain_configs_are_what_hydra_composes(model, data, overrides):
    import recipes.pretrain as rp

    with initialize_config_dir(version_base=None, config_dir=str(ROOT / "recipes" / "conf" / "pretrain")):
        want = rp.to_config(compose("pretrain", overrides=[f"model={model}", f"data={data}", *overrides]))
    assert compose_pretrain(model, data, overrides).to_dict() == want.to_dict()


def test_the_laptop_preset_reuses_the_default_mae_for_one_cell():
    from mvp_tr.mae.sim import mae_sim_config_equal
    from recipes.scale import pretrain_config_maker

    with initialize_config_dir(version_base=None, config_dir=str(ROOT / "recipes" / "conf" / "scale")):
        c = OmegaConf.to_container(compose("scale", overrides=["preset=laptop"]), resolve=True)
    assert c["task"] == "reach_block" and c["seeds"] == [0, 1, 2, 3, 4] and c["encoders"]  # compare's config is the base
    cells = scale.plan(c["model"], c["data"], model_defs=c["models"], data_defs=c["datasets"], weights=c["weights"],
                       pretrain=c["pretrain"], pretrain_config=pretrain_config_maker(c))
    assert [x.alias for x in cells] == ["tiny_sim3k", "tiny_sim12k", "small_sim3k", "small_sim12k"]
    assert [mae_sim_config_equal(x.pretrain_cfg) for x in cells] == [False, True, False, False]
    assert {x.pretrain_cfg.data.sim_frames for x in cells} == {3000, 12000}
    assert {x.pretrain_cfg.model.arch for x in cells} == {"vit_tiny", "vit_small"}


def test_cell_sources_in_order_and_every_problem_in_one_error(tmp_path, private_cache):
    """Cells named by weights.<cell> are explicit: their problems are fatal, with every published file
    missing offline, in one error; vitl_ego (no source, not named) is left out, not fatal. Before,
    the grid was a rectangle and vitl_ego's missing source failed the whole run."""
    run = tmp_path / "pretrain_run"
    run.mkdir()
    with pytest.raises(UserError) as e:
        scale.plan(["vits", "vitl"], ["hoi", "ego"], model_defs=MODELS, data_defs=DATA,
                   weights={"vitl_hoi": str(run), "vits_ego": str(tmp_path / "absent.pth")}, pretrain=False,
                   pretrain_config=None)
    msg = str(e.value)
    assert "nothing was run" in msg and "1 left out for want of a source: vitl_ego" in msg
    assert "vitl_hoi: weights.vitl_hoi=" in msg and "without encoder.pth" in msg          # a run dir not finished
    assert "vits_ego: weights.vits_ego=" in msg and "does not exist" in msg
    assert "no published checkpoint for vitl on ego" not in msg                            # left out, not fatal
    assert "mae_pretrain_hoi_vit_small.pth" in msg                                         # published, not placed
    for bad, match in [(dict(models=["vitx"]), r"unknown model 'vitx'; available: \['vitl', 'vits'\]"),
                       (dict(data=["imagenet"]), r"unknown data 'imagenet'; available: \['ego', 'hoi'\]"),
                       (dict(data=[]), "data must be a non-empty"),
                       (dict(models=["vits", "vits"]), "must not repeat"),
                       (dict(cells=["vitx_hoi"]), r"unknown cell 'vitx_hoi'.*known cells: \['vits_hoi', 'vits_ego', "),
                       (dict(weights={"vitb_hoi": "x"}), "weights.vitb_hoi names no cell")]:
        kw = {"models": ["vits"], "data": ["hoi"], "weights": {}, "cells": None, **bad}
        with pytest.raises(UserError, match=match):
            scale.plan(kw["models"], kw["data"], model_defs=MODELS, data_defs=DATA, weights=kw["weights"],
                       pretrain=False, pretrain_config=None, cells=kw["cells"])


def _scale_cfg(*overrides) -> dict:
    with initialize_config_dir(version_base=None, config_dir=str(ROOT / "recipes" / "conf" / "scale")):
        return OmegaConf.to_container(compose("scale", overrides=list(overrides)), resolve=True)


def _study(c: dict, **kw):
    from recipes.scale import _plan_args

    return scale.plan(**_plan_args(c), pretrain=c["pretrain"], pretrain_config=None, check_weights=False, **kw)


@pytest.mark.parametrize("overrides, cells, left_out", [
    (["model=vitl"], ["vits_hoi", "vitb_ego", "vitl_ego"], ["vitl_hoi"]),       # beside the smaller MVP encoders
    (["data=ego"], ["vitb_ego", "vitl_ego"], ["vits_ego"]),
    (["model=[vits,vitb,vitl]"], ["vits_hoi", "vitb_ego", "vitl_ego"], ["vits_ego", "vitb_hoi", "vitl_hoi"]),
    (["model=vitl", "beside=none"], ["vitl_ego"], ["vitl_hoi"]),
    (["cells=[vitl_ego,vits_hoi]"], ["vits_hoi", "vitl_ego"], []),               # named: smallest model first
])
def test_the_study_is_a_list_of_cells(monkeypatch, overrides, cells, left_out):
    """model=vitl used to build [vitl] x [hoi, ego] and refuse the whole run for vitl_hoi (MVP never
    published a ViT-L on HoI); now vitl_hoi is listed with what would build it and left out."""
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)  # the published files' presence is the next test's
    study = _study(_scale_cfg(*overrides))
    assert [c.alias for c in study.cells] == cells and [c.alias for c in study.left_out] == left_out
    assert all(c.source == "published" for c in study.cells)
    assert [c.model_rank for c in study.cells] == list(range(len(cells)))                 # the model-size axis
    for c in study.left_out:
        assert f"weights.{c.alias}=PATH" in c.problem and "pretrain=true" in c.problem


def test_a_named_cell_without_a_source_is_fatal(monkeypatch):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    with pytest.raises(UserError, match=r"vitb_hoi: no published checkpoint for vitb on hoi; give weights.vitb_hoi=PATH"):
        _study(_scale_cfg("cells=[vits_hoi,vitb_hoi]"))
    with pytest.raises(UserError, match="no cell of this study can be built: vitl_hoi: no published"):
        _study(_scale_cfg("model=vitl", "data=hoi"))
    from recipes.scale import _check_axes

    with pytest.raises(UserError, match="cells= or as model= / data=, not both"):
        _check_axes(_scale_cfg("cells=[vits_hoi]"), {"cells", "model"})


def test_the_light_file_table_is_the_registrys():
    from encoders import get_cfg
    from encoders.weights import published_cache_path

    c = _scale_cfg()
    published = {n for d in c["datasets"].values() for n in d["published"].values()}
    assert published == set(scale.PUBLISHED_FILES)
    for name, (file, url) in scale.PUBLISHED_FILES.items():
        cfg = get_cfg(name)
        assert (cfg.file, cfg.url) == (file, url) and published_cache_path(cfg).name == file


def test_offline_without_the_files_one_error_in_seconds_before_torch(tmp_path):
    """`recipes.scale model=vitl` offline on a fresh machine: one line naming the three published
    files, each with its URL and destination, and no torch imported (it took 199 s on a loaded
    2-core machine when the whole stack was imported first)."""
    env = {**os.environ, "MVP_TR_HOME": str(tmp_path / "home"), "HF_HUB_OFFLINE": "1"}
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "recipes.scale", "model=vitl",
                          f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True, text=True, env=env, cwd=ROOT)
    elapsed = time.perf_counter() - t0
    lines = [ln for ln in out.stderr.splitlines() if not ln.startswith("import time:")]
    assert out.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), out.stderr[-2000:]
    for name, (file, url) in scale.PUBLISHED_FILES.items():
        assert f"({name}): {url} -> {tmp_path / 'home' / 'weights' / file}" in lines[0]
    assert "left out for want of a source: vitl_hoi" in lines[0]
    imported = {ln.split("|")[-1].strip() for ln in out.stderr.splitlines() if ln.startswith("import time:")}
    assert not {m for m in imported if m.split(".")[0] in ("torch", "torchrl", "timm", "encoders", "mujoco")}
    assert elapsed < 60
    assert not (tmp_path / "run").exists()


def test_a_user_file_of_another_architecture_is_one_error_naming_both(tmp_path, monkeypatch):
    from mvp_tr.mae.export import encoder_meta, export_encoder
    from mvp_tr.mae.model import MAEConfig, MaskedAutoencoder

    cfg = MAEConfig(arch="vit_tiny", img_size=224)
    path = export_encoder(MaskedAutoencoder(cfg), tmp_path / "encoder.pth",
                          encoder_meta(cfg, {"folder": 4}, frames=4, epochs=1, steps=1))
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    c = _scale_cfg("cells=[vitl_ego]", f"weights.vitl_ego={path}")
    from recipes.scale import _plan_args

    with pytest.raises(UserError) as e:
        scale.plan(**_plan_args(c), pretrain=False, pretrain_config=None)
    msg = str(e.value)
    assert msg.count("vitl_ego:") == 1 and "is a mae_vit_tiny file (embed_dim 192, depth 12, num_heads 3" in msg
    assert "not of the cell's architecture mae_vit_large_256 (embed_dim 1024, depth 24, num_heads 16" in msg


def test_pretrain_uses_the_papers_schedule_per_dataset_and_says_which():
    """pretrain=true on HoI / Ego ran pretrain.yaml's toy schedule (6 epochs, batch 64) before."""
    from mvp_tr.mae.config import PAPER_SCHEDULES, schedule_of
    from recipes.scale import pretrain_config_maker

    c = _scale_cfg("pretrain=true", "data_base=/datasets")
    make = pretrain_config_maker(c)
    for model, data, epochs in (("vits", "hoi", 1600), ("vitl", "ego", 400)):
        cfg = make(model, data)
        assert {k: getattr(cfg, k) for k in PAPER_SCHEDULES[data]} == PAPER_SCHEDULES[data]
        assert cfg.epochs == epochs and cfg.warmup_epochs == 40 and cfg.blr == 1.5e-4
        line = schedule_of(cfg)
        assert line.startswith(f"paper {data} (MVP/MAE): {epochs} epochs, warm-up 40, effective batch 64, peak lr 3.75e-05")
        assert "the paper's batch 4096 scaled to 64, lr by MAE's linear rule" in line
    assert schedule_of(compose_pretrain("vit_base", "ego", ["data.base=/d", "accum_iter=64"])).endswith("(the paper's batch)")
    emb = _scale_cfg("preset=laptop")
    assert schedule_of(pretrain_config_maker(emb)("tiny", "sim3k")).startswith("mae_sim (laptop; not the paper's)")
    assert schedule_of(compose_pretrain("vit_small", "folder", ["data.root=/x"])).startswith("toy (pretrain.yaml")


def test_pretrain_cells_need_their_data_on_this_machine(tmp_path):
    def make(m, d):
        return compose_pretrain("vit_small", d, [f"data.base={tmp_path if d == 'hoi' else '/nonexistent'}"])

    with pytest.raises(UserError, match=r"vitl_ego: .*missing source folders \(ego4d: /nonexistent/ego4d"):
        scale.plan(["vitl"], ["ego"], model_defs=MODELS, data_defs=DATA, weights={}, pretrain=True,
                   pretrain_config=make, beside="none")
    for sub in ("epic_kitchens", "something_something", "100doh"):
        (tmp_path / sub).mkdir()
    cells = scale.plan(["vitl"], ["hoi"], model_defs=MODELS, data_defs=DATA, weights={}, pretrain=True,
                       pretrain_config=make, beside="none")
    assert cells[0].source == "pretrain" and not cells[0].on_sim_frames


def _doc(alias_rates: dict, seed: int) -> dict:
    """A results.json of one scale cell: alias -> successes over 4 variations."""
    grid = {"tiny_a": ("tiny", "a", 0, 0), "tiny_b": ("tiny", "b", 0, 1), "big_a": ("big", "a", 1, 0),
            "big_b": ("big", "b", 1, 1)}
    return {"task": "reach_block", "demos": 80, "variations": 4, "seed": seed, "split": "test", "camera": "wrist",
            "image_size": 224, "config": {"encoders": list(grid)}, "_path": f"cell{seed}",
            "scale": {a: dict(zip(("model", "data", "model_rank", "data_rank"), v)) for a, v in grid.items()},
            "encoders": {a: {"successes": s, "name": "mae", "family": "mae", "params_m": 5.5 if "tiny" in a else 21.7}
                         for a, s in alias_rates.items()}}


def test_report_draws_the_grid_and_each_step(tmp_path):
    from mvp_tr.results.groups import aggregate
    from mvp_tr.reports.study import write_study_report

    docs = [_doc({"tiny_a": [0, 0, 0, 1], "tiny_b": [0, 1, 0, 1], "big_a": [1, 0, 1, 1], "big_b": [1, 1, 1, 1]}, s)
            for s in (0, 1)]
    text = write_study_report(aggregate(docs), tmp_path, title="Scale").read_text()
    assert "## Scale grid: reach_block · 80 demos · 2 seeds × 4 variations" in text
    assert "| tiny (5.5M) | 25.0% [" in text and "| big (21.7M) | 75.0% [" in text
    assert "- model tiny → big on a: tiny_a 25.0% → big_a 75.0%" in text
    assert "- data a → b with tiny: tiny_a 25.0% → tiny_b 50.0%" in text
    assert "- model and data together: tiny_a 25.0% → big_b 100.0%" in text
    assert (tmp_path / "scale_reach_block.png").stat().st_size > 0


def test_laptop_preset_end_to_end_on_a_tiny_grid(tmp_path):  # ~60 s: 3 tiny pre-trainings, one compare cell
    env = {**os.environ, "MVP_TR_HOME": str(tmp_path / "home"), "HF_HUB_OFFLINE": "1"}
    cmd = [sys.executable, "-m", "recipes.scale", "preset=laptop", "seeds=[0]", "demos=1", "variations=1",
           'datasets.sim3k.pretrain_overrides=["data.sim_frames=48"]',
           'datasets.sim12k.pretrain_overrides=["data.sim_frames=96"]',
           'pretrain_overrides=["epochs=1","batch_size=16"]', "bc.epochs=2", "bc.warmup_epochs=0", "image_size=64",
           "progress=false", f"hydra.run.dir={tmp_path / 'run'}"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    doc = json.loads(next((tmp_path / "run" / "cells").glob("*/results.json")).read_text())
    assert sorted(doc["encoders"]) == ["small_sim12k", "small_sim3k", "tiny_sim12k", "tiny_sim3k"]
    assert doc["scale"]["small_sim12k"] == {"model": "small", "data": "sim12k", "model_rank": 1, "data_rank": 1,
                                            "source": "pretrain"}
    assert doc["encoders"]["small_sim3k"]["params_m"] > 3 * doc["encoders"]["tiny_sim3k"]["params_m"]
    assert "Scale grid" in (tmp_path / "run" / "report.md").read_text()
    assert (tmp_path / "run" / "scale_reach_block.png").exists()
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)       # rerun: nothing recomputed
    assert again.returncode == 0 and "done before (same config), skipped" in again.stdout, again.stdout[-2000:]


@pytest.mark.parametrize("override, message", [("seeds=[]", "seeds must be a non-empty list"),
                                               ("task=reach_blok", "unknown task 'reach_blok'")])
def test_bad_input_is_one_line_before_any_pretraining(tmp_path, override, message):
    env = {**os.environ, "MVP_TR_HOME": str(tmp_path / "home"), "HF_HUB_OFFLINE": "1"}
    out = subprocess.run([sys.executable, "-m", "recipes.scale", "preset=laptop", override,
                          f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 2 and out.stderr.strip().splitlines()[-1].startswith(f"error: {message}"), out.stderr[-2000:]
    assert not (tmp_path / "home" / "pretrained").exists() and not (tmp_path / "home" / "sim_frames").exists()


def _tiny_export(path, img_size=112):
    from mvp_tr.mae.export import encoder_meta, export_encoder
    from mvp_tr.mae.model import MAEConfig, MaskedAutoencoder

    cfg = MAEConfig(arch="vit_tiny", img_size=img_size)
    return export_encoder(MaskedAutoencoder(cfg), path, encoder_meta(cfg, {"folder": 4}, frames=4, epochs=1, steps=1))


def test_a_cross_product_runs_the_cells_it_can_and_reports_the_rest(tmp_path):  # ~40 s: one compare cell
    """The laptop study without pre-training and one cell given by path: that cell runs, the
    three without a source are listed in the report with what would build them (before, the grid
    refused to start)."""
    path = _tiny_export(tmp_path / "tiny" / "encoder.pth")
    env = {**os.environ, "MVP_TR_HOME": str(tmp_path / "home"), "HF_HUB_OFFLINE": "1"}
    cmd = [sys.executable, "-m", "recipes.scale", "preset=laptop", "pretrain=false", f"weights.tiny_sim3k={path.parent}",
           "seeds=[0]", "demos=1", "variations=1", "bc.epochs=2", "bc.warmup_epochs=0", "image_size=64",
           "progress=false", f"hydra.run.dir={tmp_path / 'run'}"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "[scale] left out tiny_sim12k: no published checkpoint for tiny on sim12k" in out.stdout
    doc = json.loads(next((tmp_path / "run" / "cells").glob("*/results.json")).read_text())
    assert list(doc["encoders"]) == ["tiny_sim3k"] and doc["scale"]["tiny_sim3k"]["source"] == "path"
    report = (tmp_path / "run" / "report.md").read_text()
    assert "## Model-size axis: reach_block" in report and "| ViT-tiny (5.5M) | tiny_sim3k (path) |" in report
    notrun = report.split("## Cells not run", 1)[1].split("## Sources")[0]
    for alias in ("tiny_sim12k", "small_sim3k", "small_sim12k"):
        assert f"- {alias}: left out: no published checkpoint" in notrun and f"weights.{alias}=PATH" in notrun


@pytest.mark.slow  # ~5 min on 2 cores and 1.6 GB of stand-ins: ViT-L/256 features on a CPU
def test_model_vitl_runs_to_the_end_with_the_published_files(tmp_path):
    """`recipes.scale model=vitl` with random-weight stand-ins of MVP's three published files (their
    real architectures and container, sha256 recorded): ViT-L/256 Ego beside ViT-S HoI and ViT-B Ego
    on the model-size axis, vitl_hoi left out, the paper figure's vitb_hoi listed as not run."""
    import timm
    import torch

    from encoders import get_cfg
    from mvp_tr.core.checkpoint import atomic_save, record_sha256, sha256_file

    home = tmp_path / "home"
    env = {**os.environ, "MVP_TR_HOME": str(home), "HF_HUB_OFFLINE": "1"}
    for name, timm_name, kw in [("mae_vit_small.mvp_hoi", "vit_small_patch16_224", {"num_heads": 12}),
                                ("mae_vit_base.mvp_ego", "vit_base_patch16_224", {}),
                                ("mae_vit_large_256.mvp_ego", "vit_large_patch16_224", {"img_size": 256})]:
        torch.manual_seed(0)
        sd = dict(timm.create_model(timm_name, pretrained=False, num_classes=0, **kw).state_dict())
        sd["mask_token"] = torch.zeros(1, 1, 512)  # MAE pre-training keys, dropped by the loader
        dest = home / "weights" / get_cfg(name).file
        dest.parent.mkdir(parents=True, exist_ok=True)
        atomic_save({"model": sd}, dest)
        os.environ["MVP_TR_HOME"], old = str(home), os.environ["MVP_TR_HOME"]
        try:
            record_sha256(dest.name, sha256_file(dest))
        finally:
            os.environ["MVP_TR_HOME"] = old
    cmd = [sys.executable, "-m", "recipes.scale", "model=vitl", "seeds=[0]", "demos=1", "variations=1", "bc.epochs=2",
           "bc.warmup_epochs=0", "image_size=64", "progress=false", f"hydra.run.dir={tmp_path / 'run'}"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    report = (tmp_path / "run" / "report.md").read_text()
    axis = report.split("## Model-size axis", 1)[1]
    assert axis.index("| ViT-S (21.7M) | vits_hoi") < axis.index("| ViT-B (85.8M) | vitb_ego") < axis.index(
        "| ViT-L/256 (303.4M) | vitl_ego")
    assert "- vitl_hoi: left out: no published checkpoint for vitl on hoi" in report
    assert "- vitb_hoi (in the paper figure): not in this study (no published checkpoint" in report


@pytest.mark.parametrize("override, message", [
    ("model=vitx", "unknown model 'vitx'; available: ['vitb', 'vitl', 'vits']"),
    ("data=[hoi,imagenet]", "unknown data 'imagenet'; available: ['ego', 'hoi']"),
    ("cells=[vitl_imagenet]", "unknown cell 'vitl_imagenet': a cell is <model>_<data> of models ['vits', 'vitb', 'vitl']")])
def test_an_unknown_size_or_dataset_is_one_error_with_the_known_ones(tmp_path, override, message):
    env = {**os.environ, "MVP_TR_HOME": str(tmp_path / "home"), "HF_HUB_OFFLINE": "1"}
    out = subprocess.run([sys.executable, "-m", "recipes.scale", override, f"hydra.run.dir={tmp_path / 'run'}"],
                         capture_output=True, text=True, env=env, cwd=ROOT)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and lines[0].startswith(f"error: {message}"), out.stderr[-2000:]
