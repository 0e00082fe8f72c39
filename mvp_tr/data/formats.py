"""Shared pieces of the dataset converters (:mod:`mvp_tr.data.rlds`, :mod:`mvp_tr.data.lerobot`).

* :func:`ted_episode` builds one episode in the layout ``env.rollout`` returns from T+1
  observations and T actions, ready for :class:`~mvp_tr.data.episodes.EpisodeWriter`;
* :func:`crop_frame` turns a stored camera frame into the ``uint8 [S,S,3]`` our image key holds
  (MVP's lower-centre crop, a centred square, or a plain resize);
* every imported step records its source episode under :data:`SOURCE_EPISODE`, so an interrupted
  import resumes by skipping what the output already holds (:func:`dataset_sources`);
* an import fails loudly: :func:`require_files` checks every file the source's metadata lists before
  anything is written, :class:`ImportSummary` counts the rejected episodes per reason, and
  :func:`finish_import` makes an import that leaves its output empty one :class:`UserError` (the
  folders it created removed);
* the optional ``[data]`` packages are imported through :func:`require`.
"""

from __future__ import annotations

import importlib
import json
import logging
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from mvp_tr.core import keys as K
from mvp_tr.core.errors import UserError

from .episodes import EpisodeDataset
from mvp_tr.data.storage import EpisodeRejected
from mvp_tr.data.writer import EpisodeWriter

__all__ = ["SOURCE_EPISODE", "CROPS", "MVP_CROP", "require", "task_name", "crop_frame", "ted_episode",
           "dataset_sources", "open_writer", "require_files", "listing", "ImportSummary", "finish_import"]

log = logging.getLogger(__name__)

SOURCE_EPISODE = "source_episode"        # int64 [T,1]: which source episode each step came from
MVP_CROP = 448                           # MVP's lower-centre crop of its 480x640 frames (tasks.real.camera)
CROPS = ("mvp", "center", "none")
_EXTRA = "pip install -e '.[data]' -c constraints.txt"


