"""Writing demonstrations: :class:`EpisodeWriter` publishes one verified episode folder at a time.

The dataset layout and its guarantees are described in :mod:`mvp_tr.data.episodes` and ``docs/data.md``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import tempfile
from pathlib import Path

from tensordict import TensorDictBase

from mvp_tr.core import keys as K, locks
from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.space import no_space, require_space

from mvp_tr.data.storage import COMPUTED_META, IMAGE_ROOT, EPISODE_FORMAT, FORMAT, LOCK, MANIFEST, META, PARTIAL_PREFIX, fsync_dir, key_str, meta_counts, normalise_json, published_episodes, quarantine, read_json, split_episode, write_files, write_manifest, episode_name

__all__ = ["EpisodeWriter", "episode_bytes", "require_episode_space"]

log = logging.getLogger(__name__)

_KEY_PART = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_BLOCK = 4096              # a file's last block is allocated in full
_EPISODE_EXTRA = 1 << 16   # manifest.json and the meta.json rewritten after it


def episode_bytes(env, max_steps: int) -> int:
    """Upper bound of the bytes one episode of ``env`` (at most ``max_steps`` steps) takes on disk.

    From the env's specs: each camera's ``T+1`` frames, every other key ``2 T`` times (root and
    ``next``), each file rounded up to a 4 KiB block, plus room for the manifest and ``meta.json``.

    Example:
        >>> from mvp_tr.testing import FakeReachEnv
        >>> episode_bytes(FakeReachEnv(image_size=8), 10) > 11 * 3 * 8 * 8
        True
    """
    batch = len(env.batch_size)
    total = _EPISODE_EXTRA
    for spec in (env.full_observation_spec, env.full_action_spec, env.full_reward_spec, env.full_done_spec):
        for key, leaf in spec.items(True, True):
            step = math.prod(leaf.shape[batch:]) * leaf.dtype.itemsize
            image = spec is env.full_observation_spec and isinstance(key, tuple) and key[:2] == IMAGE_ROOT
            files, steps = (1, max_steps + 1) if image else (2, 2 * max_steps)
            total += step * steps + files * _BLOCK
    return total


def require_episode_space(env, root: str | os.PathLike, episodes: int, max_steps: int) -> None:
    """Refuse to start collecting ``episodes`` episodes into ``root`` when its disk cannot hold them.

    Raises:
        NoSpace: ``no space left on <root> (about N MB needed)``, before any episode is recorded.
    """
    if episodes > 0:
        require_space(root, episodes * episode_bytes(env, max_steps))


class EpisodeWriter:
    """Append episodes to a dataset folder; each one becomes visible only once complete.

    Opening takes an exclusive ``flock`` on ``root/.writer.lock`` (released by the OS even on
    SIGKILL), deletes partial episodes a killed writer left behind, rewrites ``meta.json`` from the
    episodes on disk and resumes numbering at the lowest free index (``len(self)`` for an intact
    dataset). ``add`` validates the rollout, writes it into a temporary folder inside root (each
    file's space reserved before its bytes are written: a full disk is ``NoSpace``, never a bus
    error), hashes every file into ``manifest.json`` and publishes it with one ``os.rename``.

    A SIGKILL at any point leaves only complete episodes visible (the page cache outlives the
    process). Surviving a *power loss* needs ``fsync=True``, which fsyncs every file before the
    rename (~5 ms per file here, ~17 files per episode: one per key); without it, an episode whose bytes
    were lost fails its sha256/size check at open and is quarantined rather than read.

    Args:
        root: dataset folder (created if missing).
        meta: dataset metadata (``task``, ``cameras``, ``image_size``, ``fps`` ...). Values must
            match those already stored in ``root/meta.json``; ``cameras``/``image_size`` are
            inferred from the first episode when absent; ``fps`` defaults to 5 (the control rate).
        fsync: make every published episode durable against power loss (real-robot data).
        wait: when another process holds the folder, wait for it, saying so in one line
            (:mod:`mvp_tr.core.locks`), instead of raising ``RuntimeError`` at once.

    Example:
        >>> import tempfile
        >>> from mvp_tr.testing import FakeReachEnv, fake_expert
        >>> env = FakeReachEnv(image_size=8)
        >>> with EpisodeWriter(tempfile.mkdtemp(), meta={"task": "fake"}) as w:
        ...     w.add(env.rollout(10, fake_expert(env), break_when_any_done=True)), len(w)
        (0, 1)
    """

    def __init__(self, root: str | os.PathLike, *, meta: dict | None = None, fsync: bool = False, wait: bool = False):
        self.root = Path(root)
        self.fsync = bool(fsync)
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock_fd = None
        if wait:
            self._lock_fd = locks.acquire(self.root / LOCK, what=f"writing episodes into {self.root}")
        else:
            self._lock_fd = locks.try_acquire(self.root / LOCK)
            if self._lock_fd is None:
                pid = locks.holder(self.root / LOCK)
                raise RuntimeError(f"another process is writing to {self.root}{f' (pid {pid})' if pid else ''}; "
                                   "wait for it or use another folder")
        try:
            self._open(dict(meta or {}))
        except BaseException:
            self.close()
            raise

    def _open(self, meta: dict) -> None:
        for p in self.root.glob(f"{PARTIAL_PREFIX}*"):
            log.warning("removing partial episode %s left by an interrupted writer", p)
            shutil.rmtree(p, ignore_errors=True)
        bad = [k for k in meta if k in COMPUTED_META]
        if bad:
            raise ValueError(f"meta keys {bad} are computed by the writer; leave them out")
        stored = {}
        if (self.root / META).exists():
            stored = read_json(self.root / META)
            if stored.get("format") != FORMAT:
                raise ValueError(f"{self.root / META} is not an mvp_tr episode dataset (format "
                                 f"{stored.get('format')!r}, expected {FORMAT!r}); use another folder")
        for k, v in meta.items():
            if k in stored and stored[k] != normalise_json(v):
                raise ValueError(f"{self.root} holds a dataset with {k}={stored[k]!r}, not {v!r}: "
                                 "use another data folder or delete this one")
        self._meta = {"format": FORMAT, "fps": 5, **stored, **normalise_json(meta)}
        self._lengths: dict[int, int] = {}
        self._refresh()

    def _refresh(self) -> None:
        """Sync the index -> length table with the published episodes and rewrite meta.json."""
        on_disk = published_episodes(self.root)
        self._lengths = {i: n for i, n in self._lengths.items() if i in on_disk}
        for i, p in on_disk.items():
            if i not in self._lengths:
                try:
                    manifest = read_json(p / MANIFEST)
                    self._lengths[i] = int(manifest["length"])
                except (OSError, ValueError, KeyError, TypeError) as e:
                    quarantine(self.root, p, f"unreadable manifest ({type(e).__name__}: {e})")
                    continue
                if "schema" not in self._meta and "schema" in manifest:   # killed before meta.json caught up
                    self._meta["schema"] = manifest["schema"]
        self._meta.update(meta_counts(self._lengths))
        atomic_write_text(json.dumps(self._meta, indent=1, sort_keys=True), self.root / META)

    @property
    def meta(self) -> dict:
        """A copy of the dataset metadata as last written to ``meta.json``."""
        return dict(self._meta)

    def update_meta(self, **values) -> None:
        """Set free-form metadata entries (``attempts=12``) and rewrite ``meta.json`` atomically."""
        bad = [k for k in values if k in COMPUTED_META]
        if bad:
            raise ValueError(f"meta keys {bad} are computed by the writer; leave them out")
        self._meta.update(normalise_json(values))
        self._refresh()

    def _next_index(self) -> int:
        return next(i for i in range(len(self._lengths) + 1) if i not in self._lengths)

    def add(self, episode: TensorDictBase) -> int:
        """Validate, write and publish one episode; returns its index.

        Args:
            episode: a TED rollout ``[T]`` as ``env.rollout(..., break_when_any_done=True)`` returns it.

        Raises:
            EpisodeRejected: NaN/inf, length or shape mismatch, missing keys or cameras, or next
                images that do not follow the root images; nothing is written then.
            NoSpace: the disk cannot hold the episode (checked, then reserved file by file); its
                temporary folder is removed and the dataset keeps the episodes before it.
        """
        if self._lock_fd is None:
            raise RuntimeError(f"EpisodeWriter on {self.root} is closed")
        data, frames, schema = split_episode(episode, self._meta)
        parts = {"data": data, "frames": frames}
        for td in parts.values():
            for key in td.keys(True, True):
                if not all(_KEY_PART.fullmatch(k) for k in (key if isinstance(key, tuple) else (key,))):
                    raise RuntimeError(f"key {key_str(key)!r} cannot be stored as a file name; "
                                       "rename it to plain [A-Za-z0-9_] parts")
        index = self._next_index()
        name = episode_name(index)
        nbytes = sum(v.numel() * v.element_size() for td in parts.values() for v in td.values(True, True))
        with no_space(self.root, nbytes + _EPISODE_EXTRA):
            require_space(self.root, nbytes + _EPISODE_EXTRA)
            tmp = Path(tempfile.mkdtemp(prefix=f"{PARTIAL_PREFIX}{name}-", dir=self.root))
            try:
                files = write_files(tmp, parts, fsync=self.fsync)
                success = episode.get(K.NEXT_SUCCESS, None)
                manifest = {"format": EPISODE_FORMAT, "index": index, "length": data.batch_size[0],
                            "cameras": sorted(k[-1] for k in frames.keys(True, True)),
                            "success": None if success is None else bool(success.any()),
                            "schema": schema, "files": files}
                write_manifest(tmp, manifest)
                os.rename(tmp, self.root / name)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        fsync_dir(self.root)
        if "schema" not in self._meta:
            self._meta["schema"] = schema
            self._meta.setdefault("cameras", manifest["cameras"])
            if manifest["cameras"]:
                h, w = frames[K.image_key(manifest["cameras"][0])].shape[-2:]
                self._meta.setdefault("image_size", h if h == w else [h, w])
        self._lengths[index] = data.batch_size[0]
        self._refresh()
        return index

    def __len__(self) -> int:
        return len(self._lengths)

    def __contains__(self, index: int) -> bool:
        """Whether episode ``index`` is published in the folder."""
        return index in self._lengths

    def close(self) -> None:
        """Release the writer lock (also released when the process dies)."""
        if getattr(self, "_lock_fd", None) is not None:
            locks.release(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()
