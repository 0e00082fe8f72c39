"""Teleoperation devices on their transports: the openvr surface (a fake checked against the real
module), a terminal / pipe, evdev records in their exact binary layout, UDP datagrams on loopback."""

from __future__ import annotations

import inspect
import json
import os
import socket
import struct
import time

import numpy as np
import pytest

from mvp_tr.core.errors import UserError
from tasks.real.teleop import HandKeypointStream
from tasks.real.teleop_devices import (BTN_0, BTN_1, EV_ABS, EV_KEY, EV_REL, INPUT_EVENT, VR_TO_BASE, KeyboardTeleop,
                                       SpaceMouseTeleop, TerminalKeys, ViveController, find_spacemouse)
from tasks.real.fakes.teleop import FAKE_IVRSYSTEM_METHODS, FAKE_OPENVR_NAMES, FakeOpenVR


# ----------------------------------------------------------------------------- openvr fake vs the real module
def test_fake_openvr_matches_the_real_module():
    openvr = pytest.importorskip("openvr", reason="openvr is the [real] extra: pip install -e '.[real]' -c constraints.txt")
    for name in FAKE_OPENVR_NAMES:
        assert hasattr(openvr, name), f"openvr has no {name}: the fake (and ViveController) use a name that is gone"
        real, fake = getattr(openvr, name), getattr(FakeOpenVR, name)
        if isinstance(fake, int):
            assert real == fake, f"openvr.{name} = {real}, the fake says {fake}"
        elif isinstance(fake, type) and hasattr(fake, "_fields_"):
            names = [f[0] for f in fake._fields_]
            assert names == [f[0] for f in real._fields_][:len(names)], f"{name} fields differ"
        elif callable(fake) and not isinstance(fake, type):
            assert list(inspect.signature(real).parameters) == list(inspect.signature(fake).parameters)[1:]
    assert issubclass(openvr.error_code.InitError, openvr.OpenVRError)   # what init raises without SteamVR
    for method in FAKE_IVRSYSTEM_METHODS:
        real = getattr(openvr.IVRSystem, method)
        fake = getattr(FakeOpenVR, method)
        assert list(inspect.signature(real).parameters) == list(inspect.signature(fake).parameters), method
    # the union path the Vive code reads: event.data.controller.button
    assert "controller" in dict(openvr.VREvent_Data_t._fields_)
    assert "button" in dict(openvr.VREvent_Controller_t._fields_)


def test_vive_code_uses_only_names_the_fake_stands_in_for():
    import re

    source = inspect.getsource(ViveController)
    used = set(re.findall(r"ovr\.(\w+)", source)) | set(re.findall(r"(TrackedControllerRole_)", source))
    assert used - {"TrackedControllerRole_"} <= set(FAKE_OPENVR_NAMES), used - set(FAKE_OPENVR_NAMES)
    methods = set(re.findall(r"system\.(\w+)\(", source)) | set(re.findall(r"_system\.(\w+)\(", source))
    assert methods <= set(FAKE_IVRSYSTEM_METHODS), methods


# ----------------------------------------------------------------------------- Vive
def _vive(frames, **kw):
    fake = FakeOpenVR(frames)
    vive = ViveController(openvr=fake, **kw)
    vive.start()
    return vive, fake


def test_vive_pose_buttons_and_trigger():
    import mujoco

    def matrix(quat):
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        return rot.reshape(3, 3)

    turn = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # 90 deg about SteamVR's up axis (y)
    vive, fake = _vive([
        {"position": [0.1, 1.2, -0.3], "grip": True, "trigger": 0.25, "press": ["menu"]},
        {"position": [0.1, 1.2, -0.3], "rotation": turn, "trigger": 1.4},
        {"press": ["menu", "trackpad"], "valid": False},
    ])
    assert vive.index == FakeOpenVR.CONTROLLER and ("init", FakeOpenVR.VRApplication_Other) in fake.calls
    a, b, c = vive.read(), vive.read(), vive.read()
    # SteamVR (x right, y up, z back) -> base (x forward, y left, z up): forward 0.3 m, left -0.1 m, up 1.2 m
    np.testing.assert_allclose(a.position, [0.3, -0.1, 1.2], atol=1e-6)
    np.testing.assert_allclose(matrix(a.orientation), VR_TO_BASE, atol=1e-6)   # controller axes in the base frame
    assert a.clutch and a.gripper == pytest.approx(0.25) and a.event == "toggle"
    assert not b.clutch and b.gripper == 1.0 and b.event is None        # trigger clipped to [0, 1]
    np.testing.assert_allclose(matrix(b.orientation), VR_TO_BASE @ turn, atol=1e-6)
    # the turn about SteamVR's up is a turn about the base's z: relative rotation R_b R_a^T = rotation about z
    rel = matrix(b.orientation) @ matrix(a.orientation).T
    np.testing.assert_allclose(rel @ [0, 0, 1], [0, 0, 1], atol=1e-6)
    assert c.position is None and not c.clutch and c.event == "discard"  # lost pose: clutch released; discard wins
    vive.close()
    assert fake.calls[-1] == ("shutdown",)


