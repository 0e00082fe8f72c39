"""Safe loading, atomic saving and a verified download cache: the base every layer may use.

Rules kept here once so no other module re-invents them:

* every ``torch.load`` is ``weights_only=True`` and is never retried unsafely;
* every write goes to a temporary file in the same folder, is fsynced, then ``os.replace``-d
  into place, so a process killed mid-write leaves the previous file intact; its bytes are known
  before the file is opened (``torch.save`` serializes to memory), checked against the free space
  and reserved (:mod:`mvp_tr.core.space`), so a full disk is :class:`~mvp_tr.core.errors.NoSpace`
  and leaves no temporary file;
* a truncated, zero-length or wrong-format file raises :class:`CheckpointError` naming the file;
* ``.safetensors`` is preferred when it sits beside a ``.pth``;
* downloads land in a temporary file, are verified against a sha256 and only then renamed.

This module imports nothing of ours outside :mod:`mvp_tr.core`.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
import urllib.request
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

from mvp_tr.core.paths import cache_dir
from mvp_tr.core.space import no_space, require_space, write_reserved

__all__ = [
    "CheckpointError",
    "atomic_save",
    "atomic_write_bytes",
    "atomic_write_text",
    "safe_load",
    "load_state_dict_file",
    "save_state_dict_file",
    "strict_load",
    "sha256_file",
    "md5_file",
    "verify_file",
    "download_verified",
    "recorded_sha256",
    "record_sha256",
    "recorded_revision",
    "record_revision",
]


class CheckpointError(RuntimeError):
    """A checkpoint could not be read safely; the message names the file and the fix."""


# ----------------------------------------------------------------------------- writing
def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(path: str | os.PathLike, data, tmp_prefix: str | None = None) -> Path:
    """Write the bytes-like ``data`` to a reserved temporary file beside ``path``, fsync, rename."""
    path = Path(path)
    nbytes = memoryview(data).nbytes
    with no_space(path, nbytes):
        require_space(path.parent, nbytes)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=tmp_prefix or f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            try:
                write_reserved(fd, data, fsync=True)
            finally:
                os.close(fd)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    _fsync_dir(path.parent)
    return path


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` into memory, then write it to ``path`` atomically (see :func:`atomic_write_bytes`).

    Raises:
        NoSpace: the file system cannot hold it (``no space left on <path> (about N MB needed)``).

    Example:
        >>> import torch, tempfile, os
        >>> p = atomic_save({"w": torch.ones(2)}, os.path.join(tempfile.mkdtemp(), "c.pt"))
        >>> safe_load(p)["w"].tolist()
        [1.0, 1.0]
    """
    buf = io.BytesIO()
    torch.save(obj, buf)
    return _atomic_write(path, buf.getbuffer())


def atomic_write_bytes(data: bytes, path: str | os.PathLike, *, tmp_prefix: str | None = None) -> Path:
    """Write ``data`` to ``path`` atomically: a temporary file beside it (``<tmp_prefix>*.tmp``,
    default ``.<name>.*.tmp``), space checked and reserved first, fsynced, then ``os.replace``-d into
    place; on any error the temporary file is removed.

    Raises:
        NoSpace: the file system cannot hold ``data``.
    """
    return _atomic_write(path, data, tmp_prefix)


def atomic_write_text(text: str, path: str | os.PathLike) -> Path:
    """Write ``text`` (utf-8) to ``path`` atomically."""
    return atomic_write_bytes(text.encode("utf-8"), path)


# ----------------------------------------------------------------------------- reading
def _check_file(path: Path) -> None:
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a directory, expected a file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes): delete it and re-create it")


