"""The real xArm7 + RealSense wrist camera as a task core: :class:`XArmReal` has the
:class:`tasks.envs.torchrl_env.TaskEnv` core surface, so ``make_xarm_env`` gives the keys, specs and
action semantics of the simulated arm (state float32 [8] = 7 joints rad + gripper 0 open .. 1
closed; action float32 [8] = delta joint targets + gripper delta): a policy trained in
``recipes.compare`` runs unchanged. Mode 6, joint online trajectory planning (``set_servo_angle(wait=False)``,
radians, under ``joint_speed`` / ``joint_acc``; firmware >= 1.11.0), one target every 5 Hz period
(:class:`tasks.real.loop.RateLoop`); every command leaves through
:meth:`tasks.real.xarm_link.XArmLink.send`. The guards (``core.guards`` / ``info["guards"]`` name
those of a step, ``core.safety.counts`` counts them): joint table from the serial (a bad serial or a
disagreeing ``joint_table=`` is a ``ValueError`` before anything moves); per-step cap and limit clip
(:class:`tasks.safety.SafetyLayer`); NaN / shape -> hold + flag; a ramp from the measured pose at
enable / reset; the workspace box via FK plus the controller's reduced mode; a step that comes
later than ``stall_periods`` (``stall``), a stale or repeated frame -> hold, not the action; a
watchdog thread holds when no step comes; servo commands only in mode 6, state 0-2
(``not_ready``); a controller error, a nonzero API code, a lost connection (``sdk_error <code>``,
``disconnected``) end the episode, no motion until ``reset()`` / ``enable()``; ``stop()`` and a controller
error latch: ``reset()`` refuses, naming it, until an explicit ``enable()``.

Example:
    >>> env = make_xarm_env("reach_block", dry_run=True, image_size=64, camera_warmup_s=0)
    >>> env.rollout(3)["next", "observation", "state"].shape
    torch.Size([3, 8])
    >>> env.close()
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from mvp_tr.core.errors import UserError
from mvp_tr.core.keys import RANDOM_VARIATION, variation_id
from tasks.real.base import Robot
from tasks.real.camera import RealSenseCamera, camera_dict, camera_errors, read_cameras
from tasks.real.kinematics import ArmKinematics
from tasks.real.loop import REAL_TIME, RateLoop, Watchdog
from tasks.real.xarm_link import XArmLink
from tasks.real.xarm_safety import MOTION_MODE, GuardLog, Workspace, connect_xarm, xarm7_table
from tasks.robots import HOME
from tasks.safety import JOINT_TABLES, SafetyLayer
from tasks.sim.config import ViewConfig
from tasks.sim.core import Variations

__all__ = ["XArmConfig", "XArmReal", "make_xarm_env"]

log = logging.getLogger(__name__)


@dataclass
class XArmConfig(ViewConfig):
    """Settings of the real xArm7 env (``make_xarm_env(..., **cfg)``): :class:`ViewConfig`'s cameras /
    image_size / max_steps, and

    Args:
        ip: the controller's address.
        control_dt: control period, s (0.2 = 5 Hz, the paper's rate).
        max_delta, gripper_max_delta, joint_margin: the safety layer's per-step caps and limit margin.
        joint_table: ``None`` (from the serial) or ``"X4"`` / ``"X4_1305"`` (must agree with the serial).
        workspace_mm: TCP box ``(x_min, x_max, y_min, y_max, z_min, z_max)`` in the base frame; the
            default fits the project's scene (the base on a 12 cm pedestal: the table is z = -120 mm).
            **Measure your own cell.**
        controller_margin_mm: the controller's reduced-mode boundary is the box grown by this much.
        ramp_steps, ramp_max_delta: a reset ramps to the home pose over at least ``ramp_steps`` steps
            of at most ``ramp_max_delta`` rad per joint.
        stall_periods, frame_max_age_periods: watchdog limits in control periods.
        watchdog: run the hold-when-no-step thread.
        reduced_max_joint_speed: rad/s, the controller's reduced-mode joint speed.
        collision_sensitivity: 0..5 (``set_collision_sensitivity``).
        gripper, gripper_open_pulse, gripper_closed_pulse: the xArm Gripper and its pulse range.
        home: the reset pose [7] (rad); ``None``: ``tasks.robots.HOME``, where simulated episodes start.
        camera_serial, camera_fps, camera_timeout_s, camera_warmup_s: the RealSense the env opens itself.
        fake_camera: a fake RealSense instead (with ``dry_run=False``: the real SDK against the fake controller,
            ``python -m tasks.real.fakes.xarm_controller``, with no camera on the machine).
        enable_timeout_s: how long enabling waits for the controller to report mode and state.
        payload_kg, payload_com_mm: the gripper's payload that enabling sets with ``set_tcp_load`` (with
            ``gripper``): 0.82 kg, centre of mass (0, 0, 48) mm in the flange frame (UFACTORY's xArm Gripper
            figures; a different tool needs its own).
        readback_timeout_s: how long a controller setting may take to show in its report (5 Hz) when read back.
        estop_connection: an env that connects the arm itself opens a second connection for ``stop()`` (the
            SDK's one command lock makes an e-stop on the main connection wait for a stalled call).
        joint_speed, joint_acc: every target's joint speed (rad/s, at most ``reduced_max_joint_speed``; None: 1 rad/s or
            that speed if lower) and
            acceleration (rad/s^2, at most the SDK's 20) limits in mode 6: the controller plans each 5 Hz target
            under them, to stop at the latest one (so the arm never passes a target the guards checked). With the
            defaults a stream of full ``max_delta`` steps (0.5 rad/s) runs at 0.375-0.625 rad/s and ends each period
            within 0.03 rad of its target; 10 rad/s^2 would stop at every target and restart (0-1 rad/s).
        settle_timeout_s: how long a reset waits after its ramp for the arm to come to rest at the home pose
            (within 5 mrad; then it goes on with a warning).
    """

    ip: str = "192.168.1.185"
    control_dt: float = 0.2
    max_delta: float = 0.1
    gripper_max_delta: float = 0.25
    joint_margin: float = 0.05
    joint_table: str | None = None
    workspace_mm: tuple = (150.0, 700.0, -400.0, 400.0, -110.0, 600.0)
    controller_margin_mm: float = 20.0
    ramp_steps: int = 5
    ramp_max_delta: float = 0.05
    stall_periods: float = 2.0
    frame_max_age_periods: float = 2.0
    watchdog: bool = True
    reduced_max_joint_speed: float = 1.0
    collision_sensitivity: int = 3
    gripper: bool = True
    gripper_open_pulse: int = 850
    gripper_closed_pulse: int = 0
    home: tuple | None = None
    camera_serial: str | None = None
    fake_camera: bool = False
    camera_fps: int = 30
    camera_timeout_s: float = 1.0
    camera_warmup_s: float = 1.0
    enable_timeout_s: float = 2.0
    payload_kg: float = 0.82
    payload_com_mm: tuple = (0.0, 0.0, 48.0)
    readback_timeout_s: float = 1.0
    estop_connection: bool = True
    joint_speed: float | None = None
    joint_acc: float = 2.5
    settle_timeout_s: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        self.workspace_mm = tuple(float(v) for v in self.workspace_mm)
        self.payload_com_mm = tuple(float(v) for v in self.payload_com_mm)
        if self.joint_speed is None:
            self.joint_speed = min(1.0, float(self.reduced_max_joint_speed))
        checks = [
            (isinstance(self.ip, str) and self.ip != "" and 0.0 < self.control_dt <= 10.0,
             f"ip={self.ip!r} must be the controller's address, control_dt={self.control_dt} s in (0, 10]"),
            (self.joint_table is None or self.joint_table in JOINT_TABLES,
             f"joint_table={self.joint_table!r}: use None (from the serial) or one of {sorted(JOINT_TABLES)}"),
            (isinstance(self.ramp_steps, int) and self.ramp_steps >= 1, f"ramp_steps={self.ramp_steps!r} must be an int >= 1"),
            (0.0 < self.ramp_max_delta <= self.max_delta, f"ramp_max_delta={self.ramp_max_delta} must be in (0, max_delta]"),
            (self.stall_periods >= 1.0 and self.frame_max_age_periods > 0.0,
             f"stall_periods={self.stall_periods} must be >= 1, frame_max_age_periods={self.frame_max_age_periods} > 0"),
            (0.0 < self.reduced_max_joint_speed <= math.pi, f"reduced_max_joint_speed={self.reduced_max_joint_speed} rad/s: (0, pi]"),
            (0.0 < self.joint_speed <= self.reduced_max_joint_speed and 0.0 < self.joint_acc <= 20.0,
             f"joint_speed={self.joint_speed} rad/s must be in (0, reduced_max_joint_speed={self.reduced_max_joint_speed}], "
             f"joint_acc={self.joint_acc} rad/s^2 in (0, 20] (the SDK's limit)"),
            (self.collision_sensitivity in range(6) and self.gripper_open_pulse != self.gripper_closed_pulse,
             f"collision_sensitivity={self.collision_sensitivity!r} must be 0..5, the gripper pulses must differ"),
            (self.home is None or (len(self.home) == 7 and np.isfinite(self.home).all()), f"home={self.home!r}: 7 joints (rad)"),
            (self.controller_margin_mm >= 0 and self.camera_fps > 0 and self.enable_timeout_s > 0 and self.readback_timeout_s > 0,
             "controller_margin_mm, camera_fps, enable_timeout_s and readback_timeout_s must be positive"),
            (self.settle_timeout_s >= 0, f"settle_timeout_s={self.settle_timeout_s} must be >= 0"),
            (0.0 <= self.payload_kg <= 5.0 and len(self.payload_com_mm) == 3 and np.isfinite(self.payload_com_mm).all(),
             f"payload_kg={self.payload_kg} must be in [0, 5] (the xArm7's payload), payload_com_mm={self.payload_com_mm} "
             "three finite mm"),
        ]
        bad = [message for ok, message in checks if not ok]
        if bad:
            raise ValueError(bad[0])


class XArmReal(Variations, Robot):
    """The xArm7 task core (the surface :class:`tasks.envs.torchrl_env.TaskEnv` needs; module docstring).

    Building it connects, reads the serial, configures the controller's reduced mode and starts the
    cameras; nothing moves before :meth:`reset`. Success is not detected (always False): on the
    real robot the operator judges it (``mvp_tr.deploy.policies``).

    Args:
        config: an :class:`XArmConfig`.
        task: the task the policy was trained on (its name and step limit; an xArm7 task), or None.
        api: an ``xarm.wrapper.XArmAPI`` (or :class:`tasks.real.fakes.FakeXArmAPI`); ``None`` connects to ``config.ip``
            (and, with ``config.estop_connection``, a second connection for the e-stop).
        estop_api: the e-stop's own connection to the same controller (``XArmAPI``, or
            ``FakeXArmAPI.second_connection()``); None with a given ``api``: the e-stop goes through ``api``.
        camera: a camera (``.latest() -> Frame``) for the only camera of ``config.cameras``, a dict camera -> camera,
            or ``None`` (a :class:`RealSenseCamera` for a single camera).
        clock: the time the loop, the watchdog, the stall guard and every wait run on (:data:`tasks.real.loop.REAL_TIME`;
            a test passes a :class:`tasks.real.loop.ManualClock` and drives it).

    Attributes:
        serial, table: the arm's serial and joint table; safety: the :class:`SafetyLayer`; link: the
        :class:`XArmLink` every command leaves through; target: the commanded target float64 [8] (None
        before the first enable); guards: the events of the last step; loop: its :class:`RateLoop`;
        kinematics, workspace; last_action: what the last step applied (teaching: the measured change).
    """

    state_dim = 8
    action_dim = 8
    embodiment = "xarm7"

    def __init__(self, config: XArmConfig | None = None, task: str | None = None, *, api=None, camera=None, estop_api=None,
                 clock=REAL_TIME):
        self.config = cfg = config or XArmConfig()
        self.clock = clock
        self.name, self.max_steps = _task(task, cfg)
        self.rng, self.variation, self.split, self.current_variation = np.random.default_rng(), None, "test", RANDOM_VARIATION
        self._owned: list = []  # closers, run last first
        self._teaching, self.target, self._obs_time, self._flags, self._index = False, None, None, [], {}
        self._state = np.zeros(8, dtype=np.float32)
        self.steps, self.guards, self.last_action = 0, [], np.zeros(8, dtype=np.float32)
        self.loop, self.watchdog, self.serial = RateLoop(cfg.control_dt, clock=clock, sleep=clock.sleep), None, None
        self.api, self.estop_api, self._camera = api, estop_api, camera
        self.start()

    # ---- the robot's lifecycle (tasks.real.base.Robot) ------------------------------------------------
    def connect(self) -> None:
        """Connect the arm (and the e-stop's own connection) unless given, read the serial and its joint table, build
        the safety layer, kinematics and workspace (the home pose must lie in it), start the cameras and the SDK link."""
        cfg = self.config
        if self.api is None:
            self.api = connect_xarm(cfg.ip)
            self._owned.append(self.api.disconnect)
            if self.estop_api is None and cfg.estop_connection:
                self.estop_api = connect_xarm(cfg.ip, report=False)
                self._owned.append(self.estop_api.disconnect)
        self.serial, self.table = xarm7_table(self.api, cfg.joint_table)
        self.safety = SafetyLayer(max_delta=cfg.max_delta, gripper_max_delta=cfg.gripper_max_delta,
                                  margin=cfg.joint_margin, table=self.table)
        self._guards = GuardLog(self.safety.counts)
        self.kinematics = ArmKinematics(table=self.table)
        self.workspace = Workspace(cfg.workspace_mm, self.kinematics)
        self.home = self.safety.clip_target(np.append(HOME if cfg.home is None else cfg.home, 0.0))
        if self.workspace.violation_mm(self.home[:7]) > 0:
            raise ValueError(f"the home pose's TCP {self.kinematics.tcp_mm(self.home[:7]).round(1).tolist()} mm is "
                             f"outside workspace_mm={cfg.workspace_mm}; widen the box or set home=")
        self.cameras = camera_dict(self._camera, cfg.cameras, self._default_camera)
        grip = (cfg.gripper_open_pulse, cfg.gripper_closed_pulse) if cfg.gripper else None
        self.link = XArmLink(self.api, safety=self.safety, guards=self._guards, workspace=self.workspace, gripper=grip,
                             enable_timeout_s=cfg.enable_timeout_s, readback_timeout_s=cfg.readback_timeout_s,
                             payload=(cfg.payload_kg, cfg.payload_com_mm) if cfg.gripper else None,
                             estop_api=self.estop_api, joint_speed=cfg.joint_speed, joint_acc=cfg.joint_acc,
                             clock=self.clock)

    def configure(self) -> None:
        """The controller's settings (reduced mode and its TCP boundary, joint speed, collision sensitivity, payload;
        each read back, the previous ones restored by :meth:`close`), its error callback, the watchdog."""
        cfg = self.config
        self._owned.append(self.link.restore)  # after the callback is released, before an owned arm disconnects
        self.link.configure(self.workspace.boundary(cfg.controller_margin_mm), cfg.reduced_max_joint_speed,
                            cfg.collision_sensitivity)
        self._owned.append(lambda: self.api.release_error_warn_changed_callback(self.link.on_error_warn))
        if cfg.watchdog:
            self.watchdog = Watchdog(cfg.stall_periods * cfg.control_dt, self._watchdog_hold, name="xarm-watchdog",
                                 clock=self.clock, wait=self.clock.wait).start()
            self._owned.append(self.watchdog.close)
            self.link.on_send, self.link.on_abort = self.watchdog.kick, self.watchdog.disarm

    def _default_camera(self) -> RealSenseCamera:
        cfg = self.config
        camera = RealSenseCamera(cfg.camera_serial, fps=cfg.camera_fps, timeout_s=cfg.camera_timeout_s, warmup_s=cfg.camera_warmup_s)
        self._owned.append(camera.close)
        return camera

    # ---- enabling, teaching, e-stop ------------------------------------------------------------------
    def enable(self) -> None:
        """(Re-)enable motion: clear the latches (the e-stop, a controller error: :attr:`latched`) and the controller's
        errors, mode 6 (:data:`tasks.real.xarm_safety.MOTION_MODE`), state 0, then command the measured pose (the target becomes it). The explicit re-enable
        after :meth:`stop` or a controller error; ``RuntimeError`` if the controller keeps an error (the latches then
        stay)."""
        was = self.link.clear_latches()
        try:
            self.link.set_mode(MOTION_MODE)
            self._teaching, self.target = False, self.link.rebase()
        except BaseException:
            self.link.restore_latches(was)
            raise
        if self.watchdog is not None:
            self.watchdog.arm()

    @property
    def latched(self) -> str | None:
        """What must be cleared by an explicit :meth:`enable` before :meth:`reset` or teaching (None: nothing):
        ``"the e-stop"`` or ``"controller error <code> (<what>)"`` (codes 1, 2, 3, 22, 31, 35, ...: every controller
        error that ends an episode latches; ``mvp_tr.deploy.policies``'s evaluation asks the operator before clearing it)."""
        return self.link.latch()

    def _refuse_latched(self, before: str) -> None:
        latched = self.latched
        if latched is not None:
            raise RuntimeError(f"{latched} is latched: check the robot and its surroundings, then call enable() "
                               f"before {before}")

    def set_teaching(self, on: bool) -> None:
        """Kinesthetic teaching: ``True`` puts the arm in manual mode 2 (:meth:`step` commands no joint, the
        recorded action is the measured change; the gripper still follows the action); ``False`` re-enables servo
        mode from the measured pose."""
        if not on:
            return self.enable()
        self._refuse_latched("teaching")
        if self.watchdog is not None:
            self.watchdog.disarm()
        self.link.enabled = False
        self.link.set_mode(2)
        self._teaching = True

    def stop(self) -> None:
        """Emergency stop now (``emergency_stop()``: state 4, on the e-stop's own connection); no motion is accepted
        until :meth:`enable`."""
        self.link.estop()

    # ---- the core surface -------------------------------------------------------------------------------
    def reset(self) -> dict:
        """Enable if needed, command the measured pose, ramp to the home pose, wait for the arm to come to rest there,
        observe. In teaching mode nothing moves.
        ``RuntimeError`` naming what is latched (the e-stop, a controller error) until an explicit :meth:`enable`."""
        self._refuse_latched("reset()")
        if self._teaching and self.link.fault:
            self.set_teaching(True)  # a fault while teaching: clear it, manual mode again
        elif not self._teaching:
            if not self.link.enabled or self.link.fault:
                self.enable()
            else:
                self.target = self.link.rebase()
            self._ramp(self.home)
            self._settle()
        self.safety.reset()
        self.steps, self._index, self._flags = 0, {}, []
        self.current_variation = RANDOM_VARIATION if self.variation is None else variation_id(self.variation, self.split)
        self.loop.restart()
        self.loop.wait()  # starts the clock: the first step ends one period from now
        obs, self.guards = self._observe(), self._guards.take()
        return obs

    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        """One control period: guards, the command (or a hold), the wait, a fresh observation."""
        cfg, link = self.config, self.link
        before = None if self.target is None else self.target.copy()
        if self._teaching:
            link.teach_gripper(action)
        elif link.fault or link.estopped or not link.enabled:
            self._guards.fire("motion_refused")
        elif camera_errors(self.cameras):  # failed after the last observation: end here, send nothing
            link.abort("camera_error")
        elif self._obs_time is not None and self.clock() - self._obs_time > cfg.stall_periods * cfg.control_dt:
            link.hold_for("stall")
        elif self._flags:
            link.hold_for(*self._flags)
        else:
            self._move(action)
        self.loop.wait()
        state0 = self._state.copy()
        obs = self._observe()
        link.check(self._teaching)
        if self._teaching or before is None:
            self.last_action = obs["state"] - state0
        else:
            self.last_action = (self.target - before).astype(np.float32)
        self.steps += 1
        terminated = link.fault is not None or link.estopped
        truncated = not terminated and self.steps >= self.max_steps
        self.guards = self._guards.take()
        info = {"success": False, "safety_violation": self.safety.episode_flagged, "guards": list(self.guards),
                "action": self.last_action.copy()}
        return obs, 0.0, terminated, truncated, info

    def measure(self) -> np.ndarray:
        """float32 ``[8]``: the measured joints (rad) and gripper (0 open .. 1 closed)."""
        state = self.link.measure()
        if state is not None:
            self._state = state
        return self._state.copy()

    def command(self, q8_abs) -> np.ndarray:
        """Command the absolute target ``q8_abs`` [8] through the full safety path (cap, limits, workspace, SDK
        checks; what teleop and replay use); returns the target now commanded; ``guards`` lists what fired."""
        if self.target is None:
            raise RuntimeError("call reset() (or enable()) before command()")
        self._move(np.asarray(q8_abs, dtype=np.float64) - self.target)
        self.guards = self._guards.take()
        return self.target.copy()

    def hold(self) -> bool:
        """Re-send the last commanded target (no motion); False when motion is not allowed now."""
        return self.link.hold()

    def close(self) -> None:
        """Stop the watchdog, close the cameras it opened, release the callback, disconnect an arm it connected."""
        for closer in reversed(self._owned):
            try:
                closer()
            except Exception:  # close everything else whatever one closer does
                log.exception("closing the xArm env")
        self._owned.clear()

    # ---- the command path -------------------------------------------------------------------------------
    def _move(self, delta) -> None:
        new = self.link.move(delta, self.target)
        self.target = self.target if new is None else new

    def _ramp(self, goal: np.ndarray) -> None:
        """From the target to ``goal`` over >= ramp_steps capped steps, paced by the loop (the reset ramp)."""
        start, cfg = self.target.copy(), self.config
        dist = float(np.abs(goal[:7] - start[:7]).max())
        n = 0 if dist < 1e-4 and abs(goal[7] - start[7]) < 1e-3 else max(cfg.ramp_steps, math.ceil(dist / cfg.ramp_max_delta))
        self.loop.restart()
        for i in range(1, n + 1):
            count = self.safety.counts["workspace"]
            self._move(start + (goal - start) * (i / n) - self.target)
            if self.link.fault or self.safety.counts["workspace"] > count:
                raise RuntimeError(f"the ramp to the home pose stopped at step {i}/{n} ({self.link.fault or 'workspace'}); "
                                   "move the arm nearer home by hand (set_teaching(True)) or widen workspace_mm")
            self.loop.wait()

    def _settle(self, tol: float = 5e-3) -> None:
        """Wait (up to ``settle_timeout_s``) until the measured joints are within ``tol`` rad of the target: mode 6 plans
        under the acceleration limit, so the arm is still on its way when the ramp's last target goes out, and an
        episode starts from rest at its first observation, as in the simulator."""
        deadline = self.clock() + self.config.settle_timeout_s
        while True:
            state = self.link.measure()
            if state is None or self.link.fault or np.abs(state[:7] - self.target[:7]).max() <= tol:
                return
            if self.watchdog is not None:
                self.watchdog.kick()  # waiting here is not a stalled loop
            if self.clock() > deadline:
                log.warning("xArm: the arm is %.3f rad from the home pose %.1f s after the ramp; the episode starts anyway",
                            float(np.abs(state[:7] - self.target[:7]).max()), self.config.settle_timeout_s)
                return
            self.clock.sleep(0.01)

    # ---- observing and watching -------------------------------------------------------------------------
    def _observe(self) -> dict:
        state, size = self.measure(), self.config.image_size
        if self._teaching:
            self.target = state.astype(np.float64)
        max_age = self.config.frame_max_age_periods * self.config.control_dt
        images, self._flags, errors = read_cameras(self.cameras, self._index, size, max_age)  # judged at the next step
        for err in errors:
            log.error("%s", err)
            self.link.abort("camera_error")
        self._obs_time = self.clock()
        if self.watchdog is not None:
            self.watchdog.kick()
        return {"state": state, "image": images, "variation": self.current_variation}

    def _watchdog_hold(self) -> None:
        link = self.link
        if link.enabled and not (link.fault or link.estopped or self._teaching) and self.hold():
            self._guards.fire("watchdog_hold")

    def __repr__(self) -> str:
        return f"XArmReal(task={self.name!r}, ip={self.config.ip!r}, serial={self.serial!r}, table={self.table!r})"


def _task(task: str | None, cfg: XArmConfig) -> tuple[str, int]:
    """(name, max_steps) of the task a policy was trained on; an xArm7 task or None."""
    if task is None:
        return "xarm7", cfg.max_steps or 50
    from tasks import task_class

    cls = task_class(task)
    if getattr(cls, "embodiment", None) != "xarm7":
        raise UserError(f"task {task!r} is for the {cls.embodiment or 'unknown'} robot, not the xArm7; "
                         "use a task whose policies drive the xArm7 (e.g. reach_block)")
    return task, cfg.max_steps or cls.default_max_steps


def make_xarm_env(task: str = "reach_block", *, api=None, camera=None, dry_run: bool = False, device="cpu", estop_api=None,
                  clock=REAL_TIME, **config):
    """The real xArm7 as a torchrl :class:`tasks.envs.torchrl_env.TaskEnv`.

    Args:
        task: the task its policies were trained on (name and step limit).
        api, camera, estop_api: as :class:`XArmReal`; with ``dry_run=True`` and None, :class:`tasks.real.fakes.FakeXArmAPI`
            (and its second connection for the e-stop) and a :class:`RealSenseCamera` on
            :class:`tasks.real.fakes.FakeRealSense` (no hardware).
        device: torch device of the output tensors.
        clock: as :class:`XArmReal`; a dry run's fake arm and camera run on it too.
        **config: :class:`XArmConfig` fields.

    Example:
        >>> env = make_xarm_env(dry_run=True, camera_warmup_s=0)
        >>> env.action_spec.shape, env.core.table
        (torch.Size([8]), 'X4')
        >>> env.close()
    """
    from tasks.envs.torchrl_env import TaskEnv

    cfg = XArmConfig.from_kwargs(task, **config)
    owned = {}
    if dry_run and api is None:
        from tasks.real.fakes import FakeXArmAPI

        api = FakeXArmAPI(cfg.ip, is_radian=True, clock=clock)
        estop_api = api.second_connection() if estop_api is None and cfg.estop_connection else estop_api
    if camera is None and (dry_run or cfg.fake_camera):
        from tasks.real.fakes import FakeRealSense

        owned = {cam: RealSenseCamera(
            rs=FakeRealSense(clock=clock, sleep=clock.sleep), fps=cfg.camera_fps, timeout_s=cfg.camera_timeout_s,
            warmup_s=min(cfg.camera_warmup_s, 0.1), clock=clock, sleep=clock.sleep, wait=clock.wait)
            for cam in cfg.cameras}
    if dry_run:
        log.info("xArm env: dry run on the fake SDK and camera (nothing moves)")
    elif cfg.fake_camera:
        log.warning("xArm env: the arm at %s with a fake camera (fake_camera=true: for the fake controller, "
                    "python -m tasks.real.fakes.xarm_controller; a policy sees rendered noise, not the scene)", cfg.ip)
    try:
        core = XArmReal(cfg, task, api=api, camera=camera if camera is not None or not owned else owned, estop_api=estop_api,
                        clock=clock)
    except BaseException:
        for cam in owned.values():
            cam.close()
        raise
    core._owned[:0] = [cam.close for cam in owned.values()]  # closed last, after the watchdog
    return TaskEnv(core, device=device)
