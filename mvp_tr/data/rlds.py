"""The paper's own real data: Open-X ``berkeley_mvp_converted_externally_to_rlds`` into episode datasets.

The Real-MVP demonstrations (xArm7 at 5 Hz, one wrist camera, 480 train episodes of 6 tasks) are a
TFDS/RLDS folder::

    berkeley_mvp_converted_externally_to_rlds/0.1.0/
      dataset_info.json   name, fileFormat "tfrecord", splits[train]: shardLengths, filepathTemplate
      features.json       the FeaturesDict tree: steps = Dataset{action, observation{hand_image, ...}, ...}
      berkeley_mvp_converted_externally_to_rlds-train.tfrecord-00000-of-000NN   one tf.train.Example per episode

A record holds one episode, its steps flattened the TFDS way: ``steps/observation/hand_image`` (T
JPEGs), ``steps/action`` (T*8 floats), ``steps/observation/gripper`` (T int64; TFDS stores bools as
int64) ... It is read with the maintained ``tfrecord`` package's protobuf ``Example`` and its
``masked_crc`` for the two CRCs of a record, which its own reader skips; the record framing is read
here (see Accounting). TensorFlow is not used: it does not install beside the pinned torch set at a
reasonable size.

**Accounting.** Every train shard ``dataset_info.json`` lists must be there and not empty before
anything is written (one :class:`UserError` otherwise). Reading a shard, each record is one source
episode, imported or rejected with its reason. The record framing is read here, so a record's
length is trusted only once its CRC matches: a record whose data CRC fails is rejected alone, but a
length CRC mismatch or a cut loses the framing, and the rest of the shard cannot be read. Each
record the shard still held by ``dataset_info.json``'s ``shardLengths`` is then counted as
rejected, with the reason ``the rest of <shard> is unreadable (..., N bytes unread)``; when the
metadata lists no more records than were read, their number is unknown and the rest of the shard
counts as one. A shard that ends cleanly short of its ``shardLengths`` has its missing records
counted the same way, and records past it are rejected (their split positions are the next shard's).

One dataset per task, ``out/<task>/`` (``task`` = the language instruction as a snake_case name):

==================================  ===========================================================
ours                                RLDS
==================================  ===========================================================
observation/image/wrist [T,S,S,3]   hand_image[t] through ``tasks.real.camera.mvp_crop`` (lower-centre 448, resized)
observation/state [T,8]             joint_pos[t] (7, rad) + gripper[t] (0 open .. 1 closed, as stored)
action [T,8]                        action[t][:7] (delta joints) + the gripper (see below)
next/...                            step t+1: the final RLDS step is the last next observation, its action dropped
next/done, terminated, truncated    last transition; terminated = is_terminal of the final step
next/reward, next/success           reward[t] (the dropped step's added to the last); success = final reward > 0
source_episode [T,1]                the record's position in the train split (resume, provenance)
==================================  ===========================================================

**Gripper.** The catalogue documents ``observation/gripper`` as "Binary gripper state (1 - closed,
0 - open)" and the action's last entry as the "gripper binary state"; Octo's transform for this
dataset inverts the action to its own 1 = open convention, which agrees. Ours is 0 open .. 1
closed, so the state is copied as stored. ``gripper_action="delta"`` (default) makes the action's
8th entry what our envs apply (``tasks.sim.arm.ArmTask``, the real xArm: the change of the gripper
target, capped at ``gripper_max_delta`` per step): the capped steps that take the target to the
recorded command. ``"absolute"`` stores the command itself (0 open .. 1 closed).
"""

from __future__ import annotations

import io
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from mvp_tr.core.errors import UserError

from mvp_tr.data.storage import EpisodeRejected
from .formats import (ImportSummary, crop_frame, dataset_sources, finish_import, open_writer, require, require_files,
                      task_name, ted_episode)

__all__ = ["DATASET", "SOURCE", "SCHEMA", "GRIPPER_ACTIONS", "import_rlds", "open_rlds", "RLDSSource",
           "gripper_steps"]

log = logging.getLogger(__name__)

