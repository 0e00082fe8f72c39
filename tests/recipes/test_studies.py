"""recipes.sample_complexity (cells, nested demo subsets, resume, report) and recipes.report, on tiny configs."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from mvp_tr.core.errors import UserError
from recipes import report as report_recipe
from recipes.studies import run_study
from tests import ROOT

TINY = ["task=reach_block", "encoders=[scratch_convnet]", "variations=1", "image_size=64", "bc_end_to_end.epochs=1",
        "bc_end_to_end.warmup_epochs=0", "progress=false"]


def _cfg(*overrides):
    with initialize_config_dir(version_base=None, config_dir=str(ROOT / "recipes" / "conf")):
        return OmegaConf.to_container(compose("sample_complexity", overrides=[*TINY, *overrides]), resolve=True)


def test_sample_complexity_cells_nested_demos_resume_and_report(tmp_path):  # 4 tiny compare cells
    c = _cfg("demos=[1,2]", "seeds=[0,1]", f"data_root={tmp_path / 'data'}")
    assert c["eval_envs"] is None and c["split"] == "test"  # the compare config is the base
    log = []
    report = run_study("sample_complexity", c, tmp_path / "run", demos=c["demos"], seeds=c["seeds"], title="t",
                       echo=log.append)
    # 2 seeds: the seed-level test cannot resolve a modest difference, and the study says so before any work
    assert any(line.startswith("[sample_complexity] warning: 2 seeds") for line in log[:5]), log[:5]
    cells = sorted(p.name for p in (tmp_path / "run" / "cells").iterdir())
    assert cells == ["demos001-seed0", "demos001-seed1", "demos002-seed0", "demos002-seed1"]
    res = {n: json.loads((tmp_path / "run" / "cells" / n / "results.json").read_text()) for n in cells}
    assert {r["study"] for r in res.values()} == {"sample_complexity"}
    assert [res[n]["seed"] for n in cells] == [0, 1, 0, 1] and res["demos001-seed1"]["config"]["bc"]["seed"] == 1
    enc = res["demos001-seed0"]["encoders"]["scratch_convnet"]
    assert enc["family"] == "scratch" and enc["params_m"] > 0  # the models table's columns
    # nested subsets: the 1-demo cell trained on the first episode of the seed's 2-demo set (one folder per seed)
    demos = sorted(p.name for p in (tmp_path / "data" / "demos").iterdir())
    assert demos == ["reach_block-wrist-64px-seed0", "reach_block-wrist-64px-seed1"]
    text = report.read_text()
    assert "| default | 2 | scratch_convnet |" in text and "/2) |" in text  # 2 seeds x 1 variation
    assert (tmp_path / "run" / "sample_complexity_reach_block.png").exists()
    assert "reaches the best other encoder" not in text  # one encoder: nothing to reach
    # resume: the same command again recomputes nothing
    log.clear()
    run_study("sample_complexity", c, tmp_path / "run", demos=c["demos"], seeds=c["seeds"], title="t", echo=log.append)
    assert sum("skipped" in line for line in log) == 4 and not any("running" in line for line in log)
    # a compare run (e.g. a Hydra multirun job rerun in the same sweep dir) resumes the same way
    from mvp_tr.study.compare import run_compare
    from recipes.compare import compare_kwargs

    cell = tmp_path / "run" / "cells" / "demos002-seed1"
    kwargs = {**compare_kwargs(c), "demos": 2, "seed": 1, "bc": {**c["bc"], "seed": 1},
              "bc_end_to_end": {**c["bc_end_to_end"], "seed": 1}, "augment": {**c["augment"], "seed": 1}}
    log.clear()
    assert run_compare(**kwargs, run_dir=cell, resume=True, echo=log.append) == res["demos002-seed1"]
    assert log == [f"[compare] {cell} already holds the results of this config: not recomputed"]


def test_a_study_refuses_cells_of_another_config_before_any_work_unless_overwrite(tmp_path):  # 1 tiny cell
    c = _cfg("demos=[1]", "seeds=[0]", f"data_root={tmp_path / 'data'}")
    assert c["overwrite"] is False  # the compare config's key, the base of every study
    cell = tmp_path / "run" / "cells" / "demos001-seed0"
    (cell / "policies" / "mae_sim").mkdir(parents=True)  # a run of another config (encoders) that stopped
    (cell / "run.json").write_text(json.dumps({"config_hash": "0123456789abcdef"}))
    study = dict(demos=c["demos"], seeds=c["seeds"], title="t", echo=lambda *_: None)
    with pytest.raises(UserError, match=rf"^1 cell\(s\) of {tmp_path / 'run' / 'cells'} hold another config's outputs, "
                                        rf"e.g. {cell} holds the outputs of another config \(policies, run.json; "
                                        r"config_hash 0123456789abcdef; .*pass overwrite=true to replace those cells"):
        run_study("sample_complexity", c, tmp_path / "run", **study)
    assert not (tmp_path / "data").exists()  # before any work
    run_study("sample_complexity", {**c, "overwrite": True}, tmp_path / "run", **study)
    assert sorted(p.name for p in (cell / "policies").iterdir()) == ["scratch_convnet"]  # the other config's: gone
    assert json.loads((cell / "run.json").read_text())["config_hash"] == \
        json.loads((cell / "results.json").read_text())["config_hash"]


@pytest.mark.parametrize("override,message", [
    ("demos=[40,20]", "strictly increasing"),
    ("demos=[]", "non-empty list of positive integers"),
    ("seeds=[]", "seeds must be a non-empty list"),
    ("seeds=[0,0]", "seeds must be distinct"),
    ("encoders=[no_such_encoder]", "no_such_encoder"),
])
def test_sample_complexity_bad_input_fails_before_any_work(tmp_path, override, message):
    c = _cfg(override, f"data_root={tmp_path / 'data'}")
    with pytest.raises(UserError, match=message):
        run_study("sample_complexity", c, tmp_path / "run", demos=c["demos"], seeds=c["seeds"], title="t",
                  echo=lambda *_: None)
    assert not (tmp_path / "data").exists() and not (tmp_path / "run").exists()


def test_report_command_pools_runs_and_errors_in_one_line(tmp_path, capsys):
    for s in range(2):
        (tmp_path / f"r{s}").mkdir()
        (tmp_path / f"r{s}" / "results.json").write_text(json.dumps({
            "task": "pick_cube", "demos": 80, "seed": s, "variations": 4, "config": {"bc": {"seed": s}},
            "encoders": {"a": {"name": "x", "weights": "w", "successes": [True, True, False, s == 0]}}}))
    report_recipe.main([str(tmp_path), "--out", str(tmp_path / "out")])
    assert "2 runs pooled" in capsys.readouterr().out
    assert "| default | 80 | a | 62.5% (5/8) |" in (tmp_path / "out" / "report.md").read_text()
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as exit_info:
        report_recipe.main([str(tmp_path / "empty")])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and err[0].startswith("error: no results.json under")


@pytest.mark.slow
def test_multirun_on_the_joblib_launcher_then_one_report(tmp_path):  # ~60 s: two parallel compare jobs, twice
    """hydra/launcher=local (recipes/conf/hydra/launcher/local.yaml) runs a seed sweep in parallel processes;
    recipes.report pools the jobs over seeds; a rerun in the same sweep dir recomputes nothing."""
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher", reason="the joblib launcher is in the [dev] and [sweep] extras")
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "recipes.compare", "-m", "hydra/launcher=local", "hydra.launcher.n_jobs=2",
           "seed=0,1", "demos=1", *TINY, f"data_root={tmp_path / 'data'}", f"hydra.sweep.dir={sweep}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert sorted(p.parent.name for p in sweep.rglob("results.json")) == ["0", "1"]
    report_recipe.main([str(sweep)])
    assert "| default | 1 | scratch_convnet |" in (sweep / "report.md").read_text()
    again = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and again.stdout.count("not recomputed") == 2, again.stdout[-2000:]


def _ablate_cfg(*overrides):
    with initialize_config_dir(version_base=None, config_dir=str(ROOT / "recipes" / "conf")):
        return OmegaConf.to_container(compose("ablate", overrides=[*TINY, "demos=1", "seeds=[0]", *overrides]), resolve=True)


def test_ablate_modality_runs_one_cell_per_condition_and_labels_them(tmp_path):  # 3 tiny compare cells
    c = _ablate_cfg("study=modality", f"data_root={tmp_path / 'data'}")
    report = run_study("ablate/modality", c, tmp_path / "run", demos=c["demos"], seeds=c["seeds"], title="t",
                       conditions=c["studies"]["modality"], echo=lambda *_: None)
    cells = sorted(p.name for p in (tmp_path / "run" / "cells").iterdir())
    assert cells == ["image_and_proprio-demos001-seed0", "image_only-demos001-seed0", "proprio_only-demos001-seed0"]
    only = json.loads((tmp_path / "run" / "cells" / cells[1] / "results.json").read_text())
    assert only["config"]["controller"]["use_state"] is False and only["config"]["controller"]["use_image"] is True
    text = report.read_text()
    assert only["condition"] == "image_only"  # the study's own name of the condition, first in its label
    for label in ("proprio_only (controller.use_image=False, controller.use_state=True)",
                  "image_only (controller.use_image=True, controller.use_state=False)"):
        assert f"| {label} | 1 | scratch_convnet |" in text
    assert len(list((tmp_path / "data" / "demos").iterdir())) == 1  # one dataset serves every condition


def test_ablate_bad_overrides_and_missing_weights_fail_before_any_work(tmp_path):
    c = _ablate_cfg(f"data_root={tmp_path / 'data'}")
    with pytest.raises(UserError, match="'controller.no_such' is not a key of the compare config"):
        run_study("ablate/x", c, tmp_path / "run", demos=1, seeds=[0], title="t",
                  conditions={"a": {"controller.no_such": 1}}, echo=lambda *_: None)
    with pytest.raises(UserError, match=r"(?s)mae_vit_small.*clip_rn50|clip_rn50.*mae_vit_small"):
        run_study("ablate/finetune", c, tmp_path / "run", demos=1, seeds=[0], title="t",
                  conditions=c["studies"]["finetune"], echo=lambda *_: None)
    assert not (tmp_path / "data").exists() and not (tmp_path / "run").exists()


def test_ablate_augmentation_caches_k_copies_per_pixel_condition(tmp_path):  # 3 tiny frozen-encoder cells
    c = _ablate_cfg("study=augmentation", "encoders=[mae_sim_random]", "bc.epochs=2", "bc.warmup_epochs=0",
                    "augment.copies=2", f"data_root={tmp_path / 'data'}")
    conditions = {k: c["studies"]["augmentation"][k] for k in ("none", "shift", "joint_noise")}
    report = run_study("ablate/augmentation", c, tmp_path / "run", demos=c["demos"], seeds=c["seeds"], title="t",
                       conditions=conditions, echo=lambda *_: None)
    cells = {p.name.split("-")[0]: json.loads((p / "results.json").read_text())
             for p in (tmp_path / "run" / "cells").iterdir()}
    assert "augment" not in cells["none"]["config"]                 # off: the config of runs made before it
    assert cells["shift"]["config"]["augment"]["shift"] == 8
    folders = sorted(json.loads((p / "cache.json").read_text())["copies"]
                     for p in (tmp_path / "data" / "features").iterdir() if p.is_dir())
    assert folders == [1, 2]                                          # plain (none + joint noise) and 2 shifted copies
    text = report.read_text()
    assert "augment.shift=8" in text and "augment.joint_noise=0.01" in text


def test_a_cell_and_its_compare_run_hash_alike(tmp_path):
    """What a study cell checks (``Cell.hash``) is what its compare run records (``compare_hash``),
    with every option of the real compare config, Ray's included."""
    from mvp_tr.study.compare import compare_hash
    from mvp_tr.study.cells import Cell
    from recipes.compare import compare_kwargs

    for extra in ([], ["ray.workers=2", "ray.address=auto"], ["augment.shift=4"]):
        cfg = compare_kwargs(_cfg(f"data_root={tmp_path}", *extra))
        assert Cell("c", tmp_path, cfg).hash == compare_hash({**cfg, "run_dir": tmp_path, "resume": True})
    base = compare_kwargs(_cfg(f"data_root={tmp_path}", "ray.workers=2"))
    moved = compare_kwargs(_cfg(f"data_root={tmp_path}", "ray.workers=2", "ray.address=head:6379"))
    assert compare_hash(base) == compare_hash(moved)                     # where Ray runs is not a result
    assert compare_hash(base) != compare_hash(compare_kwargs(_cfg(f"data_root={tmp_path}")))   # N is (the demos)
