"""Human hand keypoints -> Allegro joint angles, for teleoperated demos (dex-retargeting).

:class:`HandRetargeter` maps 21 human hand keypoints (the MediaPipe / Quest layout, below) to the
16 joint angles of the project's Allegro hand, in :data:`tasks.sim.hand.HAND_JOINTS` order and
within its joint limits. The solver is dex-retargeting's (the ``[retarget]`` extra:
``pip install -e '.[retarget]' -c constraints.txt``), run on a URDF generated from the hand's own
MJCF (:func:`tasks.robots.allegro_urdf.allegro_urdf`), with the two teleoperation methods it ships
for the Allegro:

- ``"vector"``: the robot's wrist -> fingertip vectors match the human's (thumb, index, middle,
  ring -> ``th``, ``ff``, ``mf``, ``rf``), times ``scaling``;
- ``"dexpilot"``: the same plus the fingertip -> fingertip vectors, with DexPilot's pinch prior
  (a thumb-finger pair closer than 3 cm is drawn together, released past 5 cm).

Both solve with the previous frame's answer as the start point (warm start); :meth:`HandRetargeter.reset`
starts a new stream.

**Keypoint layout** (float ``[21, 3]`` in metres, or ``[T, 21, 3]`` for a stream): wrist 0; thumb
1-4 (CMC, MCP, IP, tip); index 5-8, middle 9-12, ring 13-16, pinky 17-20 (MCP, PIP, DIP, tip).
The Allegro has no pinky: points 17-20 only help fix the frame.

**Frames.** Keypoints may come in any right-handed metric frame (a camera's, MediaPipe's world
landmarks centred near the hand's middle, a headset's): the retargeter builds the *hand frame*
from the points themselves (:func:`to_hand_frame`) and solves there. Its origin is the wrist
(point 0); ``z`` points from the wrist to the middle MCP (9); ``y`` is the index-to-pinky MCP
direction (5 - 17) made orthogonal to ``z``, toward the index finger; ``x = y × z``, the palm
normal, out of the palm. The robot's palm frame has the same axes (``x`` palm normal out of the
grasping side, ``y`` toward ``ff``, ``z`` toward the fingertips; the MJCF ``palm`` body, mounted
with quat 0 1 0 1: palm up, fingers along world ``+x``), with the human wrist at the URDF's
``wrist`` link (the palm's proximal edge), so hand-frame vectors are the robot's targets directly.
The construction assumes a **right** hand in a right-handed frame: mirror a left hand, or points
from a mirrored (selfie) image, first (``keypoints * [-1, 1, 1]``), or its palm normal comes out
of the back of the hand.

:func:`allegro_keypoints` writes the Allegro's own pose in this layout and frame (tests, benchmarks,
checking a setup): points 1-3 of a finger are the origins of its ``j1``, ``j2``, ``j3`` bodies,
point 4 its tip site; the pinky repeats the ring finger one finger spacing further
(``ring + (ring - middle)``, point by point).

Example:
    >>> import numpy as np
    >>> from tasks.sim.hand import HAND_HOME
    >>> kp = allegro_keypoints(HAND_HOME)                 # [21, 3], as a tracker would give them
    >>> rt = HandRetargeter("vector", scaling=1.0)       # 1.0: the points are Allegro-sized already
    >>> q = rt.retarget(kp)                              # [16] rad, HAND_JOINTS order
    >>> bool(np.abs(allegro_keypoints(q)[[4, 8, 12, 16]] - kp[[4, 8, 12, 16]]).max() < 0.01)
    True
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

from mvp_tr.core.errors import UserError
from tasks.robots.allegro_urdf import ALLEGRO_XML, WRIST_LINK, allegro_urdf, wrist_position
from tasks.sim.hand import FINGERS, HAND_JOINTS

__all__ = ["METHODS", "NUM_KEYPOINTS", "INSTALL", "HandRetargeter", "to_hand_frame", "allegro_keypoints"]

METHODS = ("vector", "dexpilot")
NUM_KEYPOINTS = 21
INSTALL = "pip install -e '.[retarget]' -c constraints.txt"
#: human finger (thumb, index, middle, ring) -> Allegro fingertip link, in dex-retargeting's order
_TIP_LINKS = ("th_tip", "ff_tip", "mf_tip", "rf_tip")
_HUMAN_TIPS = (4, 8, 12, 16)
#: first keypoint of each Allegro finger in the human layout (thumb 1, index 5, middle 9, ring 13)
_FIRST_POINT = {"th": 1, "ff": 5, "mf": 9, "rf": 13}


def _check_keypoints(keypoints, shape: tuple) -> np.ndarray:
    want = "[21, 3]" if len(shape) == 2 else "[T, 21, 3]"
    try:
        kp = np.asarray(keypoints, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise UserError(f"keypoints must be a float array of shape {want} (21 hand points in metres): {e}") from None
    if kp.ndim != len(shape) or kp.shape[-2:] != (NUM_KEYPOINTS, 3):
        raise UserError(f"keypoints must be a float array of shape {want} (21 hand points in metres, the MediaPipe "
                        f"layout), got shape {list(kp.shape)}" + ("; use retarget_sequence for a [T, 21, 3] stream"
                                                                  if len(shape) == 2 and kp.ndim == 3 else ""))
    bad = ~np.isfinite(kp).all(axis=-1)
    if bad.any():
        where = np.argwhere(bad)[:5].tolist()
        raise UserError(f"keypoints hold NaN or inf at {'point' if kp.ndim == 2 else '[frame, point]'} "
                        f"{where}: drop or fill the frames with missing detections before retargeting")
    return kp


def to_hand_frame(keypoints) -> np.ndarray:
    """Keypoints ``[..., 21, 3]`` (any right-handed frame, metres) -> the same points in the hand
    frame (origin the wrist, ``z`` to the middle MCP, ``y`` toward the index, ``x`` the palm normal).

    Raises:
        ValueError: the wrist and middle MCP coincide, or the index and pinky MCPs lie on that line.

    Example:
        >>> from tasks.sim.hand import HAND_HOME
        >>> kp = allegro_keypoints(HAND_HOME)
        >>> moved = kp @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]) + 0.3   # turned and shifted
        >>> bool(np.allclose(to_hand_frame(moved), kp))
        True
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    z = kp[..., 9, :] - kp[..., 0, :]                                   # [..., 3]
    y = kp[..., 5, :] - kp[..., 17, :]
    zn = np.linalg.norm(z, axis=-1, keepdims=True)
    z = z / np.where(zn > 0, zn, 1)
    y = y - (y * z).sum(-1, keepdims=True) * z
    yn = np.linalg.norm(y, axis=-1, keepdims=True)
    if (zn < 1e-6).any() or (yn < 1e-6).any():
        raise UserError("degenerate keypoints: the wrist (0) and middle MCP (9) coincide, or the index (5) and pinky "
                        "(17) MCPs lie on that line; the hand frame cannot be built")
    y = y / yn
    rot = np.stack([np.cross(y, z), y, z], axis=-1)                     # [..., 3, 3], columns: hand axes
    return (kp - kp[..., :1, :]) @ rot                                  # [..., 21, 3]


