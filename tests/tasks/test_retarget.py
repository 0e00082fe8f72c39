"""Retargeting human hand keypoints to the Allegro (tasks/retarget.py, tasks/robots/allegro_urdf.py).

The keypoints are synthetic: the hand's own forward kinematics written in the human layout
(``allegro_keypoints``), turned and shifted into an arbitrary frame, so the exact answer exists and
the round trip (keypoints -> joint angles -> MuJoCo FK -> fingertips) measures the solver, the
generated URDF and the frame handling together. The dex-retargeting tests need the [retarget] extra.
"""

import sys

import mujoco
import numpy as np
import pytest

from mvp_tr.core.errors import UserError
from tasks.retarget import HandRetargeter, allegro_keypoints, to_hand_frame
from tasks.robots.allegro_urdf import ALLEGRO_XML, allegro_urdf, wrist_position
from tasks.sim.hand import HAND_HOME, HAND_JOINTS, hand_joint_limits

TIPS = [4, 8, 12, 16]  # thumb, index, middle, ring tips in the human layout
LIMITS = hand_joint_limits(mujoco.MjModel.from_xml_path(str(ALLEGRO_XML)))
MID, HALF = LIMITS.mean(1), (LIMITS[:, 1] - LIMITS[:, 0]) / 2


def _stream(frames: int = 150, amplitude: float = 0.6, thumb=None) -> np.ndarray:
    """Joint angles ``[frames, 16]``: every joint swings around mid-range, its own phase, 100-frame period."""
    t = np.arange(frames)[:, None]
    q = MID + amplitude * HALF * np.sin(2 * np.pi * t / 100 + np.arange(16))
    if thumb is not None:
        q[:, 12:] = thumb
    return q


def _camera_frame(kp: np.ndarray, seed: int = 0) -> np.ndarray:
    """The keypoints as a tracker in another frame would give them: a random rotation and shift."""
    rng = np.random.default_rng(seed)
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot *= np.sign(np.linalg.det(rot))  # proper rotation: the frame stays right-handed
    return kp @ rot.T + rng.normal(size=3)


