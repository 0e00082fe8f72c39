"""Feature cache: run a frozen encoder once over a dataset and keep the features in memmap.

A cache entry is keyed by ``sha256(format, dataset.fingerprint, encoder.fingerprint, camera)``:
the dataset fingerprint covers every stored byte (it hashes the episode manifests) and the
encoder fingerprint covers name, weights and preprocessing, so any change to either gives a new
entry and an unchanged pair is never recomputed. Layout under ``cache_root``::

    <encoder>-<camera>-<key[:16]>/     complete entry, made visible by one os.rename
      cache.json                        the full key and what went into it
      td/...                            td.memmap_ of the [N] TensorDict
    .tmp-<encoder>-<camera>-<key[:16]>-*   an entry being computed (never read; cleaned next time)
    .<entry>.lock                       flock: one process computes an entry, the others wait
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from mvp_tr.core import keys as K
from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.paths import cache_dir

from ._storage import _kfrom, _kstr, _map
from .episodes import EpisodeDataset

__all__ = ["cached_features", "feature_cache_key"]

log = logging.getLogger(__name__)

FORMAT = "mvp_tr.features/1"
_INFO = "cache.json"


def feature_cache_key(dataset: EpisodeDataset, encoder, camera: str) -> str:
    """The sha256 that names the cache entry of (dataset, encoder, camera)."""
    blob = json.dumps({"format": FORMAT, "dataset": dataset.fingerprint,
                       "encoder": encoder.fingerprint, "camera": camera}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _check_encoder(encoder) -> None:
    for attr in ("name", "embed_dim", "fingerprint"):
        if getattr(encoder, attr, None) in (None, ""):
            raise ValueError(f"encoder {type(encoder).__name__} has no {attr!r}: the feature cache needs "
                             "name, embed_dim and fingerprint (use encoders.create_encoder)")
    if getattr(encoder, "trainable", False):
        raise ValueError(f"encoder {encoder.name!r} is trainable: caching its features would freeze it; "
                         "train it end to end on pixels instead")


@contextlib.contextmanager
def _flock(path: Path):
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _frame_batches(dataset: EpisodeDataset, camera: str, batch_size: int) -> Iterator[torch.Tensor]:
    """uint8 batches [<=B,3,H,W] over the T+1 frames of every episode, in order, across episodes."""
    buf, n = [], 0
    for pos in range(len(dataset)):
        frames = dataset.images(pos, camera)                     # [T+1,3,H,W] memmap
        s = 0
        while s < len(frames):
            take = min(batch_size - n, len(frames) - s)
            buf.append(frames[s:s + take])
            n, s = n + take, s + take
            if n == batch_size:
                yield torch.cat(buf)
                buf, n = [], 0
    if buf:
        yield torch.cat(buf)


def _device(encoder) -> torch.device:
    p = next(iter(encoder.parameters()), None) if hasattr(encoder, "parameters") else None
    return p.device if p is not None else torch.device("cpu")


def _encode_into(dataset: EpisodeDataset, encoder, camera: str, batch_size: int, progress: bool,
                 feat: torch.Tensor, next_feat: torch.Tensor) -> None:
    """Encode every stored frame once and write it to its root row and/or next row ([N,D] memmaps).

    Frame s of an episode of T steps starting at row r is the root image of row r+s (s < T) and
    the next image of row r+s-1 (s > 0); T+1 frames per episode, so no image is encoded twice.
    """
    lengths = torch.tensor(dataset.lengths)                                       # [E]
    starts = torch.cat([torch.zeros(1, dtype=torch.int64), lengths.cumsum(0)[:-1]])
    step = torch.cat([torch.arange(t + 1) for t in dataset.lengths])             # [N+E]
    ep = torch.repeat_interleave(torch.arange(len(dataset)), lengths + 1)        # [N+E]
    row = starts[ep] + step                                                      # [N+E]
    root_row = torch.where(step < lengths[ep], row, -1)
    next_row = torch.where(step > 0, row - 1, -1)
    shape = tuple(getattr(encoder, "feature_shape", None) or (int(encoder.embed_dim),))   # (D,) or (L, D)
    device = _device(encoder)
    was_training = getattr(encoder, "training", False)
    if hasattr(encoder, "eval"):
        encoder.eval()
    try:
        with torch.no_grad(), tqdm(total=len(step), disable=not progress, unit="frame",
                                   desc=f"features {encoder.name}/{camera}") as bar:
            i = 0
            for batch in _frame_batches(dataset, camera, batch_size):                # [B,3,H,W]
                f = encoder(batch.to(device))
                if tuple(f.shape) != (len(batch), *shape):
                    raise ValueError(f"encoder {encoder.name!r} returned {list(f.shape)} for {len(batch)} images, "
                                     f"expected {[len(batch), *shape]} (its feature_shape)")
                f = f.float().cpu()
                if not bool(torch.isfinite(f).all()):
                    raise ValueError(f"encoder {encoder.name!r} produced NaN/inf features on {dataset.root}")
                r, nx = root_row[i:i + len(batch)], next_row[i:i + len(batch)]
                feat[r[r >= 0]] = f[r >= 0]
                next_feat[nx[nx >= 0]] = f[nx >= 0]
                i += len(batch)
                bar.update(len(batch))
    finally:
        if was_training and hasattr(encoder, "train"):
            encoder.train(True)


def _load(entry: Path, key: str, num_frames: int) -> TensorDict:
    """Map a complete entry copy-on-write; raises ValueError when it is not the entry for ``key``."""
    info = json.loads((entry / _INFO).read_text())
    if info.get("key") != key or info.get("num_frames") != num_frames:
        raise ValueError(f"{entry / _INFO} does not describe this (dataset, encoder, camera)")
    td = TensorDict({}, [num_frames])
    for rel, leaf in info["files"].items():
        td.set(_kfrom(leaf["key"]), _map(entry / rel, leaf))
    return td


def cached_features(dataset: EpisodeDataset, encoder, *, camera: str = K.DEFAULT_CAMERA,
                    cache_root: str | os.PathLike | None = None, batch_size: int = 32,
                    progress: bool = True) -> TensorDict:
    """Frozen-encoder features of every frame of ``dataset``, computed once and memmapped.

    The entry is keyed by (``dataset.fingerprint``, ``encoder.fingerprint``, ``camera``); a second
    call with the same triple maps the stored entry and never runs the encoder. A new entry is
    computed into a temporary folder and published with ``os.rename`` only when complete, so a
    killed run leaves nothing that is ever reused; an flock makes concurrent callers wait for
    the one computing it.

    Args:
        dataset: the episodes.
        encoder: frozen ``encoders.create_encoder(...)`` module (uint8 ``[B,3,H,W]`` ->
            float32 ``[B,D]``) with ``name``, ``embed_dim``, ``fingerprint``, ``trainable``.
        camera: which camera's frames to encode.
        cache_root: folder of cache entries; default ``mvp_tr.core.paths.cache_dir("features")``.
        batch_size: images per encoder call (batches run across episode boundaries).
        progress: tqdm bar over frames.

    Returns:
        TensorDict ``[N]``: ``("observation","feature",camera)`` and its ``("next", ...)`` twin
        float32 ``[N,D]`` (``[N,L,D]`` for an encoder whose ``feature_shape`` is ``(L, D)``), plus
        every non-pixel key of :meth:`EpisodeDataset.frames`
        (state, action, episode, step, variation, ``("next","done")``, ``("next","success")`` ...).
        Tensors are copy-on-write memmaps of the cache entry.

    Example:
        >>> import tempfile
        >>> from mvp_tr.data import EpisodeDataset, collect_demos
        >>> from mvp_tr.testing import FakeReachEnv, fake_expert, FakeEncoder
        >>> env = FakeReachEnv(image_size=8)
        >>> ds = collect_demos(env, fake_expert(env), tempfile.mkdtemp(), 2, progress=False)
        >>> enc = FakeEncoder(embed_dim=4)
        >>> td = cached_features(ds, enc, cache_root=tempfile.mkdtemp(), progress=False)
        >>> td["observation", "feature", "wrist"].shape[-1], td.batch_size == (ds.num_frames,)
        (4, True)
    """
    _check_encoder(encoder)
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size <= 0:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    if len(dataset) == 0:
        raise ValueError(f"{dataset.root} holds no episodes to encode")
    if camera not in dataset.cameras:
        raise KeyError(f"camera {camera!r} is not in {dataset.root} (cameras: {dataset.cameras})")
    root = Path(cache_root) if cache_root is not None else cache_dir("features")
    root.mkdir(parents=True, exist_ok=True)
    key = feature_cache_key(dataset, encoder, camera)
    name = f"{re.sub(r'[^A-Za-z0-9_.+-]', '_', str(encoder.name))}-{camera}-{key[:16]}"
    entry = root / name
    with _flock(root / f".{name}.lock"):
        if entry.exists():
            try:
                return _load(entry, key, dataset.num_frames)
            except (OSError, ValueError, KeyError, TypeError, RuntimeError) as e:
                log.warning("feature cache %s is unusable (%s); recomputing it", entry, e)
                shutil.rmtree(entry, ignore_errors=True)
        for stale in root.glob(f".tmp-{name}-*"):
            log.info("removing feature cache %s left by an interrupted run", stale)
            shutil.rmtree(stale, ignore_errors=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{name}-", dir=root))
        try:
            td = dataset.frames().memmap_(tmp / "td")              # non-pixel keys [N]
            fk = K.feature_key(camera)
            shape = (dataset.num_frames, *(getattr(encoder, "feature_shape", None) or (int(encoder.embed_dim),)))
            _encode_into(dataset, encoder, camera, batch_size, progress,
                         td.make_memmap(fk, shape, dtype=torch.float32),
                         td.make_memmap(K.next_key(fk), shape, dtype=torch.float32))
            files = {f"td/{_kstr(k)}.memmap": {"key": _kstr(k), "dtype": str(v.dtype).removeprefix("torch."),
                                               "shape": list(v.shape)}
                     for k, v in td.items(True, True)}
            missing = [rel for rel in files if not (tmp / rel).is_file()]
            if missing:
                raise RuntimeError(f"tensordict wrote {missing[0]} under another file name")
            for p in tmp.rglob("*.memmap"):
                with open(p, "rb") as f:
                    os.fsync(f.fileno())
            info = {"format": FORMAT, "key": key, "dataset": str(dataset.root),
                    "dataset_fingerprint": dataset.fingerprint, "encoder": str(encoder.name),
                    "encoder_fingerprint": encoder.fingerprint, "camera": camera,
                    "num_frames": dataset.num_frames, "embed_dim": int(encoder.embed_dim), "files": files}
            atomic_write_text(json.dumps(info, indent=1, sort_keys=True), tmp / _INFO)
            os.rename(tmp, entry)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return _load(entry, key, dataset.num_frames)
