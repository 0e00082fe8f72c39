"""The sim MAE's pre-training images: random sim scenes rendered once to a JPEG folder (cached).

The scenes are the task layer's (:func:`tasks.random_scene_renderer`: the project's xArm7 on the
tasks' table with random objects, colours, lights and cameras); this module writes them to
``$MVP_TR_HOME/sim_frames/`` resumably, under a name that carries the scene version.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from mvp_tr.core import locks
from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.paths import cache_dir

__all__ = ["render_sim_frames"]

def render_sim_frames(n: int = 12000, size: int = 112, seed: int = 0, *, out_dir: str | os.PathLike | None = None,
                      progress: bool = True) -> Path:
    """Render ``n`` random sim frames as JPEGs (cached; resumable) and return their folder.

    The folder defaults to ``cache_dir("sim_frames", f"n{n}_s{size}_seed{seed}_<scene version>")``; a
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

    import tasks  # the task layer, reached through its public API

    if n < 1 or size < 16:
        raise ValueError(f"render_sim_frames needs n >= 1 and size >= 16, got n={n}, size={size}")
    out = Path(out_dir) if out_dir else cache_dir("sim_frames", f"n{n}_s{size}_seed{seed}_{tasks.RANDOM_SCENE_VERSION}")
    out.mkdir(parents=True, exist_ok=True)
    mpath = out / "manifest.json"
    with locks.exclusive(out / ".lock", what=f"rendering the sim frames {out}"):
        done = json.loads(mpath.read_text())["done"] if mpath.exists() else 0
        if done >= n:
            return out
        renderer = tasks.random_scene_renderer(size, seed)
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
                                                  "scene": tasks.RANDOM_SCENE_VERSION}), mpath)
        finally:
            renderer.close()
    return out
