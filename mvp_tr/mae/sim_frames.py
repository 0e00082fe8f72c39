"""Frames rendered from the project's simulated scenes, for the embedded MAE default.

Each frame is an independent random scene (seeded by ``(seed, frame index)``): a table with
3–8 primitive objects of random shape, size, pose and colour, a primitive 7-joint arm in a
random configuration (the project's xArm7 MJCF when ``tasks/robots/xarm7.xml`` is present),
random floor/table colours, two randomised lights and a random camera pose ranging from a wide
table view to a close, wrist-like one. Rendering uses shadows off and ``offsamples=0`` (fast
on llvmpipe). Nothing is downloaded.
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

import numpy as np

from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.paths import cache_dir

__all__ = ["scene_xml", "SimFrameRenderer", "render_sim_frames"]

N_OBJECTS = 8
_TYPES = ("box", "sphere", "cylinder", "capsule", "ellipsoid")


def _arm_xml() -> str:
    # A 7-joint chain of capsules with a two-finger gripper, sized like an xArm7 (~0.7 m reach).
    links = [(0.267, "0 0 1"), (0.0, "0 1 0"), (0.293, "0 0 1"), (0.0, "0 1 0"),
             (0.343, "0 0 1"), (0.0, "0 1 0"), (0.097, "0 0 1")]
    body, close, prev = "", "", 0.0
    for i, (length, axis) in enumerate(links):
        seg = max(length, 0.06)
        body += (f'<body name="link{i}" pos="0 0 {prev:.3f}">'
                 f'<joint name="j{i}" type="hinge" axis="{axis}" range="-2.5 2.5"/>'
                 f'<geom type="capsule" fromto="0 0 0 0 0 {seg:.3f}" size="0.04" material="arm"/>')
        prev = seg
        close += "</body>"
    grip = ('<body name="hand" pos="0 0 0.097"><geom type="box" size="0.05 0.02 0.015" material="arm"/>'
            '<geom type="box" pos="0.035 0 0.045" size="0.008 0.015 0.035" rgba=".2 .2 .2 1"/>'
            '<geom type="box" pos="-0.035 0 0.045" size="0.008 0.015 0.035" rgba=".2 .2 .2 1"/></body>')
    return body + grip + close


def scene_xml(use_project_robot: bool = True) -> str:
    """MJCF of the randomisable scene (table, object slots, arm, lights, floor)."""
    objects = "".join(
        f'<body name="obj{i}" pos="0 0 -5"><geom name="obj{i}" type="box" size=".03 .03 .03"/></body>'
        for i in range(N_OBJECTS))
    return f"""
<mujoco model="mae_sim_frames">
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="640" offheight="640"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".8 .8 .8" rgb2=".5 .5 .5" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="24 24"/>
    <material name="arm" rgba=".85 .85 .88 1"/>
  </asset>
  <worldbody>
    <light name="l0" pos="0 0 2" dir="0 0 -1" castshadow="false"/>
    <light name="l1" pos="1 1 2" dir="-1 -1 -2" castshadow="false"/>
    <geom name="floor" type="plane" size="12 12 .1" material="floor"/>
    <geom name="table" type="box" pos="0.45 0 0.35" size="0.45 0.6 0.02"/>
    <geom name="table_leg" type="box" pos="0.45 0 0.17" size="0.05 0.05 0.17"/>
    <body name="robot" pos="0 0 0.37">{_arm_xml()}</body>
    {objects}
  </worldbody>
