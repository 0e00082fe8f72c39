"""Scripted experts: damped-least-squares IK on MuJoCo's Jacobian, acting through the 5 Hz
delta-joint interface under the per-step cap (they never touch the simulator state).

An expert reads privileged state (object poses) from the env it was given, so it works on a
single ``TaskEnv`` / gymnasium env / :class:`tasks.sim.ArmTask`, not on a batched ``ParallelEnv``.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

__all__ = ["IKExpert", "FingerIKExpert", "dls_step", "nearest_yaw", "PickExpert", "PushExpert",
           "PICK_PRIVILEGED", "pick_privileged", "PUSH_PRIVILEGED", "push_privileged", "TCP_NAMES"]

#: the TCP's world position: every arm task's privileged state ends with it (the experts read it)
TCP_NAMES = ("tcp_x", "tcp_y", "tcp_z")


def dls_step(jac: np.ndarray, err: np.ndarray, damping: float) -> np.ndarray:
    """Damped least squares: ``J^T (J J^T + damping^2 I)^-1 err`` for ``jac`` [m, n], ``err`` [m] -> [n]."""
    jjt = jac @ jac.T  # [m, m]
    return jac.T @ np.linalg.solve(jjt + damping**2 * np.eye(jjt.shape[0]), err)


class _Policy:
    """The torchrl side of every expert: ``policy(td)`` writes :meth:`act`'s action into ``td``."""

    def act(self) -> np.ndarray:
        raise NotImplementedError

    def __call__(self, tensordict):
        """torchrl policy: writes ``"action"`` into ``tensordict`` and returns it."""
        import torch

        tensordict.set("action", torch.as_tensor(self.act(), device=tensordict.device))
        return tensordict


def _core_of(env):
    core = env
    if not hasattr(core, "core"):
        core = getattr(core, "unwrapped", core)  # gymnasium wrappers do not forward attributes
    core = getattr(core, "core", core)  # TaskEnv / TaskGymEnv (and torchrl TransformedEnv, which forwards)
    if not hasattr(core, "data") or not hasattr(core, "target"):
        raise ValueError(f"an expert needs a single task env (TaskEnv, gymnasium env or ArmTask), got {type(env).__name__}")
    return core


class IKExpert(_Policy):
    """Base scripted expert: moves the TCP to :meth:`goal` with the gripper pointing down.

    Subclasses implement ``goal(core) -> (tcp_target [3], gripper_command in [0, 1])``.

    Args:
        env: the env to act on (``TaskEnv``, the gymnasium env or a ``ArmTask`` core).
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

    #: world yaw (rad) of the jaw axis (the tool y axis) to hold, or ``None`` to leave yaw free
    #: (only the tool axis is pointed down). Subclasses set it in :meth:`goal`.
    jaw_yaw: float | None = None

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
        rot = d.site_xmat[site].reshape(3, 3)  # columns: tool x, y (jaw axis), z (tool axis)
        z_des = np.array([0.0, 0.0, -1.0])
        if self.jaw_yaw is None:  # tool z down only: [3] axis * sin(angle)
            rot_err = np.cross(rot[:, 2], z_des)
        else:  # full orientation: tool z down, jaw axis at jaw_yaw
            y_des = np.array([math.cos(self.jaw_yaw), math.sin(self.jaw_yaw), 0.0])
            x_des = np.cross(y_des, z_des)
            rot_err = 0.5 * (np.cross(rot[:, 0], x_des) + np.cross(rot[:, 1], y_des) + np.cross(rot[:, 2], z_des))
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


class FingerIKExpert(_Policy):
    """Base scripted expert of the hand: per-finger DLS IK on MuJoCo's Jacobian.

    Moves one fingertip (:attr:`finger`) toward :meth:`goal` through its 4 joints (position rows
    only: a fingertip has no orientation to hold), each step at most the per-step cap with the
    direction kept; the other fingers hold the targets of :meth:`hold` (default: the reset pose).

    Subclasses set :attr:`finger` and implement ``goal(core) -> tip_target [3]``; a subclass may
    override :meth:`act` to move several fingers (:meth:`finger_step`).

    Args:
        env: the env to act on (``TaskEnv``, the gymnasium env or a ``HandTask`` core).
        damping: DLS damping (m).

    Example:
        >>> from tasks import make_env, expert
        >>> env = make_env("allegro_reach", image_size=32, seed=0)
        >>> td = env.rollout(env.max_steps, policy=expert("allegro_reach")(env))
        >>> bool(td["next", "success"].any())
        True
    """

    finger: str = "ff"

    def __init__(self, env, *, damping: float = 0.01):
        self.core = _core_of(env)
        self.damping = damping
        self._jacp = np.zeros((3, self.core.model.nv))

    def goal(self, core) -> np.ndarray:
        raise NotImplementedError

    def finger_step(self, core, finger: str, goal: np.ndarray) -> np.ndarray:
        """Joint deltas ``[4]`` moving ``finger``'s tip toward ``goal`` [3] (capped, direction kept)."""
        m, d = core.model, core.data
        mujoco.mj_jacSite(m, d, self._jacp, None, core.tip_sites[finger])
        dofs = core.finger_dofs(finger)
        dq = dls_step(self._jacp[:, dofs], goal - core.tip_pos(finger), self.damping)  # [4]
        cap = core.safety.cap[0]
        return dq * min(1.0, cap / max(np.abs(dq).max(), 1e-12))

    def act(self) -> np.ndarray:
        """The next delta action ``[16]`` (float32)."""
        core = self.core
        q = core.joint_state().astype(np.float64)
        want = core.target.copy()
        i = ("ff", "mf", "rf", "th").index(self.finger)
        want[4 * i:4 * i + 4] = q[4 * i:4 * i + 4] + self.finger_step(core, self.finger, self.goal(core))
        cap = core.safety.cap
        return np.clip(want - core.target, -cap, cap).astype(np.float32)


