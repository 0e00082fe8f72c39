"""Forward and inverse kinematics of the xArm7's TCP on the project's own MJCF (``tasks/robots/xarm7.xml``).

The same model the simulated tasks run on, so a workspace box or an end-effector target means the
same thing in simulation and on the robot. Poses are in the **robot base frame** (the ``link_base``
body: the xArm controller's base frame, z up, x forward), positions in metres, quaternions
``(w, x, y, z)``. The TCP is the ``tcp`` site, 0.172 m from the gripper base (the xArm Gripper's
TCP offset).

Example:
    >>> from tasks.robots import HOME
    >>> kin = ArmKinematics()
    >>> pos, quat = kin.fk(HOME)
    >>> q = kin.ik(pos, quat, HOME + 0.1)
    >>> bool(np.abs(kin.fk(q)[0] - pos).max() < 1e-3)
    True
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np

from tasks.robots import HOME, ROBOTS_DIR
from tasks.safety import joint_table
from tasks.sim.core import ARM_JOINTS

__all__ = ["ArmKinematics"]


def _quat_of(mat: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[4]`` (w >= 0) of a rotation matrix ``[3, 3]``."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(mat).reshape(9))
    return quat if quat[0] >= 0 else -quat


class ArmKinematics:
    """TCP forward kinematics and damped-least-squares IK of the xArm7 through MuJoCo.

    Args:
        table: joint table the IK result is clipped to (``"X4"`` or ``"X4_1305"``, :func:`tasks.safety.joint_table`).
        margin: rad kept from each limit of that table.

    Attributes:
        model, data: the arm's own ``MjModel`` / ``MjData`` (not a task scene).
        lower, upper: float64 ``[7]`` bounds of :meth:`ik`'s result.
        last_residual: ``(position m, rotation rad)`` error of the last :meth:`ik` call.

    Example:
        >>> kin = ArmKinematics()
        >>> kin.tcp_mm(np.zeros(7)).round(1).tolist()
        [206.0, 0.0, -51.5]
    """

    def __init__(self, *, table: str = "X4", margin: float = 0.0):
        self.model = mujoco.MjModel.from_xml_path(str(ROBOTS_DIR / "xarm7.xml"))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self._dofs = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self._site = m.site("tcp").id
        limits = joint_table(table)
        self.lower, self.upper = limits[:, 0] + margin, limits[:, 1] - margin
        self.last_residual = (float("nan"), float("nan"))
        self._jacp, self._jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        self._lock = threading.Lock()  # one MjData: FK from the control loop and a teleop thread must not interleave
        mujoco.mj_kinematics(m, self.data)
        base = m.body("link_base").id
        self._base_pos = self.data.xpos[base].copy()  # [3] world
        self._base_rot = self.data.xmat[base].reshape(3, 3).copy()  # [3, 3] world <- base

    def _pose(self, q7) -> tuple[np.ndarray, np.ndarray]:
        """Set the joints and return the TCP (position [3], rotation [3, 3]) in the base frame (lock held)."""
        q7 = np.asarray(q7, dtype=np.float64).reshape(-1)
        if q7.shape != (7,) or not np.isfinite(q7).all():
            raise ValueError(f"joint positions must be 7 finite numbers (rad), got {q7.tolist()}")
        self.data.qpos[self._qadr] = q7
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)  # cdof, which mj_jacSite reads
        rot_t = self._base_rot.T
        pos = rot_t @ (self.data.site_xpos[self._site] - self._base_pos)
        return pos, rot_t @ self.data.site_xmat[self._site].reshape(3, 3)

    def fk(self, q7) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose at joint positions ``q7`` [7] (rad): ``(position float64 [3] m, quaternion wxyz float64 [4])``."""
        with self._lock:
            pos, rot = self._pose(q7)
        return pos, _quat_of(rot)

    def tcp_mm(self, q7) -> np.ndarray:
        """TCP position float64 ``[3]`` in mm in the base frame (the unit of the controller's TCP boundary)."""
        with self._lock:
            pos, _ = self._pose(q7)
        return pos * 1000.0

    def jacobian(self, q7) -> np.ndarray:
        """TCP Jacobian float64 ``[6, 7]`` in the base frame (rows: linear m/rad, then angular rad/rad)."""
        with self._lock:
            self._pose(q7)
            mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self._site)
            rot_t = self._base_rot.T
            return np.vstack([rot_t @ self._jacp[:, self._dofs], rot_t @ self._jacr[:, self._dofs]])

    def ik(self, pos_m, quat_wxyz=None, q_init7=None, *, iters: int = 100, tol: float = 1e-4,
           damping: float = 0.01, max_step: float = 0.2) -> np.ndarray:
        """Joint positions ``[7]`` (rad) that put the TCP at ``pos_m`` (and orientation ``quat_wxyz``).

        Damped least squares on MuJoCo's site Jacobian, each iteration clipped to the joint table
        (``lower``/``upper``) and to ``max_step`` rad per joint; stops when the position error is
        below ``tol`` m and the rotation error below ``10 * tol`` rad. The best iterate is returned
        even when it did not converge (an unreachable target); :attr:`last_residual` says how far off.

        Args:
            pos_m: float ``[3]`` TCP position in the base frame (m).
            quat_wxyz: float ``[4]`` TCP orientation in the base frame, or ``None`` for position only.
            q_init7: float ``[7]`` start (the current joints); ``None``: the home pose.
            iters, tol, damping, max_step: iteration budget, tolerance (m), DLS damping, per-iteration cap (rad).

        Returns:
            float64 ``[7]``.
        """
        target = np.asarray(pos_m, dtype=np.float64).reshape(3)
        q = np.clip(np.asarray(HOME if q_init7 is None else q_init7, dtype=np.float64).reshape(7), self.lower, self.upper)
        want = None if quat_wxyz is None else np.asarray(quat_wxyz, dtype=np.float64).reshape(4)
        if want is not None:
            want = want / np.linalg.norm(want)
        best, best_err = q.copy(), (np.inf, np.inf)
        rot_err = np.zeros(3)
        with self._lock:
            for _ in range(max(int(iters), 1)):
                pos, rot = self._pose(q)
                pos_err = target - pos
                if want is not None:
                    mujoco.mju_subQuat(rot_err, want, _quat_of(rot))  # in the TCP frame
                    err = np.concatenate([pos_err, rot @ rot_err])  # [6] base frame
                else:
                    err = pos_err
                err_now = (float(np.linalg.norm(pos_err)), float(np.linalg.norm(err[3:])) if want is not None else 0.0)
                if sum(err_now) < sum(best_err):
                    best, best_err = q.copy(), err_now
                if err_now[0] < tol and err_now[1] < 10 * tol:
                    break
                mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self._site)
                rot_t = self._base_rot.T
                jac = rot_t @ self._jacp[:, self._dofs]
                if want is not None:
                    jac = np.vstack([jac, rot_t @ self._jacr[:, self._dofs]])  # [6, 7]
                jjt = jac @ jac.T
                dq = jac.T @ np.linalg.solve(jjt + damping**2 * np.eye(jjt.shape[0]), err)
                q = np.clip(q + np.clip(dq, -max_step, max_step), self.lower, self.upper)
        self.last_residual = best_err
        return best
