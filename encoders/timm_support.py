"""Small helpers shared by the timm-backed families (mae, imagenet, vc1, dinov2)."""

from __future__ import annotations

import math
from typing import Any

import torch


def timm_preprocessing(tag: str) -> dict[str, Any]:
    """EncoderCfg preprocessing fields from timm's pretrained cfg of ``tag`` (read offline).

    timm's eval transform resizes the shortest side to ``floor(S / crop_pct)`` and centre-crops S.

    Example:
        >>> timm_preprocessing("resnet50.tv_in1k")["resize_size"]
        256
    """
    from timm.models import get_pretrained_cfg

    c = get_pretrained_cfg(tag)
    if c is None:
        raise ValueError(f"timm has no pretrained cfg {tag!r}")
    s = int(c.input_size[-1])
    crop = float(c.crop_pct or 1.0)
    return {"resize": "shortest", "resize_size": int(math.floor(s / crop)), "interpolation": c.interpolation or "bicubic",
            "mean": tuple(float(v) for v in c.mean), "std": tuple(float(v) for v in c.std), "licence": c.license or "unknown"}


def hf_url(hub_id: str, filename: str = "model.safetensors", revision: str = "main") -> str:
    """Download URL of a file in a Hugging Face Hub repository."""
    return f"https://huggingface.co/{hub_id}/resolve/{revision}/{filename}"


def strip_module_prefix(sd: dict[str, torch.Tensor], prefix: str = "module.") -> dict[str, torch.Tensor]:
    """Drop a prefix that every key carries (DataParallel's ``module.``); other dicts unchanged."""
    if sd and all(k.startswith(prefix) for k in sd):
        return {k[len(prefix):]: v for k, v in sd.items()}
    return sd
