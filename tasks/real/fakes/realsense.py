"""An in-process fake of the ``pyrealsense2`` surface :class:`tasks.real.camera.RealSenseCamera` uses
; the tests check its names against the installed module."""

from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace
from typing import Callable

import numpy as np

__all__ = ["FakeRealSense"]


class _Token:
    def __init__(self, name: str):
        self.name = name

    def __repr__(self) -> str:
        return self.name


class _VideoFrame:
    def __init__(self, image: np.ndarray, number: int, timestamp_ms: float):
        self._image, self._number, self._ts = image, number, timestamp_ms

    def __bool__(self) -> bool:
        return True

    def get_data(self):
        return self._image

    def get_frame_number(self) -> int:
        return self._number

    def get_timestamp(self) -> float:
        return self._ts

    def get_width(self) -> int:
        return self._image.shape[1]

    def get_height(self) -> int:
        return self._image.shape[0]


class _Frameset:
    def __init__(self, color: _VideoFrame):
        self._color = color

    def get_color_frame(self, index=0):
        return self._color


class _Config:
    def __init__(self):
        self.device, self.streams = None, []

    def enable_device(self, serial):
        self.device = str(serial)

    def enable_stream(self, stream_type, width, height, format, framerate):  # noqa: A002 (the pybind name)
        self.streams.append((stream_type, int(width), int(height), format, int(framerate)))


class _Pipeline:
    def __init__(self, device: "FakeRealSense"):
        self._dev, self._started, self._last = device, False, 0.0
        self._shape, self._period = (480, 640), 1 / 30

    def start(self, config=None):
        dev = self._dev
        dev.calls.append(("pipeline.start", None if config is None else (config.device, list(config.streams)), dev._clock()))
        if self._started:
            raise RuntimeError("start() cannot be called before stop()")
        if dev.unplugged or dev.fail_starts > 0 or (config is not None and config.device not in (None, dev.serial)):
            dev.fail_starts = max(dev.fail_starts - 1, 0)
            raise RuntimeError("No device connected")
        for _, width, height, _, fps in (config.streams if config is not None else []):
            self._shape, self._period = (height, width), 1.0 / fps
        self._started, self._last = True, dev._clock()
        return SimpleNamespace(config=config)

    def wait_for_frames(self, timeout_ms=5000):
        if not self._started:
            raise RuntimeError("wait_for_frames cannot be called before start()")
        dev = self._dev
        deadline = dev._clock() + timeout_ms / 1000.0
        due = max(self._last + self._period, dev._stall_until if not dev.unplugged else math.inf)
        dev._sleep(max(min(due, deadline) - dev._clock(), 0.0))
        if due > deadline:
            raise RuntimeError(f"Frame didn't arrive within {int(timeout_ms)}")
        self._last = dev._clock()
        return _Frameset(dev._frame(self._shape))

    def stop(self):
        if not self._started:
            raise RuntimeError("stop() cannot be called before start()")
        self._started = False


class FakeRealSense:
    """An object with the ``pyrealsense2`` surface :class:`tasks.real.camera.RealSenseCamera` uses
    (``pipeline()``, ``config()``, ``stream.color``, ``format.rgb8``, framesets and video frames),
    streaming RGB frames of a moving pattern (consecutive frames differ) at the configured rate.

    Faults: :meth:`stall` (``wait_for_frames`` blocks, then raises ``RuntimeError`` at its timeout, as
    librealsense does), :meth:`repeat` (the next frames keep the same frame number and image),
    :meth:`unplug` / :meth:`plug`, ``fail_starts`` (the next n ``pipeline.start`` calls fail).

    ``clock`` / ``sleep`` (``time.monotonic`` / ``time.sleep``) pace the frames, the timeouts and
    stalls; a test passes a :class:`tasks.real.loop.ManualClock` and its ``sleep``, the same clock as
    the camera's.

    Example:
        >>> rs = FakeRealSense()
        >>> pipe, cfg = rs.pipeline(), rs.config()
        >>> cfg.enable_stream(rs.stream.color, 640, 480, rs.format.rgb8, 30)
        >>> _ = pipe.start(cfg)
        >>> pipe.wait_for_frames(1000).get_color_frame().get_data().shape
        (480, 640, 3)
    """

    def __init__(self, *, serial: str = "123622270882", clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.serial = serial
        self.stream = SimpleNamespace(color=_Token("stream.color"), depth=_Token("stream.depth"))
        self.format = SimpleNamespace(rgb8=_Token("format.rgb8"), bgr8=_Token("format.bgr8"), z16=_Token("format.z16"))
        self.calls: list[tuple] = []  # (what, detail, clock()); pipeline.start: (device, streams)
        self.unplugged, self.fail_starts = False, 0
        self._stall_until, self._repeat, self._number = 0.0, 0, 0
        self._last: _VideoFrame | None = None
        self._lock = threading.Lock()
        self._clock, self._sleep = clock, sleep

    def pipeline(self, ctx=None) -> _Pipeline:
        return _Pipeline(self)

    def config(self) -> _Config:
        return _Config()

    def stall(self, seconds: float) -> None:
        """No frames for ``seconds`` from now."""
        self._stall_until = self._clock() + float(seconds)

    def repeat(self, n: int) -> None:
        """The next ``n`` frames repeat the last one (same number, same image)."""
        self._repeat += int(n)

    def unplug(self) -> None:
        self.unplugged = True

    def plug(self) -> None:
        self.unplugged = False

    def _frame(self, shape: tuple[int, int]) -> _VideoFrame:
        with self._lock:
            if self._repeat > 0 and self._last is not None:
                self._repeat -= 1
                return self._last
            self._number += 1
            h, w = shape
            image = np.empty((h, w, 3), dtype=np.uint8)  # a gradient with a bright bar that moves each frame
            image[..., 0] = (np.arange(w, dtype=np.uint16)[None, :] * 255 // max(w - 1, 1)).astype(np.uint8)
            image[..., 1] = (np.arange(h, dtype=np.uint16)[:, None] * 255 // max(h - 1, 1)).astype(np.uint8)
            image[..., 2] = 60
            x = (self._number * 17) % max(w - 32, 1)
            image[:, x:x + 32] = 255
            self._last = _VideoFrame(image, self._number, self._clock() * 1000.0)
            return self._last
