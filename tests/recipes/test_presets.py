"""The paper-scale preset of recipes.compare (recipes/conf/preset/paper.yaml): what it sets, and that it fails
before any work, naming every missing file, where the published weights are not on the machine."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from recipes.cli import CONF_DIR
from tasks import list_tasks, task_class
from tests.recipes.test_cli import _one_error, _recipe


def _compose(*overrides, hydra: bool = False):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        cfg = compose("compare", overrides=list(overrides), return_hydra_config=hydra)
    return OmegaConf.to_container(cfg, resolve=False)


def test_the_paper_preset_is_the_papers_comparison_at_its_scale():
    cfg = _compose("+preset=paper", hydra=True)
    assert cfg["encoders"] == ["oracle_state", "mae", "clip", "imagenet", "scratch"]  # ViT-B each, and the bound
    assert (cfg["demos"], cfg["split"], cfg["variations"], cfg["device"]) == (80, "test", None, "cuda")
    assert (cfg["bc"]["epochs"], cfg["bc"]["warmup_epochs"]) == (400, 40)
    assert (cfg["bc_end_to_end"]["epochs"], cfg["bc_end_to_end"]["warmup_epochs"]) == (400, 40)  # MVP's, not 40
    params = cfg["hydra"]["sweeper"]["params"]
    xarm_tasks = {t for t in list_tasks() if getattr(task_class(t), "embodiment", None) == "xarm7"
                  and task_class(t).variant_of is None}  # the paper's six, not their harder variants
    assert set(params["task"].split(",")) == xarm_tasks and len(xarm_tasks) == 6
    assert len(params["seed"].split(",")) >= 3
    assert "JoblibLauncher" in cfg["hydra"]["launcher"]["_target_"]


def test_the_paper_preset_goes_to_slurm_with_one_override():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher",
                        reason="the SLURM launcher is the [sweep] extra: pip install -e '.[sweep]' -c constraints.txt")
    cfg = _compose("+preset=paper", "hydra/launcher=slurm", hydra=True)
    assert "Slurm" in cfg["hydra"]["launcher"]["_target_"]


def test_the_paper_preset_without_its_weights_is_one_error_naming_every_file(tmp_path):
    line = _one_error(_recipe("compare", "+preset=paper", "device=cpu", f"hydra.run.dir={tmp_path / 'r'}", timeout=120))
    assert line.startswith("error: 3 weight file(s) missing")
    for name in ("mae_vit_base.mvp_ego", "clip_vit_b16.openai", "sup_vit_base.in1k"):
        assert name in line
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("bad", ["+preset=papr"])
def test_an_unknown_preset_is_one_line(bad):
    assert "Could not find 'preset/papr'" in _one_error(_recipe("compare", bad, timeout=120))


def test_the_grid_contenders_are_the_sim_vits_with_the_grid_feature():
    """``'encoders=[mae_sim_grid,mae_sim_random_grid]'``: mae_sim and mae_sim_random but for the feature mode."""
    from mvp_tr.study.contenders import preflight, resolve_encoders

    defs = _compose()["encoder_defs"]
    grid, random_grid = resolve_encoders(["mae_sim_grid", "mae_sim_random_grid"], defs)
    cls, random_cls = resolve_encoders(["mae_sim", "mae_sim_random"], defs)
    assert (grid.name, grid.weights, grid.options) == (cls.name, cls.weights, {"feature": "grid"})
    assert (random_grid.name, random_grid.weights, random_grid.options) == (random_cls.name, random_cls.weights,
                                                                            {"feature": "grid"})
    assert preflight([random_grid]) == ["mae_sim_random_grid (mae_vit_tiny_112): random init"]
