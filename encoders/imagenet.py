"""``imagenet`` family: supervised ImageNet encoders (the paper's supervised baselines).

* ``sup_vit_base.in1k``: timm ``vit_base_patch16_224.augreg_in1k`` (alias ``imagenet``, the
  paper's supervised ImageNet ViT-B comparison: labels of ImageNet-1k only); feature = CLS after the
  final LayerNorm; timm's eval preprocessing (bicubic shortest side 248, centre crop 224, mean/std 0.5).
* ``sup_vit_base.in21k``: timm ``vit_base_patch16_224.augreg_in21k`` (alias ``imagenet21k``): the
  same architecture and preprocessing supervised on ImageNet-21k's 14M images, beyond the paper.
* ``sup_resnet50.tv_in1k``: timm ``resnet50.tv_in1k`` (torchvision's weights), global-pool 2048-d.
* ``sup_vit_small.mvp_in``: MVP's supervised ImageNet ViT-S — MVP's **12-head** architecture and
  MVP's preprocessing (bilinear resize to 224, ImageNet mean/std).

timm weights come from the Hugging Face Hub (``model.safetensors``), downloaded by our verified
downloader; the classifier head is allow-listed and dropped.
"""

from __future__ import annotations

import torch.nn as nn

from mvp_tr.core.checkpoint import strict_load

from encoders.timm_support import hf_url, strip_module_prefix, timm_preprocessing
from .mae import FEATURES, MAE_DROP, ViTFeatures, arch_params, build_mae, load_vit, vit_feature_dims
from .registry import EncoderCfg, register_encoder


class Pooled(nn.Module):
    """A timm model built with ``num_classes=0``: its forward is the pooled feature ``[N, D]``."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x):
        return self.model(x)


def build_timm(cfg: EncoderCfg, feature: str) -> nn.Module:
    """timm model of ``cfg.params["timm_name"]`` (no head); ViTs get a feature mode."""
    import timm

    kw = dict(cfg.params.get("timm_kwargs", {}))
    m = timm.create_model(cfg.params["timm_name"], pretrained=False, num_classes=0, **kw)
    return ViTFeatures(m, feature) if feature in FEATURES else Pooled(m)


def load_timm(backbone: nn.Module, sd: dict, meta: dict, cfg: EncoderCfg, source: str) -> None:
    """Strict load of a timm-format state dict; the head / allow-listed prefixes are dropped.

    A ``pos_embed`` trained at another resolution (DINOv2: 518 px) is resampled to the entry's
    grid with timm's own ``resample_abs_pos_embed``.
    """
    target = backbone.vit if isinstance(backbone, ViTFeatures) else backbone.model
    sd = strip_module_prefix(sd)
    pe = sd.get("pos_embed")
    if pe is not None and hasattr(target, "pos_embed") and pe.shape != target.pos_embed.shape:
        from timm.layers import resample_abs_pos_embed

        prefix = 0 if getattr(target, "no_embed_class", False) else target.num_prefix_tokens
        sd = dict(sd, pos_embed=resample_abs_pos_embed(pe, new_size=target.patch_embed.grid_size,
                                                       num_prefix_tokens=prefix))
    strict_load(target, sd, allow_unexpected=cfg.allow_unexpected, source=source)


def timm_entry(timm_tag: str, **kw) -> dict:
    """Common EncoderCfg fields of a timm Hub-backed entry."""
    hub = f"timm/{timm_tag}"
    params = {"hf_hub": hub, "hf_file": "model.safetensors", **kw.pop("params", {})}
    return dict(file=f"timm--{timm_tag}.safetensors", url=hf_url(hub), container_key=None, params=params, **kw)


_vit_dims = vit_feature_dims(768)
register_encoder(  # first, so the untagged sup_vit_base is the paper's ImageNet-1k model
    "sup_vit_base.in1k", aliases=("imagenet",), build=build_timm, load=load_timm, family="imagenet", arch="vit_base",
    embed_dim=768, feature_dims=_vit_dims, allow_unexpected=("head.",),
    source="supervised ImageNet-1k ViT-B/16 (timm augreg, Steiner et al. 2021)",
    **timm_entry("vit_base_patch16_224.augreg_in1k", **timm_preprocessing("vit_base_patch16_224.augreg_in1k"),
                 params={"timm_name": "vit_base_patch16_224.augreg_in1k", "embed_dim": 768, "depth": 12,
                         "num_heads": 12, "patch_size": 16, "img_size": 224}))
register_encoder(
    "sup_vit_base.in21k", aliases=("imagenet21k",), paper=False, build=build_timm, load=load_timm, family="imagenet", arch="vit_base",
    embed_dim=768, feature_dims=_vit_dims, allow_unexpected=("head.",),
    source="supervised ImageNet-21k ViT-B/16 (timm augreg, Steiner et al. 2021)",
    **timm_entry("vit_base_patch16_224.augreg_in21k", **timm_preprocessing("vit_base_patch16_224.augreg_in21k"),
                 params={"timm_name": "vit_base_patch16_224.augreg_in21k", "embed_dim": 768, "depth": 12,
                         "num_heads": 12, "patch_size": 16, "img_size": 224}))
register_encoder(
    "sup_resnet50.tv_in1k", build=build_timm, load=load_timm, family="imagenet", arch="resnet50", embed_dim=2048,
    feature="pool", allow_unexpected=("fc.",), source="supervised ImageNet-1k ResNet-50 (torchvision weights via timm)",
    **timm_entry("resnet50.tv_in1k", **timm_preprocessing("resnet50.tv_in1k"), params={"timm_name": "resnet50.tv_in1k"}))
register_encoder(
    "sup_vit_small.mvp_in", build=build_mae, load=load_vit, family="imagenet", arch="vit_small", embed_dim=384,
    feature_dims=vit_feature_dims(384), file="sup_pretrain_imagenet_vit_small.pth",
    url="https://berkeley.box.com/shared/static/95a4ncqrh1o7llne2b1gpsfip4dt65m4.pth", md5_prefix="f8f23b",
    allow_unexpected=("head.", *MAE_DROP), licence="see github.com/ir413/mvp",
    source="MVP, supervised ImageNet ViT-S (12 heads)", params=arch_params("vit_small"))
