"""recipes.scale: the (model x data) grid's cells, their sources and errors before any work, the
pre-training configs as Hydra composes them, the report's grid, and one tiny end-to-end run."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from mvp_tr import scale
from mvp_tr.core.errors import UserError
from recipes.scale import compose_pretrain
from tests import ROOT

MODELS = {"vits": {"encoder": "mae_vit_small"}, "vitl": {"encoder": "mae_vit_large_256"}}
DATA = {"hoi": {"published": {"vits": "mae_vit_small.mvp_hoi"}}, "ego": {"published": {}}}


@pytest.mark.parametrize("model, data, overrides", [
    ("vit_tiny_sim", "sim", []), ("vit_small_sim", "sim", ["data.sim_frames=3000"]),
    ("vit_base", "ego", ["data.base=/datasets"]), ("vit_small", "hoi", ["data.base=/d", "epochs=3"])])
def test_pretrain_configs_are_what_hydra_composes(model, data, overrides):
    import recipes.pretrain as rp

    with initialize_config_dir(version_base=None, config_dir=str(ROOT / "recipes" / "conf")):
        want = rp.to_config(compose("pretrain", overrides=[f"model={model}", f"data={data}", *overrides]))
    assert compose_pretrain(model, data, overrides).to_dict() == want.to_dict()


def test_the_embedded_preset_reuses_the_default_mae_for_one_cell():
    from mvp_tr.mae import embedded_config_equal
    from recipes.scale import pretrain_config_maker

    with initialize_config_dir(version_base=None, config_dir=str(ROOT / "recipes" / "conf" / "scale")):
        c = OmegaConf.to_container(compose("scale", overrides=["preset=embedded"]), resolve=True)
    assert c["task"] == "reach_block" and c["seeds"] == [0, 1, 2, 3, 4] and c["encoders"]  # compare's config is the base
    cells = scale.plan(c["model"], c["data"], model_defs=c["models"], data_defs=c["datasets"], weights=c["weights"],
                       pretrain=c["pretrain"], pretrain_config=pretrain_config_maker(c))
    assert [x.alias for x in cells] == ["tiny_sim3k", "tiny_sim12k", "small_sim3k", "small_sim12k"]
    assert [embedded_config_equal(x.pretrain_cfg) for x in cells] == [False, True, False, False]
    assert {x.pretrain_cfg.data.sim_frames for x in cells} == {3000, 12000}
    assert {x.pretrain_cfg.model.arch for x in cells} == {"vit_tiny", "vit_small"}


def test_cell_sources_in_order_and_every_problem_in_one_error(tmp_path, private_cache):
    run = tmp_path / "pretrain_run"
    run.mkdir()
    with pytest.raises(UserError) as e:
        scale.plan(["vits", "vitl"], ["hoi", "ego"], model_defs=MODELS, data_defs=DATA,
                   weights={"vitl_hoi": str(run), "vits_ego": str(tmp_path / "absent.pth")}, pretrain=False,
                   pretrain_config=None)
    msg = str(e.value)
    assert "nothing was run" in msg
    assert "vitl_hoi: weights.vitl_hoi=" in msg and "without encoder.pth" in msg          # a run dir not finished
    assert "vits_ego: weights.vits_ego=" in msg and "does not exist" in msg
    assert "vitl_ego: no published checkpoint for vitl on ego" in msg and "pretrain=true" in msg
    assert "mae_pretrain_hoi_vit_small.pth" in msg                                         # published, not placed
    for bad, match in [(dict(models=["vitx"]), "unknown model 'vitx'"), (dict(data=[]), "data must be a non-empty"),
                       (dict(models=["vits", "vits"]), "must not repeat"),
                       (dict(weights={"vitb_hoi": "x"}), "weights.vitb_hoi names no cell")]:
        kw = {"models": ["vits"], "data": ["hoi"], "weights": {}, **bad}
        with pytest.raises(UserError, match=match):
            scale.plan(kw["models"], kw["data"], model_defs=MODELS, data_defs=DATA, weights=kw["weights"],
                       pretrain=False, pretrain_config=None)


def test_pretrain_cells_need_their_data_on_this_machine(tmp_path):
    def make(m, d):
        return compose_pretrain("vit_small", d, [f"data.base={tmp_path if d == 'hoi' else '/nonexistent'}"])

    with pytest.raises(UserError, match=r"vitl_ego: .*missing source folders \(ego4d: /nonexistent/ego4d"):
        scale.plan(["vitl"], ["ego"], model_defs=MODELS, data_defs=DATA, weights={}, pretrain=True,
                   pretrain_config=make)
    for sub in ("epic_kitchens", "something_something", "100doh"):
        (tmp_path / sub).mkdir()
    cells = scale.plan(["vitl"], ["hoi"], model_defs=MODELS, data_defs=DATA, weights={}, pretrain=True,
                       pretrain_config=make)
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
    from mvp_tr.study import aggregate
    from mvp_tr.study_report import write_study_report

    docs = [_doc({"tiny_a": [0, 0, 0, 1], "tiny_b": [0, 1, 0, 1], "big_a": [1, 0, 1, 1], "big_b": [1, 1, 1, 1]}, s)
            for s in (0, 1)]
    text = write_study_report(aggregate(docs), tmp_path, title="Scale").read_text()
    assert "## Scale grid: reach_block · 80 demos · 2 seeds × 4 variations" in text
    assert "| tiny (5.5M) | 25.0% [" in text and "| big (21.7M) | 75.0% [" in text
    assert "- model tiny → big on a: tiny_a 25.0% → big_a 75.0%" in text
    assert "- data a → b with tiny: tiny_a 25.0% → tiny_b 50.0%" in text
    assert "- model and data together: tiny_a 25.0% → big_b 100.0%" in text
    assert (tmp_path / "scale_reach_block.png").stat().st_size > 0


def test_embedded_preset_end_to_end_on_a_tiny_grid(tmp_path):  # ~60 s: 3 tiny pre-trainings, one compare cell
    env = {**os.environ, "MVP_TR_HOME": str(tmp_path / "home"), "HF_HUB_OFFLINE": "1"}
    cmd = [sys.executable, "-m", "recipes.scale", "preset=embedded", "seeds=[0]", "demos=1", "variations=1",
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
    out = subprocess.run([sys.executable, "-m", "recipes.scale", "preset=embedded", override,
                          f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 2 and out.stderr.strip().splitlines()[-1].startswith(f"error: {message}"), out.stderr[-2000:]
    assert not (tmp_path / "home" / "pretrained").exists() and not (tmp_path / "home" / "sim_frames").exists()
