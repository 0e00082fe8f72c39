"""RealSenseCamera on FakeRealSense (newest frame, warm-up, stalls, repeats, bounded reconnects), mvp_crop,
and the fake's names against the installed pyrealsense2.

The camera and its fake run on one ManualClock the test drives: each frame, timeout and restart
happens at a known time, so the tests assert indices, counts and times exactly; one real-time test
(slow) checks the defaults on the wall clock."""

from __future__ import annotations

import contextlib
import inspect
import re
import sys
import time

import numpy as np
import pytest

from tasks.real.camera import CameraError, Frame, RealSenseCamera, camera_dict, camera_errors, read_cameras
from tasks.real.fakes import FakeRealSense
from tasks.real.loop import ManualClock


P = 1 / 64  # the frame period of the driven tests (64 fps): binary fractions keep the sums exact


def _camera(rs=None, **kw):
    kw = {"warmup_s": 0.0, "fps": 100, "timeout_s": 0.3, "reconnect_wait_s": 0.01, **kw}
    return RealSenseCamera(rs=rs or FakeRealSense(), **kw)


def _on_clock(**kw) -> tuple[RealSenseCamera, FakeRealSense, ManualClock]:
    """A camera and its fake on one :class:`ManualClock` (64 fps, 0.25 s timeout), not started; t = 100."""
    clock = ManualClock()
    rs = FakeRealSense(clock=clock, sleep=clock.sleep)
    kw = {"warmup_s": 0.0, "fps": 64, "timeout_s": 0.25, "reconnect_wait_s": P, **kw}
    return RealSenseCamera(rs=rs, clock=clock, sleep=clock.sleep, wait=clock.wait, **kw), rs, clock


@contextlib.contextmanager
def _running(cam: RealSenseCamera, clock: ManualClock):
    """``cam`` started, its reader waiting on the clock; after: the clock released, the camera closed, its
    reader ended."""
    cam.start()
    reader = cam._thread
    try:
        clock.settle(threads=1)
        yield cam
    finally:
        clock.release()
        cam.close()
    assert not reader.is_alive()


def _starts(rs: FakeRealSense) -> list[float]:
    return [t for what, _, t in rs.calls if what == "pipeline.start"]


def test_camera_keeps_the_newest_frame_with_its_clock_and_index():
    cam, rs, clock = _on_clock()
    with _running(cam, clock):
        first = cam.latest()
        assert (first.index, first.timestamp) == (1, 100 + P)  # start() read one frame: one period
        clock.advance(8 * P)
        later = cam.latest()
        assert (later.index, later.timestamp) == (9, clock())  # 8 more frames, the newest kept
    assert first.image.shape == (480, 640, 3) and first.image.dtype == np.uint8
    assert not np.array_equal(first.image, later.image)  # the pattern moves
    what, (device, streams), t = rs.calls[0]
    assert what == "pipeline.start" and device is None and t == 100.0
    assert streams == [(rs.stream.color, 640, 480, rs.format.rgb8, 64)]


@pytest.mark.slow
def test_camera_keeps_the_newest_frame_on_the_real_clock():
    rs = FakeRealSense()
    with _camera(rs) as cam:
        first = cam.latest()
        time.sleep(0.1)
        later = cam.latest()
    assert cam.clock is time.monotonic
    assert later.index > first.index and later.timestamp > first.timestamp
    assert abs(time.monotonic() - later.timestamp) < 0.2  # time.monotonic seconds
    assert not np.array_equal(first.image, later.image)


def test_warm_up_drops_frames_for_the_requested_time():
    cam, rs, clock = _on_clock(warmup_s=0.25)
    with _running(cam, clock):
        assert clock() == 100.25  # start() returned after the warm-up, not before, not a frame later
        assert cam.latest().index == 16  # 16 frames of 1/64 s were read; the one at 0.25 s is kept


