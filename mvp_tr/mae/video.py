"""Frames from videos for MAE pre-training: a resumable extraction to JPEG folders (PyAV, the ``[data]`` extra).

Videos are never decoded during training: :func:`extract_video_frames` writes JPEG frames at a
per-source rate plus a ``manifest.json`` with per-video counts, sizes and status; a second call
extracts only what is missing, and a truncated video is recorded, not fatal.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.errors import UserError

__all__ = ["VIDEO_EXTS", "extract_video_frames"]

log = logging.getLogger("mvp_tr.mae.data")
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm")


def _video_files(root: Path) -> list[Path]:
    if not root.is_dir():
        raise UserError(f"video folder {root} does not exist; fix the source's root")
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in VIDEO_EXTS and p.is_file())


def extract_video_frames(root: str | os.PathLike, out_dir: str | os.PathLike, fps: float, *,
                         source: str = "video", jpeg_quality: int = 90, progress: bool = True) -> dict:
    """Turn every video under ``root`` into JPEG frames at ``fps``; resumable through a manifest.

    Frames of ``<root>/a/b.mp4`` go to ``<out_dir>/a/b/000000.jpg`` … ; ``<out_dir>/manifest.json``
    records per video its status (``ok`` / ``failed`` + reason), frame count, frame size and
    native fps, and the source name and totals. A video listed in the manifest is not decoded
    again, so a killed extraction resumes where it stopped (an unfinished video is redone).
    Unreadable or truncated videos are recorded as failed and logged; they never yield frames.
    Decoding is PyAV's (``av``, the ``[data]`` extra: a missing install is one error naming it).

    Args:
        root: folder of videos (recursive; ``.mp4 .avi .mov .mkv .webm``).
        out_dir: where frames and the manifest go.
        fps: frames kept per second of video (paper: Ego4D 0.2, Epic Kitchens 1, Sth-Sth 0.3).
        source: name recorded in the manifest.
        jpeg_quality: JPEG quality of the written frames.
        progress: show a tqdm bar.

    Returns:
        The manifest dict.

    Example:
        >>> m = extract_video_frames("videos/", "frames/", fps=1.0)  # doctest: +SKIP
        >>> m["total_frames"]  # doctest: +SKIP
        120
    """
    from tqdm.auto import tqdm

    from mvp_tr.data.formats import require

    if fps is None or fps <= 0:
        raise UserError(f"source {source!r}: fps must be > 0 for video extraction, got {fps}")
    root, out_dir = Path(root).expanduser(), Path(out_dir).expanduser()
    videos = _video_files(root)
    av = require("av") if videos else None
    mpath = out_dir / "manifest.json"
    manifest = {"source": source, "root": str(root), "fps": fps, "videos": {}}
    if mpath.exists():
        old = json.loads(mpath.read_text())
        if old.get("fps") == fps:
            manifest["videos"] = old.get("videos", {})
    out_dir.mkdir(parents=True, exist_ok=True)
    todo = [v for v in videos if str(v.relative_to(root)) not in manifest["videos"]]
    for v in tqdm(todo, desc=f"extract {source} @ {fps} fps", disable=not progress, unit="video"):
        rel = str(v.relative_to(root))
        dest = out_dir / v.relative_to(root).with_suffix("")
        entry = _extract_one(av, v, dest, fps, jpeg_quality)
        if entry["status"] != "ok":
            log.warning("skipping bad video %s: %s", v, entry["reason"])
        manifest["videos"][rel] = entry
        manifest["total_frames"] = sum(e.get("frames", 0) for e in manifest["videos"].values())
        atomic_write_text(json.dumps(manifest, indent=1, sort_keys=True), mpath)
    manifest["total_frames"] = sum(e.get("frames", 0) for e in manifest["videos"].values())
    manifest["failed"] = sum(e["status"] != "ok" for e in manifest["videos"].values())
    atomic_write_text(json.dumps(manifest, indent=1, sort_keys=True), mpath)
    return manifest


def _extract_one(av, video: Path, dest: Path, fps: float, quality: int) -> dict:
    try:
        container = av.open(str(video))
    except (av.error.FFmpegError, OSError):
        return {"status": "failed", "reason": "cannot open (truncated, missing moov atom or unknown codec)"}
    with container:
        if not container.streams.video:
            return {"status": "failed", "reason": "no video stream"}
        stream = container.streams.video[0]
        native = float(stream.average_rate or stream.guessed_rate or 0)
        if not native or not math.isfinite(native) or native <= 0:
            return {"status": "failed", "reason": f"unknown native fps ({native})"}
        dest.mkdir(parents=True, exist_ok=True)
        step, nxt, idx, kept, size = native / fps, 0.0, 0, 0, None
        try:
            for frame in container.decode(stream):
                if idx >= round(nxt):
                    size = [frame.height, frame.width]
                    tmp = dest / f".{kept:06d}.tmp.jpg"
                    frame.to_image().save(tmp, format="JPEG", quality=quality)  # RGB
                    os.replace(tmp, dest / f"{kept:06d}.jpg")
                    kept += 1
                    nxt += step
                idx += 1
        except av.error.FFmpegError as e:  # a stream cut short: keep the frames decoded before it
            log.warning("%s: decoding stopped after %d frames (%s)", video, idx, e)
    if kept == 0:
        return {"status": "failed", "reason": f"no frames decoded ({idx} read)"}
    return {"status": "ok", "frames": kept, "size_hw": size, "native_fps": native, "read": idx}


# ----------------------------------------------------------------------------- mixtures
