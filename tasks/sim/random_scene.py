"""Random table-top scenes around the project's own xArm7: the frames the sim MAE pre-trains on.

Each frame is an independent random scene seeded by ``(seed, frame index)``: the tasks' table-top
scene (``tasks/robots/scene.xml`` with the built-in xArm7 MJCF) in a random joint configuration
within the arm's joint limits, 3-8 primitive objects of random shape, size, pose and colour on the
table, random floor / table / arm colours, two randomised lights and a random camera pose ranging
from a wide table view to a close, wrist-like one. Rendering has shadows, reflections, the skybox
and multisampling off (fast on a software rasteriser). Nothing is downloaded.

Example:
    >>> r = RandomSceneRenderer(size=32, seed=0)
    >>> frame = r.frame(0)
    >>> frame.shape, frame.dtype.name
    ((32, 32, 3), 'uint8')
    >>> r.close()
"""

from __future__ import annotations

import mujoco
import numpy as np

from tasks.robots import SCENE_XML
from tasks.sim.render import preload_triton

__all__ = ["SCENE_VERSION", "N_OBJECTS", "random_scene_spec", "RandomSceneRenderer"]

SCENE_VERSION = "xarm7-v1"  # changes whenever the frames a seed gives change (cache keys carry it)
N_OBJECTS = 8
_TYPES = ("box", "sphere", "cylinder", "capsule", "ellipsoid")
_ARM_ROOT = "link_base"
_TABLE_TOP = 0.0  # z of the table top in scene.xml
_LOOK_CENTRE = np.array([0.45, 0.0, 0.05])


def random_scene_spec() -> mujoco.MjSpec:
    """The tasks' table-top scene with the built-in xArm7, a second light and ``N_OBJECTS`` object slots."""
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    spec.worldbody.add_light(name="fill", pos=[1.0, 1.0, 2.0], dir=[-1.0, -1.0, -2.0], castshadow=False)
    for i in range(N_OBJECTS):
        body = spec.worldbody.add_body(name=f"obj{i}", pos=[0.0, 0.0, -5.0])
        body.add_geom(name=f"obj{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.03],
                      contype=0, conaffinity=0)
    return spec


def _in_subtree(model: mujoco.MjModel, body: int, root: int) -> bool:
    """Whether ``body`` is ``root`` or one of its descendants."""
    while body != root and body > 0:
        body = int(model.body_parentid[body])
    return body == root