def safe_load(path: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> Any:
    """Load a ``.pt/.pth`` file with ``weights_only=True``; never retries unsafely.

    Raises:
        CheckpointError: the file is missing, empty, truncated, not a torch file, or holds a
            global that ``weights_only`` refuses (a pickle with ``__reduce__`` tricks, say).
    """
    path = Path(path)
    _check_file(path)
    if path.suffix == ".safetensors":
        return load_state_dict_file(path)
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError, ...
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "weights_only" in str(e) or "Unsupported global" in str(e):
            why = "it holds objects that are not plain tensors/containers (refused for safety)"
        else:
            why = "it is truncated, corrupt or not a torch checkpoint"
        raise CheckpointError(f"cannot load checkpoint {path}: {why} ({type(e).__name__}: {first})") from None


def load_state_dict_file(path: str | os.PathLike, *, key: str | None = None) -> dict[str, torch.Tensor]:
    """Read a state dict from ``.safetensors`` or a torch file, preferring a ``.safetensors`` twin.

    Args:
        path: a ``.safetensors`` file, or a ``.pt/.pth`` whose sibling ``<stem>.safetensors`` is
            used instead when present.
        key: for torch containers, the entry holding the state dict (``"model"`` for MAE/MVP,
            ``"r3m"`` for R3M). ``None`` accepts a bare state dict.
    """
    path = Path(path)
    twin = path.with_suffix(".safetensors")
    if path.suffix != ".safetensors" and twin.exists():
        path = twin
    if path.suffix == ".safetensors":
        _check_file(path)
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except (SafetensorError, OSError, ValueError) as e:
            raise CheckpointError(f"cannot load checkpoint {path}: corrupt safetensors file ({e})") from None
    obj = safe_load(path)
    if key is not None:
        if not isinstance(obj, Mapping) or key not in obj:
            found = sorted(obj)[:8] if isinstance(obj, Mapping) else type(obj).__name__
            raise CheckpointError(f"checkpoint {path} has no {key!r} entry (found {found})")
        obj = obj[key]
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError(f"checkpoint {path} does not hold a state dict of tensors")
    return dict(obj)


def save_state_dict_file(state_dict: Mapping[str, torch.Tensor], path: str | os.PathLike,
                         *, key: str | None = "model", metadata: Mapping[str, str] | None = None) -> Path:
    """Write ``{key: state_dict}`` (or a bare dict when ``key`` is None) atomically.

    A ``.safetensors`` path writes a safetensors file (tensors made contiguous, shared storage
    cloned) with ``metadata``; any other suffix writes a torch file.
    """
    path = Path(path)
    sd = {k: v.detach().cpu().contiguous().clone() for k, v in state_dict.items()}
    if path.suffix == ".safetensors":
        from safetensors.torch import save

        return atomic_write_bytes(save(sd, metadata=dict(metadata or {})), path)
    return atomic_save({key: sd} if key else sd, path)


def strict_load(module: torch.nn.Module, state_dict: Mapping[str, torch.Tensor], *,
                allow_missing: Iterable[str] = (), allow_unexpected: Iterable[str] = (),
                source: str = "checkpoint") -> None:
    """Load ``state_dict`` into ``module``; missing/unexpected keys raise unless allow-listed.

    Allow-list entries are key prefixes (``"decoder"`` allows ``decoder_embed.weight``), so the
    list stays explicit and short. Shape mismatches always raise.
    """
    def allowed(k: str, prefixes: Iterable[str]) -> bool:
        return any(k == p or k.startswith(p) for p in prefixes)

    allow_unexpected = tuple(allow_unexpected)
    allow_missing = tuple(allow_missing)
    own = module.state_dict()
    sd = {k: v for k, v in state_dict.items() if not (k not in own and allowed(k, allow_unexpected))}
    unexpected = sorted(k for k in sd if k not in own)
    missing = sorted(k for k in own if k not in sd and not allowed(k, allow_missing))
    bad = [f"{k}: {tuple(sd[k].shape)} vs {tuple(own[k].shape)}"
           for k in sd if k in own and sd[k].shape != own[k].shape]
    if unexpected or missing or bad:
        parts = []
        if missing:
            parts.append(f"missing keys {missing[:6]}{' ...' if len(missing) > 6 else ''}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected[:6]}{' ...' if len(unexpected) > 6 else ''}")
        if bad:
            parts.append(f"shape mismatches {bad[:4]}")
        raise CheckpointError(f"{source} does not fit {type(module).__name__}: " + "; ".join(parts)
                              + " (wrong architecture or wrong file?)")
    module.load_state_dict(sd, strict=False)


# ----------------------------------------------------------------------------- hashing / cache
def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def md5_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex md5 of a file (only to check published md5 prefixes, never for security)."""
    h = hashlib.md5(usedforsecurity=False)
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _recorded_hashes_path(kind: str = "sha256") -> Path:
    return cache_dir("weights") / f"recorded_{kind}.json"


def _recorded(fname: str, kind: str = "sha256") -> str | None:
    p = _recorded_hashes_path(kind)
    if not p.exists():
        return None
    try:
        return json.loads(p.read_text()).get(fname)
    except (OSError, json.JSONDecodeError):
        return None


def _record(fname: str, value: str, kind: str = "sha256") -> None:
    p = _recorded_hashes_path(kind)
    table = {}
    if p.exists():
        try:
            table = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            table = {}
    table[fname] = value
    atomic_write_text(json.dumps(table, indent=2, sort_keys=True), p)


def verify_file(path: Path, *, sha256: str | None = None, md5_prefix: str | None = None,
                name: str | None = None) -> str:
    """Check ``path`` against a pinned sha256, else a recorded one, else a published md5 prefix.

    Returns the file's sha256. Raises :class:`CheckpointError` naming the file on a mismatch.
    On the first verified use of a file with only an md5 prefix published, its sha256 is
    recorded in the cache, and every later use must match it.
    """
    path = Path(path)
    name = name or path.name
    _check_file(path)
    digest = sha256_file(path)
    want = sha256 or _recorded(name)
    if want is not None:
        if digest != want:
            raise CheckpointError(f"{path} has sha256 {digest[:16]}…, expected {want[:16]}…: the file is "
                                  "truncated or altered; delete it and download it again")
        return digest
    if md5_prefix is not None:
        got = md5_file(path)
        if not got.startswith(md5_prefix):
            raise CheckpointError(f"{path} has md5 {got[:8]}…, the publisher lists {md5_prefix}…: the file "
                                  "is truncated or altered; delete it and download it again")
        _record(name, digest)
    return digest


def download_verified(url: str, fname: str, *, sha256: str | None = None, md5_prefix: str | None = None,
                      subdir: str = "weights", timeout: float = 30.0,
                      response_headers: dict | None = None) -> Path:
    """Return a verified local copy of ``url`` in the cache, downloading it if needed.

    The download goes to a temporary file, is verified (sha256 pinned, recorded, or md5 prefix),
    and only then renamed to ``<cache>/<subdir>/<fname>``; a file that fails verification is
    deleted, never kept. Offline, one error names the file, the URL and where to place it.
    ``response_headers``, when given, receives the response's headers (lower-case names) after a
    verified download; it stays empty when the cached copy was used.
    """
    dest = cache_dir(subdir) / fname
    if dest.exists():
        try:
            verify_file(dest, sha256=sha256, md5_prefix=md5_prefix)
            return dest
        except CheckpointError:
            dest.unlink(missing_ok=True)
            raise
    fd, tmp = tempfile.mkstemp(prefix=f".{fname}.", suffix=".part", dir=dest.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        try:
            with urllib.request.urlopen(url, timeout=timeout) as r, open(tmp, "wb") as f:
                headers = {k.lower(): v for k, v in r.headers.items()}
                while block := r.read(1 << 20):
                    f.write(block)
        except OSError as e:
            raise CheckpointError(
                f"cannot download {fname} from {url} ({type(e).__name__}: {e}); offline, download it "
                f"elsewhere and place it at {dest}") from None
        try:
            verify_file(tmp, sha256=sha256, md5_prefix=md5_prefix, name=fname)
        except CheckpointError as e:
            raise CheckpointError(str(e).replace(str(tmp), f"download of {fname} from {url}")) from None
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    if response_headers is not None:
        response_headers.update(headers)
    return dest


# ----------------------------------------------------------------------------- additions (encoders)
def recorded_sha256(fname: str) -> str | None:
    """The sha256 recorded in the cache for ``fname`` on its first verified download, if any."""
    return _recorded(fname)


def record_sha256(fname: str, digest: str) -> None:
    """Record ``digest`` as the sha256 of ``fname`` (trust on first use for files published
    without any hash); every later :func:`verify_file` of that name must match it."""
    _record(fname, digest)


def recorded_revision(fname: str) -> str | None:
    """The Hub commit ``fname`` was first downloaded from (recorded by :func:`record_revision`)."""
    return _recorded(fname, "revision")


def record_revision(fname: str, commit: str) -> None:
    """Pin ``fname`` to the Hub commit it was first downloaded from: later downloads of it (after
    the cached copy is deleted) ask for that commit instead of the moving ``main`` branch."""
    _record(fname, commit, "revision")