def require(module: str):
    """Import a package of the ``[data]`` extra, or fail with the one line that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise UserError(f"{module.split('.')[0]} is not installed ({e}); install the data extra: {_EXTRA}") from None


def task_name(instruction: str) -> str:
    """The dataset name of a language instruction: ``"Pick up the cube."`` -> ``"pick_up_the_cube"``."""
    return re.sub(r"[^a-z0-9]+", "_", instruction.lower()).strip("_")[:64]


# ----------------------------------------------------------------------------- frames and episodes
def crop_frame(image: np.ndarray, size: int | None, crop: str = "mvp") -> np.ndarray:
    """One camera frame as the env gives it: uint8 ``[H,W,3]`` -> uint8 ``[size,size,3]`` (the crop's own side for size None).

    ``crop="mvp"`` is the real camera's preprocessing, :func:`tasks.real.camera.mvp_crop` (MVP's
    lower-centre 448 square of a 480x640 frame, resized), so imported frames match what a deployed
    policy sees; ``"center"`` is the centred square of the shorter side; ``"none"`` resizes the
    whole frame. Resizing is Pillow's bilinear filter, as in ``mvp_crop``.

    Example:
        >>> crop_frame(np.zeros((480, 640, 3), np.uint8), 224).shape
        (224, 224, 3)
    """
    from PIL import Image

    h, w = image.shape[:2]
    if crop == "mvp":
        from tasks.real.camera import mvp_crop

        return mvp_crop(image, size if size is not None else min(round(h * MVP_CROP / 480), w))
    if crop == "center":
        s = min(h, w)
        image = image[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]
    elif crop != "none":
        raise UserError(f"crop={crop!r} is unknown; use one of {CROPS}")
    if size is not None and image.shape[:2] != (size, size):
        image = np.asarray(Image.fromarray(np.ascontiguousarray(image)).resize((size, size), Image.BILINEAR))
    return np.array(image, order="C")  # a fresh writable [size, size, 3]


def ted_episode(frames: dict[str, torch.Tensor], state: torch.Tensor, action: torch.Tensor, *,
                reward: torch.Tensor | None = None, success: torch.Tensor | None = None,
                terminated: bool = True, source: int = -1) -> TensorDict:
    """One recorded episode in the layout ``env.rollout`` returns (torchrl TED), for :class:`EpisodeWriter`.

    Args:
        frames: camera -> uint8 ``[T+1,H,W,3]``: the T root observations and the final one.
        state: float32 ``[T+1,S]``, same steps. action: float32 ``[T,A]``.
        reward: float32 ``[T]`` (``("next","reward")``) or None. success: bool ``[T]`` or None.
        terminated: the last transition ends in a terminal state (else it is truncated).
        source: the source episode id, stored per step as ``source_episode`` ``[T,1]``.

    Raises:
        EpisodeRejected: observations, images and actions of different lengths.

    Example:
        >>> frames = {"wrist": torch.zeros(4, 8, 8, 3, dtype=torch.uint8)}
        >>> td = ted_episode(frames, torch.zeros(4, 8), torch.zeros(3, 8))
        >>> td.batch_size, td["next", "done"][-1].item()
        (torch.Size([3]), True)
    """
    T = action.shape[0]
    lens = {"state": state.shape[0] - 1, **{f"image/{c}": f.shape[0] - 1 for c, f in frames.items()}}
    for name, v in (("reward", reward), ("success", success)):
        if v is not None:
            lens[name] = v.shape[0]
    if T < 1 or any(n != T for n in lens.values()):
        raise EpisodeRejected(f"length mismatch: {T} actions, transitions by key {lens}")
    col = lambda v, dtype: torch.full((T, 1), v, dtype=dtype)  # noqa: E731
    last = col(False, torch.bool)
    last[-1] = True
    td = TensorDict({K.ACTION: action.float(), K.VARIATION: col(K.RANDOM_VARIATION, torch.int64),
                     K.DONE: col(False, torch.bool), K.TERMINATED: col(False, torch.bool),
                     K.TRUNCATED: col(False, torch.bool), SOURCE_EPISODE: col(int(source), torch.int64)}, [T])
    td.set(K.STATE, state[:-1].float())
    nxt = {K.STATE: state[1:].float(), K.VARIATION: col(K.RANDOM_VARIATION, torch.int64), K.DONE: last,
           K.TERMINATED: last & bool(terminated), K.TRUNCATED: last & (not terminated)}
    if reward is not None:
        nxt[K.REWARD] = reward.float().reshape(T, 1)
    if success is not None:
        s = success.bool().reshape(T, 1)
        nxt[K.SUCCESS] = s
        td.set(K.SUCCESS, torch.cat([torch.zeros(1, 1, dtype=torch.bool), s[:-1]]))
    for cam, f in frames.items():
        td.set(K.image_key(cam), f[:-1])
        nxt[K.image_key(cam)] = f[1:]
    for key, v in nxt.items():
        td.set(K.next_key(key), v)
    return td


def dataset_sources(root: Path, meta: dict) -> set[int]:
    """``source_episode`` ids already in the dataset at ``root`` (empty if there is none).

    Raises:
        UserError: ``root`` holds a dataset whose metadata differs from ``meta`` (another source,
            image size, gripper mapping ...): a rerun with other settings is refused, never mixed in.
    """
    meta_path = root / "meta.json"
    if not meta_path.is_file():
        return set()
    stored = json.loads(meta_path.read_text())
    for key, value in meta.items():
        if stored.get(key) != json.loads(json.dumps(value)):
            raise UserError(f"{root} holds a dataset with {key}={stored.get(key)!r}, not {value!r}: "
                            "pass another out= or delete that folder")
    ds = EpisodeDataset(root, verify=False)
    return {int(ds.episode(i)[SOURCE_EPISODE][0, 0]) for i in range(len(ds))}


def open_writer(root: Path, meta: dict, fsync: bool) -> EpisodeWriter:
    """An :class:`EpisodeWriter` on ``root``; a folder of other settings is one :class:`UserError`."""
    try:
        return EpisodeWriter(root, meta=meta, fsync=fsync)
    except ValueError as e:
        raise UserError(str(e)) from None


def listing(items: list[str], shown: int = 3) -> str:
    """``items`` for a message: ``"episode 0, episode 1, episode 2 and 77 more"``.

    Example:
        >>> listing(["a", "b"]), listing([str(i) for i in range(5)])
        ('a, b', '0, 1, 2 and 2 more')
    """
    more = f" and {len(items) - shown} more" if len(items) > shown else ""
    return ", ".join(items[:shown]) + more


def require_files(files: dict[Path, str]) -> None:
    """Check that every file a source's metadata lists exists and is not empty, before anything is read or written.

    Args:
        files: path -> who lists it, for the message (``"meta/episodes lists it for episode 3"``).

    Raises:
        UserError: one naming the first missing or empty file and how many others are.
    """
    bad = [p for p in files if not p.is_file() or p.stat().st_size == 0]
    if bad:
        first = bad[0]
        state = "empty" if first.is_file() else "missing" if not first.exists() else "not a file"
        more = f"; {len(bad) - 1} more of the {len(files)} files listed are missing or empty" if len(bad) > 1 else ""
        raise UserError(f"{first} is {state} ({files[first]}){more}: restore the source (copy it again)")


@dataclass
class ImportSummary:
    """What an import did: the datasets it wrote to and what happened to each source episode."""

    out: Path
    datasets: dict[str, Path] = field(default_factory=dict)   # task -> dataset folder
    imported: int = 0                                          # episodes written by this call
    already: int = 0                                           # source episodes found in out (a resumed import)
    rejected: list[tuple[str, str]] = field(default_factory=list)   # (which source episode, why)
    seconds: float = 0.0
    checks: dict = field(default_factory=dict)                 # convention diagnostics over the imported data

    def reject(self, where: str, why: str) -> None:
        """Count the source episode ``where`` as rejected for ``why`` (logged at DEBUG; the counts come at the end)."""
        self.rejected.append((where, why))
        log.debug("rejected %s: %s", where, why)

    def rejections(self) -> str:
        """The rejections counted per reason, most frequent first, on one line.

        Example:
            >>> s = ImportSummary(Path("out"), imported=1)
            >>> for e in range(3):
            ...     s.reject(f"episode {e}", "7 values, not 8" if e else "no video")
            >>> s.rejections()
            'rejected 3 of 4 episodes: 2 × 7 values, not 8 (episode 1, episode 2); 1 × no video (episode 0)'
        """
        groups: dict[str, list[str]] = {}
        for where, why in self.rejected:
            groups.setdefault(why, []).append(where)
        parts = [f"{len(w)} × {why} ({listing(w)})" for why, w in sorted(groups.items(), key=lambda g: -len(g[1]))]
        return f"rejected {len(self.rejected)} of {self.imported + len(self.rejected)} episodes: " + "; ".join(parts)

    def __str__(self) -> str:
        rate = f", {self.imported / self.seconds:.2f} episodes/s" if self.seconds > 0 and self.imported else ""
        return (f"{self.imported} episodes imported, {self.already} already there, {len(self.rejected)} rejected "
                f"({self.seconds:.1f} s{rate}) into {len(self.datasets)} dataset(s) under {self.out}")


def finish_import(summary: ImportSummary, logger: logging.Logger, src: Path, *, held: int, created: list[Path],
                  nothing: str) -> None:
    """End an import: report its rejections once, or fail when its output holds no episode.

    Args:
        summary: the import's summary. logger: the importer's logger.
        src: the source, for the message. held: the episodes its output held before this call.
        created: the folders this call created (removed when it imported nothing).
        nothing: why nothing was imported when no episode was rejected (a task filter ...).

    Raises:
        UserError: nothing imported and nothing held: the count per rejection reason (or ``nothing``).
    """
    if summary.imported == 0 and held == 0:
        for path in created:
            shutil.rmtree(path, ignore_errors=True)
        raise UserError(f"imported nothing from {src}: {summary.rejections() if summary.rejected else nothing}")
    if summary.rejected:
        logger.warning("%s: %s", src, summary.rejections())
    logger.debug("%s", summary)
