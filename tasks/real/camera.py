"""The RealSense wrist camera: :class:`RealSenseCamera` (a background thread keeping the newest
:class:`Frame`) over ``pyrealsense2``, and :func:`mvp_crop`, MVP's crop of the paper's 480 x 640 frames.

The control loop never waits on the camera: it takes :meth:`RealSenseCamera.latest` and judges its
age (``Frame.timestamp``, seconds at arrival on the camera's ``clock``, ``time.monotonic`` unless a
test passes a :class:`tasks.real.loop.ManualClock`) and its index (the camera's frame number, equal
for a repeated frame). A timeout of ``wait_for_frames`` (librealsense raises
``RuntimeError``) restarts the pipeline, a bounded number of times in a row; after that, and for a
camera that cannot start, :class:`CameraError` says what to check.

Example:
    >>> from tasks.real.fakes import FakeRealSense
    >>> cam = RealSenseCamera(rs=FakeRealSense(), warmup_s=0).start()
    >>> frame = cam.latest()
    >>> frame.image.shape, mvp_crop(frame.image, 224).shape
    ((480, 640, 3), (224, 224, 3))
    >>> cam.close()
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["CameraError", "Frame", "RealSenseCamera", "mvp_crop", "import_realsense", "camera_dict", "read_cameras",
           "camera_errors"]

log = logging.getLogger(__name__)

_INSTALL = "pip install -e '.[real]' -c constraints.txt"


class CameraError(RuntimeError):
    """The camera cannot deliver frames (not found, stalled past its reconnect budget, wrong format)."""


@dataclass(frozen=True)
class Frame:
    """One colour frame: ``image`` uint8 ``[H, W, 3]`` RGB, ``timestamp`` s at arrival on the camera's clock
    (``time.monotonic()`` by default), ``index`` the camera's frame number (the same number twice is a
    repeated frame)."""

    image: np.ndarray
    timestamp: float
    index: int


def mvp_crop(image: np.ndarray, size: int = 224) -> np.ndarray:
    """MVP's crop of a RealSense frame: the lower-centre square, resized to the encoder input.

    For the paper's 480 x 640 frames the square is 448 px: rows 32..480, columns 96..544
    (``ir413/mvp``); other frame sizes keep the same proportions (side = 448/480 of the height).

    Args:
        image: uint8 ``[H, W, 3]``.
        size: output side (the encoder's input size).

    Returns:
        uint8 ``[size, size, 3]`` (contiguous).

    Example:
        >>> mvp_crop(np.zeros((480, 640, 3), np.uint8), 112).shape
        (112, 112, 3)
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"mvp_crop takes a uint8 [H, W, 3] frame, got {image.dtype} {image.shape}")
    h, w = image.shape[:2]
    side = min(int(round(h * 448 / 480)), w)
    top, left = h - side, (w - side) // 2
    crop = image[top:, left:left + side]  # [side, side, 3]
    if side != size:
        from PIL import Image

        crop = np.asarray(Image.fromarray(np.ascontiguousarray(crop)).resize((size, size), Image.BILINEAR))
    return np.array(crop, order="C")  # [size, size, 3], a fresh writable copy (never the camera's buffer)


def camera_dict(camera, names: tuple[str, ...], make=None) -> dict:
    """Cameras by name for an env's ``cameras=names``, started: ``camera`` is a dict name -> camera, one
    camera (for a single name), or ``None`` (``make()`` builds the one camera; several need a dict)."""
    if camera is None and make is not None and len(names) == 1:
        camera = make()
    if not isinstance(camera, dict):
        camera = {names[0]: camera} if camera is not None and len(names) == 1 else {}
    if set(camera) != set(names):
        raise ValueError(f"camera= gives {sorted(camera)}, but cameras={names}: pass a dict with one camera per "
                         "name, e.g. {'wrist': RealSenseCamera(serial=...)}")
    for cam in camera.values():
        if hasattr(cam, "start"):
            cam.start()
    return dict(camera)


def camera_errors(cameras: dict) -> list:
    """The :class:`CameraError` of each camera known to have failed by now, without waiting (a camera
    object without an ``error`` attribute counts as healthy): checked before a command goes out, so a
    camera that failed after the last observation stops the robot at once."""
    return [err for camera in cameras.values() if (err := getattr(camera, "error", None)) is not None]


