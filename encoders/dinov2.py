"""``dinov2`` family (beyond the paper): DINOv2 ViT-S/14 and ViT-B/14 (Oquab et al. 2023) through timm.

Built at 224 px (a 16×16 patch grid); the published 518-px ``pos_embed`` is resampled on load with
timm's ``resample_abs_pos_embed``. Feature = CLS after the final LayerNorm (also ``mean`` and
``patch``). Preprocessing as DINOv2's eval transform: Resize 256 bicubic, CenterCrop 224,
ImageNet mean/std.
"""

from __future__ import annotations

from .imagenet import build_timm, load_timm, timm_entry
from .mae import vit_feature_dims
from .registry import register_encoder

for _arch, _d, _heads in (("vits14", 384, 6), ("vitb14", 768, 12)):
    _tag = f"vit_{'small' if _arch == 'vits14' else 'base'}_patch14_dinov2.lvd142m"
    register_encoder(
        f"dinov2_{_arch}.lvd142m", aliases=("dinov2",) if _arch == "vitb14" else (), build=build_timm, load=load_timm,
        family="dinov2", arch=_arch, embed_dim=_d, feature_dims=vit_feature_dims(_d), resize="shortest",
        resize_size=256, interpolation="bicubic", paper=False, licence="apache-2.0", allow_unexpected=("mask_token",),
        source=f"DINOv2 ViT-{_arch[3].upper()}/14 (timm {_tag})",
        **timm_entry(_tag, params={"timm_name": _tag, "timm_kwargs": {"img_size": 224}, "embed_dim": _d,
                                   "num_heads": _heads, "patch_size": 14, "img_size": 224}))
