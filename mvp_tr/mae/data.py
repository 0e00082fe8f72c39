"""MAE pre-training data: image folders, frames extracted from videos, mixtures, bad-file handling.

* Image folders are scanned recursively. Videos are never decoded during training: a resumable
  extraction step (:func:`extract_video_frames`, PyAV) writes JPEG frames at a per-source rate
  plus a ``manifest.json`` with per-video counts, sizes and status.
* A mixture (:func:`build_mixture`, the paper's "Ego" recipe) concatenates sources and prints
  per-source frame counts; an empty source is an error.
* Bad files (truncated or empty JPEGs, HTML saved as .jpg, decompression bombs, broken PNGs) are
  skipped with a counted, rate-limited log line naming the path; the next file takes their place so
  every batch stays full. More than ``max_consecutive_failures`` in a row aborts with a
  summary. CMYK, 16-bit, palette, grayscale and RGBA images become ``uint8 [3, H, W]``.
* Augmentation (RandomResizedCrop scale (0.2, 1), horizontal flip) draws from a per-sample seed
  the sampler hands out, so crops do not depend on worker count and resume reproduces them.
"""

from __future__ import annotations

import logging
import math
import os
import random
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

from mvp_tr.core.errors import UserError
from mvp_tr.core.paths import cache_dir
from mvp_tr.mae.video import extract_video_frames

__all__ = ["IMAGE_EXTS", "BadDataError", "SourceConfig", "DataConfig", "list_images",
           "decode_image", "MAEImageDataset", "ResumableDistributedSampler",
           "build_mixture", "build_dataset"]

log = logging.getLogger(__name__)

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
_LOG_FIRST = 20      # log every bad file up to this many, then one line per _LOG_EVERY
_LOG_EVERY = 100


class BadDataError(UserError, RuntimeError):
    """Too many unreadable files: the message summarises what was skipped and why (the user's data
    to fix: a recipe prints it as one ``error:`` line)."""


@dataclass
class SourceConfig:
    """One source of a mixture: an image folder or a folder of videos sampled at ``fps``."""

    kind: str = "images"
    root: str = "???"
    fps: Optional[float] = None


@dataclass
class DataConfig:
    """Where the pre-training frames come from.

    Args:
        root: an image folder (recursive). ``None`` and no ``sources`` = the sim default:
            frames rendered from the project's simulated scenes (``sim_*`` fields).
        base: folder the mixture's source roots are relative to (``${data.base}/ego4d``).
        sources: a named mixture of :class:`SourceConfig` (``recipes/conf/pretrain/data/ego.yaml``).
        frames_dir: where extracted video frames go (default: the user cache).
        sim_frames, sim_size, sim_seed: size of the rendered default set.
        sim_scene: the random-scene version those frames come from (``tasks.RANDOM_SCENE_VERSION``);
            part of the sim MAE's cache key, so new scenes never reuse an old encoder.
        scale_min, scale_max, hflip: MAE augmentation.
        num_workers: DataLoader workers per process.
        max_pixels: images declaring more pixels are rejected from the header (decompression bombs).
        max_consecutive_failures: abort after this many unreadable files in a row.
        max_skip_fraction: abort when more than this fraction of samples seen was skipped.
    """

    root: Optional[str] = None
    base: Optional[str] = None
    sources: Optional[Dict[str, SourceConfig]] = None
    frames_dir: Optional[str] = None
    sim_frames: int = 12000
    sim_size: int = 112
    sim_seed: int = 0
    sim_scene: str = "xarm7-v1"
    scale_min: float = 0.2
    scale_max: float = 1.0
    hflip: bool = True
    num_workers: int = 1
    max_pixels: int = 64_000_000
    max_consecutive_failures: int = 20
    max_skip_fraction: float = 0.1

    def __post_init__(self):
        if not 0 < self.scale_min <= self.scale_max <= 1:
            raise UserError(f"data.scale_min/scale_max=({self.scale_min}, {self.scale_max}) must satisfy "
                             "0 < min <= max <= 1")
        if self.num_workers < 0 or self.max_consecutive_failures < 1:
            raise UserError("data.num_workers must be >= 0 and data.max_consecutive_failures >= 1")