def read_cameras(cameras: dict, last_index: dict, size: int, max_age_s: float) -> tuple[dict, list[str], list]:
    """One observation's images from each camera's newest frame, and what is wrong with them.

    Args:
        cameras: name -> camera (``.latest() -> Frame``; its age is judged on the camera's ``clock``
            attribute where it has one, else on ``time.monotonic``).
        last_index: name -> the frame index of the previous observation (updated in place).
        size: image side after :func:`mvp_crop`.
        max_age_s: a frame older than this is ``"stale_frame"``.

    Returns:
        ``(images {name: uint8 [size, size, 3]}, flags, errors)``: ``flags`` the sorted subset of
        ``{"repeated_frame", "stale_frame"}`` that applies to any camera, ``errors`` the :class:`CameraError` of
        each failed camera (its image is black).
    """
    images, flags, errors = {}, set(), []
    for cam, camera in cameras.items():
        try:
            frame = camera.latest()
        except CameraError as err:
            errors.append(err)
            images[cam] = np.zeros((size, size, 3), dtype=np.uint8)
            continue
        if getattr(camera, "clock", time.monotonic)() - frame.timestamp > max_age_s:
            flags.add("stale_frame")
        if frame.index == last_index.get(cam):
            flags.add("repeated_frame")
        last_index[cam] = frame.index
        images[cam] = mvp_crop(frame.image, size)
    return images, sorted(flags), errors


def import_realsense():
    """The ``pyrealsense2`` module, or one ``ImportError`` naming the install line."""
    try:
        import pyrealsense2
    except ImportError as err:  # also libusb missing: librealsense fails to load
        raise ImportError(f"the RealSense camera needs pyrealsense2 (and libusb-1.0): {_INSTALL} ({err})") from err
    return pyrealsense2