DATASET = "berkeley_mvp_converted_externally_to_rlds"
SOURCE = "rlds:berkeley_mvp"
GRIPPER_ACTIONS = ("delta", "absolute")
# flattened feature -> (kind, dtype, per-step shape), as features.json of the TFDS release describes it
SCHEMA = {
    "steps/action": ("tensor", "float32", (8,)),
    "steps/is_first": ("tensor", "bool", ()),
    "steps/is_last": ("tensor", "bool", ()),
    "steps/is_terminal": ("tensor", "bool", ()),
    "steps/reward": ("tensor", "float32", ()),
    "steps/language_instruction": ("text", "string", ()),
    "steps/observation/gripper": ("tensor", "bool", ()),
    "steps/observation/hand_image": ("image", "uint8", (480, 640, 3)),
    "steps/observation/joint_pos": ("tensor", "float32", (7,)),
}
_TF_TYPE = {"float32": "float", "bool": "int", "string": "byte", "uint8": "byte"}
_TF_LISTS = {"byte": "bytes_list", "float": "float_list", "int": "int64_list"}


def gripper_steps(command: np.ndarray, start: float, cap: float) -> np.ndarray:
    """Per-step changes of a gripper target that follows ``command`` from ``start``, each capped at ``cap``.

    ``a[t] = clip(command[t] - target[t], -cap, cap)``, ``target[t+1] = target[t] + a[t]``: what the
    envs' safety layer applies, so replaying ``a`` drives their gripper target to the command.

    Example:
        >>> gripper_steps(np.array([0, 1, 1, 1, 1, 1, 0], np.float32), 0.0, 0.25).tolist()
        [0.0, 0.25, 0.25, 0.25, 0.25, 0.0, -0.25]
    """
    out = np.empty(len(command), dtype=np.float32)   # [T]
    target = float(start)
    for t, c in enumerate(command):
        out[t] = min(max(float(c) - target, -cap), cap)
        target += float(out[t])
    return out


# ----------------------------------------------------------------------------- the TFDS folder
@dataclass(frozen=True)
class RLDSSource:
    """A checked local copy of the TFDS release: its train shards as (path, first split position, records)."""

    root: Path
    shards: tuple[tuple[Path, int, int], ...]
    total: int


def _flatten(node: dict, prefix: str = "") -> dict[str, tuple]:
    """features.json tree -> {"steps/observation/hand_image": (kind, dtype, shape), ...}."""
    if "featuresDict" in node:
        out = {}
        for name, sub in (node["featuresDict"].get("features") or {}).items():
            out.update(_flatten(sub, f"{prefix}{name}/"))
        return out
    if "sequence" in node:
        return _flatten(node["sequence"].get("feature") or {}, prefix)
    kind = next((k for k in ("image", "text", "tensor") if k in node), "unknown")
    spec = node.get(kind) or {}
    dims = (spec.get("shape") or {}).get("dimensions") or []
    return {prefix.rstrip("/"): (kind, spec.get("dtype", "string" if kind == "text" else None),
                                 tuple(int(d) for d in dims))}


def open_rlds(src) -> RLDSSource:
    """Check that ``src`` is a local copy of the Real-MVP TFDS release and list its train shards.

    Raises:
        UserError: a missing or unreadable ``dataset_info.json`` / ``features.json``, another
            dataset's name or features, a train shard it lists missing or empty. Nothing is read
            beyond them.
    """
    root = Path(src)
    docs = {}
    for name in ("dataset_info.json", "features.json"):
        path = root / name
        if not path.is_file():
            raise UserError(f"{root} is not a TFDS/RLDS folder ({name} is missing): pass src=<copy>/{DATASET}/0.1.0")
        try:
            docs[name] = json.loads(path.read_text())
        except ValueError as e:
            raise UserError(f"{path} is not JSON ({e})") from None
    info = docs["dataset_info.json"]
    if info.get("name") != DATASET:
        raise UserError(f"{root} holds the TFDS dataset {info.get('name')!r}, not {DATASET}")
    if info.get("fileFormat", "tfrecord") != "tfrecord":
        raise UserError(f"{root} stores {info.get('fileFormat')!r} files; only the tfrecord release is read")
    found = _flatten(docs["features.json"])
    wrong = [f"{k}: expected {v}, found {found.get(k, 'nothing')}" for k, v in SCHEMA.items() if found.get(k) != v]
    if wrong:
        raise UserError(f"{root / 'features.json'} is not the {DATASET} schema: " + "; ".join(wrong[:3]))
    split = next((s for s in info.get("splits") or [] if s.get("name") == "train"), None)
    if not split or not split.get("shardLengths"):
        raise UserError(f"{root / 'dataset_info.json'} lists no train split with shardLengths")
    lengths = [int(n) for n in split["shardLengths"]]
    template = split.get("filepathTemplate") or "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
    shards, listed, first = [], {}, 0
    for i, n in enumerate(lengths):
        fname = (template.replace("{DATASET}", DATASET).replace("{SPLIT}", "train").replace("{FILEFORMAT}", "tfrecord")
                 .replace("{SHARD_X_OF_Y}", f"{i:05d}-of-{len(lengths):05d}"))
        if n:                                                   # a shard of no record may be absent
            shards.append((root / fname, first, n))
            listed[root / fname] = f"dataset_info.json lists it as train shard {i + 1} of {len(lengths)}, {n} records"
        first += n
    require_files(listed)
    return RLDSSource(root, tuple(shards), first)


