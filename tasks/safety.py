"""The action safety layer: one code path for every simulated embodiment and, later, the real robots.

Every action goes through :meth:`SafetyLayer.apply` before it reaches the servos. The layer

1. **rejects** an action that is not a finite 8-vector (wrong shape, NaN, inf, not numeric): the joint
   target is held unchanged and the episode is flagged (``SafetyLayer.episode_flagged``; the torchrl env
   reports it as ``("next", "safety_violation")``, sticky until the next reset);
2. **clips the per-step delta** to ``max_delta`` rad for each arm joint and ``gripper_max_delta`` for the
   normalised gripper command (0.1 rad per 200 ms = 0.5 rad/s, far under the servo
   mode's 180 deg/s);
3. **clips the new target** to the xArm7 joint table minus ``margin`` rad (``table="X4"`` standard,
   ``"X4_1305"`` for serial numbers 1305-8499, from xarm-python-sdk ``XCONF.Robot.JOINT_LIMITS``;
   ``docs/tasks.md``, the safety layer) and the gripper to [0, 1].

Each intervention is counted by kind in ``SafetyLayer.counts`` (one count per step and kind) and
logged once per kind at WARNING level.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["JOINT_TABLES", "JointSafetyLayer", "SafetyLayer", "StepReport", "joint_table"]

log = logging.getLogger(__name__)

_2PI = 2.0 * math.pi
# (lower, upper) in rad for J1..J7, from xarm-python-sdk XCONF.Robot.JOINT_LIMITS[7].
JOINT_TABLES: dict[str, tuple[tuple[float, float], ...]] = {
    "X4": (
        (-_2PI, _2PI),
        (-2.059488, 2.094395),
        (-_2PI, _2PI),
        (-0.191986, 3.92699),
        (-_2PI, _2PI),
        (-1.692969, math.pi),
        (-_2PI, _2PI),
    ),
    "X4_1305": (
        (-_2PI, _2PI),
        (-2.042035, 2.024581),
        (-_2PI, _2PI),
        (-0.10472, 3.92699),
        (-_2PI, _2PI),
        (-1.692969, math.pi),
        (-_2PI, _2PI),
    ),
}

KINDS = ("bad_shape", "nonfinite", "delta_clipped", "limit_clipped")


def joint_table(table: str) -> np.ndarray:
    """Joint limits of an xArm7 controller table as a float64 array ``[7, 2]`` (lower, upper).

    Args:
        table: ``"X4"`` (standard) or ``"X4_1305"`` (serial numbers 1305-8499).

    Example:
        >>> joint_table("X4")[1]
        array([-2.059488,  2.094395])
    """
    if table not in JOINT_TABLES:
        raise ValueError(f"unknown xArm7 joint table {table!r}; choose one of {sorted(JOINT_TABLES)}")
    return np.asarray(JOINT_TABLES[table], dtype=np.float64)


@dataclass
class StepReport:
    """What the safety layer did to one action (all False when it passed untouched)."""

    rejected: bool = False
    delta_clipped: bool = False
    limit_clipped: bool = False


class JointSafetyLayer:
    """Validates and clips delta joint-position actions for any robot with box-bounded joint targets.

    The one code path every embodiment shares (the xArm7 through :class:`SafetyLayer`, the Allegro
    hand, external benchmarks' command vectors): reject a non-finite or mis-shaped action (hold the
    target, flag the episode), cap each component's per-step change, clip the new target into
    ``[lower, upper]``.

    Args:
        lower, upper: float ``[n]`` bounds of the absolute target (limits already minus any margin).
        cap: float ``[n]`` (or a scalar) per-step cap on each component's change.
        label: what the bounds are, for the log line (``"the Allegro joint limits minus 0.02 rad"``).

    Attributes:
        lower, upper, cap: float64 ``[n]``; ``action_dim`` = n.
        counts: interventions so far by kind: ``bad_shape``, ``nonfinite``, ``delta_clipped``, ``limit_clipped``.
        episode_flagged: True once an action was rejected since the last :meth:`reset`.

    Example:
        >>> layer = JointSafetyLayer(lower=[-1.0, 0.0], upper=[1.0, 0.5], cap=0.2)
        >>> new, report = layer.apply([0.5, float("nan")], np.zeros(2))
        >>> new.tolist(), report.rejected, layer.episode_flagged
        ([0.0, 0.0], True, True)
    """

    def __init__(self, *, lower, upper, cap, label: str = "the joint limits"):
        lower, upper = np.asarray(lower, dtype=np.float64).reshape(-1), np.asarray(upper, dtype=np.float64).reshape(-1)
        if lower.shape != upper.shape or not lower.size or not (lower <= upper).all():
            raise ValueError(f"lower {lower.tolist()} and upper {upper.tolist()} must be equal-length bounds, lower <= upper")
        cap = np.broadcast_to(np.asarray(cap, dtype=np.float64), lower.shape).copy()
        if not (np.isfinite(cap).all() and (cap > 0).all()):
            raise ValueError(f"cap {cap.tolist()} must be positive and finite")
        self.lower, self.upper, self.cap = lower, upper, cap
        self.action_dim = int(lower.size)
        self.label = label
        self.counts = {kind: 0 for kind in KINDS}
        self.episode_flagged = False
        self._warned: set[str] = set()

    def reset(self) -> None:
        """Start a new episode: clears ``episode_flagged`` (the counters keep running)."""
        self.episode_flagged = False

    def clip_target(self, target: np.ndarray) -> np.ndarray:
        """Clip an absolute target ``[n]`` into ``[lower, upper]`` (no counting)."""
        return np.clip(np.asarray(target, dtype=np.float64), self.lower, self.upper)

    def apply(self, action, target: np.ndarray) -> tuple[np.ndarray, StepReport]:
        """Turn a delta action into the next safe absolute target.

        Args:
            action: anything array-like; valid only as ``action_dim`` finite numbers.
            target: current absolute target ``[n]``, assumed already safe.

        Returns:
            ``(new_target [n] float64, StepReport)``; on rejection ``new_target`` equals ``target``.
        """
        target = np.asarray(target, dtype=np.float64)
        report = StepReport()
        try:
            if hasattr(action, "detach"):  # torch tensor, without importing torch here
                action = action.detach().cpu().numpy()
            delta = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            delta = None
        if delta is None or delta.shape != (self.action_dim,):
            got = "non-numeric" if delta is None else f"shape {tuple(delta.shape)}"
            return target.copy(), self._reject("bad_shape", f"action of {got}, expected ({self.action_dim},)", report)
        if not np.isfinite(delta).all():
            return target.copy(), self._reject("nonfinite", "action contains NaN or inf", report)
        # np.minimum/np.maximum: same result as np.clip, a few microseconds cheaper on small vectors
        clipped = np.minimum(np.maximum(delta, -self.cap), self.cap)
        # float32 actions at the cap (e.g. float32(0.1) > 0.1) are clipped but not counted as interventions
        if (np.abs(delta) > self.cap * (1.0 + 1e-6)).any():
            report.delta_clipped = True
            self._count("delta_clipped", f"per-step delta clipped to the cap {self._cap_text()}")
        raw = target + clipped
        new = np.minimum(np.maximum(raw, self.lower), self.upper)
        if ((raw < self.lower - 1e-9) | (raw > self.upper + 1e-9)).any():
            report.limit_clipped = True
            self._count("limit_clipped", f"target clipped to {self.label}")
        return new, report

    def _cap_text(self) -> str:
        values = sorted(set(self.cap.tolist()))
        return " / ".join(f"{v:g}" for v in values)

    def _reject(self, kind: str, why: str, report: StepReport) -> StepReport:
        report.rejected = True
        self.episode_flagged = True
        self._count(kind, f"{why}: holding the current target and flagging the episode")
        return report

    def _count(self, kind: str, message: str) -> None:
        self.counts[kind] += 1
        if kind not in self._warned:
            self._warned.add(kind)
            log.warning("safety layer: %s (further %s events are only counted)", message, kind)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n={self.action_dim}, label={self.label!r}, counts={self.counts})"


class SafetyLayer(JointSafetyLayer):
    """Clips and validates delta joint-position actions for the xArm7 + gripper.

    Args:
        max_delta: per-step cap on each arm joint's target change (rad).
        gripper_max_delta: per-step cap on the normalised gripper command change (0 open .. 1 closed).
        margin: distance (rad) kept from each joint-table limit.
        table: joint table, ``"X4"`` or ``"X4_1305"``.

    Attributes:
        lower, upper: float64 ``[8]`` target bounds (7 joints after the margin, then gripper 0 / 1).
        counts: interventions so far by kind: ``bad_shape``, ``nonfinite``, ``delta_clipped``, ``limit_clipped``.
        episode_flagged: True once an action was rejected since the last :meth:`reset`.

    Example:
        >>> layer = SafetyLayer(max_delta=0.1)
        >>> target = np.zeros(8)
        >>> new, report = layer.apply(np.array([1.0, 0, 0, 0, 0, 0, 0, 0]), target)
        >>> float(new[0]), report.delta_clipped
        (0.1, True)
    """

    def __init__(self, *, max_delta: float = 0.1, gripper_max_delta: float = 0.25, margin: float = 0.05,
                 table: str = "X4"):
        if not (0.0 < max_delta <= 0.5):
            raise ValueError(f"max_delta={max_delta} rad/step is outside (0, 0.5]; pick e.g. 0.1")
        if not (0.0 < gripper_max_delta <= 1.0):
            raise ValueError(f"gripper_max_delta={gripper_max_delta} is outside (0, 1]; pick e.g. 0.25")
        if not (0.0 <= margin < 0.2):
            raise ValueError(f"margin={margin} rad is outside [0, 0.2); pick e.g. 0.05")
        limits = joint_table(table)
        self.table = table
        self.max_delta = float(max_delta)
        self.gripper_max_delta = float(gripper_max_delta)
        self.margin = float(margin)
        self.joint_limits = limits  # [7, 2] the controller's own table (no margin)
        super().__init__(lower=np.append(limits[:, 0] + margin, 0.0), upper=np.append(limits[:, 1] - margin, 1.0),
                         cap=np.append(np.full(7, self.max_delta), self.gripper_max_delta),
                         label=f"the {table} table minus {margin} rad")

    def __repr__(self) -> str:
        return (f"SafetyLayer(table={self.table!r}, max_delta={self.max_delta}, "
                f"gripper_max_delta={self.gripper_max_delta}, margin={self.margin}, counts={self.counts})")
