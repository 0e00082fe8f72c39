"""``python -m tasks.gallery``: one labelled PNG grid per task, to check the scenes by eye.

Each grid has one row per camera (``wrist``, ``table``) and one column per start state: a few
fixed evaluation variations, then random training resets (seeded), each tile labelled with the
camera and the start state. Tasks come from ``tasks.list_tasks()``, so a new task file appears
without changes here.

Usage:
    python -m tasks.gallery [--out gallery] [--tasks close_fridge ...] [--variations 0 5 10 15]
                            [--resets 4] [--size 160] [--seed 0] [--quality fast]

Writes ``<out>/<task>.png`` and prints each path.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

__all__ = ["task_grid", "write_gallery", "main"]

LABEL_H = 18  # px of the label strip above each tile
TITLE_H = 26  # px of the title strip above the grid


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    """``tile`` [H, W, 3] uint8 with a dark label strip on top -> [H + LABEL_H, W, 3]."""
    strip = _text_strip(LABEL_H, tile.shape[1], text, (32,) * 3, (235,) * 3, 11, (4, LABEL_H - 5))
    return np.concatenate([strip, tile], axis=0)


def _text_strip(height: int, width: int, text: str, background, colour, px: int, org) -> np.ndarray:
    """A uint8 ``[height, width, 3]`` strip of ``background`` with ``text`` in Pillow's default font, ``px`` high,
    its baseline starting at ``org`` (x, y)."""
    from PIL import Image, ImageDraw, ImageFont

    strip = Image.new("RGB", (width, height), background)
    ImageDraw.Draw(strip).text(org, text, fill=colour, font=ImageFont.load_default(px), anchor="ls")
    return np.array(strip)


def task_grid(name: str, *, variations=(0, 5, 10, 15), resets: int = 4, size: int = 160, seed: int = 0,
              render_quality: str = "fast") -> np.ndarray:
    """The gallery grid of one task as an RGB image.

    Args:
        name: task name from ``tasks.list_tasks()``.
        variations: evaluation variations to show (each in [0, 16)).
        resets: number of random training resets to show after them (seeded by ``seed``).
        size: side of each camera tile in pixels.
        seed: seed of the random resets.
        render_quality: ``"fast"`` (as training renders) or ``"high"``.

    Returns:
        uint8 ``[TITLE_H + 2 * (LABEL_H + size), (len(variations) + resets) * size, 3]``.

    Example:
        >>> grid = task_grid("reach_block", variations=(0,), resets=1, size=64)
        >>> grid.shape
        (190, 128, 3)
    """
    from tasks import make_sim

    if not variations and resets < 1:
        raise ValueError("the gallery needs at least one variation or one random reset")
    cameras = ("wrist", "table")
    core = make_sim(name, cameras=cameras, image_size=size, seed=seed, render_quality=render_quality)
    columns = []
    try:
        starts = [(f"var {k}", k) for k in variations] + [(f"reset {i}", None) for i in range(resets)]
        for label, k in starts:
            core.set_variation(k)
            images = core.reset()["image"]  # {cam: [H, W, 3]}
            columns.append(np.concatenate(
                [_label(images[cam], f"{cam} | {label}") for cam in cameras], axis=0))
    finally:
        core.close()
    grid = np.concatenate(columns, axis=1)  # [2 * (LABEL_H + size), n * size, 3]
    title = _text_strip(TITLE_H, grid.shape[1], f"{name}: rows = cameras, columns = evaluation variations then "
                        f"random resets (seed {seed})", (255,) * 3, (0,) * 3, 13, (6, TITLE_H - 8))
    return np.concatenate([title, grid], axis=0)


def write_gallery(out="gallery", names=None, **kwargs) -> list[Path]:
    """Write ``<out>/<task>.png`` for each task (default: all registered) and return the paths.

    Args:
        out: output folder (created if missing).
        names: task names; ``None`` for ``tasks.list_tasks()``.
        **kwargs: passed to :func:`task_grid` (variations, resets, size, seed, render_quality).

    Example:
        >>> write_gallery("/tmp/gallery", ["reach_block"], size=64)  # doctest: +SKIP
        [PosixPath('/tmp/gallery/reach_block.png')]
    """
    from PIL import Image
    from tqdm import tqdm

    from tasks import list_tasks

    names = list(names) if names else list_tasks()
    unknown = sorted(set(names) - set(list_tasks()))
    if unknown:
        raise ValueError(f"unknown task(s) {unknown}; available tasks: {list_tasks()}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in tqdm(names, desc="gallery", unit="task"):
        path = out / f"{name}.png"
        Image.fromarray(task_grid(name, **kwargs)).save(path)
        paths.append(path)
    return paths


def main(argv=None) -> list[Path]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="gallery", help="output folder (default ./gallery)")
    parser.add_argument("--tasks", nargs="+", default=None, help="default: every registered task")
    parser.add_argument("--variations", nargs="*", type=int, default=[0, 5, 10, 15])
    parser.add_argument("--resets", type=int, default=4, help="random training resets per task")
    parser.add_argument("--size", type=int, default=160, help="tile side in pixels")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quality", choices=("fast", "high"), default="fast")
    args = parser.parse_args(argv)
    paths = write_gallery(args.out, args.tasks, variations=tuple(args.variations), resets=args.resets,
                          size=args.size, seed=args.seed, render_quality=args.quality)
    for path in paths:
        print(path)
    return paths


if __name__ == "__main__":
    main()
