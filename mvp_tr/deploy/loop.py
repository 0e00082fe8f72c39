"""Running a deployed policy: one episode at the robot's rate, with a live preview and the operator's keys.

:func:`run_episode` steps any torchrl env with a composed actor (:func:`mvp_tr.deploy.policies.load_actor`). A real
env paces its own ``step`` (its ``RateLoop``, 5 Hz) and lists the guards of the last step in
``env.core.guards``; for a simulated one the safety layer's counts stand in. :class:`Preview` keeps the
camera frame and the action on screen and in a PNG; :class:`TerminalKeys` reads ``q`` without blocking;
:class:`KeyListener` reads the keys in a thread of its own and stops the robot the moment the stop key
arrives, not when the control loop next looks between two steps."""

from __future__ import annotations

import contextlib
import logging
import os
import select
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mvp_tr.core import keys

__all__ = ["Episode", "Preview", "TerminalKeys", "KeyListener", "STOP_KEYS", "run_episode", "stop_robot"]

log = logging.getLogger(__name__)
STOP_KEYS = ("q", "Q", "\x1b")  # the operator's e-stop keys (q, Esc)
# guards after which an episode does not go on (the robot is stopped or its state unknown)
TERMINATING = ("estop", "sdk_error", "disconnected", "camera_error", "comm_fault", "comm_timeout", "can_error",
               "over_temperature")


@dataclass
class Episode:
    """What one episode did: ``stopped`` is ``success``, ``step limit``, ``done``, ``guard: <name>``,
    ``operator (q|Ctrl-C): e-stop`` or ``operator: ended, holding``; ``guards`` per step; the actor's latency per step (ms); the env's
    loop period statistics over the episode (``{}`` for an env without a ``RateLoop``)."""

    steps: int = 0
    success: bool = False
    stopped: str = ""
    guards: list[list[str]] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    periods: dict = field(default_factory=dict)

    def guard_counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for g in (g for step in self.guards for g in step):
            out[g] = out.get(g, 0) + 1
        return out


def _display() -> bool:
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class Preview:
    """The live view of a deployed policy: the camera frame beside a bar plot of its action per joint.

    Every :meth:`update` composes the view with Pillow (a few ms, so it fits the control period) and
    rewrites ``path`` (a PNG, atomically: a viewer never reads half a file); where a display is
    available (``window=None``: ``$DISPLAY`` / Wayland / macOS / Windows) it also refreshes a matplotlib
    window without blocking. Headless it only writes the PNG; a window that fails to open is logged and
    dropped.

    Example:
        >>> p = Preview("run/preview.png", window=False)  # doctest: +SKIP
        >>> p.update(np.zeros((64, 64, 3), np.uint8), np.zeros(8), "step 0", cap=0.1)  # doctest: +SKIP
    """

    SIDE, WIDTH = 240, 320  # the frame's side and the bar plot's width, px

    def __init__(self, path: str | os.PathLike, *, window: bool | None = None):
        self.path = Path(path)
        self.window = _display() if window is None else bool(window)
        self._fig = self._im = None

    def render(self, frame: np.ndarray, action: np.ndarray, text: str, *, cap: float = 1.0) -> np.ndarray:
        """The view, uint8 RGB ``[SIDE + 20, SIDE + WIDTH, 3]``, of ``frame`` uint8 ``[H, W, 3]`` and ``action`` ``[A]``."""
        from PIL import Image, ImageDraw, ImageFont

        s, w = self.SIDE, self.WIDTH
        view = Image.new("RGB", (s + w, s + 20), (255, 255, 255))
        view.paste(Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8)).resize((s, s), Image.BOX), (0, 20))
        draw = ImageDraw.Draw(view)
        small, font = ImageFont.load_default(9), ImageFont.load_default(11)
        action = np.nan_to_num(np.asarray(action, dtype=np.float64).ravel(), nan=0.0)
        zero, half, slot = 20 + s // 2, s // 2 - 16, (w - 20) // max(len(action), 1)
        draw.line([(s + 10, zero), (s + w - 10, zero)], fill=(0, 0, 0))
        for i, a in enumerate(action):
            x0, h = s + 10 + i * slot + 2, int(round(half * float(np.clip(a / cap, -1, 1))))
            colour = (200, 40, 40) if abs(a) >= cap * (1 - 1e-6) else (31, 119, 180)  # at the cap: red
            draw.rectangle([(x0, min(zero, zero - h)), (x0 + slot - 4, max(zero, zero - h))], fill=colour)
            draw.text((x0, 20 + s - 4), f"j{i + 1}", fill=(0, 0, 0), font=small, anchor="ls")
        draw.text((s + 10, 34), f"+/-{cap:g}", fill=(90, 90, 90), font=small, anchor="ls")
        draw.text((4, 14), text[:80], fill=(0, 0, 0), font=font, anchor="ls")
        return np.array(view)  # writable, as callers may draw on it

    def update(self, frame: np.ndarray, action: np.ndarray, text: str, *, cap: float = 1.0) -> None:
        """Show ``frame`` (uint8 ``[H, W, 3]``) and ``action`` (``[A]``) under the title ``text``."""
        from PIL import Image

        img = self.render(frame, action, text, cap=cap)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        Image.fromarray(img).save(tmp, format="PNG", compress_level=1)  # fast: rewritten every step
        os.replace(tmp, self.path)
        if self.window:
            self._show(img)

    def _show(self, img: np.ndarray) -> None:
        try:
            import matplotlib.pyplot as plt

            if self._fig is None:
                if plt.get_backend().lower() in ("agg", "pdf", "ps", "svg", "pgf", "cairo", "template"):
                    raise RuntimeError(f"matplotlib backend {plt.get_backend()} draws no window")
                self._fig = plt.figure("mvp_tr deploy", figsize=(img.shape[1] / 80, img.shape[0] / 80))
                self._im = self._fig.add_axes((0, 0, 1, 1)).imshow(img)
                self._im.axes.set_axis_off()
                plt.show(block=False)
            self._im.set_data(img)
            self._fig.canvas.draw_idle()
            self._fig.canvas.flush_events()
        except Exception as e:  # noqa: BLE001  (no usable display after all: the PNG is the preview)
            log.warning("no preview window (%s); the preview is %s", e, self.path)
            self.window = False

    def close(self) -> None:
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = self._im = None


