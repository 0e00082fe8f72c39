"""The guarded channel to the xArm7 controller: :class:`XArmLink`, through which every command of the real env
leaves (settings read back and restored, mode 6 targets under the safety layer and the workspace box, the latched
faults, the e-stop on its own connection). The checks it applies live in :mod:`tasks.real.xarm_safety`.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from mvp_tr.core.errors import UserError
from tasks.real.loop import REAL_TIME
from tasks.real.xarm_safety import (IS_REAL_FIRMWARE, MOTION_MODE, READY_STATES, SETTING_OK, GuardLog, Workspace,
                                    check_firmware, checked, describe_code, sdk_reply)

__all__ = ["XArmLink"]

log = logging.getLogger(__name__)


class XArmLink:
    """The guarded channel to the xArm controller: every servo and gripper command leaves through
    :meth:`send`, which refuses unless the arm may move (connected, enabled, no latched fault or e-stop,
    no controller error, mode :data:`MOTION_MODE` and state 0-2), re-checks that the target is
    inside the joint table and within the per-step cap of the last one sent, sends it as
    ``set_servo_angle(wait=False)`` with the joint speed and acceleration limits, and aborts on any nonzero
    API code.

    Args:
        api: an ``xarm.wrapper.XArmAPI`` or :class:`tasks.real.fakes.FakeXArmAPI`, connected.
        safety: the :class:`tasks.safety.SafetyLayer` (its joint table and caps).
        guards: the :class:`GuardLog`; workspace: the :class:`Workspace` :meth:`move` checks.
        gripper: ``None`` (no gripper) or ``(open_pulse, closed_pulse)``.
        enable_timeout_s: how long :meth:`set_mode` waits for the controller to report the mode.
        payload: ``(kg, (x, y, z) mm)`` that :meth:`set_mode` sets with ``set_tcp_load``, or None.
        estop_api: a second connection to the controller that :meth:`estop` uses (the SDK sends every call of a
            connection under one lock and waits for its reply, so an e-stop on ``api`` waits for a stalled call, up
            to the SDK's 2 s timeout); None: ``api``.
        readback_timeout_s: how long a setting may take to show in the controller's report.
        clock: the time its waits run on (:data:`tasks.real.loop.REAL_TIME`; a test's ManualClock).
        joint_speed, joint_acc: the joint speed (rad/s) and acceleration (rad/s^2) limits of every target (mode 6).

    Attributes:
        fault: the event that ended the episode (None: none); ``estopped``, ``enabled``: latches; latched_error: the
        controller error code that ended an episode (None: none; latched like the e-stop: only :meth:`clear_latches`,
        the start of an explicit enable, clears it, never :meth:`set_mode` or a reset);
        sent: the last target sent float64 [8]; io: the lock every SDK call of the env holds;
        on_send / on_abort: hooks (the watchdog's kick / disarm); previous: the controller's settings
        :meth:`configure` found (:meth:`restore` puts them back); is_real: ``get_servo_angle(is_real=True)``
        reads measured joints on this firmware.
    """

    def __init__(self, api, *, safety, guards: GuardLog, workspace: Workspace, gripper: tuple[int, int] | None,
                 enable_timeout_s: float = 2.0, payload: tuple | None = None, readback_timeout_s: float = 1.0,
                 estop_api=None, joint_speed: float = 1.0, joint_acc: float = 2.5, clock=REAL_TIME):
        self.api, self.safety, self.guards, self.workspace, self.gripper = api, safety, guards, workspace, gripper
        self.clock = clock
        self.joint_speed, self.joint_acc = float(joint_speed), float(joint_acc)
        self.estop_api = estop_api
        self.enable_timeout_s, self.readback_timeout_s = float(enable_timeout_s), float(readback_timeout_s)
        self.payload = None if payload is None else (float(payload[0]), [float(v) for v in payload[1]])
        self.io = threading.RLock()
        self.fault: str | None = None
        self.estopped = self.enabled = False
        self.latched_error: int | None = None
        self.sent: np.ndarray | None = None
        self.sent_grip = 0.0
        self.on_send = self.on_abort = None
        self.previous: dict | None = None
        self._payload_set = False
        version = getattr(api, "version_number", None)
        self.is_real = isinstance(version, tuple) and len(version) == 3 and version >= IS_REAL_FIRMWARE
        if not self.is_real:
            log.warning("xArm firmware %s is older than %s: get_servo_angle(is_real=True) is not supported, the "
                        "measured joints are the controller's last targets", version, ".".join(map(str, IS_REAL_FIRMWARE)))

    def configure(self, boundary: list[int], max_joint_speed: float, collision_sensitivity: int, tcp_mm=172.0) -> None:
        """Clear errors and warnings, read the controller's settings (for :meth:`restore`), then TCP offset (the
        boundary is checked at it), reduced mode (boundary, joint speed, on), fence mode (the boundary's switch),
        collision sensitivity; read each back (``RuntimeError`` naming what did not take); gripper, error callback.
        First of all a firmware too old for mode :data:`MOTION_MODE` is one ``RuntimeError`` (:func:`check_firmware`)."""
        api = self.api
        check_firmware(getattr(api, "version_number", None))
        offset = [0.0, 0.0, float(tcp_mm), 0.0, 0.0, 0.0]
        calls = [("set_tcp_offset", lambda: api.set_tcp_offset(offset, is_radian=True)),
                 ("set_reduced_tcp_boundary", lambda: api.set_reduced_tcp_boundary(boundary)),
                 ("set_reduced_max_joint_speed", lambda: api.set_reduced_max_joint_speed(max_joint_speed, is_radian=True)),
                 ("set_reduced_mode", lambda: api.set_reduced_mode(True)), ("set_fence_mode", lambda: api.set_fence_mode(True)),
                 ("set_collision_sensitivity",
                  lambda: self._keeping_state(lambda: api.set_collision_sensitivity(collision_sensitivity)))]
        with self.io:
            self._clear_faults()
            self.previous = self._read_settings()
            for name, call in calls:
                checked(call(), name, ok=SETTING_OK)
            want = {"reduced_mode": 1, "boundary": _ordered(boundary), "joint_speed": float(max_joint_speed), "fence": 1,
                    "tcp_offset": offset, "collision": int(collision_sensitivity)}
            self._read_back(want)
            if self.gripper is not None:
                for name, call in (("set_gripper_mode", lambda: api.set_gripper_mode(0)),
                                   ("set_gripper_enable", lambda: api.set_gripper_enable(True))):
                    checked(call(), name)
            api.register_error_warn_changed_callback(self.on_error_warn)

    # ---- settings: clear, read, read back, restore ----------------------------------------------------------
    def _clear_faults(self) -> None:
        """``clean_error`` and ``clean_warn`` before any setting (a setting's raw status carries an active error's bit)."""
        api = self.api
        checked(api.clean_error(), "clean_error", ok=(0, 1, 2))
        checked(api.clean_warn(), "clean_warn", ok=(0, 1, 2))
        error, warn = checked(api.get_err_warn_code(), "get_err_warn_code")
        if error:
            raise RuntimeError(f"the xArm keeps controller error {error} ({describe_code(error, controller=True)}) after "
                               "clean_error; clear the cause (release the E-stop, free the arm) and build the env again")
        if warn:
            log.warning("xArm controller warning %s stays after clean_warn; settings are still applied", warn)

    def _wait_report(self) -> None:
        """Block until the controller's next report has been parsed (the settings read from it are current)."""
        api, seen = self.api, threading.Event()

        def on_report(_data):
            seen.set()

        if api.register_report_callback(on_report) is not True:
            raise RuntimeError("the xArm SDK refused a report callback (is the report enabled? XArmAPI(enable_report=True))")
        try:
            if not seen.wait(self.readback_timeout_s):
                raise RuntimeError(f"the xArm sent no report in {self.readback_timeout_s} s (report port 30002): the env "
                                   "reads state, mode and errors from it; check the network and the controller")
        finally:
            api.release_report_callback(on_report)

    def _read_settings(self) -> dict:
        """The controller's settings now: reduced mode, boundary, joint speed, fence (``get_reduced_states``), TCP
        offset, collision sensitivity and payload (the report)."""
        api = self.api
        states = checked(api.get_reduced_states(is_radian=True), "get_reduced_states")
        if not isinstance(states, list) or len(states) < 4 or not isinstance(states[1], (list, tuple)):
            raise UserError(f"xArm get_reduced_states returned {states!r}: expected [mode, boundary[6], tcp speed, "
                            "joint speed, ...] (xarm-python-sdk 1.18)")
        self._wait_report()
        load = api.tcp_load
        return {"reduced_mode": int(states[0]), "boundary": [int(v) for v in states[1]], "joint_speed": float(states[3]),
                "fence": int(states[5]) if len(states) > 5 else None, "tcp_offset": [float(v) for v in api.tcp_offset],
                "collision": int(api.collision_sensitivity), "tcp_load": (float(load[0]), [float(v) for v in load[1]])}

    @staticmethod
    def _differences(want: dict, have: dict) -> list[str]:
        bad = []
        for key, value in want.items():
            got = have.get(key)
            if key == "tcp_load":
                same = got is not None and abs(got[0] - value[0]) < 1e-3 and np.allclose(got[1], value[1], atol=1e-2)
            elif isinstance(value, float) or key == "tcp_offset":
                same = got is not None and np.allclose(got, value, atol=1e-3)
            else:
                same = got == value
            if not same:
                bad.append(f"{key} is {got!r}, not {value!r}")
        return bad

    def _read_back(self, want: dict) -> None:
        """Poll the settings until they equal ``want`` (the report lags a period); one ``RuntimeError`` naming each
        that did not take, or a controller error that a setting raised."""
        deadline = self.clock() + self.readback_timeout_s
        while True:
            have = self._read_settings()
            error, _ = checked(self.api.get_err_warn_code(), "get_err_warn_code")
            bad = self._differences(want, have) + ([f"controller error {error} ({describe_code(error, controller=True)})"]
                                                   if error else [])
            if not bad:
                return
            if self.clock() > deadline:
                raise RuntimeError("the xArm did not take its settings: " + "; ".join(bad) + "; check the controller "
                                   "(UFACTORY Studio) and its firmware, nothing has moved")
            self.clock.sleep(0.02)

    def _keeping_state(self, call):
        """Run a settings call that ends with the SDK's own ``set_state(0)`` (``set_collision_sensitivity``) and put a
        stopped arm (state 4) back to stopped: building or closing the env must not make the arm ready."""
        api = self.api
        before = api.state
        result = call()
        if before == 4 and api.state != 4:
            checked(api.set_state(4), "set_state")
        return result

    def _set_payload(self) -> None:
        """``set_tcp_load`` (a queued command: the controller takes it only when ready, after ``set_state(0)``), read back."""
        api = self.api
        mass, com = self.payload
        checked(api.set_tcp_load(mass, com), "set_tcp_load")
        deadline = self.clock() + self.readback_timeout_s
        while True:
            load = api.tcp_load
            bad = self._differences({"tcp_load": (mass, com)}, {"tcp_load": (float(load[0]), [float(v) for v in load[1]])})
            if not bad:
                self._payload_set = True
                return
            if self.clock() > deadline:
                raise RuntimeError(f"the xArm did not take its payload: {bad[0]}; check the controller (UFACTORY Studio)")
            self.clock.sleep(0.02)

    def restore(self) -> None:
        """Put back the settings :meth:`configure` found (at close; each failure is logged, none raises)."""
        api, prev = self.api, self.previous
        if prev is None:
            return
        self.previous = None
        if not api.connected:
            log.warning("xArm: not connected, the controller keeps this env's settings (reduced mode, boundary, TCP offset)")
            return
        calls = [("set_tcp_offset", lambda: api.set_tcp_offset(prev["tcp_offset"], is_radian=True)),
                 ("set_reduced_tcp_boundary", lambda: api.set_reduced_tcp_boundary(prev["boundary"])),
                 ("set_reduced_max_joint_speed", lambda: api.set_reduced_max_joint_speed(prev["joint_speed"], is_radian=True)),
                 ("set_reduced_mode", lambda: api.set_reduced_mode(bool(prev["reduced_mode"])))]
        if prev["fence"] is not None:
            calls.append(("set_fence_mode", lambda: api.set_fence_mode(bool(prev["fence"]))))
        if 0 <= prev["collision"] <= 5:
            calls.append(("set_collision_sensitivity",
                          lambda: self._keeping_state(lambda: api.set_collision_sensitivity(prev["collision"]))))
        if self._payload_set:
            calls.append(("set_tcp_load", lambda: api.set_tcp_load(prev["tcp_load"][0], prev["tcp_load"][1])))
        with self.io:
            for name, call in calls:
                try:
                    code, _ = sdk_reply(call(), name)
                except Exception as err:  # restore everything else whatever one call does
                    code = f"{type(err).__name__}: {err}"
                if code not in SETTING_OK:
                    why = " (the arm is not ready: the controller takes it only after set_state(0))" if code == 9 else ""
                    log.warning("xArm: could not restore %s (code %s)%s", name, code, why)
        log.info("xArm: restored the controller's settings %s", prev)

    def set_mode(self, mode: int) -> None:
        """Clear errors, enable motion, ``set_mode(mode)``, ``set_state(0)``, and wait until the controller reports
        them; ``RuntimeError`` naming what it reports instead (an E-stop still pressed keeps its error)."""
        api = self.api
        with self.io:
            if not api.connected:
                raise ConnectionError("lost the connection to the xArm; reconnect and rebuild the env")
            for name, call, ok in (("clean_error", api.clean_error, (0, 1, 2)), ("clean_warn", api.clean_warn, (0, 1, 2)),
                                   ("motion_enable", lambda: api.motion_enable(enable=True), (0,)),
                                   ("set_mode", lambda: api.set_mode(mode), (0,)), ("set_state", lambda: api.set_state(0), (0,))):
                checked(call(), name, ok=ok)  # a cleaning call's raw status: an error that stays is judged below
            deadline = self.clock() + self.enable_timeout_s
            while not (api.mode == mode and api.state in READY_STATES and not api.error_code):
                if self.clock() > deadline:
                    code = api.error_code
                    why = f"error {code} ({describe_code(code, controller=True)})" if code else f"mode {api.mode}, state {api.state}"
                    raise RuntimeError(f"the xArm did not become ready in mode {mode} ({why}); clear the cause (release "
                                       "the E-stop, free the arm) and call enable() again")
                self.clock.sleep(0.01)
            if self.payload is not None and not self._payload_set:  # once: the controller keeps it
                self._set_payload()
            self.fault = None  # the latches (e-stop, controller error) are only cleared by clear_latches()

    def latch(self) -> str | None:
        """What is latched now and needs an explicit enable (None: nothing): ``"the e-stop"``, or ``"controller error
        <code> (<what>)"`` for the latched code or an error the controller reports now (the report may name it only
        after the motion call's reply said an error is active)."""
        if self.estopped:
            return "the e-stop"
        code = self.latched_error or (self.api.error_code if self.api.connected else 0)
        if code:
            self.latched_error = int(code)
            return f"controller error {code} ({describe_code(code, controller=True)})"
        return None

    def clear_latches(self) -> tuple[bool, int | None]:
        """The start of an explicit enable: forget the e-stop and the latched controller error; returns what they were
        (``(estopped, latched_error)``, for :meth:`restore_latches` when the enable fails)."""
        was = (self.estopped, self.latched_error)
        self.estopped, self.latched_error = False, None
        return was

    def restore_latches(self, was: tuple[bool, int | None]) -> None:
        """An enable that failed keeps what was latched before it."""
        self.estopped = self.estopped or was[0]
        self.latched_error = self.latched_error or was[1]

    def refusal(self) -> str | None:
        """Why a servo command may not be sent now, as a guard event (None: it may)."""
        api = self.api
        if not api.connected:
            return "disconnected"
        if api.error_code:  # before the latch: in manual (teaching) mode motion is refused, errors still end it
            return f"sdk_error {api.error_code}"
        if self.fault or self.estopped or not self.enabled:
            return "motion_refused"
        mode, state = api.mode, api.state
        return None if mode == MOTION_MODE and state in READY_STATES else f"not_ready mode={mode} state={state}"

    def abort(self, event: str) -> None:
        """Record a guard that ends the episode; no motion from now until the next enable."""
        if event == "motion_refused":
            self.guards.fire(event)
            return
        self.guards.fire(event, error=True)
        code = self._controller_code(event)
        if code:
            self.latched_error = code
        if self.fault is None:
            self.fault = event
            log.error("xArm: %s; the episode ends, no motion until reset() / enable()", event)
        self.safety.episode_flagged = True
        if self.on_abort is not None:
            self.on_abort()

    def _controller_code(self, event: str) -> int | None:
        """The controller error code behind a guard event: ``sdk_error <code>``, or ``sdk_error api=1`` (a motion call's
        reply says an error is active: the code the report or ``get_err_warn_code`` names); None for any other event."""
        kind, _, detail = event.partition(" ")
        if kind != "sdk_error":
            return None
        if detail.isdigit():
            return int(detail)
        if detail == "api=1":
            code = self.api.error_code
            if not code:
                try:
                    code, _ = checked(self.api.get_err_warn_code(), "get_err_warn_code")
                except Exception:  # noqa: BLE001  (the link is failing: the event still ends the episode)
                    code = 0
            return int(code) or None
        return None

    def move(self, delta, target: np.ndarray) -> np.ndarray | None:
        """The full command path of a delta action from ``target``: safety layer (reject / cap / clip), the cap
        from the last sent target, the workspace, :meth:`send`. Returns the new target, or None (held)."""
        safety, before = self.safety, dict(self.safety.counts)
        new, report = safety.apply(delta, target)
        if report.rejected:
            return self.hold_for("nan_action" if safety.counts["nonfinite"] > before["nonfinite"] else "bad_action",
                                 counted=False)
        for kind in ("delta_clipped", "limit_clipped"):
            if getattr(report, kind):
                self.guards.fire(kind, counted=False)
        new = np.clip(new, self.sent - safety.cap, self.sent + safety.cap)  # a start inside the margin
        if not self.workspace.allows(new[:7], self.sent[:7]):
            safety.episode_flagged = True
            return self.hold_for("workspace")
        return new if self.send(new) else None

    def hold(self) -> bool:
        """Re-send the last target sent (no motion); False when motion is not allowed now."""
        with self.io:
            return self.sent is not None and self.refusal() is None and self.send(self.sent)

    def hold_for(self, *events: str, counted: bool = True) -> None:
        """Record ``events`` and hold."""
        for event in events:
            self.guards.fire(event, counted=counted)
        self.hold()

    def send(self, q8: np.ndarray, *, rebase: bool = False) -> bool:
        """Command joints ``q8[:7]`` (and the gripper ``q8[7]`` when it changed); ``rebase``: a measured pose
        (the first command after an enable) is exempt from the cap check. False when refused or failed."""
        with self.io:
            why = self.refusal()
            if why is not None:
                self.abort(why)
                return False
            limits = self.safety.joint_limits
            if not np.isfinite(q8).all() or not rebase and ((q8[:7] < limits[:, 0]).any() or (q8[:7] > limits[:, 1]).any()
                               or (np.abs(q8 - self.sent) > self.safety.cap * (1 + 1e-6) + 1e-12).any()):
                raise RuntimeError(f"xArm env bug: target {q8.tolist()} escaped the safety layer (last {self.sent.tolist()})")
            code, _ = sdk_reply(self.api.set_servo_angle(angle=q8[:7].tolist(), speed=self.joint_speed, mvacc=self.joint_acc,
                                                         is_radian=True, wait=False), "set_servo_angle")
            if code != 0:
                self.abort("disconnected" if code == -1 else f"sdk_error api={code}")
                return False
            self.sent = np.array(q8, dtype=np.float64)
            if self.gripper is not None and abs(q8[7] - self.sent_grip) > 1e-3 and not self.grip_to(q8[7]):
                return False
            if self.on_send is not None:
                self.on_send()
            return True

    def grip_to(self, g: float) -> bool:
        """Command the gripper to ``g`` (0 open .. 1 closed)."""
        opened, closed = self.gripper
        code, _ = sdk_reply(self.api.set_gripper_position(int(round(opened + g * (closed - opened))), wait=False),
                            "set_gripper_position")
        if code != 0:
            self.abort("disconnected" if code == -1 else f"sdk_error api={code}")
            return False
        self.sent_grip = float(g)
        return True

    def measure(self) -> np.ndarray | None:
        """Measured joints (rad) and gripper (0..1; the last command without a gripper reading), float32 [8]; None
        when the SDK cannot read them (aborted)."""
        with self.io:
            code, q = sdk_reply(self.api.get_servo_angle(is_radian=True, is_real=self.is_real), "get_servo_angle")
            if code != 0 or not isinstance(q, list) or len(q) < 7:
                self.abort("disconnected" if code == -1 else f"sdk_error api={code}")
                return None
            grip = self.sent_grip
            if self.gripper is not None:
                code, pulse = sdk_reply(self.api.get_gripper_position(), "get_gripper_position")
                if code == 0 and pulse is not None:
                    grip = (self.gripper[0] - pulse) / (self.gripper[0] - self.gripper[1])
        return np.append(np.asarray(q[:7], dtype=np.float64), min(max(grip, 0.0), 1.0)).astype(np.float32)

    def rebase(self) -> np.ndarray:
        """Command the measured pose as is (the first command after an enable: exempt from the cap) and enable;
        returns it, float64 [8] (the new target)."""
        with self.io:
            state = self.measure()
            if state is None:
                raise RuntimeError(f"cannot read the xArm's joints ({self.fault})")
            target = state.astype(np.float64)
            self.sent, self.sent_grip, self.enabled = target.copy(), float(target[7]), True
            if not self.send(target, rebase=True):
                self.enabled = False
                raise RuntimeError(f"the xArm refused the measured pose as its first target ({self.fault})")
            return target

    def check(self, teaching: bool = False) -> None:
        """After a step: abort on what the controller reports now (an error, a lost link, a mode or state change)."""
        if self.fault is None and not self.estopped:
            why = self.refusal()
            if why is not None and why != "motion_refused" and not (teaching and why.startswith("not_ready")):
                self.abort(why)

    def teach_gripper(self, action) -> None:
        """Manual mode: the gripper follows ``action[7]`` (capped); the joints are the operator's."""
        a = np.asarray(action, dtype=np.float64).reshape(-1) if np.size(action) == 8 else None
        if (a is not None and np.isfinite(a[7]) and self.gripper is not None and self.api.connected
                and self.fault is None and not self.estopped and not self.api.error_code):
            cap = self.safety.gripper_max_delta
            self.grip_to(min(max(self.sent_grip + float(np.clip(a[7], -cap, cap)), 0.0), 1.0))

    def estop(self) -> None:
        """``emergency_stop()`` at once, on the e-stop's own connection where there is one (not under :attr:`io`, nor
        the SDK's command lock of :attr:`api`: a stalled call must not delay it), then latch."""
        self.estopped, self.enabled = True, False  # first: the watchdog and the loop refuse from here on
        other = self.estop_api
        (other if other is not None and other.connected else self.api).emergency_stop()
        self.safety.episode_flagged = True
        self.guards.fire("estop", error=True)
        if self.on_abort is not None:
            self.on_abort()

    def on_error_warn(self, data: dict) -> None:
        """The SDK's report thread: a controller error aborts at once."""
        code = int(data.get("error_code") or 0)
        if code:
            log.error("xArm controller error %d: %s", code, describe_code(code, controller=True))
            self.abort(f"sdk_error {code}")
        elif data.get("warn_code"):
            log.warning("xArm controller warning %s", data["warn_code"])


def _ordered(boundary) -> list[int]:
    """A TCP boundary as the SDK sends it: each axis ``(max, min)`` (``XArm.set_reduced_tcp_boundary`` swaps a pair)."""
    b = [int(v) for v in boundary]
    return [max(b[0], b[1]), min(b[0], b[1]), max(b[2], b[3]), min(b[2], b[3]), max(b[4], b[5]), min(b[4], b[5])]