class RandomSceneRenderer:
    """Renders random scenes; ``frame(i)`` depends only on ``(seed, i)``.

    Args:
        size: output side in pixels (square frames).
        seed: base seed.
    """

    def __init__(self, size: int = 112, seed: int = 0):
        preload_triton()
        self.model = m = random_scene_spec().compile()
        self.data = mujoco.MjData(m)
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, size)
        m.vis.global_.offheight = max(m.vis.global_.offheight, size)
        m.vis.quality.offsamples = 0
        m.vis.quality.shadowsize = 0
        self.size, self.seed = size, seed
        self.renderer = mujoco.Renderer(m, size, size)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
            self.renderer.scene.flags[flag] = 0
        self.obj_geoms = [m.geom(f"obj{i}").id for i in range(N_OBJECTS)]
        self.obj_bodies = [m.body(f"obj{i}").id for i in range(N_OBJECTS)]
        self.floor, self.table = m.geom("floor").id, m.geom("table").id
        arm = m.body(_ARM_ROOT).id
        self.arm_geoms = [g for g in range(m.ngeom) if _in_subtree(m, int(m.geom_bodyid[g]), arm)]
        self.hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
        self.cam = mujoco.MjvCamera()
        self.types = {t: getattr(mujoco.mjtGeom, f"mjGEOM_{t.upper()}") for t in _TYPES}
        # every field _randomise touches is restored first, so frame(i) never depends on frame(i-1)
        fields = ("geom_type", "geom_size", "geom_rbound", "geom_rgba", "body_pos", "body_quat",
                  "light_pos", "light_dir", "light_diffuse", "light_ambient")
        self._initial = {f: getattr(m, f).copy() for f in fields}

    def close(self) -> None:
        """Release the GL context."""
        self.renderer.close()

    def _randomise_objects(self, rng: np.random.Generator) -> None:
        m = self.model
        n_obj = int(rng.integers(3, N_OBJECTS + 1))
        for k, (g, b) in enumerate(zip(self.obj_geoms, self.obj_bodies)):
            if k >= n_obj:
                continue  # stays at its slot under the floor
            t = _TYPES[int(rng.integers(len(_TYPES)))]
            m.geom_type[g] = self.types[t]
            m.geom_size[g] = rng.uniform(0.015, 0.06, 3)
            half_h = m.geom_size[g][2] if t in ("box", "ellipsoid") else m.geom_size[g][0]
            if t in ("cylinder", "capsule"):
                half_h = m.geom_size[g][1] + (m.geom_size[g][0] if t == "capsule" else 0)
            m.geom_rbound[g] = float(np.linalg.norm(m.geom_size[g])) * 2
            m.body_pos[b] = (rng.uniform(0.2, 0.85), rng.uniform(-0.5, 0.5), _TABLE_TOP + half_h)
            q, yaw = rng.normal(size=4), rng.uniform(0, np.pi)
            # 40% tumbled at random, the rest upright with a random yaw
            m.body_quat[b] = q / np.linalg.norm(q) if rng.random() < 0.4 else (np.cos(yaw), 0, 0, np.sin(yaw))
            m.geom_rgba[g] = (*rng.uniform(0, 1, 3), 1)

    def _randomise(self, rng: np.random.Generator) -> None:
        m, d = self.model, self.data
        for f, v in self._initial.items():
            getattr(m, f)[:] = v
        self._randomise_objects(rng)
        m.geom_rgba[self.floor] = (*rng.uniform(0.3, 1, 3), 1)
        m.geom_rgba[self.table] = (*rng.uniform(0.1, 1, 3), 1)
        arm_rgba = (*(rng.uniform(0.5, 1, 3) if rng.random() < 0.7 else rng.uniform(0, 0.4, 3)), 1)
        for g in self.arm_geoms:
            m.geom_rgba[g] = arm_rgba
        for li in range(m.nlight):
            m.light_pos[li] = (rng.uniform(-1, 2), rng.uniform(-1.5, 1.5), rng.uniform(1.0, 3.0))
            direction = _LOOK_CENTRE - m.light_pos[li]
            m.light_dir[li] = direction / np.linalg.norm(direction)
            m.light_diffuse[li] = rng.uniform(0.4, 1.0, 3) * rng.uniform(0.6, 1.0)
            m.light_ambient[li] = rng.uniform(0.0, 0.25, 3)
        d.qpos[:] = 0.0
        for j in self.hinges:  # the arm anywhere in its joint limits (at most +-2.5 rad), the shoulder forward
            lo, hi = np.clip(m.jnt_range[j], -2.5, 2.5)
            d.qpos[m.jnt_qposadr[j]] = rng.uniform(lo, hi)
        d.qpos[m.jnt_qposadr[m.joint("joint2").id]] = rng.uniform(-0.2, 1.3)
        for finger in ("left_finger", "right_finger"):
            j = m.joint(finger).id
            d.qpos[m.jnt_qposadr[j]] = rng.uniform(*m.jnt_range[j])
        mujoco.mj_kinematics(m, d)
        close = rng.random() < 0.3  # wrist-like close views
        tcp = d.site_xpos[m.site("tcp").id]
        target = tcp if close and rng.random() < 0.5 else (rng.uniform(0.2, 0.7), rng.uniform(-0.3, 0.3), 0.05)
        self.cam.lookat[:] = np.asarray(target) + rng.normal(0, 0.03, 3)
        self.cam.distance = rng.uniform(0.25, 0.5) if close else rng.uniform(0.7, 1.8)
        self.cam.azimuth = rng.uniform(0, 360)
        self.cam.elevation = rng.uniform(-75, -20)

    def frame(self, i: int) -> np.ndarray:
        """Frame ``i`` as ``uint8 [size, size, 3]`` (RGB)."""
        rng = np.random.default_rng([self.seed, i])
        self._randomise(rng)
        mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, self.cam)
        return self.renderer.render()
