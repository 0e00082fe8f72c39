"""Grasping helpers shared by the pick and push tasks: contact parameters, finger contact, poses."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

if TYPE_CHECKING:
    from tasks.sim.core import TaskCore

__all__ = ["GRIP_CONTACT", "GRIP_PRIORITY", "GRASP_DEPTH", "add_grip_pairs", "fingers_touch", "body_yaw",
           "grasp_height"]

# Grasped objects' contact parameters win over the fingers' defaults. MuJoCo's default solref
# (0.02 s) lets the light fingers sink ~1 cm into an object at 40 N and the grip creep; 0.008 s
# (2 physics steps) and dmax 0.99 keep it to a few mm. Written with ``priority`` (MuJoCo >= 2.3, kept
# in 4.1, which dropped ``solmix``): against the table, the robot's links and other objects a grasped
# geom's own solref / solimp / friction / condim are used, and :func:`add_grip_pairs` gives every
# finger-object pair an explicit contact with the friction and condim the two geoms mix to (their
# element-wise maximum, MuJoCo's rule for equal priority) and the object's solref / solimp.
GRIP_PRIORITY = 1
GRIP_CONTACT = dict(solref=[0.008, 1.0], solimp=[0.95, 0.99, 0.001, 0.5, 2.0], priority=GRIP_PRIORITY)


def _collides(geom) -> bool:
    return bool(geom.contype or geom.conaffinity)


def add_grip_pairs(spec: mujoco.MjSpec, finger_bodies=("left_finger", "right_finger")) -> int:
    """Add an explicit contact pair between each finger geom and each grasped-object geom
    (``priority == GRIP_PRIORITY``) of a scene spec; returns the number of pairs added.

    Each pair has the two geoms' element-wise maximum friction and condim (what MuJoCo mixes for
    geoms of equal priority) and the object's solref / solimp; MuJoCo then skips the dynamic contact
    of those two geoms. Unnamed finger geoms are named ``<finger body>_geom<i>``.
    """
    fingers = []
    for body_name in finger_bodies:
        for i, geom in enumerate(spec.body(body_name).find_all(mujoco.mjtObj.mjOBJ_GEOM)):
            if _collides(geom):
                geom.name = geom.name or f"{body_name}_geom{i}"
                fingers.append(geom)
    finger_names = {g.name for g in fingers}
    objects = [g for g in spec.geoms if g.priority == GRIP_PRIORITY and _collides(g) and g.name not in finger_names]
    pairs = 0
    for obj in objects:
        if not obj.name:
            raise ValueError("a grasped-object geom (GRIP_CONTACT) needs a name for its finger contact pairs")
        for finger in fingers:
            if not (obj.contype & finger.conaffinity or finger.contype & obj.conaffinity):
                continue
            slide, spin, roll = np.maximum(obj.friction, finger.friction)
            spec.add_pair(geomname1=obj.name, geomname2=finger.name, condim=max(obj.condim, finger.condim),
                          friction=[slide, slide, spin, roll, roll], solref=obj.solref, solimp=obj.solimp,
                          margin=max(obj.margin, finger.margin), gap=max(obj.gap, finger.gap))
            pairs += 1
    return pairs


GRASP_DEPTH = 0.005  # TCP this far below the object's centre (never below 8 mm above the table)


def fingers_touch(core: TaskCore, body: str) -> bool:
    """Whether both gripper fingers are in contact with ``body`` (any of its geoms) right now.

    Example:
        >>> from tasks import make_sim
        >>> core = make_sim("pick_cube", image_size=32)
        >>> _ = core.reset()
        >>> fingers_touch(core, "cube")
        False
    """
    m, d = core.model, core.data
    if d.ncon == 0:
        return False
    bodies = m.geom_bodyid[d.contact.geom[: d.ncon]]  # [ncon, 2]
    target = m.body(body).id
    left, right = core.finger_bodies
    touched = set()
    for b1, b2 in bodies:
        if b1 == target:
            touched.add(b2)
        elif b2 == target:
            touched.add(b1)
    return left in touched and right in touched


def body_yaw(core: TaskCore, body: str) -> float:
    """Yaw (rad, about world z) of a body's x axis."""
    rot = core.data.body(body).xmat.reshape(3, 3)
    return math.atan2(rot[1, 0], rot[0, 0])


def grasp_height(centre_z: float) -> float:
    """TCP height for a side grasp of an object whose centre is at ``centre_z`` (m)."""
    return max(centre_z - GRASP_DEPTH, 0.008)
