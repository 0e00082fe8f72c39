"""Record expert demonstrations for a task: ``python -m recipes.collect task=reach_block demos=20``.

Overrides: ``task=``, ``demos=``, ``seed=``, ``'cameras=[wrist,table]'``, ``image_size=``,
``max_steps=``, ``data_root=``, ``hydra.run.dir=``. The dataset goes to
``mvp_tr.data.demo_dir(...)`` (reused by ``recipes.compare``); its path is printed last.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf


def run(cfg: DictConfig):
    """Collect (or reuse) the demos described by ``cfg``; returns the EpisodeDataset."""
    from mvp_tr.data import collect_task_demos

    cameras = OmegaConf.to_container(cfg.cameras) if OmegaConf.is_config(cfg.cameras) else cfg.cameras
    return collect_task_demos(
        cfg.task, cfg.demos, cameras=cameras, image_size=cfg.image_size, seed=cfg.seed,
        data_root=cfg.data_root, max_steps=cfg.max_steps, only_success=cfg.only_success,
        max_attempts=cfg.max_attempts, progress=cfg.progress,
        env_cfg={"robot": cfg.robot, "menagerie_path": cfg.menagerie_path})


@hydra.main(version_base=None, config_path="conf", config_name="collect")
def main(cfg: DictConfig) -> None:
    from recipes._cli import setup_process

    setup_process("collect")
    from recipes._cli import user_errors

    with user_errors():
        ds = run(cfg)
    print(f"{len(ds)} episodes, {ds.num_frames} frames, cameras {ds.cameras}, {ds.meta.get('image_size')} px")
    print(ds.root)


if __name__ == "__main__":
    main()
