"""Reading encoder weights safely: local files, verified published downloads, declared architectures.

Every read goes through :mod:`mvp_tr.core.checkpoint` (``weights_only=True``, no unsafe retry,
``.safetensors`` preferred, files named in every error). On top of it this module

* unwraps the entry's container (``{"model": sd}``, ``{"r3m": sd}``, a bare state dict) and the
  optional ``"meta"`` mapping our own exports carry (``{"description", "arch", "num_heads", ...}``);
* refuses a checkpoint whose *declared* architecture does not fit, even when every shape fits
  (12-head MVP ViT-S weights into a 6-head ViT-S: the qkv shapes are identical);
* for architectures where that trap is invisible in the shapes (ViT-S/16, 6 vs 12 heads), refuses
  an unlabelled file unless its hash is a known published file of the same head count —
  declare it with :func:`declare_checkpoint` instead of guessing;
* downloads published files into the per-user cache, verified, and fails at once offline.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from mvp_tr.core.checkpoint import (CheckpointError, atomic_save, download_verified, md5_file, record_revision,
                                    record_sha256, recorded_revision, recorded_sha256, safe_load, save_state_dict_file,
                                    sha256_file, verify_file)
from mvp_tr.core.paths import cache_dir

if TYPE_CHECKING:
    from .registry import EncoderCfg, EncoderEntry

ARCH_KEYS = ("embed_dim", "depth", "num_heads", "patch_size", "img_size")


def offline() -> bool:
    """True when downloads are switched off (``HF_HUB_OFFLINE=1`` or ``MVP_TR_OFFLINE=1``)."""
    return any(os.environ.get(v, "").strip().lower() in ("1", "true", "yes", "on")
               for v in ("HF_HUB_OFFLINE", "MVP_TR_OFFLINE"))


def published_cache_path(cfg: EncoderCfg) -> Path:
    """Where the published file of ``cfg`` lives (or can be placed by hand) in the cache."""
    return cache_dir("weights") / cfg.file


def read_checkpoint(path: Path, key: str | None) -> tuple[dict[str, torch.Tensor], dict[str, Any], Path]:
    """``(state_dict, meta, file actually read)`` of a weights file.

    Args:
        path: ``.safetensors`` or torch file; a ``.safetensors`` twin beside a ``.pth`` wins.
        key: the container entry holding the state dict (``"model"``, ``"r3m"``); a bare state
            dict of tensors is accepted too.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"weights file {path} does not exist (weights= takes 'random', 'published' or a path)")
    twin = path.with_suffix(".safetensors")
    if path.suffix != ".safetensors" and twin.exists():
        path = twin
    if path.suffix == ".safetensors":
        from mvp_tr.core.checkpoint import load_state_dict_file
        from safetensors import safe_open

        sd = load_state_dict_file(path)
        with safe_open(str(path), framework="pt") as f:
            raw = dict(f.metadata() or {})
        meta: dict[str, Any] = dict(raw)
        if "meta" in raw:
            try:
                meta = json.loads(raw["meta"])
            except json.JSONDecodeError:
                meta = {"description": raw["meta"]}
        return sd, clean_meta(meta), path
    obj = safe_load(path)
    meta = {}
    if isinstance(obj, Mapping) and key is not None and key in obj:
        meta = obj.get("meta", {}) if isinstance(obj.get("meta", {}), Mapping) else {}
        obj = obj[key]
    elif isinstance(obj, Mapping) and obj and not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError(f"checkpoint {path} has no {key!r} entry and is not a bare state dict "
                              f"(top-level keys {sorted(map(str, obj))[:8]})")
    if not isinstance(obj, Mapping) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError(f"checkpoint {path} does not hold a state dict of tensors"
                              + (f" under {key!r}" if key else ""))
    return dict(obj), clean_meta(meta), path


def clean_meta(meta: Mapping) -> dict[str, Any]:
    out = {}
    for k, v in meta.items():
        if k in ARCH_KEYS:
            try:
                v = int(v)
            except (TypeError, ValueError):
                pass
        out[str(k)] = v
    return out


def check_declared_arch(meta: Mapping[str, Any], cfg: EncoderCfg, source: str) -> bool:
    """Raise when a checkpoint's declared architecture differs from the entry's; True when it declares one.

    ``meta["arch"]`` may be any registry name or alias, or the entry's own arch key; the numeric
    fields ``embed_dim, depth, num_heads, patch_size, img_size`` are compared one by one.
    """
    from .registry import resolve_name, get_cfg

    want = {k: cfg.params[k] for k in ARCH_KEYS if k in cfg.params}
    declared: dict[str, Any] = {k: meta[k] for k in ARCH_KEYS if k in meta}
    arch = meta.get("arch")
    own = isinstance(arch, str) and arch in (cfg.arch, cfg.name, cfg.name.split(".")[0])
    if isinstance(arch, str) and arch and not own:
        try:
            other = get_cfg(resolve_name(arch))
        except ValueError:
            other = None
        if other is not None:
            declared = {**{k: other.params[k] for k in ARCH_KEYS if k in other.params}, **declared}
    bad = [f"{k}={declared[k]} (entry has {want[k]})" for k in declared if k in want and declared[k] != want[k]]
    if bad:
        raise CheckpointError(f"{source} declares a different architecture than {cfg.name}: {', '.join(bad)}; "
                              f"pick the encoder entry that matches the file")
    return bool(declared) or own


