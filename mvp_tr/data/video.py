"""Episodes in mp4 files with PyAV: many episodes back to back per file, located by timestamps (LeRobot v3).

:class:`VideoFiles` encodes one camera's episodes into ``chunk/file`` numbered mp4s, each episode's
frames continuing the file's timeline (frame k at ``k / fps`` s), and starts a new file past a
size limit; :func:`read_frames` seeks to the keyframe before an episode's first timestamp and
decodes forward, matching every wanted timestamp to a decoded frame. ``av`` is the ``[data]`` extra.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvp_tr.data.storage import EpisodeRejected
from .formats import require

__all__ = ["VideoFiles", "read_frames", "probe"]


class VideoFiles:
    """One camera's mp4 files: episodes encoded back to back, a new file past ``limit_mb``.

    Args:
        path: ``(chunk, file) -> Path`` of a video file.
        fps: frame rate (frame k of a file has timestamp ``k / fps``).
        vcodec, crf, gop: encoder, quality and keyframe interval; the pixel format is ``yuv420p``.
        limit_mb: a file that reached this size gets no further episode.
        chunks_size: files per chunk (file indices wrap into the next chunk, as LeRobot numbers them).

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> videos = VideoFiles(lambda c, f: root / f"{c}-{f}.mp4", fps=5)
        >>> videos.add(np.zeros((3, 3, 16, 16), np.uint8)), videos.add(np.zeros((2, 3, 16, 16), np.uint8))
        ((0, 0, 0.0, 0.6), (0, 0, 0.6, 1.0))
        >>> videos.close()
    """

    def __init__(self, path, fps: int, *, vcodec: str = "libx264", crf: int = 18, gop: int = 2,
                 limit_mb: float = 200, chunks_size: int = 1000):
        self.av, self.path, self.fps = require("av"), path, fps
        self.options = {"crf": str(crf), "g": str(gop)}
        self.vcodec, self.limit, self.chunks_size = vcodec, limit_mb * 2 ** 20, chunks_size
        self.chunk, self.file, self.container, self.frames = 0, -1, None, 0

    def add(self, frames: np.ndarray) -> tuple[int, int, float, float]:
        """Encode uint8 ``[L,3,H,W]``; returns ``(chunk, file, from_timestamp, to_timestamp)`` of the episode."""
        current = self.path(self.chunk, self.file)
        if self.container is None or (current.exists() and current.stat().st_size >= self.limit):  # written lazily
            self.close()
            self.file += 1
            if self.file >= self.chunks_size:
                self.chunk, self.file = self.chunk + 1, 0
            path = self.path(self.chunk, self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.container = self.av.open(str(path), "w")
            height, width = frames.shape[2:]
            self.stream = self.container.add_stream(self.vcodec, rate=self.fps, options=self.options, height=height,
                                                    width=width, pix_fmt="yuv420p")  # set on the stream: av >= 19
            self.frames = 0
        start = self.frames
        for image in frames:
            frame = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(image.transpose(1, 2, 0)), format="rgb24")
            frame.pts, self.frames = self.frames, self.frames + 1
            for packet in self.stream.encode(frame):
                self.container.mux(packet)
        return self.chunk, self.file, start / self.fps, self.frames / self.fps

    def close(self) -> None:
        """Flush the encoder and finish the current file (its moov atom is written here)."""
        if self.container is not None:
            container, self.container = self.container, None
            try:
                for packet in self.stream.encode():
                    container.mux(packet)
            finally:
                container.close()


def probe(path: Path) -> dict:
    """The stream facts LeRobot keeps in ``info.json``: height, width, codec, pix_fmt."""
    with require("av").open(str(path)) as container:
        v = container.streams.video[0]
        return {"video.height": v.height, "video.width": v.width, "video.codec": v.codec.canonical_name,
                "video.pix_fmt": v.pix_fmt}


def read_frames(path: Path, start: float, stamps: np.ndarray, tolerance: float) -> np.ndarray:
    """uint8 ``[L,H,W,3]``: the frames of ``path`` at ``start + stamps`` s (each within ``tolerance`` s).

    Raises:
        EpisodeRejected: a wanted timestamp has no frame (the video is shorter than its episode).
        av.FFmpegError: the file cannot be opened or decoded (e.g. a truncated mp4 without its moov atom).
    """
    want, found = start + stamps, [None] * len(stamps)
    with require("av").open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(max(0, round(start / stream.time_base) - 1), backward=True, any_frame=False, stream=stream)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            ts = float(frame.pts * stream.time_base)
            i = int(np.abs(want - ts).argmin())
            if abs(want[i] - ts) <= tolerance:
                found[i] = frame.to_ndarray(format="rgb24")
            if ts >= want[-1] - tolerance:
                break
    missing = [i for i, f in enumerate(found) if f is None]
    if missing:
        raise EpisodeRejected(f"{path} has no frame at {len(missing)} of the episode's {len(want)} timestamps (first "
                              f"{want[missing[0]]:.3f} s): the video is shorter than its episode")
    return np.stack(found)
