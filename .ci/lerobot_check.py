"""LeRobot's own ``LeRobotDataset`` opens a dataset that ``mvp_tr.data.lerobot.export_lerobot`` wrote.

Run by ``.ci/run`` in a throwaway venv holding the project, its ``[data]`` extra and the registry's
newest ``lerobot``. ``python .ci/lerobot_check.py`` exports three small episodes and loads them back
with lerobot; ``export DIR`` / ``load DIR`` do one half each (so the two can run in different venvs).
Exits non-zero, naming what differs, when lerobot reads something else than what was exported.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

LENGTHS, SIZE, CAMERAS = (5, 7, 4), 64, ("wrist", "table")


def _picture(t: int, phase: float) -> np.ndarray:
    """uint8 [3,SIZE,SIZE]: smooth shading that moves with t (codec-friendly, as a camera frame)."""
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    img = np.stack([120 + 60 * np.sin(x / 9 + t / 3 + phase), 110 + 50 * np.cos(y / 11 - t / 4),
                    100 + 40 * np.sin((x + y) / 15 + phase)])
    return np.clip(img, 0, 255).astype(np.uint8)


def export(out: Path) -> Path:
    """Three episodes of ours (T transitions -> T + 1 LeRobot frames) exported to ``out``."""
    import torch

    from mvp_tr.data import EpisodeWriter
    from mvp_tr.data.formats import ted_episode
    from mvp_tr.data.lerobot import export_lerobot

    rng = np.random.default_rng(0)
    src = out.with_name(out.name + "-ours")
    with EpisodeWriter(src, meta={"task": "reach_block", "robot": "xarm7"}) as w:
        for e, T in enumerate(LENGTHS):
            frames = {c: torch.from_numpy(np.stack([_picture(t, i + e) for t in range(T + 1)]))
                      for i, c in enumerate(CAMERAS)}
            success = torch.zeros(T, dtype=torch.bool)
            success[-1] = True
            w.add(ted_episode(frames, torch.from_numpy(rng.normal(size=(T + 1, 8)).astype(np.float32)),
                              torch.from_numpy(rng.normal(size=(T, 8)).astype(np.float32)),
                              reward=success.float(), success=success, source=e))
    return export_lerobot(src, out, progress=False)


def load(root: Path) -> str:
    """Open ``root`` with lerobot and compare every frame with what the export wrote; returns a summary line."""
    import pyarrow.parquet as pq

    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError:  # lerobot < 0.3
        from lerobot.common.datasets.lerobot_dataset import LeRobotDataset
    import lerobot

    ds = LeRobotDataset("mvp_tr/lerobot_check", root=root, video_backend="pyav")
    table = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    n = sum(T + 1 for T in LENGTHS)
    problems = [] if (ds.num_episodes, ds.num_frames, len(ds)) == (len(LENGTHS), n, n) else \
        [f"episodes/frames {(ds.num_episodes, ds.num_frames, len(ds))} != {(len(LENGTHS), n, n)}"]
    worst = 0.0
    for i in range(min(len(ds), n)):
        item = ds[i]
        for key in ("observation.state", "action"):
            if not np.allclose(item[key].numpy(), np.asarray(table[key][i], np.float32)):
                problems.append(f"frame {i}: {key} differs")
        e, t = int(item["episode_index"]), int(item["frame_index"])
        for c, cam in enumerate(CAMERAS):
            image = item[f"observation.images.{cam}"].numpy()  # float [3,H,W] in [0, 1]
            worst = max(worst, float(np.abs(image * 255 - _picture(t, c + e)).mean()))
    if worst > 3:  # yuv420p + crf 18 costs ~2/255 mean abs on these pictures
        problems.append(f"images differ by {worst:.2f}/255 mean abs (more than the codec's ~2)")
    if problems:
        raise SystemExit(f"lerobot {lerobot.__version__} misreads our export: " + "; ".join(problems[:5]))
    return (f"lerobot {lerobot.__version__} LeRobotDataset opened our export: {ds.num_episodes} episodes, "
            f"{ds.num_frames} frames, state/action equal, images within {worst:.2f}/255 mean abs")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] in ("export", "load"):
        path = Path(sys.argv[2])
        print(export(path) if sys.argv[1] == "export" else load(path))
    else:
        with tempfile.TemporaryDirectory() as tmp:
            print(load(export(Path(tmp) / "lerobot")))
