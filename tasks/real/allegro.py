"""The real Allegro hand as a task core: :class:`AllegroReal` and :func:`make_allegro_env`.

:class:`AllegroReal` has the surface of a simulated task core (:class:`tasks.sim.hand.HandTask`), so
``TaskEnv(AllegroReal(...))`` has the simulated hand's keys and specs and a policy trained on
``allegro_reach`` in simulation runs unchanged: state float32 ``[16]`` (joint angles, rad, in
:data:`tasks.sim.hand.HAND_JOINTS` order), action float32 ``[16]`` delta joint targets through the
shared :class:`tasks.safety.JointSafetyLayer` (the simulated hand's bounds and per-step cap; a NaN or
mis-shaped action holds the target and flags the episode), 5 Hz control paced by
:class:`tasks.real.loop.RateLoop`, and optional camera frames (a ``RealSenseCamera``-like object with
``latest() -> Frame(image, timestamp, index)``, cropped as MVP does by ``tasks.real.camera.mvp_crop``).

The hand only takes torques: the driver (:class:`tasks.real.allegro_can.AllegroCAN`) runs a PD loop
at the CAN rate toward each step's target, approached at ``max_delta / control_dt`` rad/s, so a
step's move is spread over the step. Guards of a step (``core.guards``, ``info["guards"]``), as the
xArm env names them: ``nan_action``, ``bad_action``, ``delta_clipped``, ``limit_clipped`` (the safety
layer), ``stale_frame`` / ``repeated_frame`` (the frame the policy acted on was older than
``frame_max_age_periods`` periods, or the same as the one before: the target is held), and the
trips ``over_temperature``, ``comm_fault``, ``comm_timeout``, ``can_error`` (the driver),
``camera_error``, ``estop``: zero torque, the episode terminates and is flagged, and commands are
refused until the next :meth:`AllegroReal.reset` finds the hand healthy. There is no success
detector on the real hand: ``info["success"]`` is False (the operator scores trials).

Example:
    >>> env = make_allegro_env(dry_run=True, cameras=(), control_dt=0.05)
    >>> td = env.rollout(3)
    >>> td["next", "observation", "state"].shape
    torch.Size([3, 16])
    >>> env.close()
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import os
import time
from dataclasses import dataclass

import numpy as np

from mvp_tr.core.errors import UserError
from mvp_tr.core.keys import RANDOM_VARIATION, variation_id
from tasks import list_tasks, task_class
from tasks.real.allegro_can import AllegroCAN
from tasks.real.allegro_protocol import HandFault, allegro_limits
from tasks.real.base import Robot
from tasks.real.camera import RealSenseCamera, camera_dict, camera_errors, read_cameras
from tasks.real.loop import RateLoop
from tasks.sim.config import ViewConfig
from tasks.sim.core import Variations
from tasks.sim.hand import HAND_HOME

__all__ = ["AllegroConfig", "AllegroReal", "make_allegro_env"]

log = logging.getLogger(__name__)
_GUARD_OF_KIND = {"nonfinite": "nan_action", "bad_shape": "bad_action", "delta_clipped": "delta_clipped",
                  "limit_clipped": "limit_clipped"}
_DRY_RUN_IDS = itertools.count()


@dataclass
class AllegroConfig(ViewConfig):
    """Settings of the real Allegro hand: :class:`tasks.sim.config.ViewConfig`'s (``cameras=()`` for
    state only), and

    Args:
        channel, interface: the CAN channel and python-can interface (``"can0"``, ``"socketcan"``).
        control_dt: control period (s; 0.2 = 5 Hz, as the simulated hand).
        max_delta: per-step cap on each joint's target change (rad), as ``HandConfig``.
        joint_margin: rad kept from each Allegro joint limit, as ``HandConfig``.
        kp, kd: PD gains (16 or one, PWM units; None: the vendor's defaults).
        comm_timeout_ms: trip when no complete joint report came for this long.
        poll: request the positions by RTR each CAN period instead of the hand streaming them.
        home_tolerance: rad; :meth:`AllegroReal.reset` waits until every joint is this close to home.
        reset_timeout_s: how long a reset may take to reach home before it raises.
        frame_max_age_periods: a camera frame older than this many control periods is stale.
    """

    channel: str = "can0"
    interface: str = "socketcan"
    control_dt: float = 0.2
    max_delta: float = 0.1
    joint_margin: float = 0.02
    kp: tuple | None = None
    kd: tuple | None = None
    comm_timeout_ms: float = 50.0
    poll: bool = False
    home_tolerance: float = 0.05
    reset_timeout_s: float = 10.0
    frame_max_age_periods: float = 2.0

    def __post_init__(self):
        state_only = not isinstance(self.cameras, str) and len(tuple(self.cameras)) == 0
        if state_only:  # ViewConfig requires a camera; the real hand may run on its joint angles alone
            self.cameras = ("wrist",)
        super().__post_init__()
        if state_only:
            self.cameras = ()
        if not 0.01 <= self.control_dt <= 1.0:
            raise ValueError(f"control_dt={self.control_dt} s must be in [0.01, 1]; the paper's is 0.2 (5 Hz)")
        if not 0.0 < self.max_delta <= 0.5:
            raise ValueError(f"max_delta={self.max_delta} rad/step is outside (0, 0.5]; pick e.g. 0.1")
        if not 0.0 <= self.joint_margin < 0.1:
            raise ValueError(f"joint_margin={self.joint_margin} rad is outside [0, 0.1); pick e.g. 0.02")
        if not (self.home_tolerance > 0 and self.reset_timeout_s > 0 and self.frame_max_age_periods > 0):
            raise ValueError("home_tolerance, reset_timeout_s and frame_max_age_periods must be > 0")

    @property
    def max_speed(self) -> float:
        """rad/s of the PD setpoint: a step's capped delta spread over the step (at most 5)."""
        return min(self.max_delta / self.control_dt, 5.0)

    def driver(self, limits) -> AllegroCAN:
        """The :class:`AllegroCAN` these settings describe, its targets clipped by ``limits``."""
        return AllegroCAN(self.channel, self.interface, kp=self.kp, kd=self.kd, poll=self.poll,
                          timeout_ms=self.comm_timeout_ms, max_speed=self.max_speed, limits=limits)


class AllegroReal(Variations, Robot):
    """The real Allegro hand with the task-core surface of :class:`tasks.sim.hand.HandTask`.

    Args:
        config: :class:`AllegroConfig` (default: ``can0``, the wrist camera, 224 px).
        task: the task the policy was trained on (``"allegro_reach"``): its step limit, its name.
        driver: an :class:`AllegroCAN` (opened here if it is not; it takes this core's bounds and
            setpoint speed; not closed by :meth:`close`); default: one from ``config``, owned.
        camera: a camera for the one configured camera, or ``{camera_name: camera}``; each has
            ``latest() -> Frame(image uint8 [H, W, 3], timestamp, index)``. Not closed by :meth:`close`.

    Attributes:
        guards: the guard events of the last step (short strings, module docstring).
        target: float64 ``[16]`` the commanded (safe) target; ``last_action``: float32 ``[16]`` the
            delta the last step actually commanded (zeros when it held).
        loop: the :class:`tasks.real.loop.RateLoop` pacing the steps; ``driver``; ``safety``;
        fake_hand: the dry run's :class:`tasks.real.fakes.allegro.FakeAllegroHand` (else None).

    Raises:
        UserError: an unknown or non-hand task, or cameras configured without a camera.
    """

    state_dim = 16
    action_dim = 16
    embodiment = "allegro"

    def __init__(self, config: AllegroConfig | None = None, task: str | None = None, *, driver=None, camera=None):
        self.config = config or AllegroConfig()
        self.name = task or "allegro_reach"
        cls = task_class(self.name)
        if getattr(cls, "embodiment", None) != "allegro":
            hands = [t for t in list_tasks() if getattr(task_class(t), "embodiment", None) == "allegro"]
            raise UserError(f"task {self.name!r} is for the {getattr(cls, 'embodiment', None) or 'unknown'} robot, not "
                            f"the Allegro hand; the real hand runs {hands} (an xArm7 task needs make_xarm_env)")
        self.max_steps = self.config.max_steps or cls.default_max_steps
        self._camera = camera
        self.safety = allegro_limits(self.config.joint_margin, self.config.max_delta)
        self._owned: list = []
        self.driver = driver
        self.loop = RateLoop(self.config.control_dt)
        self.rng = np.random.default_rng()
        self.variation, self.split, self.current_variation = None, "test", RANDOM_VARIATION
        self.guards: list[str] = []
        self.last_action = np.zeros(16, dtype=np.float32)
        self.steps = 0
        self.fake_hand = None
        self._flags: list[str] = []  # what the last observation's frames were judged (stale / repeated)
        self._last_index: dict[str, int] = {}
        self.start()

    # ---- the robot's lifecycle (tasks.real.base.Robot) ------------------------------------------------
    def connect(self) -> None:
        """The cameras, and the CAN driver (built from the config unless given, then owned), opened: the hand answers
        with its info and joints; nothing moves."""
        self.cameras = _camera_map(self.config.cameras, self._camera)
        if self.driver is None:
            self.driver = self.config.driver(self.safety)
            self._owned.append(self.driver)
        self.driver.limits, self.driver.max_speed = self.safety, self.config.max_speed
        self.driver.open()

    def configure(self) -> None:
        """The commanded target starts at the measured joints (clipped to the limits); the PD gains, the
        setpoint speed and the trip bounds went to the driver in :meth:`connect`."""
        self.target = self.safety.clip_target(self.driver.joints())

    # ---- the task-core surface ---------------------------------------------------------------------
    def reset(self) -> dict:
        """Clear a trip if the hand is healthy, move to the home pose and return the first observation.

        Raises:
            HandFault: the hand still reports its fault; RuntimeError: home not reached in time.
        """
        if self.driver.estopped:  # latched, as the xArm's, whatever tripped before it: only enable() clears it
            raise HandFault("estop", "the e-stop is latched: check the hand, then call enable() before reset()")
        if self.driver.fault is not None:
            self.driver.reset()
        home = self.safety.clip_target(HAND_HOME)
        self.driver.set_target(home)
        deadline = time.monotonic() + self.config.reset_timeout_s
        while np.abs((err := self.driver.joints() - home)).max() > self.config.home_tolerance:
            if self.driver.fault is not None:
                raise HandFault(self.driver.fault, f"during the reset: {self.driver.fault_message}")
            if time.monotonic() > deadline:
                self.hold()
                raise RuntimeError(f"the Allegro hand did not reach home within {self.config.reset_timeout_s} s "
                                   f"(error {np.abs(err).max():.3f} rad): check for an obstruction or the gains")
            time.sleep(0.01)
        self.target, self.steps, self.guards = home, 0, []
        self.last_action = np.zeros(16, dtype=np.float32)
        k = self.variation
        self.current_variation = RANDOM_VARIATION if k is None else variation_id(k, self.split)
        self.safety.reset()
        self._last_index.clear()
        self.loop.restart()
        self.loop.wait()
        return self.observation()

    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        """One control period: the action through the safety layer to the PD target, paced to ``control_dt``.

        Returns:
            ``(obs, reward 0.0, terminated, truncated, info)``; ``terminated`` when the hand tripped;
            ``info``: ``success`` (False), ``safety_violation``, ``guards``, ``fault``.
        """
        self.guards, before = [], self.target.copy()
        for err in camera_errors(self.cameras):  # failed after the last observation: trip before any target
            self.driver.stop("camera_error", str(err))
        if self.driver.fault is None:
            if self._flags:
                self.guards += self._flags  # the policy saw an old or repeated frame: hold the target
            else:
                self._apply(action)
            try:
                self.driver.set_target(self.target)
            except HandFault:
                pass  # reported below from driver.fault
        self.last_action = (self.target - before).astype(np.float32)
        self.loop.wait()
        obs = self.observation()
        self.steps += 1
        fault = self.driver.fault
        if fault is not None:
            self.guards.append(fault)
        terminated = fault is not None
        truncated = not terminated and self.steps >= self.max_steps
        info = {"success": False, "safety_violation": self.safety.episode_flagged or terminated,
                "guards": list(self.guards), "fault": fault}
        return obs, 0.0, terminated, truncated, info

    def observation(self) -> dict:
        """``{"state": float32 [16], "image": {cam: uint8 [S, S, 3]}, "variation": int}``; judges each
        frame (``stale_frame``: older than ``frame_max_age_periods``, ``repeated_frame``: the same index
        as the last observation's), and a camera error trips the hand (``camera_error``)."""
        max_age = self.config.frame_max_age_periods * self.config.control_dt
        images, flags, errors = read_cameras(self.cameras, self._last_index, self.config.image_size, max_age)
        for err in errors:
            self.driver.stop("camera_error", str(err))
        self._flags = flags  # judged at the next step: its action comes from this observation
        return {"state": self.measure(), "image": images, "variation": self.current_variation}

    def close(self) -> None:
        """Close what this core opened (the driver it built, a dry run's fakes); idempotent."""
        for thing in reversed(self._owned):
            thing.close()
        self._owned.clear()

    # ---- robot helpers (teleop, deploy) --------------------------------------------------------------
    def measure(self) -> np.ndarray:
        """The measured joint angles ``[16]`` float32 (rad, HAND_JOINTS order)."""
        return self.driver.joints().astype(np.float32)

    def command(self, q) -> np.ndarray:
        """Command an absolute target ``[16]`` (teleop, retargeting) through the same safety path as
        :meth:`step` (cap, limits, NaN hold); returns the target sent."""
        self.guards = []
        q = np.asarray(q, dtype=np.float64)
        self._apply(q - self.target if q.shape == self.target.shape else q)
        self.driver.set_target(self.target)
        return self.target.copy()

    def hold(self) -> bool:
        """Hold the measured pose; False (nothing commanded) on a tripped hand: it is at zero torque."""
        if self.driver.fault is not None:
            return False
        self.target = self.safety.clip_target(self.driver.joints())
        self.driver.set_target(self.target)
        return True

    def stop(self) -> None:
        """Stop now: zero torque, the episode ends, commands are refused until :meth:`enable` (latched)."""
        self.driver.stop("estop", "e-stop requested")

    def enable(self) -> None:
        """The explicit re-enable after :meth:`stop` (the hand must answer healthy); then :meth:`reset`."""
        self.driver.enable()

    @property
    def latched(self) -> str | None:
        """``"the e-stop"`` while the e-stop latch holds (only :meth:`enable` clears it), else the driver's trip
        (``reset()`` clears a trip once the hand answers healthy), else None."""
        if self.driver is None:
            return None
        if self.driver.estopped:
            return "the e-stop"
        return None if self.driver.fault is None else f"the trip {self.driver.fault!r} ({self.driver.fault_message})"

    def _apply(self, action) -> None:
        before = dict(self.safety.counts)
        self.target, _ = self.safety.apply(action, self.target)
        self.guards += [_GUARD_OF_KIND[k] for k, n in self.safety.counts.items() if n > before[k]]

    def __repr__(self) -> str:
        return (f"AllegroReal(task={self.name!r}, channel={self.config.channel!r}, cameras={self.config.cameras}, "
                f"fault={self.driver.fault})")


def _camera_map(cameras: tuple[str, ...], camera) -> dict:
    if not cameras:
        return {}
    if camera is None:
        raise UserError(f"cameras={cameras} needs a camera: pass camera=RealSenseCamera(...) (or a dict per camera), "
                        "dry_run=True for a fake one, or cameras=() to run the hand on its joint angles alone")
    return camera_dict(camera, cameras)


def make_allegro_env(task: str = "allegro_reach", *, driver=None, camera=None, dry_run: bool = False, device="cpu",
                     **config):
    """The real Allegro hand as a torchrl :class:`tasks.envs.torchrl_env.TaskEnv` (the simulated hand's keys).

    Args:
        task: the hand task the policy was trained on.
        driver, camera: as :class:`AllegroReal`.
        dry_run: no hardware: a :class:`tasks.real.fakes.allegro.FakeAllegroHand` (``env.core.fake_hand``)
            on a private python-can virtual channel, ``comm_timeout_ms`` 500 unless given (the fake is
            a thread of this process), and a fake RealSense camera when cameras are asked for and
            none is given; all closed with the env.
        device: torch device of the env's tensors.
        **config: :class:`AllegroConfig` fields (``cameras``, ``image_size``, ``channel`` ...).

    Example:
        >>> env = make_allegro_env(dry_run=True, cameras=())
        >>> env.action_spec.shape
        torch.Size([16])
        >>> env.close()
    """
    from tasks.envs.torchrl_env import TaskEnv

    if dry_run and driver is None:  # the fake hand is a thread of this process, starved at times by the policy
        config.setdefault("comm_timeout_ms", 500.0)
    cfg = AllegroConfig.from_kwargs(task, **config)
    owned, hand = [], None
    try:
        if dry_run and driver is None:
            from tasks.real.fakes import FakeAllegroHand

            channel = f"allegro-dry-run-{os.getpid()}-{next(_DRY_RUN_IDS)}"
            hand = FakeAllegroHand(channel)
            owned.append(hand)
            cfg = dataclasses.replace(cfg, channel=channel, interface="virtual")
            log.info("Allegro env: dry run on a fake hand on the virtual CAN channel %r (nothing moves)", channel)
        if dry_run and camera is None and cfg.cameras:
            camera = {c: _fake_camera() for c in cfg.cameras}
            owned += list(camera.values())
        core = AllegroReal(cfg, task, driver=driver, camera=camera)
    except BaseException:
        for thing in owned:
            thing.close()
        raise
    core._owned[:0] = owned  # closed after the driver
    core.fake_hand = hand
    return TaskEnv(core, device=device)


def _fake_camera():
    from tasks.real.fakes import FakeRealSense

    return RealSenseCamera(rs=FakeRealSense(), warmup_s=0.0).start()
