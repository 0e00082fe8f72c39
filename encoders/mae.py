"""``mae`` family: MVP's MAE-pretrained ViTs (and MAE's own IN-1k encoders) as timm VisionTransformers.

The MVP architecture (ir413/mvp ``mvp/backbones/vit.py``): patch 16, qkv bias, LayerNorm eps 1e-6,
a class token, no head. **ViT-S has 12 heads** (timm's ``vit_small_patch16_224`` has 6; the qkv
shapes are the same, so a 6-head model loads MVP's weights without complaint and computes a
different attention — see :mod:`encoders.weights` for how that load is refused).

Feature modes:

* ``cls`` (default): the CLS token after the final LayerNorm, MVP's "auxiliary dummy token"
  (MVP applies the LayerNorm to the CLS only; LN is per token, so it equals timm's
  ``forward_features(x)[:, 0]``).
* ``mean``: mean of the patch tokens after the final LayerNorm.
* ``patch``: the patch tokens after the final LayerNorm, ``[..., L, D]``.

Preprocessing: MVP entries resize bilinearly to the input size (224, or 256 for ViT-L) and use
ImageNet mean/std; MVP's lower-centre 448 crop of 480×640 frames is a camera setting (env /
dataset importer), not part of the entry. MAE IN-1k entries use timm's eval transform
(bicubic shortest-side 248, centre crop 224).

Input size from the checkpoint: a file whose ``meta`` declares ``img_size`` (the project's own
MAE exports do, e.g. the sim MAE's ViT-Ti pre-trained at 112 px) builds the ViT at that size and
resizes frames to it; every other declared field (heads, width, depth, patch) must still match.
"""

from __future__ import annotations

import math
from functools import partial

import torch
import torch.nn as nn

from mvp_tr.core.checkpoint import strict_load

from encoders.timm_support import strip_module_prefix, timm_preprocessing
from .registry import EncoderCfg, register_encoder

# arch -> (embed_dim, depth, num_heads, img_size); patch 16, mlp 4, qkv_bias, LN eps 1e-6
ARCHS: dict[str, tuple[int, int, int, int]] = {
    "vit_tiny": (192, 12, 3, 224),
    "vit_small": (384, 12, 12, 224),
    "vit_base": (768, 12, 12, 224),
    "vit_large": (1024, 24, 16, 224),
    "vit_large_256": (1024, 24, 16, 256),
}
# shapes alone cannot tell these from a same-width timm/eai-vc twin with another head count
HEADS_AMBIGUOUS = {"vit_small"}
FEATURES = ("cls", "mean", "patch", "grid")
GRID = 3  # "grid": the patch tokens average-pooled to GRID x GRID cells, flattened (where the object is survives)


def vit_feature_dims(dim: int) -> dict[str, int]:
    """``{mode: size}`` of a ViT of width ``dim``: ``grid`` is ``GRID**2 * dim``; ``patch`` is ``[L, dim]``."""
    return {m: GRID * GRID * dim if m == "grid" else dim for m in FEATURES}
MAE_DROP = ("decoder", "mask_token")  # MAE pre-training checkpoints carry the decoder


def arch_params(arch: str) -> dict:
    """``{embed_dim, depth, num_heads, patch_size, img_size}`` of an MVP arch (``vit_small`` or ``mae_vit_small``)."""
    a = arch.removeprefix("mae_")
    if a not in ARCHS:
        raise ValueError(f"unknown MVP ViT arch {arch!r}; choose one of {sorted(ARCHS)}")
    d, depth, heads, img = ARCHS[a]
    p = {"embed_dim": d, "depth": depth, "num_heads": heads, "patch_size": 16, "img_size": img}
    if a in HEADS_AMBIGUOUS:
        p["heads_ambiguous"] = True
    return p


