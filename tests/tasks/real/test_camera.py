"""RealSenseCamera on FakeRealSense (newest frame, warm-up, stalls, repeats, bounded reconnects), mvp_crop,
and the fake's names against the installed pyrealsense2."""

from __future__ import annotations

import inspect
import re
import sys
import time

import numpy as np
import pytest

from tasks.real.camera import CameraError, Frame, RealSenseCamera, camera_dict, camera_errors, mvp_crop, read_cameras
from tasks.real.fakes import FakeRealSense


def _camera(rs=None, **kw):
    kw = {"warmup_s": 0.0, "fps": 100, "timeout_s": 0.3, "reconnect_wait_s": 0.01, **kw}
    return RealSenseCamera(rs=rs or FakeRealSense(), **kw)


def test_mvp_crop_is_the_lower_centre_448_square_resized():
    image = np.random.default_rng(0).integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    full = mvp_crop(image, 448)
    assert full.shape == (3, 448, 448) and full.dtype == np.uint8 and full.flags.c_contiguous
    assert np.array_equal(full, image[32:480, 96:544].transpose(2, 0, 1))
    small = mvp_crop(image, 224)
    assert small.shape == (3, 224, 224)
    # a 2x bilinear downsample of the crop: close to the 2x2 block means
    blocks = image[32:480, 96:544].reshape(224, 2, 224, 2, 3).mean(axis=(1, 3)).transpose(2, 0, 1)
    assert np.abs(small.astype(float) - blocks).mean() < 20
    with pytest.raises(ValueError, match="uint8"):
        mvp_crop(image.astype(np.float32), 224)


def test_camera_keeps_the_newest_frame_with_monotonic_time_and_index():
    rs = FakeRealSense()
    with _camera(rs) as cam:
        first = cam.latest()
        time.sleep(0.1)
        later = cam.latest()
    assert first.image.shape == (480, 640, 3) and first.image.dtype == np.uint8
    assert later.index > first.index and later.timestamp > first.timestamp
    assert abs(time.monotonic() - later.timestamp) < 0.2  # time.monotonic seconds
    assert not np.array_equal(first.image, later.image)  # the pattern moves
    what, (device, streams), _ = rs.calls[0]
    assert what == "pipeline.start" and device is None
    assert streams == [(rs.stream.color, 640, 480, rs.format.rgb8, 100)]


def test_warm_up_drops_frames_for_the_requested_time():
    t0 = time.monotonic()
    cam = _camera(warmup_s=0.3).start()
    elapsed, index = time.monotonic() - t0, cam.latest().index
    cam.close()
    assert elapsed >= 0.3
    assert index >= 15  # ~30 frames at 100 fps were read and dropped before the thread started


def test_a_stall_ages_the_frame_then_a_timeout_restarts_the_pipeline():
    rs = FakeRealSense()
    with _camera(rs, timeout_s=0.2) as cam:
        before = cam.latest()
        rs.stall(0.5)
        time.sleep(0.3)
        stale = cam.latest()
        assert stale.index <= before.index + 1 and time.monotonic() - stale.timestamp > 0.2
        time.sleep(0.5)
        fresh = cam.latest()
    assert cam.timeouts >= 1 and cam.restarts >= 1
    assert fresh.index > stale.index and time.monotonic() - fresh.timestamp < 0.2


def test_repeated_frames_keep_their_index():
    rs = FakeRealSense()
    with _camera(rs) as cam:
        time.sleep(0.05)
        rs.repeat(40)
        time.sleep(0.05)
        a = cam.latest()
        time.sleep(0.05)
        b = cam.latest()
    assert a.index == b.index and np.array_equal(a.image, b.image)


def test_reconnects_are_bounded_then_latest_raises():
    rs = FakeRealSense()
    cam = _camera(rs, timeout_s=0.05, reconnect_attempts=2).start()
    try:
        assert cam.error is None and camera_errors({"wrist": cam, "plain": object()}) == []
        rs.unplug()
        deadline = time.monotonic() + 3.0
        while cam.error is None and time.monotonic() < deadline:
            time.sleep(0.02)
        with pytest.raises(CameraError, match="no frames after 2 restarts|could not start after 2 attempts") as raised:
            cam.latest()
        assert cam.error is raised.value and camera_errors({"wrist": cam}) == [raised.value]
        starts = sum(1 for c in rs.calls if c[0] == "pipeline.start")
        assert starts <= 1 + 2 * 2  # the first start, then at most 2 restarts of at most 2 attempts each
    finally:
        cam.close()