def allegro_keypoints(joint_angles, *, xml: str | os.PathLike = ALLEGRO_XML) -> np.ndarray:
    """The Allegro's own pose as 21 human-layout keypoints ``[..., 21, 3]`` in the hand frame (m).

    Forward kinematics of the MJCF (``mj_kinematics``) at ``joint_angles [..., 16]``
    (:data:`~tasks.sim.hand.HAND_JOINTS` order): point 0 the URDF's wrist point, points 1-3 of a
    finger the origins of its ``j1..j3`` bodies, point 4 its tip site; pinky = ring + (ring - middle).

    Example:
        >>> from tasks.sim.hand import HAND_HOME
        >>> kp = allegro_keypoints(HAND_HOME)
        >>> kp.shape, bool(np.allclose(kp[0], 0))
        ((21, 3), True)
    """
    q = np.asarray(joint_angles, dtype=np.float64)
    if q.shape[-1:] != (16,):
        raise UserError(f"joint_angles must have shape [..., 16] (HAND_JOINTS order), got {list(q.shape)}")
    model = mujoco.MjModel.from_xml_path(str(xml))
    data = mujoco.MjData(model)
    qadr = np.array([model.jnt_qposadr[model.joint(j).id] for j in HAND_JOINTS])
    palm, wrist = model.body("palm").id, wrist_position(model)
    bodies = {f: [model.joint(f"{f}j{i}").bodyid[0] for i in (1, 2, 3)] for f in FINGERS}
    flat = q.reshape(-1, 16)
    out = np.zeros((len(flat), NUM_KEYPOINTS, 3))
    for n, qn in enumerate(flat):
        data.qpos[qadr] = qn
        mujoco.mj_kinematics(model, data)
        rot, origin = data.xmat[palm].reshape(3, 3), data.xpos[palm]
        for f in FINGERS:
            k = _FIRST_POINT[f]
            world = np.vstack([data.xpos[bodies[f]], data.site_xpos[model.site(f"{f}_tip").id]])  # [4, 3]
            out[n, k:k + 4] = (world - origin) @ rot - wrist                # palm frame, origin at the wrist
        out[n, 17:21] = 2 * out[n, 13:17] - out[n, 9:13]
    return out.reshape(q.shape[:-1] + (NUM_KEYPOINTS, 3))


