"""``vip`` family (beyond the paper): VIP ResNet-50 (Ma et al. 2023).

Same trunk and 0..255 input convention as R3M (:mod:`encoders.r3m`), but the container is
``{"vip": state_dict}`` and the ResNet's ``fc`` is a ``Linear(2048, 1024)``: features are 1024-d.
"""

from __future__ import annotations

import torch.nn as nn

from .r3m import R3M_PRE, build_convnet, load_convnet
from .registry import EncoderCfg, register_encoder


def _build(cfg: EncoderCfg, feature: str) -> nn.Module:
    return build_convnet("resnet50", head=nn.Linear(2048, 1024))


register_encoder("vip_resnet50", aliases=("vip",), build=_build, load=load_convnet, family="vip", arch="resnet50",
                 embed_dim=1024, feature="pool", container_key="vip", paper=False, file="vip_resnet50.pt",
                 url="https://pytorch.s3.amazonaws.com/models/rl/vip/model.pt",
                 licence="see github.com/facebookresearch/vip", source="VIP ResNet-50 on Ego4D (torchrl's mirror)",
                 **R3M_PRE)
