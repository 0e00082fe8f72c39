"""``vc1`` family (beyond the paper): VC-1 ViT-B/L (Majumdar et al. 2023, eai-vc).

VC-1 is a MAE-pretrained timm-layout ViT (ViT-B 768/12/12, ViT-L 1024/24/16, patch 16); its
``{"model": sd}`` checkpoints keep MAE's decoder and ``mask_token``, which are dropped. Feature =
CLS after the final LayerNorm. Preprocessing as eai-vc: Resize 256 bicubic, CenterCrop 224,
ImageNet mean/std. The ``vc1`` alias is ViT-L, the model the VC-1 paper calls VC-1.
"""

from __future__ import annotations

from .mae import MAE_DROP, arch_params, build_mae, load_vit, vit_feature_dims
from .registry import register_encoder

for _arch, _short in (("vit_base", "b"), ("vit_large", "l")):
    _d = arch_params(_arch)["embed_dim"]
    register_encoder(
        f"vc1_{_arch}", aliases=("vc1",) if _short == "l" else (), build=build_mae, load=load_vit, family="vc1",
        arch=_arch, embed_dim=_d, feature_dims=vit_feature_dims(_d), resize="shortest", resize_size=256,
        interpolation="bicubic", allow_unexpected=MAE_DROP, paper=False, file=f"vc1_vit{_short}.pth",
        url=f"https://dl.fbaipublicfiles.com/eai-vc/vc1_vit{_short}.pth", licence="CC-BY-NC-4.0 (facebookresearch/eai-vc)",
        source=f"VC-1 ViT-{_short.upper()} (eai-vc)", params=arch_params(_arch))
