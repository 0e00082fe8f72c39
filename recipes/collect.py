"""Record expert demonstrations for a task: ``python -m recipes.collect task=reach_block demos=20``.

Overrides: ``task=``, ``demos=``, ``seed=``, ``'cameras=[wrist,table]'``, ``image_size=``,
``max_steps=``, ``num_envs=`` (N simulator processes), ``data_root=``, ``hydra.run.dir=``. The dataset goes to
``mvp_tr.data.demo_dir(...)`` (reused by ``recipes.compare``); its path is printed last.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf


def run(cfg: DictConfig):
    """Check ``cfg`` (a mistake is a :class:`~mvp_tr.core.errors.UserError` before the simulator is
    built), then collect (or reuse) the demos it describes; returns the EpisodeDataset."""
    from mvp_tr.data import collect_task_demos
    from mvp_tr.study.inputs import check_count, check_env_inputs

    cameras = OmegaConf.to_container(cfg.cameras) if OmegaConf.is_config(cfg.cameras) else cfg.cameras
    env_cfg = check_env_inputs(cfg.task, cameras=cameras, image_size=cfg.image_size, seed=cfg.seed,
                               max_steps=cfg.max_steps, env_cfg={"robot": cfg.robot,
                                                                 "menagerie_path": cfg.menagerie_path})
    check_count("demos", cfg.demos, example="demos=20")
    if cfg.max_attempts is not None:
        check_count("max_attempts", cfg.max_attempts, example="max_attempts=100 (or null)")
    if cfg.num_envs is not None:
        check_count("num_envs", cfg.num_envs, example="num_envs=4 (or null: one env in this process)")
    return collect_task_demos(
        cfg.task, cfg.demos, cameras=cameras, image_size=cfg.image_size, seed=cfg.seed,
        data_root=cfg.data_root, max_steps=cfg.max_steps, only_success=cfg.only_success,
        max_attempts=cfg.max_attempts, progress=cfg.progress, env_cfg=env_cfg, num_envs=cfg.num_envs)


@hydra.main(version_base=None, config_path="conf", config_name="collect")
def main(cfg: DictConfig) -> None:
    from recipes.cli import setup_process, user_errors

    setup_process("collect")
    with user_errors():
        ds = run(cfg)
    print(f"{len(ds)} episodes, {ds.num_frames} frames, cameras {ds.cameras}, {ds.meta.get('image_size')} px")
    print(ds.root)


if __name__ == "__main__":
    from recipes.cli import entry

    entry(main, "collect")
