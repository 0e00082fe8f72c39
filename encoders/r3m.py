"""``r3m`` family: R3M ResNet-18/34/50 (Nair et al. 2022), the paper's ResNet-50 baseline.

R3M's container is ``{"r3m": state_dict, "global_step": ...}`` with the visual trunk under
``module.convnet.*`` (a torchvision ResNet with ``fc = Identity``: 512 / 512 / 2048-d) and the
language heads under ``module.lang_enc.*`` / ``module.lang_rew.*``, which are allow-listed and
dropped. R3M takes float images in **0..255** and normalises inside (``/255`` + ImageNet
mean/std), so these entries hand the model 0..255 input (``input_range="0-255"``); the module
below does the normalisation, exactly where R3M does. R3M's own preprocessing for frames that
are not 224×224 is Resize(256) + CenterCrop(224) (bilinear); an image already 224×224 passes.

The ``vip`` family (:mod:`encoders.vip`) reuses this module with its own container and head.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from mvp_tr.core.checkpoint import strict_load

from .registry import IMAGENET_MEAN, IMAGENET_STD, EncoderCfg, register_encoder
from .weights import take_prefix

DIMS = {"resnet18": 512, "resnet34": 512, "resnet50": 2048}
LANG_KEYS = ("module.lang_enc.", "module.lang_rew.")


class ZeroTo255ResNet(nn.Module):
    """R3M/VIP's visual trunk: float ``[N, 3, S, S]`` in 0..255 -> ``[N, D]``.

    ``convnet`` is a torchvision ResNet (``fc`` = Identity for R3M, Linear(2048, 1024) for VIP).
    """

    def __init__(self, convnet: nn.Module):
        super().__init__()
        self.convnet = convnet
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x / 255.0 - self.mean.to(x.dtype)) / self.std.to(x.dtype)  # R3M: obs / 255, then Normalize
        return self.convnet(x)


def build_convnet(arch: str, head: nn.Module | None = None) -> ZeroTo255ResNet:
    """A random-init torchvision ResNet trunk with ``fc = head`` (Identity by default)."""
    import torchvision

    net = getattr(torchvision.models, arch)(weights=None)
    net.fc = nn.Identity() if head is None else head
    return ZeroTo255ResNet(net)


def load_convnet(backbone: nn.Module, sd: dict, meta: dict, cfg: EncoderCfg, source: str) -> None:
    """``module.convnet.*`` strictly into the trunk; only the entry's allow-listed other keys may exist."""
    inner = take_prefix(sd, "module.convnet.", allow_rest=cfg.allow_unexpected, source=source)
    strict_load(backbone.convnet, inner, source=source)


def _build(cfg: EncoderCfg, feature: str) -> nn.Module:
    return build_convnet(cfg.arch)


R3M_PRE = dict(resize="shortest", resize_size=256, interpolation="bilinear", mean=None, std=None, input_range="0-255")

for _arch, _dim in DIMS.items():
    _n = _arch.removeprefix("resnet")
    register_encoder(
        f"r3m_{_arch}", aliases=("r3m",) if _arch == "resnet50" else (), build=_build, load=load_convnet,
        family="r3m", arch=_arch, embed_dim=_dim, feature="pool", container_key="r3m", allow_unexpected=LANG_KEYS,
        file=f"r3m_{_n}.pt", url=f"https://pytorch.s3.amazonaws.com/models/rl/r3m/r3m_{_n}.pt",
        licence="MIT (facebookresearch/r3m)", source=f"R3M ResNet-{_n} on Ego4D (torchrl's mirror)", **R3M_PRE)
