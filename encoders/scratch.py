"""``scratch`` family: randomly initialised encoders trained end to end with the policy.

The paper's from-scratch comparison (its architecture study) uses **ViT-B**, so the ``scratch``
alias is ``scratch_vit_base`` (MVP's ViT-B architecture: 768/12/12, CLS after the final LayerNorm).
ResNet-18 / ResNet-50 are torchvision's (``fc`` removed: 512 / 2048-d global-pool features).

``scratch_convnet`` is *beyond the paper*: a small 4-layer CNN at 96 px (embed 256) that makes
end-to-end BC practical on 2 CPU cores; pass it explicitly (``encoders=[scratch_convnet]``).
All of them take ImageNet-normalised input resized bilinearly to the input size.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .mae import ViTFeatures, arch_params, build_vit
from .registry import EncoderCfg, register_encoder

_RESNET_DIMS = {"resnet18": 512, "resnet50": 2048}


class ConvNet(nn.Module):
    """4 stride-2 conv blocks (GroupNorm + ReLU) and global average pooling.

    Shapes at 96 px: [N, 3, 96, 96] -> [N, 32, 48, 48] -> [N, 64, 24, 24] -> [N, 128, 12, 12]
    -> [N, 256, 6, 6] -> mean -> [N, 256]. About 0.4 M parameters, ~35 MMAC per frame.
    """

    def __init__(self, widths: tuple[int, ...] = (32, 64, 128, 256)):
        super().__init__()
        layers, c_in = [], 3
        for i, c in enumerate(widths):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=2, padding=k // 2), nn.GroupNorm(8, c), nn.ReLU(inplace=True)]
            c_in = c
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).mean(dim=(-2, -1))  # [N, C, h, w] -> [N, C]


def build_resnet(arch: str) -> nn.Module:
    """A torchvision ResNet with ``fc = Identity`` (global-pool features), random init."""
    import torchvision

    net = getattr(torchvision.models, arch)(weights=None)
    net.fc = nn.Identity()
    return net


def _build(cfg: EncoderCfg, feature: str) -> nn.Module:
    if cfg.arch == "vit_base":
        return ViTFeatures(build_vit("vit_base"), feature)
    if cfg.arch in _RESNET_DIMS:
        return build_resnet(cfg.arch)
    if cfg.arch == "convnet":
        return ConvNet()
    raise ValueError(f"scratch arch {cfg.arch!r} unknown")


def _load(backbone: nn.Module, sd: dict, meta: dict, cfg: EncoderCfg, source: str) -> None:
    """Scratch encoders can resume from their own saved state dicts (strict)."""
    from mvp_tr.core.checkpoint import strict_load

    strict_load(backbone, sd, source=source)


_COMMON = dict(family="scratch", trainable=True, licence="n/a (random init)", container_key="model")
register_encoder("scratch_vit_base", aliases=("scratch",), build=_build, load=_load, arch="vit_base", embed_dim=768,
                 source="random init, ViT-B (the paper's from-scratch comparison)",
                 params={k: v for k, v in arch_params("vit_base").items()}, **_COMMON)
for _arch, _dim in _RESNET_DIMS.items():
    register_encoder(f"scratch_{_arch}", build=_build, load=_load, arch=_arch, embed_dim=_dim,
                     source=f"random init, torchvision {_arch}", **_COMMON)
register_encoder("scratch_convnet", build=_build, load=_load, arch="convnet", embed_dim=256, input_size=96,
                 paper=False, source="random init, 4-layer CNN for CPU end-to-end BC (beyond the paper)", **_COMMON)