def _records(path: Path, count: int):
    """(record index, payload or None, why) for every record of a shard that dataset_info.json says holds ``count``.

    A TFRecord is ``length`` (uint64) + its masked CRC, the payload + its masked CRC; the length is
    used only once its CRC matches. Broken framing yields each record still due by ``count`` (at
    least one) with the same reason, a clean end short of ``count`` each missing one (module doc).
    """
    crc = require("tfrecord.writer").TFRecordWriter.masked_crc
    size, index, lost = path.stat().st_size, 0, None
    with open(path, "rb") as f:
        while True:
            offset, head = f.tell(), f.read(12)
            if not head:                                        # a clean end
                if index < count:
                    lost = f"{path.name} ends after {index} records; dataset_info.json lists {count}"
                break
            length, problem = int.from_bytes(head[:8], "little"), None
            if len(head) < 12 or head[8:] != crc(head[:8]):
                problem = "length CRC mismatch" if len(head) == 12 else "truncated in a record header"
            elif offset + 16 + length > size:
                problem = f"truncated: the record claims {length} bytes, {size - offset - 16} are left"
            if problem is not None:
                lost = f"the rest of {path.name} is unreadable ({problem} at byte {offset}, " \
                       f"{size - offset} bytes unread)"
                if index >= count:
                    lost += "; how many records it held is unknown"
                break
            data = f.read(length)
            why = None if f.read(4) == crc(data) else "data CRC mismatch"
            if index >= count:
                why = f"a record past the {count} that dataset_info.json lists for {path.name}"
            yield index, (data if why is None else None), why
            index += 1
    for i in range(index, max(count, index + 1) if lost else index):
        yield i, None, lost


def _steps(payload: bytes) -> dict:
    """The episode's per-step arrays, shapes and flags checked (EpisodeRejected otherwise)."""
    pb2, reader = require("tfrecord.example_pb2"), require("tfrecord.reader")
    example = pb2.Example()
    try:
        example.ParseFromString(payload)
        raw = reader.extract_feature_dict(example.features, {k: _TF_TYPE[d] for k, (_, d, _) in SCHEMA.items()},
                                          _TF_LISTS)
    except (require("google.protobuf.message").DecodeError, KeyError, TypeError, IndexError) as e:
        raise EpisodeRejected(f"unreadable record ({type(e).__name__}: {e})") from None
    as_list = lambda v: [v] if isinstance(v, bytes) else list(v)  # noqa: E731  (a 1-step list comes back bare)
    jpegs, text = as_list(raw["steps/observation/hand_image"]), as_list(raw["steps/language_instruction"])
    n = len(jpegs)
    if n < 2:
        raise EpisodeRejected(f"{n} step(s); an episode needs at least 2 (one transition)")
    out = {"jpegs": jpegs}
    for key, (kind, _, shape) in SCHEMA.items():
        if kind == "tensor":
            arr = np.asarray(raw[key]).reshape(-1)
            if arr.size != n * math.prod(shape):
                raise EpisodeRejected(f"length mismatch: {key} holds {arr.size} values for {n} steps "
                                      f"({math.prod(shape)} each)")
            out[key] = arr.reshape(n, *shape)
    if len(text) != n or not text[0].strip():
        raise EpisodeRejected(f"language_instruction: {len(text)} entries for {n} steps, first {text[:1]}")
    out["instruction"] = text[0].decode("utf-8", "replace").strip()
    first, last = out["steps/is_first"], out["steps/is_last"]
    if first[0] != 1 or first.sum() != 1 or last[-1] != 1 or last.sum() != 1:
        raise EpisodeRejected(f"is_first {first.tolist()} / is_last {last.tolist()} do not mark one episode")
    for key in ("steps/observation/gripper", "steps/action"):
        g = out[key] if key.endswith("gripper") else out[key][:, 7]
        if not ((g >= 0) & (g <= 1)).all():
            raise EpisodeRejected(f"{key} gripper values {np.unique(g)[:4].tolist()} are outside [0, 1] "
                                  "(0 open .. 1 closed)")
    return out


