"""mvp_tr.deploy.record: episode boundaries from the device, the achieved rate, faults, contact sheets,
replay and deletion, on simulated tasks and the dry-run xArm (the SIGKILL case is in tests/recipes/test_record.py)."""

from __future__ import annotations

import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from mvp_tr.core import keys as K
from mvp_tr.core.errors import UserError
from mvp_tr.data import EpisodeDataset, EpisodeWriter
from mvp_tr.deploy.record import DELETED, TIMESTAMP, contact_sheet, delete_episode, record_demos, replay, sheet_path
from tasks.real.teleop import make_teleop
from tasks.real.teleop_devices import KeyboardTeleop
from tasks.real.fakes import dry_run_device

DT = 0.1  # a 10 Hz simulated task: the same loop, twice as fast tests


@pytest.fixture(scope="module")
def env():
    from tasks import make_env

    env = make_env("reach_block", image_size=32, max_steps=12, control_dt=DT)
    env.set_variation(0)                                   # a fixed start, so a replay retraces the episode
    yield env
    env.close()


LOOSE = {"fps_tolerance": 0.5}  # where the rate is not the subject: a loaded 2-core machine may miss 10 Hz


def keys(script, delay=0.0):
    def read():
        time.sleep(delay)
        return next(script, "")

    script = iter(script)
    return KeyboardTeleop(keys=read)


def test_device_starts_stops_discards_and_quits(env, tmp_path):
    script = ["", "\n", "w", "w", "x",              # an episode discarded after two steps
              "\n", "w", "wr", "r", "\n",           # kept: three steps
              "\n", "w", "q"]                       # quit mid-episode: dropped, the session ends
    ds = record_demos(env, make_teleop(env.core, keys(script)), tmp_path, 5, progress=False, **LOOSE)
    assert len(ds) == 1 and ds.lengths == [3] and ds.episode_ids == [0]
    ep = ds.episode(0)
    assert ep[K.ACTION].abs().max() > 0 and (ep[K.ACTION].abs() <= torch.tensor(env.core.safety.cap) + 1e-6).all()
    stamps = ep[TIMESTAMP]
    assert stamps.dtype == torch.float64 and stamps[0] == 0 and (torch.diff(stamps) > 0).all()
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["num_episodes"] == 1 and meta["fps"] == 10 and meta["source"] == "teleoperation"
    assert set(meta["episode_fps"]) == {"0"} and meta["fps_measured"] == meta["episode_fps"]["0"]
    assert 0 < meta["episode_fps"]["0"] < 10.5                       # paced: never faster than the control rate
    assert sheet_path(tmp_path, 0).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_step_limit_ends_and_keeps_an_episode(env, tmp_path):
    ds = record_demos(env, make_teleop(env.core, keys(["\n"] + ["w"] * 30)), tmp_path, 1, max_steps=4,
                      progress=False, sheets=False, **LOOSE)
    assert ds.lengths == [4] and not sheet_path(tmp_path, 0).exists()


def test_an_episode_off_the_control_rate_is_refused_unless_forced(env, tmp_path):
    slow = ["\n", "w", "w", "w", "w", "\n"]                          # each read 0.2 s: ~4 Hz against 10 Hz
    with pytest.raises(UserError, match=r"off the 10 Hz control rate .* force_fps=true"):
        record_demos(env, make_teleop(env.core, keys(slow, delay=0.2)), tmp_path, 1, progress=False)
    assert len(EpisodeDataset(tmp_path)) == 0                        # nothing mislabelled was written
    ds = record_demos(env, make_teleop(env.core, keys(slow, delay=0.2)), tmp_path, 1, progress=False, force_fps=True)
    rate = ds.meta["episode_fps"]["0"]
    assert 2.0 < rate < 5.0 and ds.meta["fps_forced"] == [0] and ds.meta["fps"] == 10
    periods = torch.diff(ds.episode(0)[TIMESTAMP])
    assert (periods > 0.19).all()                                    # the stored times are the true ones


def test_replay_retraces_a_recorded_episode(env, tmp_path):
    record_demos(env, make_teleop(env.core, keys(["\n", "w", "wr", "wra", "a", "\n"])), tmp_path, 1, progress=False,
                 **LOOSE)
    ds = EpisodeDataset(tmp_path)
    r = replay(ds, 0, env)
    assert r.rollout.shape[0] == 4 and r.start_error < 1e-6 and r.max_error < 1e-4
    torch.testing.assert_close(r.rollout[K.ACTION], ds.episode(0)[K.ACTION])
    env.set_variation(None)
    env.set_seed(3)
    with pytest.raises(UserError, match="rad from episode 0's first state"):
        replay(ds, 0, env)                                           # a random start: refused before moving
    env.set_variation(0)
    with pytest.raises(UserError, match=r"holds no episode 7; its episodes are \[0\]"):
        replay(ds, 7, env)


