"""Teleoperation mapping: EE commands -> IK -> capped joint deltas; hand keypoints -> retargeted joints;
the recorded action is what the safety layer actually sent; kinesthetic teaching records the measured change."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from mvp_tr.core.errors import UserError
from tasks.real.kinematics import ArmKinematics
from tasks.real.teleop import (ArmTeleop, HandTeleop, KinestheticTeaching, Teleop, check_device, make_device,
                               make_teleop)
from tasks.real.teleop_devices import Command, KeyboardTeleop
from tasks.robots import HOME
from tasks.safety import joint_table

START = np.append(HOME, 0.0)


@pytest.fixture(scope="module")
def kin():
    return ArmKinematics()


def twist(dx=0.0, dy=0.0, dz=0.0, rx=0.0, ry=0.0, rz=0.0):
    return Command(delta=np.array([dx, dy, dz, rx, ry, rz]))


def test_twist_moves_the_tcp_by_that_much(kin):
    arm = ArmTeleop(kin)
    arm.reset(START)
    q = arm.target(twist(dx=0.01, dz=-0.005), START)
    pos0, quat0 = kin.fk(HOME)
    pos, quat = kin.fk(q[:7])
    np.testing.assert_allclose(pos - pos0, [0.01, 0, -0.005], atol=5e-4)
    assert abs(abs(np.dot(quat, quat0)) - 1) < 1e-4                       # orientation kept
    q = arm.target(twist(rz=0.1), q)                                       # yaw about base z, in place
    pos2, quat2 = kin.fk(q[:7])
    np.testing.assert_allclose(pos2, pos, atol=5e-4)
    angle = 2 * np.arccos(min(abs(np.dot(quat2, quat)), 1.0))
    assert angle == pytest.approx(0.1, abs=5e-3)


def test_clutch_maps_relative_vive_motion(kin):
    arm = ArmTeleop(kin, scale=0.5)
    arm.reset(START)
    pos0, _ = kin.fk(HOME)
    ident = np.array([1.0, 0, 0, 0])
    hold = Command(position=np.array([2.0, 1.0, 1.0]), orientation=ident, clutch=True)
    q = arm.target(hold, START)                                            # engaging does not move
    np.testing.assert_allclose(kin.fk(q[:7])[0], pos0, atol=5e-4)
    moved = Command(position=np.array([2.04, 1.0, 0.98]), orientation=ident, clutch=True)
    q = arm.target(moved, q)
    np.testing.assert_allclose(kin.fk(q[:7])[0] - pos0, [0.02, 0, -0.01], atol=5e-4)   # half the hand's motion
    released = Command(position=np.array([3.0, 0.0, 0.0]), orientation=ident, clutch=False)
    q2 = arm.target(released, q)
    np.testing.assert_allclose(q2, q, atol=1e-6)                           # clutch open: the hand moves, the arm holds
    again = Command(position=np.array([3.0, 0.02, 0.0]), orientation=ident, clutch=True)
    q3 = arm.target(again, q2)                                             # re-engaged elsewhere: no jump
    np.testing.assert_allclose(kin.fk(q3[:7])[0], kin.fk(q2[:7])[0], atol=5e-4)
    q4 = arm.target(Command(position=np.array([3.0, 0.04, 0.0]), orientation=ident, clutch=True), q3)
    np.testing.assert_allclose(kin.fk(q4[:7])[0] - kin.fk(q3[:7])[0], [0, 0.01, 0], atol=5e-4)


def test_target_is_leashed_to_the_measured_tcp(kin):
    arm = ArmTeleop(kin, leash_m=0.03)
    arm.reset(START)
    for _ in range(20):                                                    # the arm never follows (state fixed)
        q = arm.target(twist(dx=0.01), START)
    ahead = kin.fk(q[:7])[0] - kin.fk(HOME)[0]
    assert np.linalg.norm(ahead) == pytest.approx(0.03, abs=2e-3)


def test_ik_targets_stay_within_the_joint_table_and_the_cap():
    from tasks import make_sim

    core = make_sim("reach_block", image_size=16, max_steps=200)
    limits = joint_table("X4")
    teleop = make_teleop(core, KeyboardTeleop(keys=["wwr"] * 120, step_mm=40))
    assert teleop.mapper.kinematics.lower.tolist() == limits[:, 0].tolist()
    state = core.reset()["state"]
    teleop.begin(core, state)
    capped = 0
    for _ in range(120):                                                   # push far out of reach, up and forward
        before = core.target.copy()
        action = teleop.action(teleop.device.read(), core, state)
        q = teleop.mapper.kinematics.ik(teleop.mapper._pos, teleop.mapper._quat, state[:7])
        assert (q >= limits[:, 0]).all() and (q <= limits[:, 1]).all()
        obs, *_ = core.step(action)
        sent = teleop.recorded(core, state, obs["state"])
        np.testing.assert_allclose(sent, core.target - before, atol=1e-6)  # the action recorded is the one sent
        assert (np.abs(sent) <= core.safety.cap + 1e-6).all()
        assert (core.target >= core.safety.lower - 1e-9).all() and (core.target <= core.safety.upper + 1e-9).all()
        capped += bool((np.abs(action) > core.safety.cap + 1e-6).any())
        state = obs["state"]
    assert capped > 0                                                      # the cap was needed and applied
    core.close()


def test_hand_keypoints_round_trip_through_retargeting():
    pytest.importorskip("dex_retargeting", reason="dex-retargeting is the [retarget] extra: pip install -e '.[retarget]' -c constraints.txt")
    from tasks.retarget import allegro_keypoints
    from tasks.sim.hand import HAND_HOME

    hand = HandTeleop(scaling=1.6)
    flexed = HAND_HOME + np.array([0.0, 0.4, 0.4, 0.3] * 3 + [0.2, 0.3, 0.3, 0.2])
    hand.reset(HAND_HOME)
    kp = allegro_keypoints(flexed) / 1.6                                   # a hand 1/1.6 the Allegro's size
    for _ in range(3):                                                     # warm start converges
        q = hand.target(Command(keypoints=kp), HAND_HOME)
    tips = [4, 8, 12, 16]
    assert np.abs(allegro_keypoints(q)[tips] - allegro_keypoints(flexed)[tips]).max() < 0.01
    assert (q >= hand.retargeter.joint_limits[:, 0]).all() and (q <= hand.retargeter.joint_limits[:, 1]).all()
    np.testing.assert_allclose(hand.target(Command(), HAND_HOME), q)       # no fresh keypoints: hold
    with pytest.raises(UserError, match=r"shape \[21, 3\]"):
        hand.target(Command(keypoints=np.zeros((20, 3))), HAND_HOME)


class _TeachingCore:
    """The kinesthetic slice of a core: set_teaching and action_dim (the xArm env's own test drives the fake arm)."""

    action_dim = 8

    def __init__(self):
        self.calls = []

    def set_teaching(self, on):
        self.calls.append(on)


def test_kinesthetic_commands_nothing_and_records_the_measured_change():
    core = _TeachingCore()
    teleop = make_teleop(core, KinestheticTeaching(events=KeyboardTeleop(keys=["g", "\n"])))
    assert teleop.teaching and teleop.mapper is None
    teleop.device.start()
    teleop.begin(core, START)
    cmd = teleop.device.read()
    assert cmd.delta is None and cmd.gripper == 1.0                        # events and gripper from the keys only
    action = teleop.action(cmd, core, START)
    assert not action[:7].any() and action[7] == 1.0                      # only the gripper is commanded
    moved = START + np.array([0.02, -0.01, 0, 0.03, 0, 0, 0, 0.5])
    np.testing.assert_allclose(teleop.recorded(core, START, moved), moved - START, atol=1e-6)
    assert teleop.device.read().event == "toggle"
    teleop.end(core)
    assert core.calls == [True, False]
    with pytest.raises(UserError, match="kinesthetic teaching needs the real xArm"):
        make_teleop(object(), KinestheticTeaching(events=KeyboardTeleop(keys=[])))


@pytest.mark.parametrize("robot, device, message", [
    ("ur5", "vive", "robot='ur5' is unknown"),
    ("xarm7", "glove", "unknown device 'glove'"),
    ("xarm7", "hand", "device=hand cannot drive robot=xarm7"),
    ("allegro", "vive", "device=vive cannot drive robot=allegro"),
])
def test_bad_robot_or_device(robot, device, message):
    with pytest.raises(UserError, match=message):
        check_device(robot, device)


def test_make_device_by_name():
    assert isinstance(make_device("keyboard", keys=[]), KeyboardTeleop)
    with pytest.raises(UserError, match="unknown device"):
        make_device("mouse")
    with pytest.raises(ValueError, match="needs a mapper"):
        Teleop(KeyboardTeleop(keys=[]))
