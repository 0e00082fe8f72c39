"""Pixels in and out of the MAE: uint8 frames → normalised input, and reconstruction pictures."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from encoders.registry import IMAGENET_MEAN, IMAGENET_STD
from mvp_tr.mae.model import MaskedAutoencoder

__all__ = ["normalise", "save_reconstruction"]


def normalise(x: torch.Tensor) -> torch.Tensor:
    """uint8 ``[B, 3, S, S]`` frames → float, normalised with ImageNet's mean / std (the MAE's input).

    Example:
        >>> normalise(torch.full((1, 3, 1, 1), 255, dtype=torch.uint8)).flatten().round(decimals=3)
        tensor([2.2490, 2.4290, 2.6400])
    """
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1) * 255
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1) * 255
    return (x.float() - mean) / std


@torch.no_grad()
def save_reconstruction(model: MaskedAutoencoder, images: torch.Tensor, path: str | os.PathLike,
                        seed: int = 0) -> Path:
    """Write a PNG grid, one column per image: originals / masked inputs / reconstructions
    (visible patches pasted back). The mask comes from its own generator seeded with ``seed``,
    so the picture never moves the training RNG and the same seed masks the same patches.

    Args:
        model: the MAE (left in the train / eval mode it was in).
        images: uint8 ``[n, 3, S, S]``.
        path: the ``.png`` to write (atomically).

    Example:
        >>> save_reconstruction(mae, frames[:8], "run/recon/final.png")  # doctest: +SKIP
    """
    from torchvision.utils import save_image

    was_training = model.training
    model.eval()
    dev = next(model.parameters()).device
    x = normalise(images.to(dev))
    g = torch.Generator(device="cpu").manual_seed(seed)
    noise = torch.rand(x.shape[0], model.num_patches, generator=g).to(dev)  # [n, L]
    recon, mask_img = model.reconstruct(x, noise)
    mean = torch.tensor(IMAGENET_MEAN, device=dev).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=dev).view(1, 3, 1, 1)
    orig, recon = x * std + mean, recon * std + mean
    masked = orig * (1 - mask_img) + 0.5 * mask_img
    grid = torch.cat([orig, masked, recon]).clamp(0, 1).cpu()  # [3n, 3, S, S]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    save_image(grid, tmp, nrow=images.shape[0], padding=2)
    os.replace(tmp, path)
    model.train(was_training)
    return path