def test_vive_calibration_and_errors():
    vive, _ = _vive([{"position": [1.0, 2.0, 3.0]}], calibration=np.eye(3))
    np.testing.assert_allclose(vive.read().position, [1, 2, 3], atol=1e-6)
    with pytest.raises(UserError, match="rotation matrix"):
        ViveController(calibration=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(UserError, match="SteamVR did not start"):
        ViveController(openvr=FakeOpenVR([], available=False)).start()
    with pytest.raises(UserError, match="no left-hand controller"):
        ViveController(openvr=FakeOpenVR([]), role="left").start()


def test_vive_without_openvr_names_the_extra(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "openvr", None)                      # import openvr -> ImportError
    with pytest.raises(UserError, match=r"pip install -e '\.\[real\]' -c constraints.txt"):
        ViveController().start()


# ----------------------------------------------------------------------------- keyboard
def test_keyboard_from_a_pipe():
    r, w = os.pipe()
    kb = KeyboardTeleop(keys=r, step_mm=5, step_rad=0.1)
    kb.start()
    try:
        assert not kb.read().delta.any()                                  # nothing typed yet
        os.write(w, b"wwwwad")                                            # auto-repeat: one step, a/d cancel
        cmd = kb.read()
        np.testing.assert_allclose(cmd.delta, [0.005, 0, 0, 0, 0, 0])
        os.write(w, b"rjg")
        cmd = kb.read()
        np.testing.assert_allclose(cmd.delta, [0, 0, 0.005, 0, 0, 0.1])
        assert cmd.gripper == 1.0 and cmd.event is None
        os.write(w, b"g\n")
        cmd = kb.read()
        assert cmd.gripper == 0.0 and cmd.event == "toggle"
        os.write(w, b"x")
        assert kb.read().event == "discard"
        os.write(w, b"\nq")
        assert kb.read().event == "quit"                                  # quit wins over toggle
    finally:
        kb.close()
        os.close(r)
        os.close(w)


def test_terminal_keys_cbreak_on_a_tty_and_restored():
    import termios

    master, slave = os.openpty()
    before = termios.tcgetattr(slave)
    keys = TerminalKeys(slave)
    keys.start()
    try:
        assert not termios.tcgetattr(slave)[3] & termios.ICANON          # cbreak: keys without Enter
        os.write(master, b"w")
        deadline = time.monotonic() + 2
        typed = ""
        while not typed and time.monotonic() < deadline:
            typed = keys()
        assert typed == "w"
    finally:
        keys.close()
    assert termios.tcgetattr(slave) == before
    os.close(master)
    os.close(slave)


def test_keyboard_step_sizes_are_checked():
    with pytest.raises(UserError, match="step_mm"):
        KeyboardTeleop(keys=[], step_mm=500)


# ----------------------------------------------------------------------------- SpaceMouse (evdev)
def ev(kind, code, value, sec=1, usec=0):
    return struct.pack("llHHi", sec, usec, kind, code, value)      # linux/input.h struct input_event (64-bit)


def syn():
    return ev(0, 0, 0)


def test_input_event_layout_is_the_kernels():
    assert INPUT_EVENT.size == 24 and INPUT_EVENT.format == "llHHi"
    assert INPUT_EVENT.unpack(ev(EV_REL, 5, -7, 12, 34)) == (12, 34, EV_REL, 5, -7)


def test_spacemouse_reads_an_event_node(tmp_path):
    node = tmp_path / "event7"
    node.write_bytes(b"")
    sm = SpaceMouseTeleop(path=node, step_mm=10, step_rad=0.1, deadzone=0.1)
    sm.start()

    def append(data):
        with open(node, "ab") as f:
            f.write(data)

    try:
        # REL axes averaged over the step: y (toward the user) -350 and -175 -> away = +x at 0.75 of full scale
        append(ev(EV_REL, 1, -350) + syn() + ev(EV_REL, 1, -175) + ev(EV_REL, 5, 20) + syn())
        cmd = sm.read()
        np.testing.assert_allclose(cmd.delta, [0.0075, 0, 0, 0, 0, 0], atol=1e-9)   # rz 20/350 < deadzone
        assert not sm.read().delta.any()                                   # REL: no report -> at rest
        whole = ev(EV_REL, 2, -700) + syn()                                # z down = -z: up is +z, clipped to 1
        append(whole[:10])                                                 # a record split across reads
        assert not sm.read().delta.any()
        append(whole[10:])
        np.testing.assert_allclose(sm.read().delta, [0, 0, 0.01, 0, 0, 0])
        append(ev(EV_ABS, 3, 175) + syn())                                 # ABS axes hold their value
        np.testing.assert_allclose(sm.read().delta, [0, 0, 0, 0, -0.05, 0])
        np.testing.assert_allclose(sm.read().delta, [0, 0, 0, 0, -0.05, 0])
        append(ev(EV_KEY, BTN_0, 1) + syn())                               # buttons act on release
        assert sm.read().gripper == 0.0
        append(ev(EV_KEY, BTN_0, 0) + syn())
        assert sm.read().gripper == 1.0
        append(ev(EV_KEY, BTN_1, 1) + ev(EV_KEY, BTN_1, 0) + syn())
        assert sm.read().event == "toggle"
        append(ev(EV_KEY, BTN_1, 1) + ev(EV_KEY, BTN_0, 1) + syn())
        assert sm.read().event is None
        append(ev(EV_KEY, BTN_0, 0) + ev(EV_KEY, BTN_1, 0) + syn())
        cmd = sm.read()
        assert cmd.event == "discard" and cmd.gripper == 1.0               # a chord: discard only
    finally:
        sm.close()


def test_find_spacemouse_in_the_kernel_list(tmp_path):
    devices = tmp_path / "devices"
    devices.write_text('I: Bus=0011 Vendor=0001 Product=0001\nN: Name="AT keyboard"\nH: Handlers=kbd event0\n\n'
                       'I: Bus=0003 Vendor=256f Product=c635\nN: Name="3Dconnexion SpaceMouse Compact"\n'
                       'H: Handlers=event12 js0\n')
    assert find_spacemouse(devices).as_posix() == "/dev/input/event12"
    devices.write_text('N: Name="AT keyboard"\nH: Handlers=kbd event0\n')
    with pytest.raises(UserError, match="no 3Dconnexion SpaceMouse"):
        find_spacemouse(devices)


# ----------------------------------------------------------------------------- hand keypoints over UDP
@pytest.fixture
def hand():
    stream = HandKeypointStream("127.0.0.1", 0, max_age_s=0.3)
    stream.start()
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield stream, (lambda data: (out.sendto(data, stream.address), time.sleep(0.02)))
    out.close()
    stream.close()


def test_hand_stream_binary_and_json(hand):
    stream, send = hand
    kp = np.arange(63, dtype=np.float64).reshape(21, 3) / 100
    assert stream.read().keypoints is None
    send(kp.astype("<f4").tobytes())
    np.testing.assert_allclose(stream.read().keypoints, kp, atol=1e-6)
    send(json.dumps({"keypoints": (kp + 1).tolist()}).encode())
    send(json.dumps({"keypoints": (kp + 2).tolist(), "event": "toggle"}).encode())
    cmd = stream.read()                                                   # the newest of the two
    np.testing.assert_allclose(cmd.keypoints, kp + 2)
    assert cmd.event == "toggle"
    time.sleep(0.35)
    assert stream.read().keypoints is None                                # stale: the hand holds


@pytest.mark.parametrize("packet, message", [
    (np.zeros(60, "<f4").tobytes(), "holds 60 numbers"),
    (json.dumps({"keypoints": [[0, 0, 0]] * 20}).encode(), r"shape \[20, 3\]"),
    (b"\x00" * 7, "holds 7 numbers"),
    (b"{not json", "not valid keypoint JSON"),
    (json.dumps({"event": "stop"}).encode(), "event 'stop'"),
])
def test_hand_stream_refuses_a_wrong_packet(hand, packet, message):
    stream, send = hand
    send(packet)
    with pytest.raises(UserError, match=message):
        stream.read()


def test_hand_stream_mirror():
    stream = HandKeypointStream(mirror=True)
    kp, _ = stream.parse(np.ones(63, "<f4").tobytes())
    np.testing.assert_allclose(kp[:, 0], -1.0)
    np.testing.assert_allclose(kp[:, 1:], 1.0)
