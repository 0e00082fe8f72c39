"""Masked autoencoder around the same timm ViT the ``mae`` encoder family loads (He et al. 2021).

The encoder *is* a ``timm`` ``VisionTransformer`` (patch 16, qkv bias, LayerNorm eps 1e-6, CLS
token, ``num_classes=0``), so ``model.encoder.state_dict()`` is exactly the MAE/MVP checkpoint
layout and moves 1:1 into ``encoders.create_encoder("mae_vit_<size>", weights=...)``. The MAE parts
(mask token, decoder, fixed 2-D sin-cos position embeddings) live in :class:`MaskedAutoencoder`.
Attention goes through ``F.scaled_dot_product_attention`` (timm's fused path; checked in tests).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import partial
from typing import Optional

import numpy as np
import torch
import torch.nn as nn

# One definition of the MVP ViTs (arch -> (embed_dim, depth, num_heads, default img_size); MVP's
# ViT-S has 12 heads, not timm's 6), shared with the encoder zoo so weights move 1:1.
from encoders.mae import ARCHS, build_vit
from mvp_tr.core.errors import UserError

__all__ = ["ATTENTION", "MAEConfig", "MaskedAutoencoder", "build_encoder", "set_attention",
           "sincos_pos_embed_2d", "patchify", "unpatchify"]


@dataclass
class MAEConfig:
    """Architecture and objective of a masked autoencoder.

    Args:
        arch: one of :data:`ARCHS`, or ``"custom"`` with ``embed_dim/depth/num_heads`` set (tests).
        img_size: input side in pixels (must be a multiple of ``patch_size``); ``None`` = the arch's.
        patch_size: ViT patch side (16 for every published entry).
        embed_dim, depth, num_heads: override the arch's encoder shape (only for ``arch="custom"``).
        decoder_embed_dim, decoder_depth, decoder_num_heads: the light decoder (MAE: 512, 8, 16).
        mlp_ratio: MLP hidden / embed ratio for encoder and decoder blocks.
        mask_ratio: fraction of patches removed per sample.
        norm_pix_loss: normalise each target patch by its own mean / std (MAE's best setting).

    Example:
        >>> cfg = MAEConfig(arch="custom", img_size=32, embed_dim=32, depth=2, num_heads=2,
        ...                 decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2)
        >>> MaskedAutoencoder(cfg).num_patches
        4
    """

    arch: str = "vit_tiny"
    img_size: Optional[int] = None
    patch_size: int = 16
    embed_dim: Optional[int] = None
    depth: Optional[int] = None
    num_heads: Optional[int] = None
    decoder_embed_dim: int = 512
    decoder_depth: int = 8
    decoder_num_heads: int = 16
    mlp_ratio: float = 4.0
    mask_ratio: float = 0.75
    norm_pix_loss: bool = True

    def __post_init__(self):
        if self.arch != "custom" and self.arch not in ARCHS:
            raise UserError(f"model.arch={self.arch!r} is unknown; use one of {sorted(ARCHS)} or 'custom'")
        if self.arch == "custom":
            if None in (self.embed_dim, self.depth, self.num_heads):
                raise UserError("model.arch=custom needs model.embed_dim, model.depth and model.num_heads")
        else:
            d, n, h, s = ARCHS[self.arch]
            for name, want in (("embed_dim", d), ("depth", n), ("num_heads", h)):
                got = getattr(self, name)
                if got is not None and got != want:
                    raise UserError(f"model.{name}={got} contradicts arch {self.arch} ({want}); "
                                     "drop the override or use model.arch=custom")
            self.embed_dim, self.depth, self.num_heads = d, n, h
            self.img_size = s if self.img_size is None else self.img_size
        if self.img_size is None or self.img_size % self.patch_size:
            raise UserError(f"model.img_size={self.img_size} must be set and a multiple of "
                             f"model.patch_size={self.patch_size}")
        if self.embed_dim % self.num_heads or self.decoder_embed_dim % self.decoder_num_heads:
            raise UserError("embed dims must be divisible by their head counts "
                             f"({self.embed_dim}/{self.num_heads}, "
                             f"{self.decoder_embed_dim}/{self.decoder_num_heads})")
        if not 0.0 <= self.mask_ratio < 1.0:
            raise UserError(f"model.mask_ratio={self.mask_ratio} must be in [0, 1)")

    def to_dict(self) -> dict:
        return asdict(self)


def sincos_pos_embed_2d(embed_dim: int, grid_size: int, cls_token: bool = True) -> torch.Tensor:
    """Fixed 2-D sin-cos position embedding as in MAE: ``[1 + grid², D]`` (CLS row zeros).

    Half of the channels encode the row, half the column; each half is ``[sin, cos]`` of the
    position times ``1 / 10000^(2i/d)``.

    Example:
        >>> sincos_pos_embed_2d(8, 2).shape
        torch.Size([5, 8])
    """
    if embed_dim % 4:
        raise ValueError(f"sin-cos position embedding needs embed_dim % 4 == 0, got {embed_dim}")
    coords = np.arange(grid_size, dtype=np.float64)
    gw, gh = np.meshgrid(coords, coords)  # gw varies along columns, as MAE's meshgrid(w, h)

    def one_d(d: int, pos: np.ndarray) -> np.ndarray:
        omega = 1.0 / 10000 ** (np.arange(d // 2, dtype=np.float64) / (d / 2.0))
        out = np.einsum("m,d->md", pos.reshape(-1), omega)  # [M, d/2]
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)  # [M, d]

    emb = np.concatenate([one_d(embed_dim // 2, gw), one_d(embed_dim // 2, gh)], axis=1)  # [G², D]
    if cls_token:
        emb = np.concatenate([np.zeros([1, embed_dim]), emb], axis=0)
    return torch.from_numpy(emb).float()


def patchify(imgs: torch.Tensor, p: int) -> torch.Tensor:
    """``[B, 3, H, W]`` -> ``[B, L, p*p*3]`` (row-major patches, channels last inside a patch)."""
    b, c, h, w = imgs.shape
    x = imgs.reshape(b, c, h // p, p, w // p, p)
    return torch.einsum("nchpwq->nhwpqc", x).reshape(b, (h // p) * (w // p), p * p * c)


def unpatchify(x: torch.Tensor, p: int, c: int = 3) -> torch.Tensor:
    """``[B, L, p*p*c]`` -> ``[B, c, H, W]`` (inverse of :func:`patchify`, square images)."""
    b, n, _ = x.shape
    g = int(math.isqrt(n))
    x = x.reshape(b, g, g, p, p, c)
    return torch.einsum("nhwpqc->nchpwq", x).reshape(b, c, g * p, g * p)


ATTENTION = ("sdpa", "math")


def set_attention(module: nn.Module, impl: str) -> nn.Module:
    """Switch every timm ``Attention`` inside ``module`` to ``"sdpa"`` (fused) or ``"math"``.

    ``math`` is timm's own explicit-matmul path (``fused_attn=False``): on CPU the fused SDPA
    *backward* is the slowest op of an MAE step under bf16 (measured, see benchmarks/mae.py). The
    weights and the function computed are the same; only the kernels differ. Returns ``module``.

    Example:
        >>> vit = build_encoder(MAEConfig(arch="custom", img_size=32, embed_dim=32, depth=1, num_heads=2))
        >>> set_attention(vit, "math").blocks[0].attn.fused_attn
        False
    """
    from timm.layers.attention import Attention

    if impl not in ATTENTION:
        raise ValueError(f"attention={impl!r} must be one of {ATTENTION}")
    for m in module.modules():
        if isinstance(m, Attention):
            m.fused_attn = impl == "sdpa"
    return module


def build_encoder(cfg: MAEConfig) -> nn.Module:
    """The timm ``VisionTransformer`` of ``cfg``, built by the ``mae`` family's ``build_vit`` (one
    definition of the architecture); ``custom`` shapes override its width, depth and heads.

    Example:
        >>> vit = build_encoder(MAEConfig(arch="vit_tiny", decoder_depth=1))
        >>> vit.pos_embed.shape
        torch.Size([1, 197, 192])
    """
    shape = {} if cfg.arch in ARCHS else dict(embed_dim=cfg.embed_dim, depth=cfg.depth, num_heads=cfg.num_heads)
    return build_vit(cfg.arch if cfg.arch in ARCHS else "vit_tiny", img_size=cfg.img_size, patch_size=cfg.patch_size,
                     mlp_ratio=cfg.mlp_ratio, **shape)


class MaskedAutoencoder(nn.Module):
    """ViT encoder on visible patches + light Transformer decoder reconstructing masked ones.

    Args:
        cfg: a :class:`MAEConfig`.

    Example:
        >>> cfg = MAEConfig(arch="custom", img_size=32, embed_dim=32, depth=2, num_heads=2,
        ...                 decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2)
        >>> mae = MaskedAutoencoder(cfg)
        >>> loss, pred, mask = mae(torch.randn(2, 3, 32, 32))
        >>> pred.shape, mask.shape, int(mask.sum())
        (torch.Size([2, 4, 768]), torch.Size([2, 4]), 6)
    """

    def __init__(self, cfg: MAEConfig):
        super().__init__()
        from timm.models.vision_transformer import Block

        self.cfg = cfg
        self.encoder = build_encoder(cfg)
        p, g = cfg.patch_size, cfg.img_size // cfg.patch_size
        self.num_patches = g * g
        # MAE: fixed (non-learned) sin-cos position embeddings for encoder and decoder.
        self.encoder.pos_embed.requires_grad_(False)
        self.encoder.pos_embed.data.copy_(sincos_pos_embed_2d(cfg.embed_dim, g).unsqueeze(0))
        dd = cfg.decoder_embed_dim
        self.decoder_embed = nn.Linear(cfg.embed_dim, dd)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dd))
        self.register_buffer("decoder_pos_embed", sincos_pos_embed_2d(dd, g).unsqueeze(0), persistent=True)
        norm = partial(nn.LayerNorm, eps=1e-6)
        self.decoder_blocks = nn.Sequential(*[
            Block(dd, cfg.decoder_num_heads, cfg.mlp_ratio, qkv_bias=True, norm_layer=norm)
            for _ in range(cfg.decoder_depth)])
        self.decoder_norm = norm(dd)
        self.decoder_pred = nn.Linear(dd, p * p * 3)
        self._init_mae_weights()

    def _init_mae_weights(self) -> None:
        # As MAE: xavier on the patch projection (seen as a Linear), N(0, .02) on tokens,
        # xavier-uniform linears with zero bias, unit LayerNorms.
        w = self.encoder.patch_embed.proj.weight.data
        nn.init.xavier_uniform_(w.view(w.shape[0], -1))
        nn.init.normal_(self.encoder.cls_token, std=0.02)
        nn.init.normal_(self.mask_token, std=0.02)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    @staticmethod
    def random_masking(x: torch.Tensor, mask_ratio: float, noise: torch.Tensor | None = None):
        """Per-sample random masking by argsort of uniform noise (MAE).

        Args:
            x: ``[B, L, D]`` patch tokens.
            mask_ratio: fraction to remove; ``int(L * (1 - ratio))`` tokens are kept.
            noise: optional ``[B, L]`` uniform noise (fixes the mask; else drawn from torch's RNG).

        Returns:
            ``(x_kept [B, K, D], mask [B, L] with 1 = removed, ids_restore [B, L])``.
        """
        b, n, d = x.shape
        keep = int(n * (1 - mask_ratio))
        if noise is None:
            noise = torch.rand(b, n, device=x.device)
        ids_shuffle = torch.argsort(noise, dim=1)  # ascending: small noise is kept
        ids_restore = torch.argsort(ids_shuffle, dim=1)
        ids_keep = ids_shuffle[:, :keep]
        x_kept = torch.gather(x, 1, ids_keep.unsqueeze(-1).expand(-1, -1, d))
        mask = torch.ones(b, n, device=x.device)
        mask[:, :keep] = 0
        mask = torch.gather(mask, 1, ids_restore)
        return x_kept, mask, ids_restore

    def forward_encoder(self, imgs: torch.Tensor, mask_ratio: float, noise: torch.Tensor | None = None):
        vit = self.encoder
        x = vit.patch_embed(imgs)  # [B, L, D]
        x = x + vit.pos_embed[:, 1:, :]
        x, mask, ids_restore = self.random_masking(x, mask_ratio, noise)  # [B, K, D]
        cls = (vit.cls_token + vit.pos_embed[:, :1, :]).expand(x.shape[0], -1, -1)
        x = torch.cat([cls.to(x.dtype), x], dim=1)  # [B, 1+K, D]
        x = vit.norm(vit.blocks(vit.norm_pre(x)))
        return x, mask, ids_restore

    def forward_decoder(self, x: torch.Tensor, ids_restore: torch.Tensor) -> torch.Tensor:
        x = self.decoder_embed(x)  # [B, 1+K, Dd]
        b, n = ids_restore.shape
        mask_tokens = self.mask_token.to(x.dtype).expand(b, n + 1 - x.shape[1], -1)
        x_ = torch.cat([x[:, 1:, :], mask_tokens], dim=1)  # [B, L, Dd] in shuffled order
        x_ = torch.gather(x_, 1, ids_restore.unsqueeze(-1).expand(-1, -1, x.shape[2]))  # unshuffle
        x = torch.cat([x[:, :1, :], x_], dim=1) + self.decoder_pos_embed.to(x.dtype)  # [B, 1+L, Dd]
        x = self.decoder_norm(self.decoder_blocks(x))
        return self.decoder_pred(x)[:, 1:, :]  # [B, L, p*p*3]

    def target(self, imgs: torch.Tensor) -> torch.Tensor:
        """Per-patch targets ``[B, L, p*p*3]`` (normalised per patch when ``norm_pix_loss``)."""
        t = patchify(imgs.float(), self.cfg.patch_size)
        if self.cfg.norm_pix_loss:
            mean = t.mean(dim=-1, keepdim=True)
            var = t.var(dim=-1, keepdim=True)
            t = (t - mean) / (var + 1.0e-6) ** 0.5
        return t

    def forward_loss(self, imgs: torch.Tensor, pred: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """MSE averaged over the *removed* patches only."""
        loss = (pred.float() - self.target(imgs)).pow(2).mean(dim=-1)  # [B, L]
        return (loss * mask).sum() / mask.sum()

    def forward(self, imgs: torch.Tensor, mask_ratio: float | None = None, noise: torch.Tensor | None = None):
        """Args: ``imgs`` normalised float ``[B, 3, H, W]``. Returns ``(loss, pred [B, L, p²·3], mask [B, L])``."""
        ratio = self.cfg.mask_ratio if mask_ratio is None else mask_ratio
        latent, mask, ids_restore = self.forward_encoder(imgs, ratio, noise)
        pred = self.forward_decoder(latent, ids_restore)
        return self.forward_loss(imgs, pred, mask), pred, mask

    @torch.no_grad()
    def reconstruct(self, imgs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reconstruction in image space for pictures: ``(recon [B,3,H,W], mask_img [B,3,H,W])``.

        With ``norm_pix_loss`` the prediction is de-normalised with each target patch's own
        mean / std (as MAE's visualisation does); visible patches are pasted from the input.
        """
        p = self.cfg.patch_size
        _, pred, mask = self(imgs, noise=noise)
        pred = pred.float()
        if self.cfg.norm_pix_loss:
            t = patchify(imgs.float(), p)
            pred = pred * (t.var(-1, keepdim=True) + 1.0e-6) ** 0.5 + t.mean(-1, keepdim=True)
        mask_img = unpatchify(mask.unsqueeze(-1).expand(-1, -1, p * p * 3), p)  # 1 = removed
        recon = unpatchify(pred, p)
        return imgs * (1 - mask_img) + recon * mask_img, mask_img
