"""``clip`` family: OpenAI CLIP image towers through open_clip (ViT-B/16, ViT-B/32, RN50).

Only the image tower is built (``open_clip``'s vision tower with OpenAI's QuickGELU); the text
tower's keys in a full CLIP checkpoint are allow-listed and dropped. Preprocessing is CLIP's own:
bicubic resize of the shortest side to 224, centre crop 224, CLIP mean/std.

Feature modes (ViTs):

* ``proj`` (default): the projected image embedding, ``model.encode_image`` (512-d), what CLIP
  users (and eai-vc's CLIP baseline) take;
* ``pre``: the pre-projection pooled CLS after ``ln_post`` (768-d).

RN50 has ``proj`` only (its attention pool ends in the projection; 1024-d).

bf16: CPU autocast makes open_clip's ViTs 5-7× *slower* (stack notes §5), so frozen CLIP
encoders cast their weights to bf16 instead (``bf16="cast"``); features stay within 1e-2 of fp32.

Published weights: open_clip's ``pretrained="openai"`` files live on the Hugging Face Hub
(``timm/vit_base_patch16_clip_224.openai`` ...); we download ``open_clip_model.safetensors`` with
our verified downloader (sha256 recorded on first download) and load it strictly.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from mvp_tr.core.checkpoint import strict_load

from encoders.timm_support import hf_url
from .registry import CLIP_MEAN, CLIP_STD, EncoderCfg, register_encoder
from .weights import take_prefix

# entry arch -> (open_clip model name, HF hub repo of pretrained="openai", {feature: dim})
ARCHS = {
    "vit_b16": ("ViT-B-16", "timm/vit_base_patch16_clip_224.openai", {"proj": 512, "pre": 768}),
    "vit_b32": ("ViT-B-32", "timm/vit_base_patch32_clip_224.openai", {"proj": 512, "pre": 768}),
    "rn50": ("RN50", "timm/resnet50_clip.openai", {"proj": 1024}),
}
TEXT_KEYS = ("transformer.", "token_embedding", "positional_embedding", "ln_final", "text_projection", "logit_scale",
             "attn_mask")


def _open_clip():
    try:
        import open_clip
    except ImportError as e:  # optional heavy dependency
        raise ImportError("the clip encoders need open_clip: pip install open_clip_torch") from e
    return open_clip


def build_visual(model_name: str) -> nn.Module:
    """open_clip's image tower of ``model_name`` with OpenAI's QuickGELU, random init.

    Example:
        >>> type(build_visual("ViT-B-32")).__name__
        'VisionTransformer'
    """
    open_clip = _open_clip()
    cfg = open_clip.get_model_config(model_name)
    try:
        from open_clip.model import _build_vision_tower

        return _build_vision_tower(cfg["embed_dim"], cfg["vision_cfg"], quick_gelu=True)
    except (ImportError, TypeError):  # layout changed upstream: build the full model, keep its image tower
        return open_clip.create_model(model_name, pretrained=None, force_quick_gelu=True).visual


class ClipVisual(nn.Module):
    """open_clip image tower + feature mode: float ``[N, 3, 224, 224]`` -> ``[N, D]``."""

    def __init__(self, visual: nn.Module, feature: str = "proj"):
        super().__init__()
        self.visual = visual
        self.feature = feature

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.feature == "proj":
            return self.visual(x)  # == CLIP.encode_image (unnormalised)
        v = self.visual
        tokens = v.transformer(v._embeds(x))  # [N, 1 + L, W]
        pooled, _ = v._pool(tokens)  # CLS after ln_post, before @ proj
        return pooled


def _build(cfg: EncoderCfg, feature: str) -> nn.Module:
    return ClipVisual(build_visual(ARCHS[cfg.arch][0]), feature)


def _load(backbone: nn.Module, sd: dict, meta: dict, cfg: EncoderCfg, source: str) -> None:
    """A full open_clip CLIP state dict (``visual.*`` + text tower) or an image-tower-only one."""
    if any(k.startswith("visual.") for k in sd):
        sd = take_prefix(sd, "visual.", allow_rest=TEXT_KEYS, source=source)
    strict_load(backbone.visual, sd, source=source)


for _arch, (_oc, _hub, _dims) in ARCHS.items():
    register_encoder(
        f"clip_{_arch}.openai", aliases=("clip",) if _arch == "vit_b16" else (), build=_build, load=_load,
        family="clip", arch=_arch, embed_dim=_dims["proj"], feature="proj", feature_dims=_dims,
        resize="shortest", resize_size=224, interpolation="bicubic", mean=CLIP_MEAN, std=CLIP_STD, bf16="cast",
        file=f"{_hub.replace('/', '--')}.open_clip_model.safetensors", url=hf_url(_hub, "open_clip_model.safetensors"),
        container_key=None, licence="MIT (openai/CLIP)",
        source=f"OpenAI CLIP {_oc} (Radford et al. 2021) via open_clip pretrained='openai'",
        params={"open_clip_name": _oc, "hf_hub": _hub, "hf_file": "open_clip_model.safetensors"})
