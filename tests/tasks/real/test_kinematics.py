"""ArmKinematics: FK against the simulated arm, IK round trips, the joint-table clip."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import tasks
from tasks.real.kinematics import ArmKinematics
from tasks.robots import HOME
from tasks.safety import joint_table


@pytest.fixture(scope="module")
def kin():
    return ArmKinematics()


def _rot_of(quat):
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def test_fk_equals_the_simulated_tcp_site(kin):
    core = tasks.make_sim("reach_block", image_size=32)
    core.reset()
    m, d = core.model, core.data
    base = d.body("link_base")
    rng = np.random.default_rng(0)
    for q in [HOME, np.zeros(7), *(HOME + rng.uniform(-0.8, 0.8, size=(10, 7)))]:
        d.qpos[core.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        pos, quat = kin.fk(q)
        want_pos = base.xmat.reshape(3, 3).T @ (d.site_xpos[core.tcp_site] - base.xpos)  # the base frame
        assert np.abs(pos - want_pos).max() < 1e-9
        want_rot = base.xmat.reshape(3, 3).T @ d.site_xmat[core.tcp_site].reshape(3, 3)
        assert np.abs(_rot_of(quat) - want_rot).max() < 1e-9
        assert np.allclose(kin.tcp_mm(q), want_pos * 1000.0)
    core.close()
    # the base sits 12 cm above the world on the project's pedestal: the real controller's frame starts there
    assert np.allclose(base.xpos, [0.0, 0.0, 0.12])


def test_ik_round_trip_reaches_pose_and_stays_in_the_table(kin):
    rng = np.random.default_rng(1)
    limits = joint_table("X4")
    for _ in range(20):
        q = HOME + rng.uniform(-0.6, 0.6, size=7)
        pos, quat = kin.fk(q)
        sol = kin.ik(pos, quat, q + rng.uniform(-0.3, 0.3, size=7))
        got_pos, got_quat = kin.fk(sol)
        assert np.abs(got_pos - pos).max() < 2e-4
        assert abs(abs(float(np.dot(got_quat, quat))) - 1.0) < 1e-5  # same rotation
        assert kin.last_residual[0] < 1e-4 and kin.last_residual[1] < 1e-3
        assert np.all(sol >= limits[:, 0]) and np.all(sol <= limits[:, 1])


def test_ik_position_only_and_jacobian_match_finite_differences(kin):
    target = kin.fk(HOME)[0] + np.array([0.05, -0.03, -0.04])
    sol = kin.ik(target, None, HOME)
    assert np.abs(kin.fk(sol)[0] - target).max() < 2e-4
    jac, eps = kin.jacobian(HOME), 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        fd = (kin.fk(HOME + dq)[0] - kin.fk(HOME - dq)[0]) / (2 * eps)
        assert np.allclose(jac[:3, j], fd, atol=1e-6)


def test_ik_of_an_unreachable_target_returns_a_clipped_best_effort():
    kin = ArmKinematics(table="X4_1305", margin=0.05)
    sol = kin.ik([2.0, 0.0, 0.3], None, HOME)  # 2 m away: out of reach
    assert np.all(sol >= kin.lower) and np.all(sol <= kin.upper)
    assert kin.last_residual[0] > 0.5
    assert np.allclose(kin.upper[1], joint_table("X4_1305")[1, 1] - 0.05)


@pytest.mark.parametrize("bad", [np.zeros(6), [0, 0, 0, np.nan, 0, 0, 0]])
def test_fk_refuses_bad_joints(kin, bad):
    with pytest.raises(ValueError, match="7 finite numbers"):
        kin.fk(bad)
