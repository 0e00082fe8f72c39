"""An int8 path for frozen encoders on CPU: torch's dynamic quantization of the backbone's ``nn.Linear`` layers.

:func:`quantize_int8` returns a copy of a frozen fp32 :class:`~encoders.Encoder` whose Linear layers (in a ViT:
``qkv``, ``proj``, ``fc1``, ``fc2`` and any head: ~96 % of a ViT-B/16's FLOPs at 224 px, attention's own matmuls
~4 %) hold int8 weights, one scale per output channel, and quantize their input per batch at run time
(``torch.ao.quantization.quantize_dynamic`` with ``per_channel_dynamic_qconfig``, the ``x86`` / ``fbgemm``
engine). Per-channel, not per-tensor, weights: on 8 rendered sim frames per-tensor ones gave ViT-L/256 (random
init) a worst-frame cosine of 0.956 to fp32, per-channel 0.998 (ViT-S 0.995 -> 0.998, ViT-B 0.997 -> 0.998);
convolutions (the patch embedding), norms, attention (its matmuls and softmax) and the output stay fp32. Features
come back float32 as from every encoder.

Whether it is good enough is measured, not assumed: :func:`feature_cosine` compares it with the fp32 encoder on
real frames; ``benchmarks.real_loop`` accepts the int8 row only at a cosine >= 0.99 on every frame.

``torch.ao.quantization`` is deprecated in favour of ``torchao`` (not a dependency of this project); its
deprecation warnings are silenced here, and :func:`int8_available` says whether this torch still has it.
"""

from __future__ import annotations

import copy
import hashlib
import warnings

import torch
import torch.nn as nn

from .base import Encoder

__all__ = ["feature_cosine", "int8_available", "quantize_int8"]


def int8_available() -> bool:
    """Whether this torch has dynamic int8 quantization with an x86/fbgemm or qnnpack engine."""
    try:
        from torch.ao.quantization import quantize_dynamic  # noqa: F401
    except ImportError:
        return False
    return bool(set(torch.backends.quantized.supported_engines) & {"x86", "fbgemm", "qnnpack"})


def quantize_int8(encoder: Encoder) -> Encoder:
    """A copy of a frozen fp32 CPU encoder with its backbone's Linear layers dynamically quantized to int8
    (per-channel weights).

    The copy's ``precision`` is ``"int8"`` and its ``fingerprint`` differs from the original's (a feature cache
    never mixes the two); the original is left as it was.

    Raises:
        ValueError: a trainable encoder (quantized Linear layers have no gradients), one not in fp32, one not on
            the CPU, one without Linear layers, or a torch without dynamic quantization.

    Example:
        >>> from encoders import create_encoder
        >>> q = quantize_int8(create_encoder("mae_vit_tiny", precision="fp32"))
        >>> q.precision, q(torch.zeros(1, 3, 224, 224, dtype=torch.uint8)).dtype
        ('int8', torch.float32)
    """
    if not isinstance(encoder, Encoder):
        raise ValueError(f"quantize_int8 takes an encoders.Encoder, got {type(encoder).__name__}")
    if encoder.trainable:
        raise ValueError(f"{encoder.name} is trainable: int8 is for frozen encoders only")
    if encoder.precision != "fp32":
        raise ValueError(f"{encoder.name} runs in {encoder.precision}: quantize an fp32 encoder "
                         "(create_encoder(..., precision='fp32'))")
    if encoder._scale.device.type != "cpu":
        raise ValueError(f"{encoder.name} is on {encoder._scale.device}: dynamic int8 quantization runs on the CPU")
    if not any(isinstance(m, nn.Linear) for m in encoder.backbone.modules()):
        raise ValueError(f"{encoder.name} has no nn.Linear layers to quantize")
    if not int8_available():
        raise ValueError(f"this torch ({torch.__version__}) has no dynamic int8 quantization engine")
    from torch.ao.quantization import per_channel_dynamic_qconfig, quantize_dynamic

    q = copy.deepcopy(encoder)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.filterwarnings("ignore", message=r".*quantize_per_tensor.*deprecated", category=UserWarning)
        q.backbone = quantize_dynamic(q.backbone, {nn.Linear: per_channel_dynamic_qconfig}, dtype=torch.qint8)
    q.precision = "int8"
    q.bf16_mode = None
    q.fingerprint = hashlib.sha256(f"{encoder.fingerprint}:int8-dynamic-linear-per-channel".encode()).hexdigest()[:20]
    return q


def feature_cosine(reference: nn.Module, other: nn.Module, frames: torch.Tensor) -> torch.Tensor:
    """Per-frame cosine similarity of two encoders' features on uint8 ``frames [N, 3, H, W]`` -> float ``[N]``
    (``patch`` features are flattened per frame)."""
    with torch.no_grad():
        a, b = reference(frames).flatten(1).double(), other(frames).flatten(1).double()
    return torch.nn.functional.cosine_similarity(a, b, dim=1)