def _known_published(path: Path, sha256: str) -> EncoderCfg | None:
    """The registered entry whose published file this is (by pinned/recorded sha256 or md5 prefix)."""
    from .registry import ENTRIES

    md5 = None
    for e in ENTRIES.values():
        c = e.cfg
        if c.file is None:
            continue
        pinned = c.sha256 or recorded_sha256(c.file)
        if pinned is not None:
            if pinned == sha256:
                return c
            continue
        if c.md5_prefix:
            md5 = md5 or md5_file(path)
            if md5.startswith(c.md5_prefix):
                return c
    return None


def _check_ambiguous(path: Path, sha256: str, cfg: EncoderCfg) -> None:
    """Shapes cannot tell 6- from 12-head ViT-S/16 weights: an unlabelled file must be a known one."""
    known = _known_published(path, sha256)
    if known is not None:
        if known.params.get("num_heads") != cfg.params.get("num_heads"):
            raise CheckpointError(f"{path} is the published {known.name} file ({known.params.get('num_heads')} heads) "
                                  f"but {cfg.name} has {cfg.params.get('num_heads')} heads: use encoder {known.name}")
        return
    raise CheckpointError(
        f"{path} declares no architecture, and {cfg.name} ({cfg.params.get('embed_dim')}-d ViT, patch "
        f"{cfg.params.get('patch_size')}) has a twin with the same shapes but a different head count, so a wrong "
        f"load would succeed silently; declare it: encoders.declare_checkpoint({str(path)!r}, {cfg.name!r}) "
        f"(writes meta arch/num_heads)")


@dataclass
class LoadedWeights:
    """A checkpoint read and checked, not yet loaded into a model."""

    state_dict: dict[str, torch.Tensor]
    meta: dict[str, Any]
    path: Path
    sha256: str
    description: str
    cfg: EncoderCfg  # the entry's cfg, or a copy at the checkpoint's declared input size


def read_weights(entry: EncoderEntry, path: Path, *, published: bool = False) -> LoadedWeights:
    """Read a weights file for ``entry`` and check its declared architecture (before anything is built).

    Args:
        entry: the registry entry the file should fit.
        path: the file (a ``.safetensors`` twin beside it wins).
        published: the file is the entry's verified published download (its hash already ties it
            to the entry, so the unlabelled-ViT-S check is skipped).
    """
    cfg = entry.cfg
    if entry.load is None:
        raise ValueError(f"{cfg.name} cannot load weight files (random init only)")
    sd, meta, used = read_checkpoint(path, cfg.container_key)
    sha = sha256_file(used)
    img, note = meta.get("img_size"), ""
    if cfg.params.get("resolution_from_meta") and isinstance(img, int) and img != cfg.input_size:
        # our own MAE exports declare the input size they were trained at (e.g. ViT-Ti at 112 px)
        if img <= 0 or img % cfg.params["patch_size"]:
            raise CheckpointError(f"checkpoint {used} declares img_size={img}, not a multiple of patch {cfg.params['patch_size']}")
        cfg = cfg.replace(input_size=img, params={**cfg.params, "img_size": img})
        note = f", input {img} px as the checkpoint declares"
    declared = check_declared_arch(meta, cfg, f"checkpoint {used}")
    if cfg.params.get("heads_ambiguous") and not declared and not published:
        _check_ambiguous(used, sha, cfg)
    if published:
        desc = f"published {cfg.tag or cfg.name} weights ({cfg.file}, sha256 {sha[:12]}…; {cfg.source})"
    else:
        desc = f"local file {used} (sha256 {sha[:12]}…{note})"
        if meta.get("description"):
            desc += f": {meta['description']}"
    return LoadedWeights(sd, meta, used, sha, desc, cfg)


def apply_weights(entry: EncoderEntry, backbone: torch.nn.Module, w: LoadedWeights) -> None:
    """Strictly load ``w`` into a freshly built ``backbone``; any misfit is a CheckpointError naming the file."""
    source = f"checkpoint {w.path}"
    try:
        entry.load(backbone, w.state_dict, w.meta, w.cfg, source)
    except CheckpointError:
        raise
    except (RuntimeError, KeyError, ValueError) as e:
        raise CheckpointError(f"{source} does not fit {entry.cfg.name}: {e}") from None