def _tip_error(q_hat: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """Fingertip distance (m) ``[..., 4]`` between the FK of the answer and the target keypoints."""
    return np.linalg.norm(allegro_keypoints(q_hat)[..., TIPS, :] - kp[..., TIPS, :], axis=-1)


@pytest.fixture(scope="module")
def dex():
    return pytest.importorskip("dex_retargeting", reason="dex-retargeting is the [retarget] extra: pip install -e '.[retarget]' -c constraints.txt")


# --- the synthetic keypoints and the frame convention (no extra needed) -------------------------


def test_synthetic_keypoints_are_in_the_hand_frame():
    q = _stream(20)
    kp = allegro_keypoints(q)
    assert kp.shape == (20, 21, 3) and np.allclose(kp[:, 0], 0)
    # the frame built from the points is the palm frame: moving the points anywhere gives them back
    assert np.abs(to_hand_frame(_camera_frame(kp, seed=3)) - kp).max() < 1e-12
    # palm frame axes: fingers along +z, index at +y, ring at -y, flexion toward +x (the palm normal)
    straight, bent = allegro_keypoints(np.zeros(16)), allegro_keypoints(np.r_[0, 1.2, 1.2, 1.2, np.zeros(12)])
    assert straight[8, 2] > 0.2 and straight[5, 1] > 0.04 and straight[13, 1] < -0.04
    assert bent[8, 0] - straight[8, 0] > 0.05
    # the MJCF's tip site, read straight from MuJoCo, is point 8
    model = mujoco.MjModel.from_xml_path(str(ALLEGRO_XML))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    palm = model.body("palm").id
    tip = (data.site_xpos[model.site("ff_tip").id] - data.xpos[palm]) @ data.xmat[palm].reshape(3, 3)
    assert np.allclose(straight[8], tip - wrist_position(model))


def test_degenerate_keypoints_are_refused():
    with pytest.raises(ValueError, match="degenerate keypoints"):
        to_hand_frame(np.zeros((21, 3)))


# --- the generated URDF ---------------------------------------------------------------------------


def test_urdf_is_written_once_and_refreshed_when_stale(tmp_path):
    path = allegro_urdf(tmp_path)
    text, stamp = path.read_text(), path.stat().st_mtime_ns
    assert allegro_urdf(tmp_path).stat().st_mtime_ns == stamp  # same text: not rewritten
    path.write_text("stale")
    assert allegro_urdf(tmp_path).read_text() == text
    for j in HAND_JOINTS:
        assert f'<joint name="{j}" type="revolute">' in text
    assert text.count("<cylinder") == 8 and text.count("<sphere") == 16  # 4 capsule tips, visual + collision


def test_urdf_kinematics_and_limits_equal_the_mjcf(dex):
    import pinocchio as pin

    pm = pin.buildModelFromUrdf(str(allegro_urdf()))
    pd = pm.createData()
    lower = np.array([pm.lowerPositionLimit[pm.idx_qs[pm.getJointId(j)]] for j in HAND_JOINTS])
    upper = np.array([pm.upperPositionLimit[pm.idx_qs[pm.getJointId(j)]] for j in HAND_JOINTS])
    assert np.array_equal(np.c_[lower, upper], LIMITS)
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(LIMITS[:, 0], LIMITS[:, 1])
        qp = np.zeros(pm.nq)
        for j, v in zip(HAND_JOINTS, q):
            qp[pm.idx_qs[pm.getJointId(j)]] = v
        pin.forwardKinematics(pm, pd, qp)
        pin.updateFramePlacements(pm, pd)
        kp = allegro_keypoints(q)  # MuJoCo FK, origin at the wrist
        for finger, point in zip(("th", "ff", "mf", "rf"), TIPS):
            urdf_tip = pd.oMf[pm.getFrameId(f"{finger}_tip")].translation - pd.oMf[pm.getFrameId("wrist")].translation
            assert np.abs(urdf_tip - kp[point]).max() < 1e-9


def test_urdf_loads_in_dex_retargeting_with_the_hands_limits(dex):
    for method in ("vector", "dexpilot"):
        rt = HandRetargeter(method)
        assert rt.joint_names == HAND_JOINTS
        assert np.array_equal(rt.joint_limits, LIMITS)


# --- round trips ----------------------------------------------------------------------------------


def test_vector_round_trip_fingertip_error(dex):
    """A 150-frame stream from a cold start: measured max 7.3 mm (the first, cold frame), median 0.6 mm."""
    kp = allegro_keypoints(_stream())
    q_hat = HandRetargeter("vector", scaling=1.0).retarget_sequence(_camera_frame(kp))
    assert q_hat.shape == (150, 16)
    assert ((q_hat >= LIMITS[:, 0]) & (q_hat <= LIMITS[:, 1])).all()
    err = _tip_error(q_hat, kp)
    assert err.max() < 0.01 and np.median(err) < 0.0012


def test_dexpilot_round_trip_fingertip_error(dex):
    """Thumb held out of pinch range (every thumb-finger gap > 5 cm): measured max 3.4 mm, median 0.16 mm."""
    q = _stream(thumb=HAND_HOME[12:])
    kp = allegro_keypoints(q)
    gaps = np.linalg.norm(kp[:, [8, 12, 16]] - kp[:, [4]], axis=-1)
    assert gaps.min() > 0.05  # the pinch prior never engages: the exact answer is the optimum
    err = _tip_error(HandRetargeter("dexpilot", scaling=1.0).retarget_sequence(_camera_frame(kp, seed=1)), kp)
    assert err.max() < 0.005 and np.median(err) < 0.0005


def test_dexpilot_pinches_a_close_thumb_and_index(dex):
    """Frames where the human thumb-index gap falls under 3 cm: DexPilot closes the pinch, vector keeps the gap."""
    kp = allegro_keypoints(_stream(100))  # this stream's thumb-index gap dips to 2.6 cm at frames 92-99
    gap = np.linalg.norm(kp[:, 8] - kp[:, 4], axis=-1)
    close = gap < 0.03
    assert close.sum() >= 5
    pilot = allegro_keypoints(HandRetargeter("dexpilot", scaling=1.0).retarget_sequence(kp))
    vector = allegro_keypoints(HandRetargeter("vector", scaling=1.0).retarget_sequence(kp))
    pilot_gap = np.linalg.norm(pilot[:, 8] - pilot[:, 4], axis=-1)
    vector_gap = np.linalg.norm(vector[:, 8] - vector[:, 4], axis=-1)
    assert pilot_gap[close].max() < 0.003  # measured 1.0 mm
    assert np.abs(vector_gap[close] - gap[close]).max() < 0.002  # measured 0.4 mm


def test_warm_start_from_the_true_pose_and_frame_invariance(dex):
    rt = HandRetargeter("vector", scaling=1.0)
    q = _stream(40)[-1]
    kp = allegro_keypoints(q)
    rt.reset(q)  # e.g. the hand's current joint state
    assert _tip_error(rt.retarget(kp), kp).max() < 1e-4
    rt.reset()
    a = rt.retarget(kp)
    rt.reset()
    b = rt.retarget(_camera_frame(kp, seed=5))
    assert np.abs(a - b).max() < 1e-3  # where the tracker's frame is does not matter


def test_human_sized_targets_stay_within_the_joint_limits(dex):
    kp = allegro_keypoints(_stream(30, amplitude=1.0))
    q_hat = HandRetargeter("dexpilot", scaling=1.6, low_pass_alpha=0.5).retarget_sequence(kp)  # reach too far
    assert ((q_hat >= LIMITS[:, 0]) & (q_hat <= LIMITS[:, 1])).all()
    assert np.isclose(q_hat, LIMITS[:, 1]).any()  # some targets are out of reach: clipped onto a limit


# --- bad input ------------------------------------------------------------------------------------


def test_wrong_shape_and_non_finite_keypoints(dex):
    rt = HandRetargeter("vector")
    kp = allegro_keypoints(HAND_HOME)
    for bad in (kp[:20], kp[:, :2], kp.ravel()):
        with pytest.raises(ValueError, match=r"shape \[21, 3\].*got shape"):
            rt.retarget(bad)
    with pytest.raises(ValueError, match=r"\[21, 3\].*use retarget_sequence"):
        rt.retarget(kp[None])
    with pytest.raises(ValueError, match=r"shape \[T, 21, 3\]"):
        rt.retarget_sequence(kp)
    with pytest.raises(ValueError, match=r"shape \[21, 3\] \(21 hand points in metres\): could not convert"):
        rt.retarget([["wrist"] * 3] * 21)
    nan = kp.copy()
    nan[8, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN or inf at point \[\[8\]\]"):
        rt.retarget(nan)
    stream = np.repeat(kp[None], 4, axis=0)
    stream[2, 4, 0] = np.inf
    with pytest.raises(ValueError, match=r"NaN or inf at \[frame, point\] \[\[2, 4\]\]"):
        rt.retarget_sequence(stream)
    with pytest.raises(ValueError, match="unknown retargeting method 'position'"):
        HandRetargeter("position")
    with pytest.raises(ValueError, match="scaling=0"):
        HandRetargeter(scaling=0)


def test_missing_extra_is_one_clear_error(monkeypatch):
    for name in [m for m in sys.modules if m.split(".")[0] == "dex_retargeting"] + ["dex_retargeting"]:
        monkeypatch.setitem(sys.modules, name, None)  # as if not installed: importing raises ImportError
    with pytest.raises(UserError, match=r"\[retarget\] extra.*pip install -e '\.\[retarget\]' -c constraints\.txt"):
        HandRetargeter("vector")