def list_images(root: str | os.PathLike) -> list[Path]:
    """All image files under ``root`` (recursive, sorted). Raises ``ValueError`` if there are none.

    Example:
        >>> list_images("/no/such/dir")
        Traceback (most recent call last):
        ...
        mvp_tr.core.errors.UserError: data root /no/such/dir does not exist; set data.root to an image folder
    """
    root = Path(root).expanduser()
    if not root.is_dir():
        raise UserError(f"data root {root} does not exist; set data.root to an image folder")
    files = sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_EXTS and p.is_file())
    if not files:
        raise UserError(f"data root {root} holds no images ({', '.join(IMAGE_EXTS)}); "
                         "point data.root at a folder with images or run the frame extraction first")
    return files


def require_readable(files: Sequence[Path], root, max_pixels: int, probe: int = 16) -> None:
    """Refuse a folder where none of ``probe`` evenly spaced files decodes, before any training.

    A folder of a few unreadable files among good ones trains (they are skipped and counted); one
    with none readable would otherwise fail only once training has started.
    """
    k = min(probe, len(files))
    picks = sorted({round(i * (len(files) - 1) / max(k - 1, 1)) for i in range(k)})
    reasons: Counter = Counter()
    for i in picks:
        try:
            decode_image(files[i], max_pixels).close()
            return
        except (ValueError, OSError) as e:
            reasons[str(e).split(" (")[0]] += 1
    detail = ", ".join(f"{n} × {why}" for why, n in reasons.most_common())
    raise UserError(f"data root {root}: none of {len(picks)} sampled files of {len(files)} is a readable image "
                    f"({detail}); point data.root at a folder of images")