</mujoco>"""


class SimFrameRenderer:
    """Renders random scenes; ``frame(i)`` depends only on ``(seed, i)``.

    Args:
        size: output side in pixels (square frames).
        seed: base seed.

    Example:
        >>> r = SimFrameRenderer(size=64, seed=0)  # doctest: +SKIP
        >>> r.frame(0).shape, r.frame(0).dtype  # doctest: +SKIP
        ((64, 64, 3), dtype('uint8'))
    """

    def __init__(self, size: int = 112, seed: int = 0):
        import mujoco  # MUJOCO_GL: mvp_tr.core's default applies (imported above)

        self.mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(scene_xml())
        self.data = mujoco.MjData(self.model)
        self.size, self.seed = size, seed
        self.renderer = mujoco.Renderer(self.model, size, size)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        m = self.model
        self.obj_geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obj{i}") for i in range(N_OBJECTS)]
        self.obj_bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"obj{i}") for i in range(N_OBJECTS)]
        self.floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self.table = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("table", "table_leg")]
        arm_mat = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "arm")
        self.arm_geoms = [g for g in range(m.ngeom) if m.geom_matid[g] == arm_mat]
        self.cam = mujoco.MjvCamera()
        self.types = {t: getattr(mujoco.mjtGeom, f"mjGEOM_{t.upper()}") for t in _TYPES}
        # every field _randomise touches is restored first, so frame(i) never depends on frame(i-1)
        fields = ("geom_type", "geom_size", "geom_rbound", "geom_rgba", "body_pos", "body_quat",
                        "light_pos", "light_dir", "light_diffuse", "light_ambient")
        self._initial = {f: getattr(m, f).copy() for f in fields}

    def close(self) -> None:
        self.renderer.close()

    def _randomise(self, rng: np.random.Generator) -> None:
        m, d = self.model, self.data
        for f, v in self._initial.items():
            getattr(m, f)[:] = v
        n_obj = int(rng.integers(3, N_OBJECTS + 1))
        for k, (g, b) in enumerate(zip(self.obj_geoms, self.obj_bodies)):
            if k >= n_obj:
                m.body_pos[b] = (0, 0, -5)
                continue
            t = _TYPES[int(rng.integers(len(_TYPES)))]
            m.geom_type[g] = self.types[t]
            m.geom_size[g] = rng.uniform(0.015, 0.06, 3)
            half_h = m.geom_size[g][2] if t in ("box", "ellipsoid") else m.geom_size[g][0]
            if t in ("cylinder", "capsule"):
                half_h = m.geom_size[g][1] + (m.geom_size[g][0] if t == "capsule" else 0)
            m.geom_rbound[g] = float(np.linalg.norm(m.geom_size[g])) * 2
            m.body_pos[b] = (rng.uniform(0.15, 0.85), rng.uniform(-0.5, 0.5), 0.37 + half_h)
            q, yaw = rng.normal(size=4), rng.uniform(0, np.pi)
            # 40% tumbled at random, the rest upright with a random yaw
            m.body_quat[b] = q / np.linalg.norm(q) if rng.random() < 0.4 else (np.cos(yaw), 0, 0, np.sin(yaw))
            m.geom_rgba[g] = (*rng.uniform(0, 1, 3), 1)
        m.geom_rgba[self.floor] = (*rng.uniform(0.3, 1, 3), 1)
        table_rgba = (*rng.uniform(0.1, 1, 3), 1)
        for g in self.table:
            m.geom_rgba[g] = table_rgba
        arm_rgba = (*(rng.uniform(0.5, 1, 3) if rng.random() < 0.7 else rng.uniform(0, 0.4, 3)), 1)
        for g in self.arm_geoms:
            m.geom_rgba[g] = arm_rgba
        for li in range(m.nlight):
            m.light_pos[li] = (rng.uniform(-1, 2), rng.uniform(-1.5, 1.5), rng.uniform(1.0, 3.0))
            direction = np.array([0.45, 0, 0.37]) - m.light_pos[li]
            m.light_dir[li] = direction / np.linalg.norm(direction)
            m.light_diffuse[li] = rng.uniform(0.4, 1.0, 3) * rng.uniform(0.6, 1.0)
            m.light_ambient[li] = rng.uniform(0.0, 0.25, 3)
        d.qpos[:] = rng.uniform(-1.2, 1.2, m.nq)
        d.qpos[1] = rng.uniform(-0.2, 1.3)  # shoulder mostly forward, over the table
        self.mj.mj_kinematics(m, d)
        close = rng.random() < 0.3  # wrist-like close views
        target = d.xpos[-1] if close and rng.random() < 0.5 else (rng.uniform(0.2, 0.7), rng.uniform(-0.3, 0.3), 0.4)
        self.cam.lookat[:] = np.asarray(target) + rng.normal(0, 0.03, 3)
        self.cam.distance = rng.uniform(0.25, 0.5) if close else rng.uniform(0.7, 1.8)
        self.cam.azimuth = rng.uniform(0, 360)
        self.cam.elevation = rng.uniform(-75, -20)

    def frame(self, i: int) -> np.ndarray:
        """Frame ``i`` as ``uint8 [size, size, 3]`` (RGB)."""
        rng = np.random.default_rng([self.seed, i])
        self._randomise(rng)
        self.mj.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, self.cam)
        return self.renderer.render()


def render_sim_frames(n: int = 12000, size: int = 112, seed: int = 0, *, out_dir: str | os.PathLike | None = None,
                      progress: bool = True) -> Path:
    """Render ``n`` random sim frames as JPEGs (cached; resumable) and return their folder.

    The folder defaults to ``cache_dir("sim_frames", f"n{n}_s{size}_seed{seed}")``; a
    ``manifest.json`` there records how many frames are complete, and a second call (or another
    process, serialised by a file lock) only renders what is missing.

    Args:
        n: number of frames.
        size: side in pixels.
        seed: base seed (frame ``i`` depends only on ``(seed, i)``).
        out_dir: override the cache folder.
        progress: show a tqdm bar.

    Example:
        >>> folder = render_sim_frames(n=16, size=64, progress=False)  # doctest: +SKIP
        >>> len(list(folder.rglob("*.jpg")))  # doctest: +SKIP
        16
    """
    from PIL import Image
    from tqdm.auto import tqdm

    if n < 1 or size < 16:
        raise ValueError(f"render_sim_frames needs n >= 1 and size >= 16, got n={n}, size={size}")
    out = Path(out_dir) if out_dir else cache_dir("sim_frames", f"n{n}_s{size}_seed{seed}")
    out.mkdir(parents=True, exist_ok=True)
    mpath = out / "manifest.json"
    with open(out / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        done = json.loads(mpath.read_text())["done"] if mpath.exists() else 0
        if done >= n:
            return out
        renderer = SimFrameRenderer(size, seed)
        try:
            for i in tqdm(range(done, n), desc="render sim frames", initial=done, total=n,
                          disable=not progress, unit="frame"):
                sub = out / f"{i // 1000:04d}"
                sub.mkdir(exist_ok=True)
                tmp = sub / f".{i:06d}.tmp"
                Image.fromarray(renderer.frame(i)).save(tmp, format="JPEG", quality=92)
                os.replace(tmp, sub / f"{i:06d}.jpg")
                if (i + 1) % 500 == 0 or i + 1 == n:
                    atomic_write_text(json.dumps({"done": i + 1, "n": n, "size": size, "seed": seed,
                                                  "source": "mvp_tr.mae.sim_frames"}), mpath)
        finally:
            renderer.close()
    return out
