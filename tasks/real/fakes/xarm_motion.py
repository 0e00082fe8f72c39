"""The xArm controller's joint motion in its two servo modes, as both fakes of the controller run it
(:class:`tasks.real.fakes.xarm_controller.FakeController` on TCP, :class:`tasks.real.fakes.xarm_sdk.FakeXArmAPI`
in process): mode 1 (:func:`servo_j`: each target at the full joint speed at once) and mode 6, joint
online trajectory planning (:func:`online_plan`: under the command's speed and acceleration limits).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["servo_j", "online_plan", "table_name"]


def table_name(serial) -> str:
    """The joint table a fake arm of this serial moves within: the SDK's choice (:func:`tasks.real.xarm_safety.
    table_for_serial`), and the standard ``"X4"`` for a serial that is not an xArm7's (a fake of another arm still
    runs, for the env to refuse)."""
    from tasks.real.xarm_safety import table_for_serial

    try:
        return table_for_serial(serial)
    except ValueError:
        return "X4"


def servo_j(q, v, target, vmax, dt: float, substep: float = 0.001):
    """Servo mode 1 over ``dt`` s: each joint goes to ``target`` at ``vmax`` at once (no acceleration limit), in
    ``substep`` s steps. Returns ``(q, v, peak acceleration, peak speed)``."""
    n = max(1, math.ceil(dt / substep))
    h, peak, fastest = dt / n, 0.0, 0.0
    for _ in range(n):
        step = np.clip(target - q, -vmax * h, vmax * h)
        q, v_new = q + step, step / h
        peak, fastest = max(peak, float(np.abs(v_new - v).max()) / h), max(fastest, float(np.abs(v_new).max()))
        v = v_new
        if not np.abs(v).any():
            break
    return q, v, peak, fastest


def online_plan(q, v, target, vmax, amax, dt: float, substep: float = 0.001):
    """Joint online trajectory planning (mode 6) over ``dt`` s: each joint goes toward ``target`` from position ``q``
    and velocity ``v`` (float64 [7]) at most ``vmax`` rad/s and ``amax`` rad/s^2, slowing so that it stops at the
    target (the fastest speed that can still stop there is sqrt(2 a |e|)); integrated in ``substep`` s steps.
    Returns ``(q, v, peak acceleration, peak speed)``.

    Example:
        >>> q, v, acc, speed = online_plan(np.zeros(7), np.zeros(7), np.full(7, 0.1), 1.0, 2.5, 1.0)
        >>> bool(np.allclose(q, 0.1, atol=1e-4) and np.allclose(v, 0, atol=1e-2)), acc <= 2.5 + 1e-9, speed <= 1.0
        (True, True, True)
    """
    q, v, target = (np.array(x, dtype=np.float64) for x in (q, v, target))
    n = max(1, math.ceil(dt / substep))
    h, peak, fastest = dt / n, 0.0, 0.0
    for _ in range(n):
        e = target - q
        want = np.sign(e) * np.minimum(vmax, np.sqrt(2.0 * amax * np.abs(e)))
        dv = np.clip(want - v, -amax * h, amax * h)
        v = np.clip(v + dv, -vmax, vmax)
        q = q + v * h
        peak, fastest = max(peak, float(np.abs(dv).max()) / h), max(fastest, float(np.abs(v).max()))
        near = (np.abs(target - q) < amax * h * h) & (np.abs(v) <= amax * h)
        q[near], v[near] = target[near], 0.0
        if near.all():  # at rest on the target
            break
    return q, v, peak, fastest
