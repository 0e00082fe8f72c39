"""MAE pre-training entry point: Hydra config -> :func:`mvp_tr.mae.engine.pretrain`.

Examples::

    python -m recipes.pretrain                               # sim default (sim frames, ViT-tiny)
    python -m recipes.pretrain model=vit_tiny data.root=/data/frames epochs=2 batch_size=32 \\
        seed=0 checkpoint_every=100 resume=auto hydra.run.dir=runs/mae_tiny
    torchrun --standalone --nproc_per_node=2 -m recipes.pretrain model=vit_small data=folder data.root=/data
    python -m recipes.pretrain model=vit_base data=ego data.base=/datasets   # the paper's Ego mixture

Writes into the Hydra run dir: ``checkpoints/``, ``logs/`` (CSV or TensorBoard scalars),
``recon/final.png`` and ``encoder.pth`` + ``encoder.safetensors``; prints the run dir last.
"""

from __future__ import annotations

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from mvp_tr.mae.config import PretrainConfig
from mvp_tr.mae.engine import pretrain
from mvp_tr.mae.model import MAEConfig


def schema_node():
    """What ``pretrain.yaml`` is composed onto: :class:`PretrainConfig`'s types and defaults, with the model
    at :class:`MAEConfig`'s own defaults (the paper's decoder), so that each ``model/`` group file states
    only how its model differs (the sim models read theirs from ``mae_sim_config``)."""
    node = OmegaConf.structured(PretrainConfig)
    node.model = OmegaConf.structured(MAEConfig)  # the class's defaults (sizes left to the arch), not an instance's
    return node


ConfigStore.instance().store(name="pretrain_schema", node=schema_node())


def to_config(cfg: DictConfig) -> PretrainConfig:
    """The validated :class:`PretrainConfig` of a composed Hydra config (runs ``__post_init__`` checks)."""
    return OmegaConf.to_object(cfg)


@hydra.main(version_base=None, config_path="conf/pretrain", config_name="pretrain")
def main(cfg: DictConfig) -> None:
    from recipes.cli import setup_process, user_errors

    setup_process("pretrain")
    run_dir = HydraConfig.get().runtime.output_dir
    with user_errors():
        pretrain(to_config(cfg), run_dir)
    print(run_dir)


def cli() -> None:
    """The command line (``python -m recipes.pretrain``, ``mvp-pretrain``): every override checked first."""
    from recipes.cli import CONF_DIR, entry

    entry(main, "pretrain", config_dir=CONF_DIR / "pretrain")


if __name__ == "__main__":
    cli()