def test_delete_keeps_the_dataset_consistent(env, tmp_path):
    script = ["\n", "w", "\n"] * 3
    record_demos(env, make_teleop(env.core, keys(script)), tmp_path, 3, progress=False, **LOOSE)
    dest = delete_episode(tmp_path, 1)
    assert dest.parent == tmp_path / DELETED and (dest / "manifest.json").exists()
    assert (dest / "contact_sheet.png").exists()
    ds = EpisodeDataset(tmp_path)
    assert ds.episode_ids == [0, 2] and ds.meta["num_episodes"] == 2 and not sheet_path(tmp_path, 1).exists()
    assert set(json.loads((tmp_path / "meta.json").read_text())["episode_fps"]) == {"0", "2"}
    with EpisodeWriter(tmp_path):                                    # a recorder holds the dataset
        with pytest.raises(RuntimeError, match="another process is writing"):
            delete_episode(tmp_path, 0)
    with pytest.raises(UserError, match="holds no episode 1"):
        delete_episode(tmp_path, 1)
    ds = record_demos(env, make_teleop(env.core, keys(script)), tmp_path, 1, progress=False, **LOOSE)
    assert ds.episode_ids == [0, 1, 2]                               # the freed index is filled


def test_contact_sheet_frames_and_traces(env, tmp_path):
    from PIL import Image

    record_demos(env, make_teleop(env.core, keys(["\n"] + ["w"] * 11 + ["\n"])), tmp_path, 1, progress=False, **LOOSE)
    with Image.open(sheet_path(tmp_path, 0)) as img:
        img.verify()
    with Image.open(sheet_path(tmp_path, 0)) as img:
        assert img.format == "PNG" and img.width >= 600 and img.height >= 700   # 3 rows of frames + the trace
        pixels = np.asarray(img.convert("RGB"))
    assert pixels.std() > 10                                         # frames and lines, not a blank page
    ep = EpisodeDataset(tmp_path).episode(0).exclude(K.image_key("wrist"), K.next_key(K.image_key("wrist")))
    path = contact_sheet(ep, tmp_path / "state_only.png", title="no camera")   # state only: the trace alone
    with Image.open(path) as img:
        assert img.height < 400


def test_a_faulted_xarm_episode_is_dropped(tmp_path, caplog):
    from tasks.real.xarm import make_xarm_env

    env = make_xarm_env("reach_block", dry_run=True, image_size=32, camera_warmup_s=0)
    api, reads = env.core.api, iter(range(100))

    def script():
        n = next(reads)
        if n == 3:
            api.inject_error(31)                                     # a collision mid-episode
        return ["\n", "w", "w", "w", "w", "w", "w"][n] if n < 7 else ""

    try:
        with caplog.at_level("WARNING", logger="mvp_tr.deploy.record"):
            ds = record_demos(env, make_teleop(env.core, KeyboardTeleop(keys=script)), tmp_path, 1, progress=False,
                              idle_timeout_s=1.0, force_fps=True)
        assert len(ds) == 0
        dropped = [r.getMessage() for r in caplog.records if "dropped: the robot faulted" in r.getMessage()]
        assert len(dropped) == 1 and "sdk_error 31" in dropped[0], dropped
    finally:
        env.close()


def test_the_estop_key_stops_the_xarm_mid_step_and_ends_the_session(tmp_path, caplog):
    """``estop_keys`` are read by a listener thread: Esc typed 50 ms into a 200 ms step reaches ``emergency_stop()``
    within milliseconds, the episode is dropped and the session ends. The recorder used to have no e-stop key at all
    (only the device's quit, read once per step, which does not stop the arm)."""
    from tasks.real.xarm import make_xarm_env

    env = make_xarm_env("reach_block", dry_run=True, image_size=32, camera_warmup_s=0)  # 5 Hz
    api, typed = env.core.api, {}
    script = iter(["\n"] + ["w"] * 30)

    def operator():  # Esc, 50 ms into the third step
        if env.core.steps >= 2 and "at" not in typed:
            typed["at"] = time.monotonic() + 0.05
        if "at" in typed and "read" not in typed and time.monotonic() >= typed["at"]:  # typed at typed["at"]
            typed["read"] = time.monotonic()
            return "\x1b"
        return None

    try:
        with caplog.at_level("WARNING", logger="mvp_tr.deploy.record"):
            ds = record_demos(env, make_teleop(env.core, KeyboardTeleop(keys=lambda: next(script, ""))), tmp_path, 2,
                              progress=False, force_fps=True, estop_keys=operator)
        assert len(ds) == 0 and env.core.latched == "the e-stop"
        (stop,) = [c.t for c in api.calls if c.name == "emergency_stop"]
        assert stop - typed["at"] < 0.05, f"{(stop - typed['at']) * 1e3:.0f} ms"
        messages = [r.getMessage() for r in caplog.records]
        assert any("dropped: e-stop" in m for m in messages) and any("the session ends" in m for m in messages)
    finally:
        env.close()


