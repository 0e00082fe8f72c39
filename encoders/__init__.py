"""Visual encoders behind one interface: a registry of weight entries and one torchrl transform.

Public API::

    register_encoder(name, *, aliases=(), build, load=None, **cfg_fields)
    list_encoders(family=None) -> list[str]
    create_encoder(name_or_alias, *, weights="random", finetune=False, seed=0, precision="auto",
                   feature=None) -> Encoder
    EncoderTransform(encoder, in_keys=[image_key("wrist")], out_keys=[feature_key("wrist")], del_keys=False)
    EncoderModule(encoder, in_keys=[image_key("wrist")], out_keys=[feature_key("wrist")])

An ``Encoder`` takes uint8 ``[..., 3, H, W]``; the transform and the module take the env's frames
(uint8 ``[..., H, W, 3]``) or ``ToTensorImage``'s float ``[..., 3, H, W]`` and convert them.

Each family file (``mae``, ``scratch``, ``clip``, ``imagenet``, ``r3m``, ``vip``, ``vc1``,
``dinov2``) registers its entries on import; importing this package imports all of them.
``python -m encoders list`` prints the table.

Example:
    >>> import torch
    >>> from encoders import create_encoder, list_encoders
    >>> enc = create_encoder("mae_vit_tiny", precision="fp32")
    >>> enc(torch.zeros(2, 3, 224, 224, dtype=torch.uint8)).shape
    torch.Size([2, 192])
"""

import mvp_tr.core  # noqa: F401,I001  (first: the MUJOCO_GL default, before torchrl imports mujoco)
from .registry import (EncoderCfg, get_cfg, list_aliases, list_encoders, register_encoder,  # noqa: F401
                       resolve_name)
from .base import Encoder, create_encoder, cpu_has_bf16, has_fast_bf16, resolve_precision  # noqa: F401
from .weights import declare_checkpoint, fetch_published  # noqa: F401
from .transform import EncoderModule, EncoderTransform, encoder_input  # noqa: F401

from . import mae, scratch, clip, imagenet, r3m, vip, vc1, dinov2  # noqa: F401,E402  (registration, one file per family)

__all__ = ["EncoderCfg", "Encoder", "EncoderModule", "EncoderTransform", "encoder_input", "create_encoder",
           "declare_checkpoint", "fetch_published",
           "get_cfg", "list_aliases", "list_encoders", "register_encoder", "resolve_name"]