# ---- shared primitives for the manipulation tasks ------------------------------------------------

def nearest_yaw(current: float, yaw: float, period: float) -> float:
    """The angle ``yaw + k * period`` (k integer) closest to ``current`` (rad).

    A parallel jaw is symmetric under a half turn, a cube under a quarter turn: with ``period``
    the expert never turns the wrist further than half a period.

    Example:
        >>> round(nearest_yaw(0.0, 3.0, math.pi), 3)
        -0.142
    """
    return yaw + period * round((current - yaw) / period)


def _jaw_yaw_of(core) -> float:
    jaw = core.data.site_xmat[core.tcp_site].reshape(3, 3)[:, 1]  # tool y: the fingers' closing axis
    return math.atan2(jaw[1], jaw[0])


class _PhaseExpert(IKExpert):
    """An :class:`IKExpert` with a per-episode phase machine (restarted whenever the env resets)."""

    def __init__(self, env, **kwargs):
        super().__init__(env, **kwargs)
        self._episode_step = -1
        self._restart()

    def _restart(self) -> None:
        self.phase, self.phase_steps = self.first_phase, 0

    def _enter(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def _tick(self, core) -> None:
        if core.steps == 0 or core.steps < self._episode_step:  # a new episode began
            self._restart()
        self._episode_step = core.steps
        self.phase_steps += 1

    def _track_yaw(self, core, yaw: float | None, period: float) -> float:
        """Set :attr:`jaw_yaw` to the nearest equivalent of ``yaw``; returns the remaining error (rad)."""
        if yaw is None:
            self.jaw_yaw = None
            return 0.0
        current = _jaw_yaw_of(core)
        self.jaw_yaw = nearest_yaw(current, yaw, period)
        return abs(self.jaw_yaw - current)


class PickExpert(_PhaseExpert):
    """Scripted grasp: approach above the object, descend, close the gripper, lift; retry on a slip.

    The task core provides ``grasp_pose() -> (tcp_pos [3], jaw_yaw or None, period)`` (where the
    TCP goes to grasp, the jaw-axis yaw that grasps it and that yaw's symmetry period, e.g. pi/2
    for a cube, ``None`` for a sphere) and ``object_z() -> float`` (the grasped object's height).

    Phases: ``approach`` (TCP ``hover`` m above the grasp point, gripper open, jaw turning to the
    grasp yaw) -> ``descend`` (to the grasp point, once within 1 cm horizontally and 0.1 rad in
    yaw) -> ``close`` (gripper closing for ``close_steps`` steps, TCP held) -> ``lift`` (TCP
    ``lift`` m straight up). If the object does not follow the lift, the gripper opens and the
    approach restarts (``release``).

    Args:
        env: the env to act on (``TaskEnv``, the gymnasium env or a ``ArmTask`` core).
        hover: approach height above the grasp point (m).
        lift: lift height (m).
        close_steps: control steps spent closing the gripper.
        **kwargs: :class:`IKExpert` options.

    Example:
        >>> from tasks import make_env, expert
        >>> env = make_env("pick_cube", image_size=32, seed=0)
        >>> td = env.rollout(env.max_steps, policy=expert("pick_cube")(env))
        >>> bool(td["next", "success"].any())
        True
    """

    first_phase = "approach"

    def __init__(self, env, *, hover: float = 0.10, lift: float = 0.15, close_steps: int = 4, **kwargs):
        self.hover, self.lift, self.close_steps = hover, lift, close_steps
        self._hold = np.zeros(3)
        self._hold_yaw: float | None = None
        self._obj_z0 = 0.0
        super().__init__(env, **kwargs)

    def goal(self, core) -> tuple[np.ndarray, float]:
        self._tick(core)
        pos, yaw, period = core.grasp_pose()
        tcp = core.tcp_pos()
        horiz = float(np.linalg.norm(pos[:2] - tcp[:2]))
        if self.phase == "approach":
            yaw_err = self._track_yaw(core, yaw, period)
            if horiz < 0.01 and yaw_err < 0.1 and self.phase_steps > 1:
                self._enter("descend")
            else:
                return pos + np.array([0.0, 0.0, self.hover]), 0.0
        if self.phase == "descend":
            self._track_yaw(core, yaw, period)
            if horiz > 0.025:  # the object moved away: line up again
                self._enter("approach")
                return pos + np.array([0.0, 0.0, self.hover]), 0.0
            if np.linalg.norm(pos - tcp) < 0.008 or self.phase_steps > 10:
                self._enter("close")
                self._hold, self._hold_yaw = pos.copy(), self.jaw_yaw
            else:
                return pos, 0.0
        if self.phase == "close":
            self.jaw_yaw = self._hold_yaw
            if self.phase_steps > self.close_steps:
                self._enter("lift")
                self._obj_z0, self._tcp_z0 = core.object_z(), tcp[2]
            else:
                return self._hold, 1.0
        if self.phase == "lift":
            self.jaw_yaw = self._hold_yaw
            rose = tcp[2] - self._tcp_z0
            if rose > 0.03 and core.object_z() - self._obj_z0 < 0.5 * rose:  # slipped out
                self._enter("release")
            else:
                return self._hold + np.array([0.0, 0.0, self.lift]), 1.0
        # release: open and rise, then approach again
        if self.phase_steps > 3:
            self._enter("approach")
        return np.array([tcp[0], tcp[1], pos[2] + self.hover]), 0.0


#: what :class:`PickExpert` reads, as the ``oracle_state`` contender's input (``privileged_state``
#: of every pick task): the grasp point, the grasp yaw's error against the jaw's (as an angle on
#: the yaw's symmetry period, so it is continuous), the object's height, the TCP
PICK_PRIVILEGED = ("grasp_x", "grasp_y", "grasp_z", "yaw_err_sin", "yaw_err_cos", "object_z", *TCP_NAMES)


def _yaw_error(core, yaw: float | None, period: float) -> tuple[float, float]:
    """``(sin, cos)`` of the jaw's yaw error to ``yaw`` on its symmetry ``period`` (``(0, 1)``: no yaw to hold)."""
    if yaw is None:
        return 0.0, 1.0
    current = _jaw_yaw_of(core)
    err = 2 * math.pi * (nearest_yaw(current, yaw, period) - current) / period
    return math.sin(err), math.cos(err)


def pick_privileged(core) -> np.ndarray:
    """:data:`PICK_PRIVILEGED` of a pick task's core, float32 ``[9]``."""
    pos, yaw, period = core.grasp_pose()
    return np.array([*pos, *_yaw_error(core, yaw, period), core.object_z(), *core.tcp_pos()], dtype=np.float32)


class PushExpert(_PhaseExpert):
    """Scripted push with the closed gripper as the pusher, steering the object to a target.

    The task core provides ``push_state() -> (object_xy [2], target_xy [2], back, push_z)``:
    ``back`` is the distance (m) from the object's centre to its face opposite the push direction,
    ``push_z`` the TCP height while pushing.

    Phases: ``align`` (closed gripper ``clearance`` m above a point 2 cm behind the object on the
    target line, jaw axis across the push direction) -> ``lower`` (to ``push_z``) -> ``push``
    (the TCP goal stays on the line through the object and the target, ``lead`` m beyond the
    object's back face, recomputed every step so the push steers) -> ``retreat`` (up again) when
    the pusher drifts more than 2 cm off that line, then ``align``.

    Args:
        env: the env to act on.
        lead: how far (m) the TCP goal leads the contact point per step while pushing.
        clearance: height (m) above ``push_z`` for the moves around the object.
        pusher: half-width (m) of the closed fingers along the push direction.
        **kwargs: :class:`IKExpert` options.

    Example:
        >>> from tasks import make_env, expert
        >>> env = make_env("push_cube", image_size=32, seed=0)
        >>> td = env.rollout(env.max_steps, policy=expert("push_cube")(env))
        >>> bool(td["next", "success"].any())
        True
    """

    first_phase = "align"

    def __init__(self, env, *, lead: float = 0.03, clearance: float = 0.07, pusher: float = 0.011, **kwargs):
        self.lead, self.clearance, self.pusher = lead, clearance, pusher
        super().__init__(env, **kwargs)

    def goal(self, core) -> tuple[np.ndarray, float]:
        self._tick(core)
        obj, tgt, back, push_z = core.push_state()
        tcp = core.tcp_pos()
        line = tgt - obj
        dist = float(np.linalg.norm(line))
        u = line / max(dist, 1e-9)  # [2] push direction
        rel = tcp[:2] - obj
        lateral, along = float(u[0] * rel[1] - u[1] * rel[0]), float(u @ rel)
        contact = obj - u * (back + self.pusher)  # [2] TCP position touching the back face
        pre = contact - 0.02 * u
        self._track_yaw(core, math.atan2(u[1], u[0]) + math.pi / 2, math.pi)
        high, low = push_z + self.clearance, push_z
        if self.phase == "align":
            if np.linalg.norm(tcp[:2] - pre) < 0.012 and self.phase_steps > 1:
                self._enter("lower")
            else:
                return np.array([pre[0], pre[1], high]), 1.0
        if self.phase == "lower":
            if np.linalg.norm(tcp[:2] - pre) > 0.03:
                self._enter("align")
                return np.array([pre[0], pre[1], high]), 1.0
            if tcp[2] - low < 0.01:
                self._enter("push")
            else:
                return np.array([pre[0], pre[1], low]), 1.0
        if self.phase == "push":
            if abs(lateral) > 0.02 or along > -back:
                self._enter("retreat")
            else:
                goal = contact + u * min(self.lead, dist)
                return np.array([goal[0], goal[1], low]), 1.0
        if tcp[2] > high - 0.015 or self.phase_steps > 4:  # retreat
            self._enter("align")
        return np.array([tcp[0] - 0.02 * u[0], tcp[1] - 0.02 * u[1], high]), 1.0


#: what :class:`PushExpert` reads (``privileged_state`` of a push task): the object and the target,
#: the object's yaw against the push line (on a cube's quarter-turn period), the back-face distance,
#: the TCP
PUSH_PRIVILEGED = ("object_x", "object_y", "target_x", "target_y", "face_sin", "face_cos", "back", *TCP_NAMES)


def push_privileged(core) -> np.ndarray:
    """:data:`PUSH_PRIVILEGED` of a push task's core, float32 ``[10]``."""
    obj, tgt, back, _ = core.push_state()
    face = 4.0 * (math.atan2(tgt[1] - obj[1], tgt[0] - obj[0]) - core.object_yaw())
    return np.array([*obj, *tgt, math.sin(face), math.cos(face), back, *core.tcp_pos()], dtype=np.float32)
