"""Feature cache: run a frozen encoder once over every episode and keep the features on disk.

Entries are **per episode**, so every dataset that holds an episode shares its features: the
nested demo subsets of a sample-complexity study (the first N episodes of a larger set), a grown
dataset, and every study cell with the same encoder and frames. Each episode is encoded on its own
(batches restart at its first frame), so its features are the same bits whatever dataset or cache
history it is read through. Layout under ``cache_root``::

    <encoder>-<camera>-<key[:16]>/     one folder per (encoder fingerprint, camera, pixel augmentation)
      cache.json                        what the key covers
      ep-<episode fingerprint[:32]>.safetensors   float32 [K, T+1, *feature_shape]: every frame, K copies
      .tmp-<host>-<pid>-*               an episode being written (never read; removed once its writer is gone)
      .locks/ep-<...>.safetensors       flock held by the one process encoding that episode
    .<folder>.lock                      flock while a folder is set up

Entries of the earlier format (``mvp_tr.features/1``: one ``td/`` memmap folder per dataset) are
no longer read; delete them from the cache to reclaim their space.

An episode's fingerprint is the sha256 of its manifest, which hashes every stored file; the encoder
fingerprint covers name, weights and preprocessing. Without pixel augmentation K = 1; with it
(:class:`~mvp_tr.config.AugmentConfig`) the K copies are augmented frames, each drawn from
a generator of (augmentation seed, episode, copy).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import socket
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from mvp_tr.core import keys as K, locks
from mvp_tr.core.checkpoint import atomic_write_bytes, atomic_write_text
from mvp_tr.core.paths import cache_dir
from mvp_tr.core.runtime import FairShare

from mvp_tr.config import AugmentConfig

from .augment import augment_images, episode_generator
from .episodes import EpisodeDataset

__all__ = ["cached_features", "feature_cache_key"]

log = logging.getLogger(__name__)

FORMAT = "mvp_tr.features/2"
_INFO = "cache.json"
_LOCKS = ".locks"


def feature_cache_key(encoder, camera: str, augment: AugmentConfig | None = None) -> str:
    """The sha256 that names the cache folder of (encoder, camera, pixel augmentation)."""
    spec = augment.pixel_spec() if augment is not None else None
    blob = json.dumps({"format": FORMAT, "encoder": encoder.fingerprint, "camera": camera, "augment": spec},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _check_encoder(encoder) -> None:
    for attr in ("name", "embed_dim", "fingerprint"):
        if getattr(encoder, attr, None) in (None, ""):
            raise ValueError(f"encoder {type(encoder).__name__} has no {attr!r}: the feature cache needs "
                             "name, embed_dim and fingerprint (use encoders.create_encoder)")
    if getattr(encoder, "trainable", False):
        raise ValueError(f"encoder {encoder.name!r} is trainable: caching its features would freeze it; "
                         "train it end to end on pixels instead")


def _device(encoder) -> torch.device:
    p = next(iter(encoder.parameters()), None) if hasattr(encoder, "parameters") else None
    return p.device if p is not None else torch.device("cpu")


def _shape(encoder) -> tuple[int, ...]:
    return tuple(getattr(encoder, "feature_shape", None) or (int(encoder.embed_dim),))   # (D,) or (L, D)


def _encode_episode(frames: torch.Tensor, encoder, copies: int, augment: AugmentConfig | None, fingerprint: str,
                    batch_size: int, device) -> torch.Tensor:
    """float32 ``[K, T+1, *shape]`` of one episode's frames, in batches that start at its first frame."""
    out = []
    for k in range(copies):
        g = episode_generator(augment, fingerprint, k) if augment is not None and augment.pixels else None
        parts = []
        for s in range(0, len(frames), batch_size):
            batch = torch.as_tensor(frames[s:s + batch_size])
            if g is not None:
                batch = augment_images(batch, augment, g)
            f = encoder(batch.to(device))
            if tuple(f.shape) != (len(batch), *_shape(encoder)):
                raise ValueError(f"encoder {encoder.name!r} returned {list(f.shape)} for {len(batch)} images, "
                                 f"expected {[len(batch), *_shape(encoder)]} (its feature_shape)")
            parts.append(f.float().cpu())
        out.append(torch.cat(parts))
    feats = torch.stack(out)
    if not bool(torch.isfinite(feats).all()):
        raise ValueError(f"encoder {encoder.name!r} produced NaN/inf features")
    return feats


