"""Augmentation during behaviour cloning (the paper's augmentation ablation): pixels and proprio.

Pixel augmentations act on uint8 frames ``[B,3,H,W]`` (the dataset's stored layout; BC permutes the
image key's ``[B,H,W,3]`` to it and back), each frame with its own random draw:

* ``color_jitter`` s: brightness, contrast and saturation factors in ``[1-s, 1+s]``, hue shift in
  ``[-s/4, s/4]`` (torchvision's ``ColorJitter`` ranges, applied in that fixed order);
* ``shift`` n: pad by n pixels (edge replicate) and crop back at a random offset (DrQ's random
  shift, a crop of the padded frame);
* ``blur`` p: with probability p a gaussian blur, kernel ~1/10 of the frame, sigma in [0.1, 2];
* ``grayscale`` p: with probability p the frame becomes grey (3 equal channels).

``joint_noise`` sigma adds gaussian noise (rad) to the proprio input of every BC sample; the action
target is left alone.

Frozen encoders see pixel augmentation through the feature cache, which holds ``copies`` augmented
copies of every frame (:func:`mvp_tr.data.cached_features` with ``augment=``; each copy drawn
from a generator seeded by the augmentation seed, the episode's fingerprint and the copy index, so
a copy never depends on what else was cached); BC draws one copy per sample each time it is
sampled. End-to-end policies augment each batch on the fly. The primitives are torchvision's
``transforms.v2.functional``; only the per-frame parameter draws are ours, so they come from an
explicit generator.
"""

from __future__ import annotations

import hashlib

import torch

from mvp_tr.config import AugmentConfig

__all__ = ["augment_images", "episode_generator"]


def episode_generator(cfg: AugmentConfig, episode_fingerprint: str, copy: int) -> torch.Generator:
    """The generator of cached copy ``copy`` of one episode: a function of the augmentation, the
    episode's bytes and the copy index only."""
    digest = hashlib.sha256(f"{cfg.seed}/{episode_fingerprint}/{copy}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & ((1 << 63) - 1))


def _u(g: torch.Generator | None, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=g))


def augment_images(images: torch.Tensor, cfg: AugmentConfig, generator: torch.Generator | None = None) -> torch.Tensor:
    """Augment uint8 frames ``[B,3,H,W]`` (each frame its own draw); returns uint8 of the same shape.

    Example:
        >>> x = torch.randint(0, 256, (2, 3, 16, 16), dtype=torch.uint8)
        >>> augment_images(x, AugmentConfig(shift=2, grayscale=1.0), torch.Generator().manual_seed(0)).shape
        torch.Size([2, 3, 16, 16])
    """
    from torchvision.transforms.v2 import functional as F

    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"augment_images takes uint8 [B,3,H,W] frames, got {images.dtype} {list(images.shape)}")
    if not cfg.pixels:
        return images
    H, W = images.shape[-2:]
    out = []
    for img in images:
        if cfg.color_jitter:
            s = cfg.color_jitter
            img = F.adjust_brightness(img, _u(generator, 1 - s, 1 + s))
            img = F.adjust_contrast(img, _u(generator, 1 - s, 1 + s))
            img = F.adjust_saturation(img, _u(generator, 1 - s, 1 + s))
            img = F.adjust_hue(img, _u(generator, -s / 4, s / 4))
        if cfg.shift:
            n = cfg.shift
            padded = F.pad(img, [n, n, n, n], padding_mode="edge")
            dy, dx = (int(v) for v in torch.randint(0, 2 * n + 1, (2,), generator=generator))
            img = padded[:, dy:dy + H, dx:dx + W]
        if cfg.blur and float(torch.rand((), generator=generator)) < cfg.blur:
            k = max(3, (min(H, W) // 10) | 1)
            img = F.gaussian_blur(img, [k, k], [_u(generator, 0.1, 2.0)] * 2)
        if cfg.grayscale and float(torch.rand((), generator=generator)) < cfg.grayscale:
            img = F.rgb_to_grayscale(img, num_output_channels=3)
        out.append(img)
    return torch.stack(out).contiguous()