def test_start_retries_a_bounded_number_of_times():
    rs = FakeRealSense()
    rs.fail_starts = 2
    with _camera(rs, reconnect_attempts=3) as cam:
        assert cam.latest().index >= 1
    rs = FakeRealSense()
    rs.fail_starts = 10
    with pytest.raises(CameraError, match="could not start after 3 attempts.*USB 3"):
        _camera(rs, reconnect_attempts=3).start()
    assert rs.fail_starts == 7


def test_a_camera_that_never_sends_is_a_camera_error():
    rs = FakeRealSense()
    rs.stall(5.0)
    with pytest.raises(CameraError, match="sent no frame"):
        _camera(rs, timeout_s=0.1).start()


def test_a_wrong_serial_does_not_start():
    with pytest.raises(CameraError, match="could not start"):
        _camera(FakeRealSense(serial="111"), serial="222", reconnect_attempts=1).start()


def test_missing_pyrealsense2_is_one_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(ImportError, match=r"pip install -e '\.\[real\]'"):
        RealSenseCamera(warmup_s=0).start()


def test_camera_dict_names_the_cameras():
    cam = _camera()
    assert camera_dict(cam, ("wrist",)) == {"wrist": cam}
    with pytest.raises(ValueError, match="one camera per name"):
        camera_dict(cam, ("wrist", "table"))
    cam.close()


def test_read_cameras_flags_stale_and_repeated_frames_and_failed_cameras():
    class Stub:
        def __init__(self, frame=None):
            self.frame = frame

        def latest(self):
            if self.frame is None:
                raise CameraError("unplugged")
            return self.frame

    image = np.zeros((480, 640, 3), np.uint8)
    wrist, table = Stub(Frame(image, time.monotonic(), 7)), Stub(Frame(image, time.monotonic() - 1.0, 3))
    last = {}
    images, flags, errors = read_cameras({"wrist": wrist}, last, 32, 0.4)
    assert images["wrist"].shape == (3, 32, 32) and flags == [] and errors == [] and last == {"wrist": 7}
    assert read_cameras({"wrist": wrist}, last, 32, 0.4)[1] == ["repeated_frame"]  # the same index again
    assert read_cameras({"table": table}, last, 32, 0.4)[1] == ["stale_frame"]  # 1 s old
    images, flags, errors = read_cameras({"wrist": Stub()}, last, 32, 0.4)
    assert len(errors) == 1 and not images["wrist"].any()


# ---- the fake against the real module ------------------------------------------------------------------
def _pybind_overloads(doc: str, name: str) -> list[list[str]]:
    """Parameter names (without self) of each overload in a pybind11 docstring."""
    out = []
    for sig in re.findall(rf"{name}\((.*?)\) ->", doc):
        params = [p.split(":")[0].strip() for p in sig.split(",") if p.strip()]
        out.append([p for p in params if p != "self" and not p.startswith("*")])
    return out


def test_the_fake_has_the_pyrealsense2_names_and_argument_names():
    try:
        import pyrealsense2 as rs
    except ModuleNotFoundError:
        pytest.skip("pyrealsense2 is not installed: pip install -e '.[real]' -c constraints.txt")
    except ImportError as e:  # installed, but its system library is missing
        pytest.skip(f"pyrealsense2 cannot load ({e}): apt-get install -y libusb-1.0-0")
    fake = FakeRealSense()
    assert hasattr(rs.stream, "color") and hasattr(rs.format, "rgb8")
    pipe, cfg = fake.pipeline(), fake.config()
    surface = {  # fake object -> the real class, and the methods RealSenseCamera calls on it
        (type(pipe), rs.pipeline): ("start", "wait_for_frames", "stop"),
        (type(cfg), rs.config): ("enable_stream", "enable_device"),
    }
    cfg.enable_stream(fake.stream.color, 640, 480, fake.format.rgb8, 30)
    pipe.start(cfg)
    frameset = pipe.wait_for_frames(1000)
    frame = frameset.get_color_frame()
    surface[(type(frameset), rs.composite_frame)] = ("get_color_frame",)
    surface[(type(frame), rs.video_frame)] = ("get_data", "get_frame_number", "get_timestamp", "get_width", "get_height",
                                              "__bool__")
    for (fake_cls, real_cls), methods in surface.items():
        for name in methods:
            real = getattr(real_cls, name)  # AttributeError: the fake uses a name pyrealsense2 does not have
            ours = [p for p in inspect.signature(getattr(fake_cls, name)).parameters if p != "self"]
            overloads = _pybind_overloads(real.__doc__, name) or [[]]
            assert ours in overloads, (name, ours, overloads)
    # the keyword the camera passes by position is the real one
    assert "timeout_ms" in rs.pipeline.wait_for_frames.__doc__
    assert callable(rs.pipeline) and callable(rs.config)
