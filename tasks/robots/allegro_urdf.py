"""A URDF of the project's Allegro hand, generated from its compiled MJCF (for dex-retargeting).

dex-retargeting (the ``[retarget]`` extra, :mod:`tasks.retarget`) solves on a Pinocchio model,
which it loads from a URDF. Rather than keep a second description of the hand in sync by hand,
:func:`urdf_from_model` writes one from ``tasks/robots/allegro.xml`` as MuJoCo compiles it: every
body of the ``palm`` subtree becomes a link (mass, centre of mass and principal inertia from
``body_mass`` / ``body_ipos`` / ``body_iquat`` / ``body_inertia``), every hinge a ``revolute``
joint with the body's pose in its parent (``body_pos`` / ``body_quat``), the hinge axis
(``jnt_axis``), its range (``jnt_range``) and damping; boxes, spheres and cylinders become the same
URDF shapes, and a capsule (URDF has none) a cylinder with a sphere at each end, for both
``<visual>`` and ``<collision>``.

Fixed extra links (zero mass) mark the points retargeting needs:

- ``ff_tip``, ``mf_tip``, ``rf_tip``, ``th_tip``: one per MJCF site, at the site (the centre of
  the fingertip's distal sphere), in the finger's distal link;
- ``wrist`` (:data:`WRIST_LINK`): on the palm's mid-line at the proximal edge of the palm box,
  where a human hand's wrist keypoint maps (:func:`wrist_position`).

The root link is ``palm``; its frame is the MJCF palm body's: ``x`` the palm normal (out of the
grasping side), ``y`` toward the index finger, ``z`` toward the fingertips. Joint names are the
MJCF's (``ffj0`` ... ``thj3``). Effort limits are the most the position actuator can exert over the
joint's range (``kp`` x range width, or its ``forcerange`` where limited); the MJCF has no velocity
limit, so the URDF carries a nominal :data:`NOMINAL_VELOCITY` for tools that require the attribute.

The file is generated at run time (a few ms), by default into the cache (``$MVP_TR_HOME/robots``),
and rewritten only when its text changes.

Example:
    >>> import os, tempfile
    >>> os.environ["MVP_TR_HOME"] = tempfile.mkdtemp()
    >>> path = allegro_urdf()
    >>> path.name, "<joint name=\\"thj3\\" type=\\"revolute\\">" in path.read_text()
    ('allegro.urdf', True)
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.paths import cache_dir
from tasks.robots import ROBOTS_DIR

__all__ = ["ALLEGRO_XML", "WRIST_LINK", "NOMINAL_VELOCITY", "allegro_urdf", "urdf_from_model", "wrist_position"]

ALLEGRO_XML = ROBOTS_DIR / "allegro.xml"
WRIST_LINK = "wrist"
NOMINAL_VELOCITY = 2 * math.pi  # rad/s; not in the MJCF, written because URDF requires the attribute
_ROOT = "palm"


def wrist_position(model: mujoco.MjModel) -> np.ndarray:
    """The wrist point ``[3]`` in the palm frame: on the palm's mid-line (``x = y = 0``, the plane of
    the finger bases) at the proximal edge (``-z``) of the geom named ``palm``."""
    g = model.geom("palm")
    return np.array([0.0, 0.0, g.pos[2] - g.size[2]])


def allegro_urdf(path: str | os.PathLike | None = None, *, xml: str | os.PathLike = ALLEGRO_XML) -> Path:
    """Write the hand's URDF to ``path`` (default ``$MVP_TR_HOME/robots/allegro.urdf``) and return it.

    The text is generated from the compiled ``xml`` (:func:`urdf_from_model`); an existing file with
    the same text is left alone, anything else is replaced atomically.

    Args:
        path: where to write; a folder gets ``allegro.urdf`` inside it.
        xml: the hand's MJCF (the built-in ``tasks/robots/allegro.xml``).

    Example:
        >>> import tempfile
        >>> p = allegro_urdf(tempfile.mkdtemp())
        >>> p.read_text().count("type=\\"revolute\\"")
        16
    """
    model = mujoco.MjModel.from_xml_path(str(xml))
    text = urdf_from_model(model, name="mvp_tr_allegro",
                           extra_links={WRIST_LINK: (_ROOT, wrist_position(model))})
    if path is None:
        out = cache_dir("robots") / "allegro.urdf"
    else:
        out = Path(path).expanduser()
        if out.is_dir():
            out = out / "allegro.urdf"
    if not (out.is_file() and out.read_text() == text):
        atomic_write_text(text, out)
    return out


def urdf_from_model(model: mujoco.MjModel, *, root: str = _ROOT, name: str = "robot",
                    extra_links: dict[str, tuple[str, np.ndarray]] | None = None) -> str:
    """URDF text of the subtree of body ``root`` of a compiled MuJoCo model.

    Args:
        model: the compiled model; bodies of the subtree may hold at most one hinge each, at the
            body's origin (as the Allegro MJCF does), else ``ValueError``.
        root: the body that becomes the URDF's root link (its frame is the URDF's base frame).
        name: the ``<robot name>``.
        extra_links: ``{link: (parent link, position [3] in the parent)}``: fixed massless links,
            added beside one fixed link per site of the subtree (named after the site).
    """
    rid = model.body(root).id
    bodies = [b for b in range(model.nbody) if _in_subtree(model, b, rid)]
    out = [f'<?xml version="1.0"?>\n<robot name={quoteattr(name)}>']
    for b in bodies:
        out.append(_link(model, b))
    for b in bodies:
        if b != rid:
            out.append(_joint(model, b))
    fixed = [(model.site(s).name, model.body(int(model.site_bodyid[s])).name, model.site_pos[s], model.site_quat[s])
             for s in range(model.nsite) if int(model.site_bodyid[s]) in bodies]
    fixed += [(link, parent, np.asarray(pos, dtype=float), np.array([1.0, 0, 0, 0]))
              for link, (parent, pos) in (extra_links or {}).items()]
    for link, parent, pos, quat in fixed:
        out.append(f"  <link name={quoteattr(link)}/>")
        out.append(f'  <joint name={quoteattr(link + "_joint")} type="fixed">\n'
                   f'    <parent link={quoteattr(parent)}/>\n    <child link={quoteattr(link)}/>\n'
                   f"    {_origin(pos, quat)}\n  </joint>")
    out.append("</robot>\n")
    return "\n".join(out)


def _in_subtree(model: mujoco.MjModel, b: int, root: int) -> bool:
    while b != root and b != 0:
        b = int(model.body_parentid[b])
    return b == root


def _fmt(v, digits: int = 9) -> str:
    return " ".join(f"{float(x) + 0.0:.{digits}g}" for x in np.ravel(v))  # + 0.0: no "-0"


def _rpy(quat) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z: ``R = Rz(yaw) Ry(pitch) Rx(roll)``) of a MuJoCo quat."""
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, dtype=float))
    r = m.reshape(3, 3)
    cp = math.hypot(r[0, 0], r[1, 0])
    if cp > 1e-9:
        return np.array([math.atan2(r[2, 1], r[2, 2]), math.atan2(-r[2, 0], cp), math.atan2(r[1, 0], r[0, 0])])
    # pitch = +-90 degrees: roll and yaw share one axis; put it all in roll
    return np.array([math.atan2(-r[1, 2], r[1, 1]), math.copysign(math.pi / 2, -r[2, 0]), 0.0])