def _import_dex():
    try:
        from dex_retargeting.retargeting_config import RetargetingConfig
    except ImportError as e:
        raise UserError(f"hand retargeting needs the [retarget] extra (dex-retargeting; {e}): {INSTALL}") from None
    return RetargetingConfig


class HandRetargeter:
    """Human hand keypoints ``[21, 3]`` -> Allegro joint angles ``[16]`` with dex-retargeting.

    Args:
        method: ``"vector"`` (wrist -> fingertip vectors) or ``"dexpilot"`` (plus fingertip ->
            fingertip vectors and the pinch prior).
        scaling: robot-over-human size of the target vectors; 1.6 is dex-retargeting's Allegro
            value for an adult hand, 1.0 for points already at the Allegro's size
            (:func:`allegro_keypoints`).
        low_pass_alpha: dex-retargeting's low-pass filter on the output (``q += alpha * (new - q)``,
            smaller is smoother and slower); None (default) returns each frame's solution unfiltered.
        urdf: the hand's URDF; default :func:`~tasks.robots.allegro_urdf.allegro_urdf` (the cache).

    Attributes:
        joint_names: :data:`~tasks.sim.hand.HAND_JOINTS`, the order of every output.
        joint_limits: ``[16, 2]`` rad, as the URDF (= the MJCF) gives them; outputs lie within.

    Example:
        >>> from tasks.sim.hand import HAND_HOME
        >>> rt = HandRetargeter("dexpilot", scaling=1.0)
        >>> stream = allegro_keypoints(np.stack([HAND_HOME, HAND_HOME + 0.1]))   # [2, 21, 3]
        >>> rt.retarget_sequence(stream).shape
        (2, 16)
    """

    joint_names = HAND_JOINTS

    def __init__(self, method: str = "vector", *, scaling: float = 1.6, low_pass_alpha: float | None = None,
                 urdf: str | os.PathLike | None = None):
        if method not in METHODS:
            raise UserError(f"unknown retargeting method {method!r}; pick one of {list(METHODS)}")
        if not (isinstance(scaling, (int, float)) and scaling > 0):
            raise UserError(f"scaling={scaling!r} must be a positive number (1.6 for an adult hand on the Allegro)")
        if low_pass_alpha is not None and not (0 < low_pass_alpha <= 1):
            raise UserError(f"low_pass_alpha={low_pass_alpha!r} must be in (0, 1], or None for no filter")
        RetargetingConfig = _import_dex()
        cfg = {"type": method, "urdf_path": str(urdf or allegro_urdf()), "scaling_factor": float(scaling),
               "low_pass_alpha": -1.0 if low_pass_alpha is None else float(low_pass_alpha)}
        if method == "vector":
            cfg.update(target_origin_link_names=[WRIST_LINK] * 4, target_task_link_names=list(_TIP_LINKS),
                       target_link_human_indices=[[0] * 4, list(_HUMAN_TIPS)])
        else:  # DexPilot pairs links [wrist, *tips] with human points 4 * index: tips in thumb..ring order
            cfg.update(wrist_link_name=WRIST_LINK, finger_tip_link_names=list(_TIP_LINKS))
        self.method = method
        self._seq = RetargetingConfig.from_dict(cfg).build()
        names = list(self._seq.joint_names)
        missing = [j for j in HAND_JOINTS if j not in names]
        if missing:
            raise ValueError(f"the URDF {cfg['urdf_path']} lacks joints {missing}; is it the Allegro's "
                             "(tasks.robots.allegro_urdf)?")
        self._order = np.array([names.index(j) for j in HAND_JOINTS])      # ours[i] = dex's[_order[i]]
        self.joint_limits = np.asarray(self._seq.optimizer.robot.joint_limits)[self._order].copy()
        self._origin, self._task = np.asarray(self._seq.optimizer.target_link_human_indices)

    def reset(self, joint_angles=None) -> None:
        """Start a new stream: the next solve starts from ``joint_angles [16]`` (e.g. the hand's
        current state) or, by default, the middle of every joint's range; filter and pinch state cleared."""
        self._seq.reset()
        if self._seq.filter is not None:
            self._seq.filter.reset()
        if hasattr(self._seq.optimizer, "projected"):
            self._seq.optimizer.projected[:] = False
        if joint_angles is not None:
            q = np.asarray(joint_angles, dtype=np.float64)
            if q.shape != (16,) or not np.isfinite(q).all():
                raise UserError(f"joint_angles must be 16 finite angles in HAND_JOINTS order, got shape "
                                f"{list(q.shape)}")
            dex = np.zeros(len(self._order))
            dex[self._order] = np.clip(q, self.joint_limits[:, 0], self.joint_limits[:, 1])
            self._seq.set_qpos(dex)

    def retarget(self, keypoints) -> np.ndarray:
        """Joint angles ``[16]`` (rad, float64, :data:`HAND_JOINTS` order) for one frame of keypoints
        ``[21, 3]``, warm-started from the previous frame.

        Raises:
            ValueError: the keypoints are not ``[21, 3]``, hold NaN / inf, or are degenerate.
        """
        return self._solve(to_hand_frame(_check_keypoints(keypoints, (NUM_KEYPOINTS, 3))))

    def retarget_sequence(self, keypoints, *, reset: bool = True) -> np.ndarray:
        """Joint angles ``[T, 16]`` for a stream ``[T, 21, 3]``, each frame warm-started from the one
        before; ``reset=False`` continues from the last call. The whole stream is checked first."""
        hand = to_hand_frame(_check_keypoints(keypoints, (-1, NUM_KEYPOINTS, 3)))
        if reset:
            self.reset()
        return np.stack([self._solve(h) for h in hand]) if len(hand) else np.zeros((0, 16))

    def _solve(self, hand: np.ndarray) -> np.ndarray:
        q = self._seq.retarget(hand[self._task] - hand[self._origin])    # [16] in the URDF's joint order
        # the optimiser's bounds are the limits +- 1e-3 rad: clip onto the hand's own
        return np.clip(q[self._order], self.joint_limits[:, 0], self.joint_limits[:, 1])