def test_a_stall_ages_the_frame_then_a_timeout_restarts_the_pipeline():
    cam, rs, clock = _on_clock(timeout_s=0.25)
    with _running(cam, clock):
        before = cam.latest()  # frame 1 at 100 + P
        rs.stall(0.5)  # no frames until 100.5 + P
        clock.advance(0.25)
        stale = cam.latest()
        assert stale.index == before.index + 1  # the frame already on its way still came, at 100 + 2P
        assert clock() - stale.timestamp == 0.25 - P
        assert read_cameras({"wrist": cam}, {}, 32, 0.2)[1] == ["stale_frame"]
        assert cam.timeouts == cam.restarts == 0
        clock.advance(P)  # wait_for_frames times out 0.25 s after that frame: the pipeline restarts
        assert cam.timeouts == cam.restarts == 1 and _starts(rs) == [100.0, 100.25 + 2 * P]
        assert cam.latest().index == stale.index
        clock.advance(0.25)  # the stall ends at 100.5 + P: frames again from then, on the restarted pipeline
        fresh = cam.latest()
        assert (fresh.index, fresh.timestamp) == (stale.index + 2, clock())
        assert read_cameras({"wrist": cam}, {}, 32, 0.2)[1] == []
    assert cam.timeouts == cam.restarts == 1


def test_repeated_frames_keep_their_index():
    cam, rs, clock = _on_clock()
    with _running(cam, clock):
        first, last = cam.latest(), {}
        read_cameras({"wrist": cam}, last, 32, 1.0)
        rs.repeat(3)
        seen = []
        for _ in range(4):
            clock.advance(P)
            frame = cam.latest()
            seen.append((frame.index, np.array_equal(frame.image, first.image),
                         read_cameras({"wrist": cam}, last, 32, 1.0)[1]))
    assert seen == [(1, True, ["repeated_frame"])] * 3 + [(2, False, [])]  # 3 repeats of frame 1, then a new one


def test_the_restart_budget_is_for_timeouts_in_a_row():
    cam, rs, clock = _on_clock(timeout_s=8 * P, reconnect_attempts=1)
    with _running(cam, clock):
        for n in (1, 2, 3):  # three stalls, each one timeout and one restart, with frames between them
            rs.stall(12 * P)
            clock.advance(16 * P)
            assert (cam.timeouts, cam.restarts, cam.error) == (n, n, None)
            assert clock() - cam.latest().timestamp < P  # frames again
        rs.stall(100.0)  # two timeouts in a row: past the budget of 1
        clock.advance(1.0)
        assert (cam.timeouts, cam.restarts) == (5, 4) and "no frames after 1 restarts" in str(cam.error)


def test_reconnects_after_an_unplug_are_bounded_then_latest_raises():
    cam, rs, clock = _on_clock(timeout_s=8 * P, reconnect_attempts=2)  # 125 ms (librealsense takes whole ms)
    with _running(cam, clock):
        assert cam.error is None and camera_errors({"wrist": cam, "plain": object()}) == []
        rs.unplug()  # at 100 + P; the frame at 100 + 2P was on its way
        clock.advance(9 * P)  # the timeout at 100 + 10P: restart, its first start fails, it waits P
        assert cam.error is None and (cam.timeouts, cam.restarts) == (1, 1)
        assert cam.latest().index == 2
        clock.advance(P)  # the second start fails too: given up
        with pytest.raises(CameraError, match="could not start after 2 attempts") as raised:
            cam.latest()
        assert cam.error is raised.value and camera_errors({"wrist": cam}) == [raised.value]
        assert _starts(rs) == [100.0, 100 + 10 * P, 100 + 11 * P]  # the first start, then 2 attempts
        clock.advance(1.0)
        assert len(_starts(rs)) == 3 and cam.timeouts == 1  # nothing more is tried