def build_vit(arch: str, **overrides):
    """The bare timm ``VisionTransformer`` of an MVP arch, randomly initialised (no head).

    The MAE pre-training code builds its encoder with this, so its weights move 1:1 into the
    ``mae`` entries (same module names as MAE and timm: ``patch_embed``, ``cls_token``,
    ``pos_embed``, ``blocks``, ``norm``).

    Args:
        arch: ``vit_tiny``, ``vit_small`` (12 heads), ``vit_base``, ``vit_large``,
            ``vit_large_256`` (the ``mae_`` prefix is accepted too).
        **overrides: passed to ``VisionTransformer`` (``drop_path_rate=0.1`` ...).

    Example:
        >>> build_vit("vit_small").blocks[0].attn.num_heads
        12
    """
    from timm.models.vision_transformer import VisionTransformer

    p = arch_params(arch)
    kw = dict(img_size=p["img_size"], patch_size=16, embed_dim=p["embed_dim"], depth=p["depth"],
              num_heads=p["num_heads"], mlp_ratio=4.0, qkv_bias=True, norm_layer=partial(nn.LayerNorm, eps=1e-6),
              class_token=True, global_pool="token", num_classes=0)
    kw.update(overrides)
    return VisionTransformer(**kw)


def checkpoint_meta(arch: str, **extra) -> dict:
    """The ``"meta"`` a ``{"model": sd, "meta": ...}`` export of an MVP ViT should carry.

    The loader checks it, so a 12-head file can never load into a 6-head entry or vice versa.

    Example:
        >>> checkpoint_meta("vit_tiny", description="pretrained here")["num_heads"]
        3
    """
    p = {k: v for k, v in arch_params(arch).items() if k != "heads_ambiguous"}
    return {"arch": "mae_" + arch.removeprefix("mae_"), **p, **extra}


class ViTFeatures(nn.Module):
    """A timm ViT plus a feature mode: float ``[N, 3, S, S]`` -> ``[N, D]`` (``[N, L, D]`` for patch).

    ``cls``: the CLS token after the final LayerNorm (the paper's); ``mean``: the mean patch token;
    ``patch``: every patch token; ``grid``: the patch tokens average-pooled to a ``GRID x GRID`` grid of
    the image and flattened cell by cell, ``[N, GRID * GRID * D]`` (a vector that keeps where things are).
    """

    def __init__(self, vit: nn.Module, feature: str = "cls"):
        super().__init__()
        if feature not in FEATURES:
            raise ValueError(f"ViT feature mode {feature!r} unknown; choose one of {FEATURES}")
        self.vit = vit
        self.feature = feature

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = self.vit.forward_features(x)  # [N, P + L, D], after the final LayerNorm
        if self.feature == "cls":
            return t[:, 0]
        patches = t[:, self.vit.num_prefix_tokens:]  # [N, L, D]
        if self.feature == "grid":
            n, length, d = patches.shape
            side = math.isqrt(length)
            if side * side != length:
                raise ValueError(f"grid features need a square patch grid, got {length} patch tokens")
            grid = patches.transpose(1, 2).reshape(n, d, side, side)
            return nn.functional.adaptive_avg_pool2d(grid, GRID).permute(0, 2, 3, 1).reshape(n, GRID * GRID * d)
        return patches.mean(1) if self.feature == "mean" else patches


def build_mae(cfg: EncoderCfg, feature: str) -> nn.Module:
    """Registry builder for MVP-architecture ViTs."""
    return ViTFeatures(build_vit(cfg.arch, img_size=cfg.input_size), feature)


def load_vit(backbone: nn.Module, sd: dict, meta: dict, cfg: EncoderCfg, source: str) -> None:
    """Strict load into ``backbone.vit``; only the entry's allow-listed prefixes may be dropped."""
    sd = strip_module_prefix(sd)
    strict_load(backbone.vit, sd, allow_unexpected=cfg.allow_unexpected, source=source)


def _vit_fields(arch: str, **kw) -> dict:
    d = ARCHS[arch][0]
    return dict(family=kw.pop("family", "mae"), arch=arch, embed_dim=d, feature_dims=vit_feature_dims(d),
                input_size=ARCHS[arch][3], params={**arch_params(arch), "resolution_from_meta": True}, **kw)