class TerminalKeys:
    """Key presses from the terminal without blocking: ``with TerminalKeys() as poll: poll() -> str | None``.

    Inside the block the terminal is in cbreak mode (a key counts without Enter; the teleop's
    :class:`tasks.real.teleop_devices.TerminalKeys`); it is restored on exit. ``poll`` answers the
    stop key (``q`` / Esc) if one was typed since the last call, else the last key typed, else None;
    without a terminal (a pipe, a test) always None.
    """

    def __init__(self, stream=None):
        self.stream = stream if stream is not None else sys.stdin
        self._keys = None

    def __enter__(self) -> Callable[[], str | None]:
        if hasattr(self.stream, "isatty") and self.stream.isatty() and sys.platform != "win32":
            from tasks.real.teleop_devices import TerminalKeys as Keys

            self._keys = Keys(self.stream.fileno())
            self._keys.start()
        return self.poll

    def wait(self, timeout_s: float) -> None:
        """Block until a key is typed or ``timeout_s`` has passed (without a terminal: sleep ``timeout_s``)."""
        if self._keys is None or self._keys.fd is None:
            time.sleep(timeout_s)
        else:
            select.select([self._keys.fd], [], [], timeout_s)

    def poll(self) -> str | None:
        typed = self._keys() if self._keys is not None else ""
        for stop in ("q", "\x1b"):
            if stop in typed:
                return stop
        return typed[-1] if typed else None

    def __exit__(self, *exc) -> None:
        if self._keys is not None:
            self._keys.close()
            self._keys = None