def _decode(jpegs: list[bytes], size: int) -> torch.Tensor:
    """hand_image JPEGs -> uint8 [N,size,size,3] through MVP's crop; an undecodable frame rejects the episode."""
    from PIL import Image

    frames = np.empty((len(jpegs), size, size, 3), dtype=np.uint8)   # [N,S,S,3]; numpy: torch copies cost more here
    for t, data in enumerate(jpegs):
        try:
            with Image.open(io.BytesIO(data)) as im:
                if im.size != (640, 480):   # header only: a bomb or a wrong camera never decodes
                    raise EpisodeRejected(f"hand_image[{t}] is {im.size[0]}x{im.size[1]}, the schema says 640x480")
                im.load()
                rgb = np.asarray(im if im.mode == "RGB" else im.convert("RGB"))
        except (OSError, ValueError, Image.DecompressionBombError) as e:
            if isinstance(e, EpisodeRejected):
                raise
            raise EpisodeRejected(f"hand_image[{t}] is not a decodable image ({type(e).__name__}: {e})") from None
        frames[t] = crop_frame(rgb, size, "mvp")
    return torch.from_numpy(frames)


def _episode(steps: dict, size: int, gripper_action: str, cap: float, source: int) -> TensorDict:
    q = steps["steps/observation/joint_pos"].astype(np.float32)        # [N,7]
    g = steps["steps/observation/gripper"].astype(np.float32)          # [N]
    a = steps["steps/action"].astype(np.float32)                       # [N,8]
    r = steps["steps/reward"].astype(np.float32)                       # [N]
    action = a[:-1].copy()                                             # [T,8]: the final step's action is dropped
    if gripper_action == "delta":
        action[:, 7] = gripper_steps(a[:-1, 7], g[0], cap)
    reward = r[:-1].copy()
    reward[-1] += r[-1]
    success = np.zeros(len(action), dtype=bool)
    success[-1] = r[-1] > 0
    return ted_episode({"wrist": _decode(steps["jpegs"], size)}, torch.from_numpy(np.concatenate([q, g[:, None]], 1)),
                       torch.from_numpy(action), reward=torch.from_numpy(reward), success=torch.from_numpy(success),
                       terminated=bool(steps["steps/is_terminal"][-1]), source=source)


def _check_args(image_size, episodes, gripper_action, cap) -> None:
    if isinstance(image_size, bool) or not isinstance(image_size, int) or not 16 <= image_size <= 448:
        raise UserError(f"image_size={image_size!r} must be an int in [16, 448] (224 is the encoders' input)")
    if episodes is not None and (isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1):
        raise UserError(f"episodes={episodes!r} must be a positive int or null (all)")
    if gripper_action not in GRIPPER_ACTIONS:
        raise UserError(f"gripper_action={gripper_action!r} is unknown; use one of {GRIPPER_ACTIONS}")
    if not 0.0 < cap <= 1.0:
        raise UserError(f"gripper_max_delta={cap!r} must lie in (0, 1] (the envs' default is 0.25)")


