"""The paper's ablations as one override each: ``python -m recipes.ablate study=<name>``.

    python -m recipes.ablate study=modality task=reach_block 'seeds=[0,1,2]'
    python -m recipes.ablate study=camera task=pick_cube
    python -m recipes.ablate study=augmentation task=reach_block 'encoders=[mae_sim]' augment.copies=4
    python -m recipes.ablate study=scratch_arch task=reach_block demos=40
    python -m recipes.ablate study=finetune            # needs the published ViT-S HoI and CLIP RN50 files

Studies (``recipes/conf/ablate.yaml``, ``studies:``; add your own there): ``camera`` (wrist vs
table), ``modality`` (image and proprio, image only, proprio only), ``features`` (standardised vs
MVP's raw units), ``augmentation`` (none, colour jitter, shift, blur, grayscale, joint noise, all;
K = ``augment.copies`` cached copies per frame for frozen encoders), ``scratch_arch`` (ConvNet, ResNet-18/50, ViT-B from scratch), ``clip_arch`` (RN50
vs ViT-B/16), ``finetune`` (frozen vs fine-tuned ViT-S HoI and CLIP RN50). Each condition x seed is
one ``recipes.compare`` cell under ``<run dir>/cells/`` (resumable); then ``report.md`` and
``success.png`` (bars per condition and encoder with intervals over seeds) in the run dir. An
unknown study, a bad override or a missing weights file fails before any work.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf


@hydra.main(version_base=None, config_path="conf", config_name="ablate")
def main(cfg: DictConfig) -> None:
    from recipes.cli import setup_process

    setup_process("ablate")
    from mvp_tr.core.errors import UserError
    from recipes.cli import user_errors
    from recipes.studies import run_study

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    with user_errors():
        study = cfg.study
        if study not in cfg.studies:
            raise UserError(f"study={study!r} is unknown; choose one of {sorted(cfg.studies)} "
                            "(or add one under `studies:` in recipes/conf/ablate.yaml)")
        c = OmegaConf.to_container(cfg, resolve=True)
        report = run_study(f"ablate/{study}", c, run_dir, demos=c["demos"], seeds=c["seeds"],
                           title=f"Ablation {study}: {c['task']}", conditions=c["studies"][study])
    print(report.read_text().split("## Sources")[0])
    print(run_dir)


if __name__ == "__main__":
    from recipes.cli import entry

    entry(main, "ablate")