_BOX = "https://berkeley.box.com/shared/static/"
_MVP = dict(licence="see github.com/ir413/mvp", allow_unexpected=MAE_DROP)

register_encoder("mae_vit_tiny", build=build_mae, load=load_vit, paper=False,
                 source="no published weights; the project's own MAE pre-training target",
                 **_vit_fields("vit_tiny", licence="n/a", allow_unexpected=MAE_DROP))
# The same ViT-tiny at 112 px: the input size of the project's sim MAE, pre-trained on rendered
# sim frames (mvp_tr.mae.sim.mae_sim_path); with weights="random" it is that model's untrained twin.
_tiny112 = _vit_fields("vit_tiny", licence="n/a", allow_unexpected=MAE_DROP)
_tiny112.update(input_size=112, params={**_tiny112["params"], "img_size": 112})
register_encoder("mae_vit_tiny_112", build=build_mae, load=load_vit, paper=False,
                 source="no published weights; the sim MAE's input size (112 px)", **_tiny112)
# ViT-S at 112 px: the larger model of the laptop scale grid (recipes.scale preset=laptop)
_small112 = _vit_fields("vit_small", licence="n/a", allow_unexpected=MAE_DROP)
_small112.update(input_size=112, params={**_small112["params"], "img_size": 112})
register_encoder("mae_vit_small_112", build=build_mae, load=load_vit, paper=False,
                 source="no published weights; ViT-S at the sim MAE's input size (112 px)", **_small112)
register_encoder("mae_vit_small.mvp_hoi", aliases=("mvp_vits",), build=build_mae, load=load_vit,
                 file="mae_pretrain_hoi_vit_small.pth", url=_BOX + "m93ynem558jo8vltlads5rcmnahgsyzr.pth",
                 md5_prefix="fe6e30", source="MVP (Xiao et al. 2022), MAE on HOI frames", **_vit_fields("vit_small", **_MVP))
register_encoder("mae_vit_small.mvp_in", build=build_mae, load=load_vit,
                 file="mae_pretrain_imagenet_vit_small.pth", url=_BOX + "qlsjkv03nngu37eyvtjikfe7rz14k66d.pth",
                 md5_prefix="29a004", source="MVP, MAE on ImageNet", **_vit_fields("vit_small", **_MVP))
register_encoder("mae_vit_base.mvp_ego", aliases=("mae",), build=build_mae, load=load_vit,
                 file="mae_pretrain_egosoup_vit_base.pth", url=_BOX + "0ckepd2ja3pi570z89ogd899cn387yut.pth",
                 md5_prefix="526093", source="MVP real-robot (Radosavovic et al. 2022), MAE on Ego soup",
                 **_vit_fields("vit_base", **_MVP))
register_encoder("mae_vit_large_256.mvp_ego", aliases=("mvp_vitl",), build=build_mae, load=load_vit,
                 file="mae_pretrain_egosoup_vit_large_256.pth", url=_BOX + "6p0pc47mlpp4hhwlin2hf035lxlgddxr.pth",
                 md5_prefix="5352b0", source="MVP real-robot, MAE on Ego soup, 256 px", **_vit_fields("vit_large_256", **_MVP))

for _arch, _md5 in (("vit_base", "8cad7c"), ("vit_large", "b8b06e")):
    _pre = timm_preprocessing(f"{_arch}_patch16_224.mae")
    register_encoder(f"mae_{_arch}.in1k", build=build_mae, load=load_vit,
                     file=f"mae_pretrain_{_arch}.pth", url=f"https://dl.fbaipublicfiles.com/mae/pretrain/mae_pretrain_{_arch}.pth",
                     md5_prefix=_md5, source="MAE (He et al. 2022), ImageNet-1k",
                     **_vit_fields(_arch, allow_unexpected=MAE_DROP, **_pre))