def import_rlds(src, out, *, image_size: int = 224, tasks=None, episodes: int | None = None,
                gripper_action: str = "delta", gripper_max_delta: float = 0.25, fsync: bool = False,
                progress: bool = True) -> ImportSummary:
    """Import the Real-MVP RLDS episodes into one episode dataset per task, ``out/<task>/``.

    Resumable: every episode records its source position (``source_episode``), so rerunning an
    interrupted import skips what ``out`` already holds and continues. An episode that breaks the
    schema (length mismatch, NaN, a corrupt JPEG or record, gripper values outside [0, 1]) is
    rejected, and so is every record a broken shard loses (module doc); the others continue, and
    the rejections are counted per reason in one warning at the end (naming shard and record).

    Args:
        src: the TFDS folder (``.../berkeley_mvp_converted_externally_to_rlds/0.1.0``).
        out: parent folder of the datasets (created).
        image_size: side of the stored frames after MVP's 448 crop.
        tasks: only these task names (``task_name`` of the instruction); None = all.
        episodes: stop once ``out`` holds this many episodes (all its tasks together); None = all.
        gripper_action: ``"delta"`` (the envs' action semantics) or ``"absolute"`` (the command).
        gripper_max_delta: the envs' per-step gripper cap used by ``"delta"``.
        fsync: make every published episode durable against power loss.
        progress: show a tqdm bar over the source episodes.

    Returns:
        an :class:`ImportSummary` (``datasets``: task -> folder).

    Raises:
        UserError: ``src`` is not this dataset or lacks a shard (before anything is written), bad
            arguments; ``out`` holds no episode afterwards (every record rejected, or none of ``tasks``):
            with the count per reason, the folders this call created removed.

    Example:
        >>> import_rlds(f"/data/{DATASET}/0.1.0", "/data/mvp").datasets  # doctest: +SKIP
        {'close_the_fridge': PosixPath('/data/mvp/close_the_fridge'), ...}
    """
    _check_args(image_size, episodes, gripper_action, gripper_max_delta)
    source, out, started = open_rlds(src), Path(out), time.perf_counter()
    wanted = None if tasks is None else {str(t) for t in ([tasks] if isinstance(tasks, str) else tasks)}
    settings = {"source": SOURCE, "image_size": image_size, "gripper_action": gripper_action,
                **({"gripper_max_delta": gripper_max_delta} if gripper_action == "delta" else {})}
    folders = [p for p in out.iterdir() if (p / "meta.json").is_file()] if out.is_dir() else []
    done = set().union(*(dataset_sources(p, settings) for p in folders))
    summary, writers, have, fresh = ImportSummary(out), {}, len(done), not out.exists()
    diffs, closed_start, seen, created = [], [], set(), []
    try:
        with tqdm(total=source.total, disable=not progress, unit="ep", desc="rlds") as bar:
            for path, first, count in source.shards:
                for index, payload, why in _records(path, count):
                    if episodes is not None and have >= episodes:
                        break
                    bar.update(1)
                    if index < count and first + index in done:
                        summary.already += 1
                        continue
                    where = f"{path.name} record {index} (episode {first + index})"
                    try:
                        if payload is None:
                            raise EpisodeRejected(why)
                        steps = _steps(payload)
                        task = task_name(steps["instruction"])
                        seen.add(task)
                        if wanted is not None and task not in wanted:
                            continue
                        td = _episode(steps, image_size, gripper_action, gripper_max_delta, first + index)
                        if task not in writers:
                            meta = {"task": task, "robot": "xarm7", "cameras": ["wrist"], "fps": 5,
                                    "crop": "mvp_lower_center_448", "gripper": "0 open .. 1 closed", **settings}
                            if not (out / task / "meta.json").exists():
                                meta["instruction"] = steps["instruction"]
                            created += [] if (out / task).exists() else [out / task]
                            writers[task] = open_writer(out / task, meta, fsync)
                        writers[task].add(td)
                    except EpisodeRejected as e:
                        summary.reject(where, e.reason)
                        continue
                    summary.imported, have = summary.imported + 1, have + 1
                    summary.datasets[task] = out / task
                    q = steps["steps/observation/joint_pos"]
                    diffs.append(np.abs(steps["steps/action"][:-1, :7] - (q[1:] - q[:-1])).mean())
                    closed_start.append(float(steps["steps/observation/gripper"][0]))
    finally:
        for w in writers.values():
            w.close()
    summary.seconds = time.perf_counter() - started
    finish_import(summary, log, source.root, held=len(done), created=[out] if fresh else created,
                  nothing=f"none of its episodes has the tasks {sorted(wanted)} (it holds {sorted(seen)})"
                  if wanted is not None else "its train shards hold no episode")
    for p in folders:
        summary.datasets.setdefault(json.loads((p / "meta.json").read_text()).get("task", p.name), p)
    if diffs:   # how the stored conventions look on this data (docs: the action and gripper mapping)
        summary.checks = {"mean_abs_action_minus_joint_change": float(np.mean(diffs)),
                          "episodes_starting_closed": float(np.mean(closed_start))}
        if summary.checks["episodes_starting_closed"] > 0.5:
            log.warning("%.0f%% of the imported episodes start with the gripper closed; check the gripper "
                        "convention (docs: mvp_tr.data.rlds)", 100 * summary.checks["episodes_starting_closed"])
    return summary