_HF_MAIN = "/resolve/main/"
_COMMIT = re.compile(r"[0-9a-f]{40}")
log = logging.getLogger(__name__)


def pinned_revision(cfg: EncoderCfg) -> str | None:
    """The Hub commit a Hub-backed entry's weights come from: the entry's own
    ``params["hf_revision"]`` if it declares one, else the commit recorded on the first verified
    download (the snapshot ``hf_hub_download`` resolved ``main`` to), else None (the ``main`` branch)."""
    rev = cfg.params.get("hf_revision") or recorded_revision(cfg.file)
    if rev is not None and not _COMMIT.fullmatch(rev):
        raise ValueError(f"{cfg.name}: hf_revision {rev!r} is not a 40-hex commit hash")
    return rev


def published_url(cfg: EncoderCfg, rev: str | None) -> str:
    """``cfg.url`` with a Hub ``resolve/main`` path pinned to commit ``rev`` (None: unchanged)."""
    return cfg.url.replace(_HF_MAIN, f"/resolve/{rev}/", 1) if rev and _HF_MAIN in cfg.url else cfg.url


def hub_file(cfg: EncoderCfg) -> tuple[str, str] | None:
    """``(repo id, file name)`` of an entry fetched with ``huggingface_hub.hf_hub_download``, else None.

    An entry is Hub-hosted when it carries ``params["hf_hub"]``/``["hf_file"]`` and its ``url`` is that
    file on the Hub; an entry whose ``url`` was pointed elsewhere (a mirror, a local server) keeps the
    plain verified downloader, like the non-Hub entries (MVP's Box files, R3M's Google Drive...).
    """
    from encoders.timm_support import hf_url

    hub, fname = cfg.params.get("hf_hub"), cfg.params.get("hf_file")
    return (hub, fname) if hub and fname and cfg.url == hf_url(hub, fname) else None


def published_provenance(cfg: EncoderCfg) -> dict[str, str]:
    """What results.json records of a published file: its cache path and, for a Hub entry, the commit."""
    rev = pinned_revision(cfg) if hub_file(cfg) else None
    return {"weights_file": str(published_cache_path(cfg)), **({"hf_revision": rev} if rev else {})}


def _not_cached_offline(cfg: EncoderCfg, url: str, dest: Path) -> CheckpointError:
    return CheckpointError(f"published weights {cfg.file} for {cfg.name} are not in the cache and downloads are off "
                           f"(HF_HUB_OFFLINE/MVP_TR_OFFLINE): download {url} elsewhere and place it at {dest}")


def _record_first_use(cfg: EncoderCfg, path: Path, digest: str | None = None) -> None:
    """Trust on first use for a file published without any hash; later loads must match."""
    if cfg.sha256 is None and cfg.md5_prefix is None and recorded_sha256(cfg.file) is None:
        digest = digest or sha256_file(path)
        record_sha256(cfg.file, digest)
        log.info("recorded sha256 %s of %s (%s): later loads must match it", digest, cfg.file, cfg.name)


def _fetch_from_hub(cfg: EncoderCfg, repo_id: str, fname: str, dest: Path) -> Path:
    """Download (or reuse from the Hugging Face cache) a Hub entry's file with ``hf_hub_download``,
    then place a verified hard link (or copy) of it at ``dest``.

    ``HF_ENDPOINT``, ``HF_HUB_CACHE`` and tokens are read when called (huggingface_hub reads its
    constants once, at import); offline, only the Hugging Face cache is looked at.
    """
    import shutil
    import tempfile

    from huggingface_hub import hf_hub_download

    rev = pinned_revision(cfg)  # None: main, resolved by the Hub and recorded below
    url, local_only = published_url(cfg, rev), offline()
    try:
        found = hf_hub_download(repo_id, fname, revision=rev, cache_dir=os.environ.get("HF_HUB_CACHE") or None,
                                endpoint=os.environ.get("HF_ENDPOINT") or None, local_files_only=local_only)
    except Exception as e:  # noqa: BLE001 (OSError, httpx and Hub errors: one message naming file, URL, place)
        if local_only:
            raise _not_cached_offline(cfg, url, dest) from None
        why = (str(e).splitlines() or [""])[0]
        raise CheckpointError(f"cannot download {cfg.file} from {url} ({type(e).__name__}: {why}); offline, "
                              f"download it elsewhere and place it at {dest}") from None
    commit = Path(found).parents[len(Path(fname).parts) - 1].name  # .../snapshots/<commit>/<fname>
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".hf", dir=dest.parent)
    os.close(fd)
    os.unlink(tmp)
    try:
        try:
            os.link(os.path.realpath(found), tmp)  # the snapshot entry links into blobs/; no second 1 GB copy
        except OSError:
            shutil.copyfile(found, tmp)
        try:
            digest = verify_file(Path(tmp), sha256=cfg.sha256, md5_prefix=cfg.md5_prefix, name=cfg.file)
        except CheckpointError as e:
            raise CheckpointError(str(e).replace(tmp, f"{cfg.file} from {repo_id}@{commit}") +
                                  f" (delete the Hugging Face cache copy {found})") from None
        os.replace(tmp, dest)
    finally:
        Path(tmp).unlink(missing_ok=True)
    _record_first_use(cfg, dest, digest)
    if rev is None and _COMMIT.fullmatch(commit):
        record_revision(cfg.file, commit)  # pinned: a re-download asks for this commit, not main
        log.info("recorded Hub commit %s of %s (%s)", commit, cfg.file, repo_id)
    return dest