def test_a_camera_that_stops_sending_is_given_up_after_its_restarts():
    cam, rs, clock = _on_clock(timeout_s=8 * P, reconnect_attempts=2)
    with _running(cam, clock):
        rs.stall(100.0)  # at 100 + P; the frame at 100 + 2P was on its way
        clock.advance(24 * P)  # timeouts at 100 + 10P and 100 + 18P, each followed by a restart that starts
        assert cam.error is None and (cam.timeouts, cam.restarts) == (2, 2)
        assert _starts(rs) == [100.0, 100 + 10 * P, 100 + 18 * P]
        clock.advance(P)  # the third timeout in a row, at 100 + 26P: given up
        assert isinstance(cam.error, CameraError) and "no frames after 2 restarts" in str(cam.error)
        assert (cam.timeouts, cam.restarts) == (3, 2)
        with pytest.raises(CameraError, match="no frames after 2 restarts"):
            cam.latest()


def test_start_retries_a_bounded_number_of_times():
    cam, rs, clock = _on_clock(reconnect_attempts=3)
    rs.fail_starts = 2
    with _running(cam, clock):
        assert _starts(rs) == [100.0, 100 + P, 100 + 2 * P]  # two failures, each followed by a wait of P
        assert cam.latest().index == 1 and clock() == 100 + 3 * P
    cam, rs, clock = _on_clock(reconnect_attempts=3)
    rs.fail_starts = 10
    with pytest.raises(CameraError, match="could not start after 3 attempts.*USB 3"):
        cam.start()
    assert rs.fail_starts == 7 and clock() == 100 + 2 * P and cam._thread is None


def test_a_camera_that_never_sends_is_a_camera_error():
    cam, rs, clock = _on_clock(timeout_s=0.125)
    rs.stall(5.0)
    with pytest.raises(CameraError, match="sent no frame within 0.125 s"):
        cam.start()
    assert clock() == 100.125 and cam._thread is None and rs.calls[-1][0] == "pipeline.start"


def test_latest_before_start_waits_its_timeout_then_raises():
    cam, rs, clock = _on_clock(timeout_s=0.125)
    with pytest.raises(CameraError, match=r"no frame within 0.125 s \(was start\(\) called\?\)"):
        cam.latest()
    assert clock() == 100.125 and rs.calls == []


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
    clock = ManualClock()

    class Stub:
        def __init__(self, frame=None):
            self.frame, self.clock = frame, clock  # ages are judged on the camera's clock

        def latest(self):
            if self.frame is None:
                raise CameraError("unplugged")
            return self.frame

    image = np.zeros((480, 640, 3), np.uint8)
    wrist, table = Stub(Frame(image, clock(), 7)), Stub(Frame(image, clock() - 1.0, 3))
    last = {}
    images, flags, errors = read_cameras({"wrist": wrist}, last, 32, 0.5)
    assert images["wrist"].shape == (32, 32, 3) and flags == [] and errors == [] and last == {"wrist": 7}
    assert read_cameras({"wrist": wrist}, last, 32, 0.5)[1] == ["repeated_frame"]  # the same index again
    assert read_cameras({"table": table}, last, 32, 0.5)[1] == ["stale_frame"]  # 1 s old
    wrist.frame = Frame(image, clock(), 8)
    clock.advance(0.5)  # exactly the limit: not stale yet
    assert read_cameras({"wrist": wrist}, last, 32, 0.5)[1] == []
    clock.advance(2 ** -20)
    assert read_cameras({"wrist": wrist}, last, 32, 0.5)[1] == ["repeated_frame", "stale_frame"]
    images, flags, errors = read_cameras({"wrist": Stub()}, last, 32, 0.5)
    assert len(errors) == 1 and not images["wrist"].any()
    plain = Stub(Frame(image, time.monotonic() - 1.0, 1))
    del plain.clock  # a camera without a clock: time.monotonic
    assert read_cameras({"plain": plain}, {}, 32, 0.5)[1] == ["stale_frame"]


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