class RealSenseCamera:
    """An Intel RealSense colour stream read by a background thread that keeps the newest frame.

    Args:
        serial: the camera's serial number (``rs-enumerate-devices``); ``None``: the first camera.
        width, height, fps: the colour stream (the paper's 640 x 480 at 30 fps).
        rs: the ``pyrealsense2`` module or an object with its surface (:class:`tasks.real.fakes.FakeRealSense`);
            ``None`` imports ``pyrealsense2``.
        timeout_s: ``wait_for_frames`` timeout, and how long :meth:`latest` waits for the first frame.
        warmup_s: frames read and dropped after start (auto exposure settles; LeRobot uses >= 1 s).
        reconnect_attempts: pipeline restarts in a row (start failures or timeouts) before giving up.
        reconnect_wait_s: pause between restarts.
        clock: the time of warm-up and frame timestamps (``time.monotonic``); sleep: the pause between
            restarts (``time.sleep``); wait: ``wait(event, timeout) -> bool``, how :meth:`latest` waits
            for the first frame (``Event.wait``). Tests pass a :class:`tasks.real.loop.ManualClock`
            and its ``sleep`` and ``wait`` (and the same clock to the fake camera).

    Attributes:
        timeouts: ``wait_for_frames`` timeouts so far; ``restarts``: pipeline restarts so far;
        clock: the clock of the timestamps.

    Example:
        >>> from tasks.real.fakes import FakeRealSense
        >>> with RealSenseCamera(rs=FakeRealSense(), warmup_s=0) as cam:
        ...     cam.latest().index > 0
        True
    """

    def __init__(self, serial: str | None = None, width: int = 640, height: int = 480, fps: int = 30, rs=None, *,
                 timeout_s: float = 1.0, warmup_s: float = 1.0, reconnect_attempts: int = 3,
                 reconnect_wait_s: float = 0.5, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 wait: Callable[[threading.Event, float], bool] | None = None):
        if not (width > 0 and height > 0 and fps > 0 and timeout_s > 0 and warmup_s >= 0 and reconnect_attempts >= 1):
            raise ValueError(f"RealSenseCamera: width={width}, height={height}, fps={fps}, timeout_s={timeout_s}, "
                             f"warmup_s={warmup_s}, reconnect_attempts={reconnect_attempts} must be positive")
        self.serial, self.width, self.height, self.fps = serial, int(width), int(height), int(fps)
        self.timeout_s, self.warmup_s = float(timeout_s), float(warmup_s)
        self.reconnect_attempts, self.reconnect_wait_s = int(reconnect_attempts), float(reconnect_wait_s)
        self._rs = rs
        self.clock, self._sleep = clock, sleep
        self._wait = wait if wait is not None else (lambda event, timeout: event.wait(timeout))
        self._pipe = None
        self._frame: Frame | None = None
        self._error: CameraError | None = None
        self._lock = threading.Lock()
        self._ready = threading.Event()  # a frame or an error is there
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.timeouts = 0
        self.restarts = 0

    @property
    def name(self) -> str:
        return f"RealSense {self.serial or '(first found)'} {self.width}x{self.height}@{self.fps}"

    def start(self) -> "RealSenseCamera":
        """Open the stream (bounded retries), drop ``warmup_s`` of frames, start the reader thread."""
        if self._thread is not None:
            return self
        if self._rs is None:
            self._rs = import_realsense()
        self._open()
        deadline = self.clock() + self.warmup_s
        try:
            while True:
                self._store(self._read_blocking())
                if self.clock() >= deadline:
                    break
        except RuntimeError as err:  # a librealsense timeout during warm-up (CameraError passes through)
            self._stop_pipe()
            if isinstance(err, CameraError):
                raise
            raise CameraError(f"{self.name}: started but sent no frame within {self.timeout_s} s ({err}); "
                              "check the USB 3 connection (a USB 2 port cannot carry 640x480@30)") from err
        self._thread = threading.Thread(target=self._run, name=f"realsense-{self.serial}", daemon=True)
        self._thread.start()
        return self

    def latest(self) -> Frame:
        """The newest frame (it may be old: judge ``timestamp`` / ``index``); ``CameraError`` when the
        camera failed, or no frame arrived within ``timeout_s`` of the first call."""
        if not self._ready.is_set():
            self._wait(self._ready, self.timeout_s)
        with self._lock:
            if self._error is not None:
                raise self._error
            if self._frame is None:
                raise CameraError(f"{self.name}: no frame within {self.timeout_s} s (was start() called?)")
            return self._frame

    @property
    def error(self) -> CameraError | None:
        """The :class:`CameraError` once the camera has failed for good (past its reconnects), else None; no wait."""
        with self._lock:
            return self._error

    def close(self) -> None:
        """Stop the reader thread and the pipeline."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.timeout_s + 1.0)
            self._thread = None
        self._stop_pipe()

    def __enter__(self) -> "RealSenseCamera":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- internals ------------------------------------------------------------------------------
    def _open(self) -> None:
        """Start a pipeline on the configured stream, up to ``reconnect_attempts`` tries."""
        rs = self._rs
        last = None
        for attempt in range(self.reconnect_attempts):
            if attempt:
                self._sleep(self.reconnect_wait_s)
            config = rs.config()
            if self.serial is not None:
                config.enable_device(str(self.serial))
            config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
            pipe = rs.pipeline()
            try:
                pipe.start(config)
            except RuntimeError as err:  # librealsense: no device, busy, unsupported profile
                last = err
                log.warning("%s: start failed (attempt %d/%d): %s", self.name, attempt + 1, self.reconnect_attempts, err)
                continue
            self._pipe = pipe
            return
        raise CameraError(f"{self.name}: could not start after {self.reconnect_attempts} attempts ({last}); check the "
                          "USB 3 cable and that no other program holds the camera (rs-enumerate-devices lists it)")

    def _stop_pipe(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:  # already stopped or unplugged
                pass

    def _read_blocking(self) -> Frame:
        """One colour frame from the pipeline; ``RuntimeError`` on a librealsense timeout."""
        frames = self._pipe.wait_for_frames(int(self.timeout_s * 1000))
        color = frames.get_color_frame()
        if not color:
            raise RuntimeError("frameset without a colour frame")
        image = np.asanyarray(color.get_data())
        if image.shape != (self.height, self.width, 3):
            raise CameraError(f"{self.name}: frame of shape {image.shape}, expected ({self.height}, {self.width}, 3)")
        return Frame(image.copy(), self.clock(), int(color.get_frame_number()))

    def _store(self, frame: Frame) -> None:
        with self._lock:
            self._frame = frame
        self._ready.set()

    def _fail(self, error: CameraError) -> None:
        log.error("%s", error)
        with self._lock:
            self._error = error
        self._ready.set()

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            try:
                frame = self._read_blocking()
            except CameraError as err:
                self._fail(err)
                return
            except RuntimeError as err:  # timeout / unplugged: restart the pipeline, a bounded number of times
                if self._stop.is_set():
                    return
                self.timeouts += 1
                failures += 1
                if failures > self.reconnect_attempts:
                    self._fail(CameraError(f"{self.name}: no frames after {self.reconnect_attempts} restarts ({err}); "
                                           "check the cable and the camera, then rebuild the env"))
                    return
                log.warning("%s: %s; restarting the pipeline (%d/%d)", self.name, err, failures, self.reconnect_attempts)
                self._stop_pipe()
                self.restarts += 1
                try:
                    self._open()
                except CameraError as open_err:
                    self._fail(open_err)
                    return
                continue
            failures = 0
            self._store(frame)
