"""MAE pre-training (He et al. 2021) as the paper uses it: ``model`` / ``data`` / ``engine``, as in the MAE repo.

Public API::

    MAEConfig, MaskedAutoencoder                     # mvp_tr.mae.model
    DataConfig, build_dataset, extract_video_frames  # mvp_tr.mae.data
    PretrainConfig, pretrain, export_encoder         # mvp_tr.mae.engine
    mae_sim_path(progress=True) -> Path     # mvp_tr.mae.sim: the project's own pre-trained ViT-tiny (built once)
    mae_sim_file() -> Path                  # where it is cached (nothing built)
    mae_sim_info(path=None) -> dict         # its schedule, and whether the cached file finished it
    mae_sim_config_equal(cfg) -> bool       # whether a config makes exactly the default's weights

Importing this package is light; the submodules load torch / timm when used.
"""