def decode_image(path: str | os.PathLike, max_pixels: int = 64_000_000):
    """Open ``path`` as an RGB PIL image, or raise ``ValueError`` saying why it is unusable.

    The pixel count is checked from the header before any decode (decompression bombs); odd
    modes are converted: CMYK/P/L/LA/RGBA -> RGB, 16-bit -> top 8 bits.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if path.stat().st_size == 0:
        raise ValueError("zero-length file")
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            im = Image.open(path)
        except UnidentifiedImageError:
            raise ValueError("not an image (unidentified format)") from None
        except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
            raise ValueError(f"decompression bomb rejected ({e})") from None
        except (OSError, SyntaxError) as e:
            raise ValueError(f"unreadable header ({e})") from None
    w, h = im.size
    if w * h > max_pixels or w == 0 or h == 0:
        im.close()
        raise ValueError(f"declares {w}x{h} = {w * h} pixels (> data.max_pixels={max_pixels}); "
                         "rejected before decoding")
    try:
        im.load()
    except (OSError, SyntaxError, ValueError) as e:
        raise ValueError(f"truncated or corrupt ({e})") from None
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(im).astype(np.int64)  # 16-bit range
        im = Image.fromarray((np.clip(arr, 0, 65535) >> 8).astype(np.uint8)).convert("RGB")
    elif im.mode == "F":
        im = Image.fromarray((np.clip(np.asarray(im), 0, 1) * 255).astype(np.uint8)).convert("RGB")
    elif im.mode != "RGB":
        im = im.convert("RGB")
    return im


def _crop_params(rng: random.Random, w: int, h: int, scale, ratio=(3 / 4, 4 / 3)):
    # torchvision RandomResizedCrop.get_params, drawing from a per-sample RNG.
    area = w * h
    log_ratio = (math.log(ratio[0]), math.log(ratio[1]))
    for _ in range(10):
        target = area * rng.uniform(*scale)
        aspect = math.exp(rng.uniform(*log_ratio))
        cw, ch = int(round(math.sqrt(target * aspect))), int(round(math.sqrt(target / aspect)))
        if 0 < cw <= w and 0 < ch <= h:
            return rng.randint(0, w - cw), rng.randint(0, h - ch), cw, ch
    in_ratio = w / h
    if in_ratio < ratio[0]:
        cw, ch = w, int(round(w / ratio[0]))
    elif in_ratio > ratio[1]:
        ch, cw = h, int(round(h * ratio[1]))
    else:
        cw, ch = w, h
    return (w - cw) // 2, (h - ch) // 2, cw, ch


class MAEImageDataset(Dataset):
    """Image files -> augmented ``uint8 [3, S, S]`` crops for MAE (normalisation happens on device).

    Items are ``{"image": uint8 [3, S, S], "skipped": int}``; ``skipped`` counts the unreadable
    files that were replaced to produce this item, so the trainer can export a skip counter
    even with worker processes.

    Args:
        files: image paths.
        img_size: output side ``S``.
        scale: RandomResizedCrop area range (MAE: (0.2, 1.0)); ``None`` = plain resize (pictures).
        hflip: random horizontal flip.
        max_pixels: decompression-bomb limit (header check).
        max_consecutive_failures: unreadable files in a row before :class:`BadDataError`.
        sources: optional per-file source names (for summaries).

    Example:
        >>> ds = MAEImageDataset(list_images("my_frames"), img_size=96)  # doctest: +SKIP
        >>> ds[(0, 123)]["image"].shape  # doctest: +SKIP
        torch.Size([3, 96, 96])
    """

    def __init__(self, files: Sequence[str | os.PathLike], img_size: int, scale=(0.2, 1.0), hflip: bool = True,
                 max_pixels: int = 64_000_000, max_consecutive_failures: int = 20,
                 sources: Sequence[str] | None = None):
        if not files:
            raise UserError("MAEImageDataset got no files")
        self.files = [str(f) for f in files]
        self.img_size, self.scale, self.hflip = img_size, scale, hflip
        self.max_pixels, self.max_consecutive_failures = max_pixels, max_consecutive_failures
        self.sources = list(sources) if sources is not None else None
        self._skips = 0

    def __len__(self) -> int:
        return len(self.files)

    def _log_skip(self, path: str, why: str) -> None:
        self._skips += 1
        if self._skips <= _LOG_FIRST or self._skips % _LOG_EVERY == 0:
            more = "" if self._skips <= _LOG_FIRST else " (logging every 100th from now on)"
            log.warning("skipping bad image %s: %s [%d skipped in this process]%s", path, why, self._skips, more)

    def load(self, index: int, seed: int | None = None) -> torch.Tensor:
        """Decode and augment one file; raises ``ValueError`` if it is unusable."""
        from PIL import Image

        im = decode_image(self.files[index], self.max_pixels)
        s = self.img_size
        if self.scale is None:
            im = im.resize((s, s), Image.BICUBIC)
        else:
            rng = random.Random(index if seed is None else seed)
            x, y, cw, ch = _crop_params(rng, im.width, im.height, self.scale)
            im = im.resize((s, s), Image.BICUBIC, box=(x, y, x + cw, y + ch))
            if self.hflip and rng.random() < 0.5:
                im = im.transpose(Image.FLIP_LEFT_RIGHT)
        arr = np.asarray(im, dtype=np.uint8)  # [S, S, 3]
        return torch.from_numpy(arr.copy()).permute(2, 0, 1).contiguous()  # [3, S, S]

    def __getitem__(self, item):
        index, seed = item if isinstance(item, tuple) else (int(item), None)
        reasons: Counter = Counter()
        for attempt in range(self.max_consecutive_failures):
            i = (index + attempt) % len(self.files)
            try:
                return {"image": self.load(i, seed), "skipped": attempt}
            except (ValueError, OSError) as e:
                reasons[str(e).split(" (")[0]] += 1
                self._log_skip(self.files[i], str(e))
        raise BadDataError(f"{self.max_consecutive_failures} consecutive unreadable files starting at "
                           f"{self.files[index]} (reasons: {dict(reasons)}); fix or remove them, or raise "
                           "data.max_consecutive_failures")


class ResumableDistributedSampler(DistributedSampler):
    """``DistributedSampler`` that can start mid-epoch and hands out per-sample augmentation seeds.

    Yields ``(index, seed)`` with ``seed`` a function of (sampler seed, epoch, index) only, and
    skips the first ``start`` entries of this rank's share (the saved data position).

    Example:
        >>> s = ResumableDistributedSampler(range(10), num_replicas=1, rank=0, seed=0)
        >>> s.set_epoch(0); s.start = 8; len(list(s))
        2
    """

    def __init__(self, dataset, num_replicas: int, rank: int, seed: int = 0, shuffle: bool = True):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed,
                         drop_last=True)
        self.start = 0

    def __iter__(self):
        for pos, idx in enumerate(super().__iter__()):
            if pos >= self.start:
                yield idx, (self.seed * 1_000_003 + self.epoch) * 10_000_019 + idx

    def __len__(self) -> int:
        return max(0, super().__len__() - self.start)


# ----------------------------------------------------------------------------- videos
def _frames_dir(data: DataConfig, name: str, src: SourceConfig) -> Path:
    if data.frames_dir:
        return Path(data.frames_dir).expanduser() / name
    import hashlib

    tag = hashlib.sha256(str(Path(src.root).expanduser().resolve()).encode()).hexdigest()[:8]
    return cache_dir("frames", f"{name}-{tag}-{src.fps}fps")


def build_mixture(data: DataConfig, img_size: int, *, progress: bool = True, echo=print):
    """Dataset over every source of ``data.sources`` (videos extracted first); prints counts.

    Raises ``ValueError`` naming a source that has no usable frames.

    Returns:
        ``(MAEImageDataset, {source: frame count})``.
    """
    files: list[Path] = []
    names: list[str] = []
    counts: dict[str, int] = {}
    for name, src in data.sources.items():
        src = src if isinstance(src, SourceConfig) else SourceConfig(**src)
        if src.kind == "video":
            m = extract_video_frames(src.root, _frames_dir(data, name, src), src.fps, source=name,
                                     progress=progress)
            if m["total_frames"] == 0:
                raise UserError(f"source {name!r}: no frames could be extracted from {src.root} "
                                 f"({len(m['videos'])} videos, {m.get('failed', 0)} failed)")
            got = list_images(_frames_dir(data, name, src))
        elif src.kind == "images":
            try:
                got = list_images(src.root)
                require_readable(got, src.root, data.max_pixels)
            except UserError as e:
                raise UserError(f"source {name!r}: {e}") from None
        else:
            raise UserError(f"source {name!r}: kind={src.kind!r} must be 'images' or 'video'")
        counts[name] = len(got)
        files += got
        names += [name] * len(got)
    total = sum(counts.values())
    echo(f"{'source':<24}{'frames':>12}{'share':>8}")
    for name, n in counts.items():
        echo(f"{name:<24}{n:>12,}{n / total:>8.1%}")
    echo(f"{'total':<24}{total:>12,}")
    ds = MAEImageDataset(files, img_size, (data.scale_min, data.scale_max), data.hflip, data.max_pixels,
                         data.max_consecutive_failures, sources=names)
    return ds, counts


def build_dataset(data: DataConfig, img_size: int, *, progress: bool = True, echo=print):
    """The training set ``data`` describes: a mixture, an image folder, or rendered sim frames.

    Returns:
        ``(MAEImageDataset, {source: frame count})``.

    Example:
        >>> ds, counts = build_dataset(DataConfig(root="my_frames"), 96)  # doctest: +SKIP
    """
    if data.sources:
        return build_mixture(data, img_size, progress=progress, echo=echo)
    if data.root:
        files, name = list_images(data.root), "folder"
        require_readable(files, data.root, data.max_pixels)
    else:
        import tasks
        from mvp_tr.mae.sim_frames import render_sim_frames

        if data.sim_scene != tasks.RANDOM_SCENE_VERSION:
            raise UserError(f"data.sim_scene={data.sim_scene!r}, but this version renders "
                             f"{tasks.RANDOM_SCENE_VERSION!r} scenes; set data.sim_scene={tasks.RANDOM_SCENE_VERSION}")
        root = render_sim_frames(n=data.sim_frames, size=data.sim_size, seed=data.sim_seed, progress=progress)
        files, name = list_images(root), "sim"
    ds = MAEImageDataset(files, img_size, (data.scale_min, data.scale_max), data.hflip, data.max_pixels,
                         data.max_consecutive_failures)
    echo(f"{name}: {len(files):,} frames from {data.root or root}")
    return ds, {name: len(files)}