def test_kinesthetic_teaching_on_the_dry_run_xarm(tmp_path):
    from tasks.real.xarm import make_xarm_env

    env = make_xarm_env("reach_block", dry_run=True, image_size=32, camera_warmup_s=0)
    try:
        teleop = make_teleop(env.core, dry_run_device("kinesthetic", episodes=1, steps=4, env=env))
        ds = record_demos(env, teleop, tmp_path, 1, progress=False, force_fps=True)
        ep = ds.episode(0)
        moved = ep[K.next_key(K.STATE)] - ep[K.STATE]
        torch.testing.assert_close(ep[K.ACTION], moved)              # the action is the measured change
        assert ep[K.ACTION][:, 0].min() > 0.015 and env.core.api.mode == 6   # moved by hand; mode 6 again
        assert ep[K.STATE][-1, 7] == 0 and ep[K.next_key(K.STATE)][-1, 7] > 0  # the gripper still follows the keys
    finally:
        env.close()


def test_hand_keypoints_drive_the_simulated_allegro(tmp_path):
    pytest.importorskip("dex_retargeting", reason="dex-retargeting is the [retarget] extra: pip install -e '.[retarget]' -c constraints.txt")
    from tasks import make_env

    env = make_env("allegro_reach", image_size=32, max_steps=10, control_dt=DT)
    try:
        teleop = make_teleop(env.core, dry_run_device("hand", episodes=1, steps=4))
        ds = record_demos(env, teleop, tmp_path, 1, progress=False, force_fps=True)
        ep = ds.episode(0)
        assert ds.lengths == [4] and ep[K.ACTION].shape[-1] == 16
        flex = ep[K.next_key(K.STATE)][-1] - ep[K.STATE][0]
        assert flex[[1, 2, 5, 6, 9, 10]].min() > 0.05                 # the fingers curl as the streamed hand does
    finally:
        env.close()


def test_a_folder_of_another_dataset_is_one_error_before_recording(env, tmp_path):
    with EpisodeWriter(tmp_path, meta={"fps": 10, "cameras": ["wrist"], "image_size": 64}):
        pass  # a dataset at 64 px; the env records at 32
    device = keys(["\n", "w", "\n"])
    with pytest.raises(UserError, match=r"image_size=64, not 32.*out=<another folder>"):
        record_demos(env, make_teleop(env.core, device), tmp_path, 1, progress=False, **LOOSE)
    assert len(EpisodeDataset(tmp_path)) == 0


def test_an_episode_recorded_through_the_real_sdk_against_the_fake_controller(tmp_path):
    """``recipes.record robot=xarm7 dry_run=false +env.ip=<controller>``'s path: the unmodified SDK drives the fake
    controller while a scripted keyboard operator records one episode (``fake_camera``: no RealSense here)."""
    pytest.importorskip("xarm.wrapper", reason="the vendor SDK is the [real] extra: pip install -e '.[real]' -c constraints.txt")
    from tasks.real.base import make_robot_env
    from tests.tasks.real.conftest import start_controller

    ctl = start_controller()
    env = make_robot_env("xarm7", "reach_block", dry_run=False, ip=ctl.host, fake_camera=True, image_size=32,
                         camera_warmup_s=0, control_dt=0.05)
    try:
        device = dry_run_device("keyboard", episodes=1, steps=4, env=env)
        ds = record_demos(env, make_teleop(env.core, device), tmp_path, 1, progress=False, idle_timeout_s=2.0,
                          force_fps=True)
        assert len(ds) == 1 and ds.meta["fps"] == 20
        moved = [c for c in ctl.servo_log if c.register == 23 and c.speed > 0]  # MOVE_JOINT targets the arm ran
        assert moved and np.abs(ctl.joints - np.asarray(moved[0].q)).max() > 1e-3
    finally:
        env.close()
        ctl.close()
