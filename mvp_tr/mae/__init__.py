"""MAE pre-training (He et al. 2021) as the paper uses it: ``model`` / ``data`` / ``engine``, as in the MAE repo.

Public API::

    MAEConfig, MaskedAutoencoder                     # mvp_tr.mae.model
    DataConfig, build_dataset, extract_video_frames  # mvp_tr.mae.data
    PretrainConfig, pretrain, export_encoder         # mvp_tr.mae.engine
    embedded_encoder_path(progress=True) -> Path     # the project's own pre-trained ViT-tiny

Importing this package is light; the submodules load torch / timm when used.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
from pathlib import Path

__all__ = ["embedded_encoder_path"]


def _embedded_config():
    from mvp_tr.mae.engine import embedded_config

    return embedded_config()


def embedded_encoder_path(progress: bool = True) -> Path:
    """The project's own MAE encoder (ViT-tiny/16, pre-trained on rendered sim frames), built once.

    On first use this renders the sim frames and runs the embedded default pre-training
    (``python -m recipes.pretrain`` with no arguments; ≤ 10 minutes on 2 cores) with a
    progress bar, then caches ``encoder.pth`` (+ ``.safetensors``) under
    ``mvp_tr.core.paths.cache_dir("pretrained")``. The cache name carries a hash of the
    configuration, so a changed default builds a new file. An interrupted build resumes from
    its last checkpoint; concurrent callers wait on a file lock. The checkpoint's
    ``meta["description"]`` reads "pretrained here on N sim frames, E epochs";
    ``meta["img_size"]`` (112) and ``meta["pos_embed_shape"]`` (``[1, 50, 192]``) record its
    input size; ``encoders.create_encoder("mae_vit_tiny", weights=path)`` builds the ViT at the
    declared 112 px and resizes frames to it.

    Args:
        progress: show progress bars while building.

    Returns:
        Path of the cached ``encoder.pth``.

    Example:
        >>> from mvp_tr.mae import embedded_encoder_path
        >>> path = embedded_encoder_path()  # doctest: +SKIP
        >>> path.name  # doctest: +SKIP
        'mae_vit_tiny_sim112_3f2a9c1b0d.pth'
    """
    from mvp_tr.core.paths import cache_dir

    cfg = _embedded_config()
    spec = {k: v for k, v in cfg.to_dict().items() if k not in ("progress", "resume", "logger")}
    spec["data"] = {k: v for k, v in spec["data"].items() if k != "num_workers"}
    blob = json.dumps(spec, sort_keys=True, default=str)
    tag = hashlib.sha256(blob.encode()).hexdigest()[:10]
    root = cache_dir("pretrained")
    dest = root / f"mae_{cfg.model.arch}_sim{cfg.model.img_size}_{tag}.pth"
    if dest.exists() and dest.with_suffix(".safetensors").exists():
        return dest
    with open(root / f".{dest.stem}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if dest.exists() and dest.with_suffix(".safetensors").exists():
            return dest
        from mvp_tr.mae.engine import pretrain

        cfg.progress = progress
        # no DataLoader worker: spawned workers re-import the caller's __main__, which breaks scripts
        # without a main guard; crops are seeded per sample, so the result does not depend on it
        cfg.data.num_workers = 0
        run_dir = root / f"run_{dest.stem}"
        summary = pretrain(cfg, run_dir)
        src = Path(summary["encoder"])
        for a, b in ((src.with_suffix(".safetensors"), dest.with_suffix(".safetensors")), (src, dest)):
            tmp = b.with_name(f".{b.name}.tmp")
            shutil.copyfile(a, tmp)
            os.replace(tmp, b)
    return dest