def _origin(pos, quat) -> str:
    return f'<origin xyz="{_fmt(pos)}" rpy="{_fmt(_rpy(quat))}"/>'


def _shapes(model: mujoco.MjModel, g: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``(URDF geometry element, pos, quat)`` in the body frame: a capsule is a cylinder + 2 spheres."""
    t, size, pos, quat = model.geom_type[g], model.geom_size[g], model.geom_pos[g], model.geom_quat[g]
    G = mujoco.mjtGeom
    if t == G.mjGEOM_BOX:
        return [(f'<box size="{_fmt(2 * size)}"/>', pos, quat)]
    if t == G.mjGEOM_SPHERE:
        return [(f'<sphere radius="{size[0]:.9g}"/>', pos, quat)]
    if t == G.mjGEOM_CYLINDER:
        return [(f'<cylinder radius="{size[0]:.9g}" length="{2 * size[1]:.9g}"/>', pos, quat)]
    if t == G.mjGEOM_CAPSULE:
        axis = np.zeros(3)
        mujoco.mju_rotVecQuat(axis, np.array([0.0, 0.0, size[1]]), quat)
        sphere = f'<sphere radius="{size[0]:.9g}"/>'
        return [(f'<cylinder radius="{size[0]:.9g}" length="{2 * size[1]:.9g}"/>', pos, quat),
                (sphere, pos + axis, quat), (sphere, pos - axis, quat)]
    raise ValueError(f"geom {model.geom(g).name or g!r} has type {G(t).name}; the URDF writer takes boxes, spheres, "
                     "cylinders and capsules only")


def _link(model: mujoco.MjModel, b: int) -> str:
    body = model.body(b)
    lines = [f"  <link name={quoteattr(body.name)}>",
             f"    <inertial>\n      {_origin(model.body_ipos[b], model.body_iquat[b])}\n"
             f'      <mass value="{model.body_mass[b]:.9g}"/>\n'
             '      <inertia ixx="{:.9g}" ixy="0" ixz="0" iyy="{:.9g}" iyz="0" izz="{:.9g}"/>\n'
             "    </inertial>".format(*model.body_inertia[b])]
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != b:
            continue
        rgba = _fmt(model.geom_rgba[g], 6)  # float32 in the model
        for i, (shape, pos, quat) in enumerate(_shapes(model, g)):
            gname = (model.geom(g).name or f"{body.name}_geom{g}") + (f"_{i}" if i else "")
            for kind in ("visual", "collision"):
                material = (f'\n      <material name={quoteattr(gname)}><color rgba="{rgba}"/></material>'
                            if kind == "visual" else "")
                lines.append(f"    <{kind} name={quoteattr(gname)}>\n      {_origin(pos, quat)}\n"
                             f"      <geometry>{shape}</geometry>{material}\n    </{kind}>")
    lines.append("  </link>")
    return "\n".join(lines)


def _joint(model: mujoco.MjModel, b: int) -> str:
    body, parent = model.body(b), model.body(int(model.body_parentid[b])).name
    origin = _origin(model.body_pos[b], model.body_quat[b])
    n = int(model.body_jntnum[b])
    if n == 0:
        return (f'  <joint name={quoteattr(body.name + "_fixed")} type="fixed">\n'
                f"    <parent link={quoteattr(parent)}/>\n"
                f"    <child link={quoteattr(body.name)}/>\n    {origin}\n  </joint>")
    j = int(model.body_jntadr[b])
    if n > 1 or model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE or np.any(np.abs(model.jnt_pos[j]) > 1e-12):
        raise ValueError(f"body {body.name!r}: the URDF writer takes at most one hinge per body, at the body's origin")
    lo, hi = model.jnt_range[j]
    effort = _effort(model, j, hi - lo)
    dof = int(model.jnt_dofadr[j])
    return (f'  <joint name={quoteattr(model.joint(j).name)} type="revolute">\n'
            f"    <parent link={quoteattr(parent)}/>\n    <child link={quoteattr(body.name)}/>\n    {origin}\n"
            f'    <axis xyz="{_fmt(model.jnt_axis[j])}"/>\n'
            f'    <limit lower="{lo:.9g}" upper="{hi:.9g}" effort="{effort:.9g}" velocity="{NOMINAL_VELOCITY:.9g}"/>\n'
            f'    <dynamics damping="{model.dof_damping[dof]:.9g}" friction="{model.dof_frictionloss[dof]:.9g}"/>\n'
            "  </joint>")


def _effort(model: mujoco.MjModel, j: int, width: float) -> float:
    for a in range(model.nu):
        if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and model.actuator_trnid[a, 0] == j:
            if model.actuator_forcelimited[a]:
                return float(np.max(np.abs(model.actuator_forcerange[a])))
            return float(abs(model.actuator_gainprm[a, 0]) * width)  # a position servo's kp x travel
    return 0.0