def _read_episode(path: Path, copies: int, length: int, shape: tuple[int, ...]) -> torch.Tensor | None:
    """The stored ``[K, T+1, *shape]`` of one episode, or None (with a warning) when it is unusable."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        t = load_file(str(path))["features"]
    except (OSError, SafetensorError, KeyError, RuntimeError, ValueError) as e:
        log.warning("feature cache %s is unusable (%s); recomputing it", path, e)
        return None
    if tuple(t.shape) != (copies, length + 1, *shape) or t.dtype != torch.float32:
        log.warning("feature cache %s holds %s %s, expected float32 %s; recomputing it", path, t.dtype,
                    list(t.shape), [copies, length + 1, *shape])
        return None
    return t


def _write_episode(folder: Path, name: str, feats: torch.Tensor) -> None:
    from safetensors.torch import save

    # .tmp-<host>-<pid>-...: a later call removes it only once that process is gone; a full disk is NoSpace
    atomic_write_bytes(save({"features": feats.contiguous()}), folder / name,
                       tmp_prefix=f".tmp-{socket.gethostname().replace('-', '_')}-{os.getpid()}-")


def cached_features(dataset: EpisodeDataset, encoder, *, camera: str = K.DEFAULT_CAMERA,
                    cache_root: str | os.PathLike | None = None, batch_size: int = 32,
                    progress: bool = True, augment: AugmentConfig | None = None) -> TensorDict:
    """Frozen-encoder features of every frame of ``dataset``, each episode computed once and cached.

    Entries are per episode (keyed by its fingerprint) inside a folder keyed by (``encoder.fingerprint``,
    ``camera``, pixel augmentation): any dataset holding an episode reads the same stored features
    (a subset of the first N episodes, a grown dataset, another study cell), and an episode is
    not encoded again. Each episode is encoded alone, so its features do not depend on which
    other episodes were encoded with it. An episode file is written to a temporary name and
    published with ``os.replace`` when complete, so a killed run leaves nothing that is ever read;
    an episode is encoded by one process at a time, under its own lock: a concurrent caller encodes
    the episodes no one holds, then waits for the others' and reads what they wrote.

    Args:
        dataset: the episodes.
        encoder: frozen ``encoders.create_encoder(...)`` module (uint8 ``[B,3,H,W]`` ->
            float32 ``[B,D]``) with ``name``, ``embed_dim``, ``fingerprint``, ``trainable``.
        camera: which camera's frames to encode.
        cache_root: folder of cache entries; default ``mvp_tr.core.paths.cache_dir("features")``.
        batch_size: images per encoder call (within one episode).
        progress: tqdm bar over the frames still to encode.
        augment: with pixel augmentation on, ``augment.copies`` augmented copies of every frame.

    Returns:
        TensorDict ``[N]``: ``("observation","feature",camera)`` and its ``("next", ...)`` twin
        float32 ``[N,D]`` (``[N,L,D]`` for an encoder whose ``feature_shape`` is ``(L, D)``; with
        pixel augmentation ``[N,K,D]``: K copies per frame), plus every non-pixel key of
        :meth:`EpisodeDataset.frames` (state, action, episode, step, variation, ``("next","done")``,
        ``("next","success")`` ...).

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
    pixels = augment is not None and augment.pixels
    copies = augment.copies if pixels else 1
    root = Path(cache_root) if cache_root is not None else cache_dir("features")
    root.mkdir(parents=True, exist_ok=True)
    key = feature_cache_key(encoder, camera, augment)
    name = f"{re.sub(r'[^A-Za-z0-9_.+-]', '_', str(encoder.name))}-{camera}-{key[:16]}"
    folder, shape = root / name, _shape(encoder)
    files = [f"ep-{fp[:32]}.safetensors" for fp in dataset.episode_fingerprints]
    lock = root / f".{name}.lock"
    with locks.exclusive(lock, what=f"setting up the feature cache {folder}"):  # held only for the set-up
        folder.mkdir(exist_ok=True)
        _clean_stale(folder)
        info = {"format": FORMAT, "key": key, "encoder": str(encoder.name), "encoder_fingerprint": encoder.fingerprint,
                "camera": camera, "feature_shape": list(shape), "copies": copies,
                "augment": augment.pixel_spec() if augment is not None else None}
        if not (folder / _INFO).is_file():
            atomic_write_text(json.dumps(info, indent=1, sort_keys=True), folder / _INFO)
    todo = [i for i, f in enumerate(files)
            if not (folder / f).is_file() or _read_episode(folder / f, copies, dataset.lengths[i], shape) is None]
    if todo:
        # one process encodes an episode, under that episode's lock: a second job on the same entry
        # encodes the episodes nobody holds, then waits for the others' and reuses what they wrote
        device = _device(encoder)
        was_training = getattr(encoder, "training", False)
        if hasattr(encoder, "eval"):
            encoder.eval()
        total = sum(dataset.lengths[i] + 1 for i in todo) * copies
        (folder / _LOCKS).mkdir(exist_ok=True)

        def encode(i: int, bar) -> None:
            path = folder / files[i]
            if not path.is_file() or _read_episode(path, copies, dataset.lengths[i], shape) is None:  # not done meanwhile
                try:
                    feats = _encode_episode(dataset.images(i, camera), encoder, copies, augment if pixels else None,
                                            dataset.episode_fingerprints[i], batch_size, device)
                except ValueError as e:
                    raise ValueError(f"{e} on episode {i} of {dataset.root}") from None
                _write_episode(folder, files[i], feats)
            bar.update((dataset.lengths[i] + 1) * copies)

        try:
            with torch.no_grad(), FairShare() as share, tqdm(total=total, disable=not progress, unit="frame",
                                       desc=f"features {encoder.name}/{camera}" + (f" x{copies}" if pixels else "")) as bar:
                held_elsewhere = []
                for i in todo:
                    share.tick()  # a fair share of the CPUs when another job runs beside this one
                    fd = locks.try_acquire(folder / _LOCKS / files[i])
                    if fd is None:
                        held_elsewhere.append(i)
                        continue
                    try:
                        encode(i, bar)
                    finally:
                        locks.release(fd)
                for i in held_elsewhere:
                    with locks.exclusive(folder / _LOCKS / files[i],
                                         what=f"encoding episode {i} of {dataset.root} with {encoder.name}"):
                        encode(i, bar)
        finally:
            if was_training and hasattr(encoder, "train"):
                encoder.train(True)
    td = dataset.frames()                                                   # non-pixel keys [N]
    n = dataset.num_frames
    root_f = torch.empty((n, copies, *shape) if pixels else (n, *shape))   # filled episode by episode:
    next_f = torch.empty_like(root_f)                                       # one episode in memory at a time
    row = 0
    for i, f in enumerate(files):
        t = _read_episode(folder / f, copies, dataset.lengths[i], shape)    # [K, T+1, *shape]
        if t is None:
            raise RuntimeError(f"feature cache file {folder / f} vanished or broke while in use")
        t = t.movedim(0, 1) if pixels else t[0]                             # [T+1, K, *shape] or [T+1, *shape]
        T = dataset.lengths[i]
        root_f[row:row + T], next_f[row:row + T] = t[:-1], t[1:]
        row += T
    fk = K.feature_key(camera)
    td.set(fk, root_f)
    td.set(K.next_key(fk), next_f)
    return td


def _clean_stale(folder: Path) -> None:
    """Remove ``.tmp-*`` files of writers on this host that no longer run (killed mid-episode)."""
    host = socket.gethostname().replace("-", "_")
    for stale in folder.glob(".tmp-*"):
        parts = stale.name.split("-")
        if len(parts) < 4 or parts[1] != host:
            continue
        try:
            os.kill(int(parts[2]), 0)
            continue                                                          # its writer is alive
        except (ProcessLookupError, ValueError):
            pass
        except PermissionError:
            continue
        log.info("removing feature cache file %s left by an interrupted run", stale)
        stale.unlink(missing_ok=True)
