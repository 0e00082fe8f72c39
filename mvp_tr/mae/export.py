"""The encoder-only export of a pre-trained MAE, in the MAE/MVP container the encoder zoo loads.

``encoder.pth`` holds ``{"model": sd, "meta": meta}`` and ``encoder.safetensors`` the same state dict
with the meta as JSON in its header. The state dict is the timm ViT's own (``patch_embed``,
``cls_token``, ``pos_embed``, ``blocks``, ``norm``): timm and
``encoders.create_encoder("mae_vit_<arch>", weights=path)`` load it strictly.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from encoders.registry import IMAGENET_MEAN, IMAGENET_STD
from mvp_tr.mae.model import MAEConfig, MaskedAutoencoder

__all__ = ["encoder_meta", "export_encoder"]


def encoder_meta(model: MAEConfig, sources: dict[str, int], *, frames: int, epochs: float, steps: int) -> dict:
    """The plain-data ``meta`` of an export: architecture, input size, what it was trained on and for how long.

    Args:
        model: the MAE's config.
        sources: images per data source (``{"sim": 12000}``, ``{"folder": 4}``…).
        frames: images in the training set.
        epochs: epochs actually done (a time-limited run stops early); steps: optimizer steps done.

    Example:
        >>> encoder_meta(MAEConfig(arch="vit_tiny", img_size=112), {"sim": 8}, frames=8, epochs=1,
        ...              steps=2)["description"]
        'pretrained here on 8 sim frames, 1 epochs'
    """
    if set(sources) == {"sim"}:
        desc = f"pretrained here on {frames:,} sim frames, {epochs:g} epochs"
    else:
        src = ", ".join(f"{k} {v:,}" for k, v in sources.items())
        desc = f"pretrained here on {frames:,} frames ({src}), {epochs:g} epochs"
    g = model.img_size // model.patch_size
    return {"description": desc, "arch": "mae_" + model.arch if model.arch != "custom" else "custom",
            "embed_dim": model.embed_dim, "depth": model.depth, "num_heads": model.num_heads,
            "patch_size": model.patch_size, "img_size": model.img_size,
            "pos_embed_shape": [1, 1 + g * g, model.embed_dim], "frames": frames, "sources": dict(sources),
            "epochs": epochs, "steps": steps, "mask_ratio": model.mask_ratio, "norm_pix_loss": model.norm_pix_loss,
            "feature": "cls after final LayerNorm", "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)}


def export_encoder(model: MaskedAutoencoder, path: str | os.PathLike, meta: dict) -> Path:
    """Write the encoder alone: ``path`` (``{"model": sd, "meta": meta}``) and its ``.safetensors`` twin.

    Both are written atomically, the ``.safetensors`` first, so a finished ``.pth`` always has its twin.

    Example:
        >>> export_encoder(mae, "run/encoder.pth", {"description": "pretrained here"})  # doctest: +SKIP
    """
    from mvp_tr.core.checkpoint import atomic_save, save_state_dict_file

    path = Path(path)
    sd = {k: v.detach().cpu().contiguous().clone() for k, v in model.encoder.state_dict().items()}
    save_state_dict_file(sd, path.with_suffix(".safetensors"),
                         metadata={"meta": json.dumps(meta), "description": str(meta.get("description", ""))})
    atomic_save({"model": sd, "meta": meta}, path)
    return path