def fetch_published(cfg: EncoderCfg) -> Path:
    """Verified local copy of ``cfg``'s published file (download on first use).

    Hub-hosted entries (:func:`hub_file`) are fetched with ``huggingface_hub.hf_hub_download`` at
    the pinned or recorded commit; the others with :func:`~mvp_tr.core.checkpoint.download_verified`.

    Raises:
        ValueError: the entry has no published weights.
        CheckpointError: offline and not cached (message names file, URL and cache path), or
            the file fails verification (it is deleted, never kept).
    """
    if not cfg.has_published:
        raise ValueError(f"{cfg.name} has no published weights; use weights='random' or a local path")
    dest = published_cache_path(cfg)
    hub = hub_file(cfg)
    if hub is not None and not dest.exists():
        return _fetch_from_hub(cfg, *hub, dest)
    url = published_url(cfg, pinned_revision(cfg))
    if not dest.exists() and offline():
        raise _not_cached_offline(cfg, url, dest)
    headers: dict = {}  # a copy already in our cache is verified (and deleted if it fails), not downloaded
    path = download_verified(url, cfg.file, sha256=cfg.sha256, md5_prefix=cfg.md5_prefix, response_headers=headers)
    _record_first_use(cfg, path)
    commit = headers.get("x-repo-commit", "")
    if _HF_MAIN in url and _COMMIT.fullmatch(commit):
        record_revision(cfg.file, commit)  # pinned: a re-download asks for this commit, not main
    return path


def declare_checkpoint(src: str | os.PathLike, name: str, dst: str | os.PathLike | None = None, *,
                       description: str | None = None) -> Path:
    """Re-save a weights file with the architecture it holds declared in its ``"meta"``.

    Use it for an unlabelled file of an architecture whose shapes cannot tell its head count
    (ViT-S/16). Only do it when you know which model produced the file.

    Args:
        src: the weights file (torch container, bare state dict or safetensors).
        name: the registry entry the file belongs to (its arch params are written).
        dst: output path (default: ``src`` with ``.declared`` before the suffix).
        description: text kept in ``meta["description"]`` (shown in reports).

    Example:
        >>> # declare_checkpoint("my_vits.pth", "mae_vit_small")  -> my_vits.declared.pth
    """
    from .registry import get_cfg

    cfg = get_cfg(name)
    sd, meta, used = read_checkpoint(Path(src), cfg.container_key)
    meta = {**meta, "arch": cfg.name, **{k: cfg.params[k] for k in ARCH_KEYS if k in cfg.params}}
    if description is not None:
        meta["description"] = description
    used = Path(used)
    dst = Path(dst) if dst is not None else used.with_name(f"{used.stem}.declared{used.suffix}")
    if dst.suffix == ".safetensors":
        return save_state_dict_file(sd, dst, metadata={"meta": json.dumps(meta)})
    return atomic_save({cfg.container_key or "model": sd, "meta": meta}, dst)


def take_prefix(sd: Mapping[str, torch.Tensor], prefix: str, *, allow_rest: tuple[str, ...] = (),
                source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """The sub-state-dict under ``prefix`` (stripped); every other key must match an allow-listed prefix.

    Example:
        >>> sd = {"module.convnet.w": torch.ones(1), "module.lang_enc.v": torch.ones(1)}
        >>> list(take_prefix(sd, "module.convnet.", allow_rest=("module.lang_enc",)))
        ['w']
    """
    inner = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
    rest = sorted(k for k in sd if not k.startswith(prefix) and not any(k.startswith(a) for a in allow_rest))
    if not inner:
        raise CheckpointError(f"{source} has no keys under {prefix!r} (first keys {sorted(sd)[:5]}): wrong file for this encoder?")
    if rest:
        raise CheckpointError(f"{source} has unexpected keys {rest[:6]}{' ...' if len(rest) > 6 else ''} outside {prefix!r}")
    return inner