class KeyListener:
    """The operator's keys, read in a thread of their own: a stop key calls ``on_stop`` (the robot's ``stop()``) from
    that thread the moment it is read; the control loop only learns of it (:attr:`stopped`) between two steps. A
    step is a 200 ms period, and a stalled SDK call longer: polled between steps, the stop waited for both.

    ``with KeyListener(source, on_stop) as keys:`` starts and stops the thread; ``keys.take()`` answers the stop key
    once it came, else the last other key since the last call (None: none).

    Args:
        source: the keys: ``() -> str | None`` (the keys typed since the last call, e.g. :meth:`TerminalKeys.poll`, or
            a script); one with a ``wait(timeout_s)`` (a :class:`TerminalKeys`) is waited on, so a key is read when it
            is typed; any other is read every ``interval_s``. A source that raises (a script run out) ends listening.
        on_stop: called once, in the listener's thread, when a stop key is read.
        stop_keys: the keys that stop (:data:`STOP_KEYS`).
        interval_s: the longest time between two reads.

    Attributes:
        stopped: the stop key read (None: none yet); key_time, stop_time: ``time.monotonic()`` when it was read and
        when ``on_stop`` returned; error: what ``on_stop`` raised (None: nothing).

    Example:
        >>> stops = []
        >>> with KeyListener(iter([None, "x", "q"]).__next__, lambda: stops.append(1), interval_s=0.001) as keys:
        ...     _ = keys.wait_stopped(1.0)
        >>> keys.stopped, stops, keys.take()
        ('q', [1], 'q')
    """

    def __init__(self, source: Callable[[], str | None], on_stop: Callable[[], None], *,
                 stop_keys: tuple[str, ...] = STOP_KEYS, interval_s: float = 0.002):
        self.source, self.on_stop, self.stop_keys, self.interval_s = source, on_stop, tuple(stop_keys), float(interval_s)
        self._wait = getattr(getattr(source, "__self__", None), "wait", None)  # a TerminalKeys' poll: wait on its fd
        self.stopped: str | None = None
        self.key_time = self.stop_time = None
        self.error: BaseException | None = None
        self._last: str | None = None
        self._lock, self._done, self._stop_seen = threading.Lock(), threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="operator-keys")

    def __enter__(self) -> KeyListener:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._done.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def _run(self) -> None:
        while not self._done.is_set():
            if self._wait is not None:
                self._wait(self.interval_s * 25)
            else:
                self._done.wait(self.interval_s)
            try:
                typed = self.source()
            except Exception as err:  # noqa: BLE001  (a script run out, a closed terminal: no more keys)
                if not isinstance(err, StopIteration):
                    log.warning("the operator's keys are not read any more (%s)", err)
                return
            if not typed:
                continue
            now = time.monotonic()
            stop = next((k for k in self.stop_keys if k in typed), None)
            if stop is None:
                with self._lock:
                    self._last = typed[-1]
                continue
            self.key_time = now
            try:
                self.on_stop()
            except Exception as err:  # noqa: BLE001  (said, and the loop still ends the episode)
                log.exception("the e-stop failed")
                self.error = err
            self.stop_time = time.monotonic()
            self.stopped = stop
            self._stop_seen.set()
            return  # after a stop nothing more is read

    def take(self) -> str | None:
        """The stop key once one came, else the last other key since the last call (None: none)."""
        if self.stopped is not None:
            return self.stopped
        with self._lock:
            key, self._last = self._last, None
        return key

    def wait_stopped(self, timeout_s: float) -> bool:
        """Block until a stop key has been handled (True) or ``timeout_s`` has passed (False)."""
        return self._stop_seen.wait(timeout_s)


def stop_robot(env) -> None:
    """The software e-stop of the robot under ``env`` (its :class:`tasks.real.base.Robot` core's ``stop()``); a
    warning for an env with no robot under it (nothing to stop)."""
    from tasks.real.base import robot_core

    robot = robot_core(env)
    if robot is None:
        log.warning("%s has no robot under it: nothing to stop", type(env).__name__)
    else:
        robot.stop()


def _fmt(x) -> str:
    return "[" + " ".join(f"{v:+.3f}" for v in np.asarray(x, dtype=np.float64).ravel()) + "]"


def _step_guards(core, before: dict) -> list[str]:
    """The env's own guard list of the last step, else the safety-layer kinds that counted up in it."""
    guards = getattr(core, "guards", None)
    if guards is not None:
        return [str(g) for g in guards]
    counts = dict(getattr(getattr(core, "safety", None), "counts", None) or {})
    return [k for k, v in counts.items() if v > before.get(k, 0)]


def _summary(guards: list[str]) -> str:
    """``"stall, watchdog_hold x5"``: each guard once, with its count."""
    counts = {g: guards.count(g) for g in dict.fromkeys(guards)}
    return ", ".join(g if n == 1 else f"{g} x{n}" for g, n in counts.items()) or "-"


