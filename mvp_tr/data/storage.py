"""The episode dataset's on-disk format: validation, manifests, copy-on-write mapping, quarantine.

Shared by the reader (:mod:`mvp_tr.data.episodes`) and the writer (:mod:`mvp_tr.data.writer`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import re
import time
from pathlib import Path

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase

from mvp_tr.core import keys as K
from mvp_tr.core.checkpoint import atomic_write_text, sha256_file
from mvp_tr.core.space import write_reserved

log = logging.getLogger("mvp_tr.data.episodes")


FORMAT = "mvp_tr.episodes/1"
EPISODE_FORMAT = "mvp_tr.episode/1"
META = "meta.json"
MANIFEST = "manifest.json"
LOCK = ".writer.lock"
QUARANTINE = "quarantine"
PARTIAL_PREFIX = ".partial-"
_EPISODE_RE = re.compile(r"^episode_(\d{6})$")
_ALLOWED_SUFFIXES = (".memmap", ".json")   # raw tensor bytes and JSON metadata; never pickle
COMPUTED_META = ("format", "num_episodes", "num_frames", "schema")
IMAGE_ROOT = (K.OBSERVATION, "image")


class EpisodeRejected(ValueError):
    """An episode was refused at write time; ``reason`` says why."""

    def __init__(self, reason: str):
        super().__init__(f"episode rejected: {reason}")
        self.reason = reason


# ----------------------------------------------------------------------------- helpers
def episode_name(index: int) -> str:
    """Folder name of episode ``index``: ``episode_000042``."""
    return f"episode_{index:06d}"


def key_str(key) -> str:
    return "/".join(key) if isinstance(key, tuple) else key


def key_from_str(s: str):
    parts = tuple(s.split("/"))
    return parts if len(parts) > 1 else parts[0]


def fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def published_episodes(root: Path) -> dict[int, Path]:
    """Complete episodes on disk: ``episode_XXXXXX`` folders holding a manifest."""
    out = {}
    if root.is_dir():
        for p in root.iterdir():
            m = _EPISODE_RE.match(p.name)
            if m and p.is_dir() and (p / MANIFEST).is_file():
                out[int(m.group(1))] = p
    return dict(sorted(out.items()))


def read_json(path: Path) -> dict:
    return json.loads(path.read_text())


def quarantine(root: Path, ep_dir: Path, reason: str) -> None:
    """Move a bad episode out of the dataset (or, if the move fails, only skip it) and log why."""
    log.warning("quarantining %s: %s", ep_dir, reason)
    dest = root / QUARANTINE / f"{ep_dir.name}-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"
    try:
        dest.parent.mkdir(exist_ok=True)
        os.rename(ep_dir, dest)
        (dest / "REASON.txt").write_text(reason + "\n")
    except OSError as e:
        log.warning("could not move %s to %s (%s); it is skipped but left in place", ep_dir, dest, e)


def meta_counts(episodes: dict[int, int]) -> dict:
    return {"num_episodes": len(episodes), "num_frames": int(sum(episodes.values()))}


def normalise_json(v):
    return json.loads(json.dumps(v, default=str))


# ----------------------------------------------------------------------------- validation
def _leading_lengths(td: TensorDictBase) -> dict[str, int]:
    return {key_str(k): (v.shape[0] if v.ndim else -1)
            for k, v in td.items(include_nested=True, leaves_only=True) if isinstance(v, torch.Tensor)}


def split_episode(episode, meta: dict) -> tuple[TensorDict, TensorDict, dict]:
    """Validate a rollout and split it into (data [T] without images, frames [T+1], schema)."""
    if not isinstance(episode, TensorDictBase):
        raise EpisodeRejected(f"expected a TensorDict as env.rollout returns it, got {type(episode).__name__}")
    if episode.batch_dims == 0:
        lens = _leading_lengths(episode)
        if len(set(lens.values())) > 1:
            detail = ", ".join(f"{k}: {n}" for k, n in sorted(lens.items()))
            raise EpisodeRejected(f"length mismatch between keys ({detail}); every key needs the same T steps")
    if episode.batch_dims != 1:
        raise EpisodeRejected(f"batch size must be [T] (one env.rollout), got {list(episode.batch_size)}; "
                              "add each environment's trajectory separately")
    T = episode.batch_size[0]
    if T == 0:
        raise EpisodeRejected("the episode has 0 steps")
    episode = episode.to("cpu")
    non_tensor = [k for k, v in episode.items(True, True) if not isinstance(v, torch.Tensor)]
    if non_tensor:
        log.warning("dropping non-tensor entries %s (demo storage holds tensors only, no pickle)",
                    [key_str(k) for k in non_tensor])
        episode = episode.exclude(*non_tensor)
    keys = set(episode.keys(True, True))
    for required in (K.ACTION, K.STATE, K.NEXT_DONE):
        if required not in keys:
            raise EpisodeRejected(f"missing key {required!r} (found {sorted(key_str(k) for k in keys)})")
    for k, v in episode.items(True, True):
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            bad = (~torch.isfinite(v)).reshape(T, -1).any(-1).nonzero()[0, 0].item()
            raise EpisodeRejected(f"NaN/inf in {key_str(k)!r} at step {bad}")
    cams = sorted(k[-1] for k in keys if len(k) == 3 and k[:2] == IMAGE_ROOT)
    want = meta.get("cameras")
    if want is not None and sorted(want) != cams:
        raise EpisodeRejected(f"cameras {cams} do not match the dataset's {sorted(want)}")
    frames = {}
    for cam in cams:
        key = K.image_key(cam)
        img, nxt = episode[key], episode.get(K.next_key(key), None)
        if img.dtype != torch.uint8 or img.ndim != 4 or img.shape[-1] != 3:
            hint = " (channels first: the image key is [T,H,W,3] now)" if img.ndim == 4 and img.shape[1] == 3 else ""
            raise EpisodeRejected(f"{key_str(key)} must be uint8 [T,H,W,3], got {img.dtype} {list(img.shape)}{hint}")
        img = img.permute(0, 3, 1, 2)                            # stored channels first: [T,3,H,W]
        nxt = None if nxt is None or nxt.ndim != 4 else nxt.permute(0, 3, 1, 2)
        size = meta.get("image_size")
        if size is not None and list(img.shape[-2:]) != ([size, size] if isinstance(size, int) else list(size)):
            raise EpisodeRejected(f"{key_str(key)} is {list(img.shape[-2:])} px, the dataset holds {size} px")
        if nxt is None or nxt.shape != img.shape:
            raise EpisodeRejected(f"{key_str(K.next_key(key))} is missing or has another shape than {key_str(key)}")
        if T > 1 and not torch.equal(nxt[:-1], img[1:]):
            raise EpisodeRejected(f"{key_str(K.next_key(key))}[t] differs from {key_str(key)}[t+1]: the rollout "
                                  "crosses a reset; record one episode per env.rollout(break_when_any_done=True)")
        frames[key] = torch.cat([img, nxt[-1:]])                 # [T+1,3,H,W]
    data = episode.exclude(*frames, *(K.next_key(k) for k in frames)).filter_empty_()
    schema = {key_str(k): {"dtype": str(v.dtype).removeprefix("torch."), "shape": list(v.shape[1:])}
              for k, v in episode.items(True, True)}
    for key in frames:  # images as stored, [3,H,W] (the schema of datasets written before the HWC key)
        for k in (key, K.next_key(key)):
            h, w, c = schema[key_str(k)]["shape"]
            schema[key_str(k)]["shape"] = [c, h, w]
    stored = meta.get("schema")
    if stored is not None and stored != schema:
        diff = [k for k in sorted(set(stored) | set(schema)) if stored.get(k) != schema.get(k)]
        detail = "; ".join(f"{k}: dataset {stored.get(k)} vs episode {schema.get(k)}" for k in diff[:4])
        raise EpisodeRejected(f"keys or shapes differ from the dataset's earlier episodes ({detail})")
    return data, TensorDict(frames, [T + 1]), schema


def write_files(folder: Path, parts: dict[str, TensorDictBase], *, fsync: bool) -> dict[str, dict]:
    """Write each tensor of ``parts`` to ``folder/<part>/<key>.memmap`` (raw C-order bytes, the files
    :func:`map_tensor` maps), its space reserved before any byte is written; their manifest entries."""
    files = {}
    for sub, td in parts.items():
        for key, value in td.items(True, True):
            rel = f"{sub}/{key_str(key)}.memmap"
            raw = value.contiguous().view(-1).view(torch.uint8).numpy()
            path = folder / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            try:
                write_reserved(fd, raw, fsync=fsync)
            finally:
                os.close(fd)
            files[rel] = {"sha256": hashlib.sha256(raw).hexdigest(), "size": raw.nbytes, "key": key_str(key),
                          "dtype": str(value.dtype).removeprefix("torch."), "shape": list(value.shape)}
    return files


def write_manifest(folder: Path, manifest: dict) -> None:
    atomic_write_text(json.dumps(manifest, indent=1, sort_keys=True), folder / MANIFEST)


# ----------------------------------------------------------------------------- reading
def map_tensor(path: Path, entry: dict) -> torch.Tensor:
    dtype = getattr(torch, entry["dtype"])
    shape = torch.Size(entry["shape"])
    if shape.numel() == 0:
        return torch.empty(shape, dtype=dtype)
    t = torch.from_file(str(path), shared=False, size=shape.numel(), dtype=dtype).view(shape)  # copy-on-write
    out = MemoryMappedTensor(t)
    out.filename = str(path)
    return out


def check_episode_dir(ep_dir: Path, manifest: dict, verify: bool) -> str | None:
    """Why an episode folder is unusable, or None when it matches its manifest."""
    if manifest.get("format") != EPISODE_FORMAT:
        return f"manifest format {manifest.get('format')!r}, expected {EPISODE_FORMAT!r}"
    T = manifest.get("length")
    if isinstance(T, bool) or not isinstance(T, int) or T < 1:
        return f"manifest length {T!r} is not a positive int"
    files = manifest.get("files", {})
    for rel, entry in files.items():
        if "key" in entry:
            dtype = getattr(torch, str(entry.get("dtype")), None)
            shape = entry.get("shape")
            if not isinstance(dtype, torch.dtype) or not isinstance(shape, list) \
                    or not all(isinstance(n, int) and n >= 0 for n in shape):
                return f"{rel}: bad dtype/shape {entry.get('dtype')!r} {shape!r} in the manifest"
            if shape[:1] not in ([T], [T + 1]) or entry.get("size") != math.prod(shape) * dtype.itemsize:
                return f"{rel}: shape {shape} / {entry.get('size')} bytes do not fit an episode of {T} steps"
    on_disk = {p.relative_to(ep_dir).as_posix() for p in ep_dir.rglob("*") if p.is_file()} - {MANIFEST}
    for rel in sorted(on_disk | set(files)):
        if not rel.endswith(_ALLOWED_SUFFIXES):
            return f"unexpected file {rel} (only .memmap and .json are accepted; no pickle)"
        if rel not in files:
            return f"file {rel} is not in the manifest"
        if rel not in on_disk:
            return f"file {rel} is missing"
        path = ep_dir / rel
        if path.stat().st_size != files[rel]["size"]:
            return f"{rel} has {path.stat().st_size} bytes, the manifest says {files[rel]['size']}"
        if verify and sha256_file(path) != files[rel]["sha256"]:
            return f"{rel} does not match its sha256 (bit rot or an edit after writing)"
    return None
