"""Offscreen rendering of a task's cameras: one reused ``mujoco.Renderer``, uint8 ``[H, W, 3]`` frames.

``quality="fast"`` turns off shadows, reflections, the skybox and multisampling: on Mesa's
software rasteriser a 224² frame then renders ~20x faster than with MuJoCo's defaults.
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np

__all__ = ["RENDER_QUALITIES", "CameraRenderer"]

RENDER_QUALITIES = ("fast", "high")
_ORPHANS: list = []  # renderers whose GL context belongs to another thread (see CameraRenderer.render)


def preload_triton() -> None:
    """Import triton (if installed) before the first EGL context exists.

    Loading triton's bundled LLVM after Mesa's llvmpipe has created an EGL context segfaults the
    process (seen here with torch 2.14 / triton and Mesa 22.3); torch._dynamo, and so tensordict and
    torchrl, import triton lazily. Importing it first (~0.3 s) makes any later import order safe.
    """
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        try:
            import triton  # noqa: F401
        except ImportError:
            pass


class CameraRenderer:
    """Render the named fixed cameras of ``model`` at ``size`` x ``size`` pixels.

    Args:
        model: the compiled ``mujoco.MjModel`` (its offscreen buffer is enlarged to ``size`` if needed).
        cameras: names of fixed cameras in the model.
        size: square image side in pixels.
        quality: ``"fast"`` (no shadows, reflections, skybox; ``offsamples=0``) or ``"high"``.

    Example:
        >>> import mujoco
        >>> xml = '<mujoco><worldbody><camera name="c" pos="0 0 1"/><geom size=".1"/></worldbody></mujoco>'
        >>> model = mujoco.MjModel.from_xml_string(xml)
        >>> r = CameraRenderer(model, ("c",), 32)
        >>> r.render(mujoco.MjData(model))["c"].shape
        (32, 32, 3)
        >>> r.close()
    """

    def __init__(self, model: mujoco.MjModel, cameras: tuple[str, ...], size: int, quality: str = "fast"):
        if quality not in RENDER_QUALITIES:
            raise ValueError(f"render quality {quality!r}; choose one of {RENDER_QUALITIES}")
        preload_triton()
        vis = model.vis
        vis.global_.offwidth = max(vis.global_.offwidth, size)
        vis.global_.offheight = max(vis.global_.offheight, size)
        fast = quality == "fast"
        if fast:
            vis.quality.offsamples = 0
            vis.quality.shadowsize = 0
        self.cameras = tuple(cameras)
        self._model, self._size, self._fast = model, size, fast
        self._hwc = np.empty((size, size, 3), dtype=np.uint8)  # [H, W, 3], reused
        self._renderers: dict[int, mujoco.Renderer] = {}  # thread id -> its renderer (see render)
        self._thread = threading.get_ident()
        self._make()

    def _make(self) -> mujoco.Renderer:
        """A ``mujoco.Renderer`` whose GL context belongs to the calling thread."""
        r = mujoco.Renderer(self._model, self._size, self._size)
        flags = r.scene.flags
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            flags[flag] = 0 if self._fast else 1
        self._renderers[threading.get_ident()] = r
        return r

    @property
    def mujoco_renderer(self) -> mujoco.Renderer:
        """This thread's ``mujoco.Renderer`` (its ``scene`` holds what the last frame drew)."""
        return self._renderers.get(threading.get_ident()) or self._make()

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Every camera of this renderer: ``{camera: uint8 [H, W, 3]}``, a fresh array per frame.

        An EGL context is current to one thread at a time, and MuJoCo's renderer never releases
        it; so each calling thread gets its own renderer, made on its first call (a Ray actor or a
        thread pool calling from another thread than the one that built it; a ~0.1 s one-off per
        thread: the same frames), instead of failing with EGL_BAD_ACCESS.
        """
        r = self._renderers.get(threading.get_ident()) or self._make()
        images = {}
        for cam in self.cameras:
            r.update_scene(data, camera=cam)
            r.render(out=self._hwc)  # [H, W, 3]
            images[cam] = self._hwc.copy()  # a fresh [H, W, 3]: the buffer is reused for the next camera
        return images

    def close(self) -> None:
        """Release this thread's GL context; those of other threads are kept unused (a context
        current to another thread cannot be freed from this one)."""
        mine = self._renderers.pop(threading.get_ident(), None)
        if mine is not None:
            mine.close()
        _ORPHANS.extend(self._renderers.values())
        self._renderers.clear()