def run_episode(env, actor, *, max_steps: int | None = None, echo: Callable[[str], None] = print,
                verbose: bool = False, preview: Preview | None = None, poll_key=None) -> Episode:
    """Reset ``env`` and step ``actor`` on it until done, ``max_steps``, an operator key or a terminating guard.

    The actor (and the preview) run once on a zero observation before the reset, so their cold start
    (allocation, kernel selection) is not inside the control loop (the policy-latency bound, ``docs/reliability.md``).

    Args:
        env: a torchrl env with the task keys (``tasks.real.xarm.make_xarm_env(...)``, ``tasks.make_env(...)``).
        actor: ``TensorDict -> TensorDict`` writing ``"action"`` (:func:`mvp_tr.deploy.policies.load_actor`).
        max_steps: step limit (default: the env's ``max_steps``).
        echo: where the per-step lines go (``verbose``: step, action, the target commanded, the guards that fired).
        preview: a :class:`Preview` updated every step with the policy camera's frame and the action.
        poll_key: ``() -> str | None`` or a context manager giving one (:class:`TerminalKeys`), read by a
            :class:`KeyListener` thread from before the reset on. ``q`` or Esc stops the robot through the env's
            the robot's ``stop()`` the moment it is read, even in the middle of a step or the reset's ramp (Ctrl-C stops it
            too); space or Enter ends the episode with the robot holding its pose (``hold()``) after the step.

    Returns:
        :class:`Episode`.
    """
    from mvp_tr.core.runtime import flush_denormal

    core = getattr(env, "core", env)
    loop = getattr(core, "loop", None)
    max_steps = int(max_steps or getattr(env, "max_steps", 0) or 50)
    in_keys = list(actor.in_keys)
    camera = next((k for k in in_keys if isinstance(k, tuple) and k[:2] == (keys.OBSERVATION, "image")), None)
    device = next(iter(actor.parameters()), torch.empty(0)).device  # a parameter-free actor: the CPU
    cap = float(torch.as_tensor(env.action_spec.space.high).abs().max()) if hasattr(env.action_spec, "space") else 1.0

    def act(td):
        with torch.no_grad(), flush_denormal():
            return actor(td.select(*in_keys).to(device)).get(keys.ACTION).to(env.device)

    zero = env.observation_spec.zero()
    warm = act(zero)  # the cold start, outside the loop
    if preview is not None and camera is not None:
        preview.update(zero.get(camera).cpu().numpy(), warm.cpu().numpy(), "warming up", cap=cap)
    ep = Episode(stopped="step limit")
    first, late = (len(loop.periods), loop.overruns) if loop is not None else (0, 0)
    ctx = poll_key if hasattr(poll_key, "__enter__") else contextlib.nullcontext(poll_key)
    with ctx as poll, (KeyListener(poll, lambda: stop_robot(env)) if poll is not None else contextlib.nullcontext()) as listener:
        try:
            try:
                td = env.reset()
            except Exception:
                if listener is None or listener.stopped is None:
                    raise
                log.warning("the reset ended by the operator's e-stop", exc_info=True)  # e.g. the ramp's command refused
                ep.stopped = f"operator ({listener.stopped.lower().replace(chr(27), 'Esc')}): e-stop"
                return ep
            if loop is not None:  # the reset's ramp is not the episode's
                first, late = len(loop.periods), loop.overruns
            for step in range(max_steps):
                if listener is not None and listener.stopped is not None:  # during the reset or the last step's wait
                    ep.stopped = f"operator ({listener.stopped.lower().replace(chr(27), 'Esc')}): e-stop"
                    break
                t0 = time.perf_counter()
                action = act(td)
                ep.latency_ms.append((time.perf_counter() - t0) * 1e3)
                before = dict(getattr(getattr(core, "safety", None), "counts", None) or {})
                td.set(keys.ACTION, action)
                nxt = env.step(td).get(keys.NEXT)
                guards = _step_guards(core, before)
                ep.guards.append(guards)
                ep.steps = step + 1
                ep.success = ep.success or bool(nxt.get(keys.SUCCESS).any())
                if verbose:
                    sent = getattr(core, "target", None)
                    echo(f"step {step:3d}  action {_fmt(action)}  sent {_fmt(sent) if sent is not None else '-'}  "
                         f"guards: {_summary(guards)}")
                if preview is not None and camera is not None:
                    preview.update(nxt.get(camera).cpu().numpy(), action.cpu().numpy(),
                                   f"step {step}  guards: {_summary(guards)}", cap=cap)
                key = listener.take() if listener is not None else None
                if key in STOP_KEYS:  # the listener has already stopped the robot
                    ep.stopped = f"operator ({key.lower().replace(chr(27), 'Esc')}): e-stop"
                    break
                if key in (" ", "\n", "\r"):
                    getattr(core, "hold", lambda: None)()
                    ep.stopped = "operator: ended, holding"
                    break
                fatal = [g for g in guards if g.split()[0] in TERMINATING]
                if bool(nxt.get(keys.DONE).any()) or fatal:
                    ep.stopped = ("success" if ep.success else f"guard: {fatal[0]}" if fatal else
                                  "step limit" if bool(nxt.get(keys.TRUNCATED, torch.zeros(1)).any()) else "done")
                    break
                td = nxt
        except KeyboardInterrupt:
            stop_robot(env)
            ep.stopped = "operator (Ctrl-C): e-stop"
    if loop is not None and len(loop.periods) > first:
        ms = np.asarray(loop.periods[first:]) * 1e3
        ep.periods = {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                      "max_ms": float(ms.max()), "overruns": loop.overruns - late, "n": int(ms.size)}
    return ep
