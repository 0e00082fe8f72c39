"""Scripted experts: damped-least-squares IK on MuJoCo's Jacobian, acting through the 5 Hz
delta-joint interface under the per-step cap (they never touch the simulator state).

An expert reads privileged state (object poses) from the env it was given, so it works on a
single ``TaskEnv`` / gymnasium env / :class:`tasks.base.Task`, not on a batched ``ParallelEnv``.
"""

from __future__ import annotations

import mujoco
import numpy as np

__all__ = ["IKExpert", "dls_step"]


def dls_step(jac: np.ndarray, err: np.ndarray, damping: float) -> np.ndarray:
    """Damped least squares: ``J^T (J J^T + damping^2 I)^-1 err`` for ``jac`` [m, n], ``err`` [m] -> [n]."""
    jjt = jac @ jac.T  # [m, m]
    return jac.T @ np.linalg.solve(jjt + damping**2 * np.eye(jjt.shape[0]), err)


def _core_of(env):
    core = env
    if not hasattr(core, "core"):
        core = getattr(core, "unwrapped", core)  # gymnasium wrappers do not forward attributes
    core = getattr(core, "core", core)  # TaskEnv / TaskGymEnv (and torchrl TransformedEnv, which forwards)
    if not hasattr(core, "data") or not hasattr(core, "target"):
        raise ValueError(f"an expert needs a single task env (TaskEnv, gymnasium env or Task), got {type(env).__name__}")
    return core


class IKExpert:
    """Base scripted expert: moves the TCP to :meth:`goal` with the gripper pointing down.

    Subclasses implement ``goal(core) -> (tcp_target [3], gripper_command in [0, 1])``.

    Args:
        env: the env to act on (``TaskEnv``, the gymnasium env or a ``Task`` core).
        damping: DLS damping (m, rad).
        orientation_weight: weight of the tool-axis alignment rows relative to position.
        posture_gain: null-space pull toward the task's centre pose (keeps the redundant DoF tame).

    Example:
        >>> from tasks import make_env, expert
        >>> env = make_env("reach_block", seed=0)
        >>> td = env.rollout(50, policy=expert("reach_block")(env))
        >>> bool(td["next", "success"].any())
        True
    """

    def __init__(self, env, *, damping: float = 0.05, orientation_weight: float = 0.3, posture_gain: float = 0.2):
        self.core = _core_of(env)
        self.damping = damping
        self.orientation_weight = orientation_weight
        self.posture_gain = posture_gain
        m = self.core.model
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))

    def goal(self, core) -> tuple[np.ndarray, float]:
        raise NotImplementedError

    def act(self) -> np.ndarray:
        """The next delta action ``[8]`` float32 (7 joint deltas in rad, gripper delta last)."""
        core = self.core
        m, d = core.model, core.data
        target_pos, grip = self.goal(core)
        site = core.tcp_site
        pos_err = target_pos - d.site_xpos[site]  # [3]
        tool_z = d.site_xmat[site].reshape(3, 3)[:, 2]
        rot_err = np.cross(tool_z, np.array([0.0, 0.0, -1.0]))  # [3] axis * sin(angle)
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, site)
        w = self.orientation_weight
        jac = np.vstack([self._jacp[:, core.arm_dofs], w * self._jacr[:, core.arm_dofs]])  # [6, 7]
        err = np.concatenate([pos_err, w * rot_err])  # [6]
        q = d.qpos[core.arm_qpos]
        dq = dls_step(jac, err, self.damping)  # [7]
        null = np.eye(7) - np.linalg.pinv(jac) @ jac  # [7, 7]
        dq = dq + null @ (self.posture_gain * (core.centre_pose() - q))
        cap = core.safety.max_delta
        dq *= min(1.0, cap / max(np.abs(dq).max(), 1e-12))  # scale uniformly: keep the direction
        joint_delta = np.clip(q + dq - core.target[:7], -cap, cap)
        gcap = core.safety.gripper_max_delta
        grip_delta = np.clip(grip - core.target[7], -gcap, gcap)
        return np.append(joint_delta, grip_delta).astype(np.float32)

    def __call__(self, tensordict):
        """torchrl policy: writes ``"action"`` into ``tensordict`` and returns it."""
        import torch

        tensordict.set("action", torch.as_tensor(self.act(), device=tensordict.device))
        return tensordict
