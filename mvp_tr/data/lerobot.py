"""LeRobot v3 datasets in and out, written and read with ``pyarrow`` and PyAV (``lerobot`` itself needs torch < 2.11).

The layout is LeRobot's ``codebase_version`` "v3.0" (``src/lerobot/datasets/utils.py``,
``dataset_writer.py``, ``video_utils.py`` of huggingface/lerobot)::

    meta/info.json        codebase_version, robot_type, fps, total_episodes/frames/tasks, chunks_size,
                          data_files_size_in_mb, video_files_size_in_mb, data_path, video_path, features, splits
    meta/stats.json       per feature min, max, mean, std, count, q01 .. q99 (images: per channel in [0, 1])
    meta/tasks.parquet    task (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   a row per episode: episode_index, tasks, length, data/chunk_index,
                          data/file_index, dataset_from_index, dataset_to_index, videos/<key>/{chunk_index,
                          file_index, from_timestamp, to_timestamp}, stats/<feature>/<stat>
    data/chunk-CCC/file-FFF.parquet            the frames of many episodes (observation.state, action, next.reward,
                          next.done, next.success, timestamp, frame_index, episode_index, index, task_index)
    videos/observation.images.<camera>/chunk-CCC/file-FFF.mp4   many episodes back to back (from/to timestamps)

An episode of ours with T transitions is T+1 LeRobot frames: frame t holds observation t and
action t; the last frame holds the final observation, a zero action (hold) and the last transition's
``next.*`` flags again. Importing, an episode of L frames becomes L-1 transitions: frame t+1 is the
next observation of frame t, and the last frame's action, which has none, is dropped. Exported per
frame: state, action, next.reward / next.done / next.success; variation, terminated, truncated and
source_episode stay ours.
Videos are H.264 (``libx264``) ``yuv420p`` at ``crf=18`` with a keyframe every 2 frames (LeRobot's
default GOP, so its random access stays cheap): a round trip at 224 px is ~1.8/255 mean abs, ~40 dB PSNR,
nearly all of it the yuv420p conversion itself. Any codec PyAV decodes (LeRobot's AV1 too) is read.

Importing checks the source before it writes anything: every file ``meta/episodes`` lists for the
task (through info.json's ``data_path`` / ``video_path`` templates, as lerobot 0.6.2 resolves them)
exists and is not empty, and every data file's columns are info.json's features (names, dtypes,
values per frame); a mismatch is one :class:`~mvp_tr.core.errors.UserError` naming the file and the
feature. An episode broken past that (a truncated video) is rejected and counted per reason; an
import that rejects them all is a UserError too and leaves no output folder.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from mvp_tr.core import keys as K
from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.errors import UserError

from .episodes import EpisodeDataset
from mvp_tr.data.storage import EpisodeRejected
from .formats import (CROPS, ImportSummary, crop_frame, dataset_sources, finish_import, listing, open_writer, require,
                      require_files, task_name, ted_episode)
from .video import VideoFiles, probe, read_frames

__all__ = ["CODEBASE_VERSION", "export_lerobot", "import_lerobot", "read_info"]

log = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                  "task_index": "int64"}
_NEXT = {"next.reward": (K.REWARD, "float32"), "next.done": (K.DONE, "bool"), "next.success": (K.SUCCESS, "bool")}
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_ARROW_DTYPES = {"float": "float32", "double": "float64", "bool": "bool", "int64": "int64"}
CAMERA_KEY = "observation.images.{}"     # the video feature of our camera "wrist": observation.images.wrist


def _stats(x: np.ndarray, image: bool = False) -> dict:
    """LeRobot's per-feature statistics of ``x`` [N, ...]; images [N,3,H,W] per channel ``(3,1,1)`` in [0, 1],
    from at most ~50 frames at ~64 px (LeRobot samples frames too; these are normalisation statistics)."""
    count = len(x)
    if image:                                                        # count: the frames used, as LeRobot counts
        f, h, w = max(1, len(x) // 50), max(1, x.shape[2] // 64), max(1, x.shape[3] // 64)
        x, count = x[::f, :, ::h, ::w], len(x[::f])
        x = x.transpose(1, 0, 2, 3).reshape(3, -1).T / 255.0         # [n,3]
    x = x.astype(np.float64).reshape(len(x), -1)
    q = np.quantile(x, _QUANTILES, axis=0)                           # one partition for all five
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([count]),
           **{f"q{round(p * 100):02d}": q[i] for i, p in enumerate(_QUANTILES)}}
    return {k: (v.reshape(3, 1, 1) if image and k != "count" else v).tolist() for k, v in out.items()}


def _merge_stats(parts: list[dict]) -> dict:
    """Dataset statistics from per-episode ones (count-weighted; quantiles averaged, as LeRobot aggregates)."""
    n = np.array([p["count"][0] for p in parts], dtype=np.float64)
    w = (n / n.sum()).reshape(-1, *[1] * np.ndim(parts[0]["mean"]))
    arr = lambda k: np.array([p[k] for p in parts], dtype=np.float64)  # noqa: E731
    mean = (w * arr("mean")).sum(0)
    var = (w * (arr("std") ** 2 + (arr("mean") - mean) ** 2)).sum(0)
    out = {"min": arr("min").min(0), "max": arr("max").max(0), "mean": mean, "std": np.sqrt(var),
           "count": np.array([int(n.sum())])}
    out.update({k: (w * arr(k)).sum(0) for k in parts[0] if k.startswith("q")})
    return {k: v.tolist() for k, v in out.items()}


def _tasks_table(pa, tasks: list[str]):
    """meta/tasks.parquet as ``pandas.DataFrame.to_parquet`` writes it (``task`` is the index LeRobot looks up)."""
    col = lambda name, kind, np_kind: {"name": name, "field_name": name, "pandas_type": kind,  # noqa: E731
                                       "numpy_type": np_kind, "metadata": None}
    pandas = {"index_columns": ["task"],
              "column_indexes": [{**col(None, "unicode", "object"), "metadata": {"encoding": "UTF-8"}}],
              "columns": [col("task_index", "int64", "int64"), col("task", "unicode", "object")],
              "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas).encode()})


def _vector(pa, x: np.ndarray):
    """[L, n] -> a fixed-size list column (n > 1) or a scalar column (n == 1), as LeRobot stores shapes (n,) / (1,)."""
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1]) if x.shape[1] > 1 \
        else pa.array(x[:, 0])


# ----------------------------------------------------------------------------- export
def export_lerobot(src, out, *, vcodec: str = "libx264", crf: int = 18, gop: int = 2, robot_type: str | None = None,
                   chunks_size: int = 1000, data_files_size_in_mb: int = 100, video_files_size_in_mb: int = 200,
                   progress: bool = True) -> Path:
    """Write the episode dataset ``src`` as a LeRobot v3 dataset at ``out`` (published by one rename when complete).

    Args:
        src: an episode dataset folder (``EpisodeDataset``).
        out: the LeRobot dataset folder; must not exist yet (or be empty).
        vcodec, crf, gop: the video encoder, its quality and keyframe interval (``yuv420p`` always).
        robot_type: ``info.json``'s robot_type; default the dataset's ``robot`` meta entry.
        chunks_size, data_files_size_in_mb, video_files_size_in_mb: LeRobot's file layout limits.
        progress: show a tqdm bar.

    Returns:
        ``out``.

    Example:
        >>> export_lerobot("/data/demos/reach_block-wrist-224px-seed0", "/data/lerobot/reach_block")  # doctest: +SKIP
    """
    av, pa, pq = require("av"), require("pyarrow"), require("pyarrow.parquet")
    if vcodec not in av.codecs_available:
        raise UserError(f"vcodec={vcodec!r} is not available in this PyAV build; try libx264 or libsvtav1")
    try:
        ds = EpisodeDataset(src)
    except ValueError as e:
        raise UserError(str(e)) from None
    out = Path(out)
    if len(ds) == 0 or (out.exists() and any(out.iterdir())):
        raise UserError(f"{src} holds no episode" if len(ds) == 0 else
                        f"{out} exists and is not empty; pass a new out=")
    odd = [c for c in ds.cameras if any(n % 2 for n in ds.images(0, c).shape[-2:])]
    if odd:
        raise UserError(f"cameras {odd} have an odd frame size; yuv420p video needs even height and width")
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    fps, task = int(ds.meta.get("fps", 5)), str(ds.meta.get("task", "unknown"))
    videos = {c: VideoFiles(lambda chunk, file, key=CAMERA_KEY.format(c): tmp / VIDEO_PATH.format(
        video_key=key, chunk_index=chunk, file_index=file), fps, vcodec=vcodec, crf=crf, gop=gop,
        limit_mb=video_files_size_in_mb, chunks_size=chunks_size) for c in ds.cameras}
    rows, tables, stats, frames, data_file = [], [], [], 0, (0, 0)
    try:
        for i in tqdm(range(len(ds)), disable=not progress, unit="ep", desc="lerobot"):
            ep = ds.episode(i)
            L = ep.batch_size[0] + 1
            cols = {"observation.state": torch.cat([ep[K.STATE], ep[K.next_key(K.STATE)][-1:]]).numpy(),
                    "action": torch.cat([ep[K.ACTION], torch.zeros_like(ep[K.ACTION][-1:])]).numpy()}
            for name, (key, dtype) in _NEXT.items():
                if K.next_key(key) in ep.keys(True, True):
                    v = ep[K.next_key(key)].reshape(L - 1, 1)
                    pad = torch.zeros_like(v[-1:]) if name == "next.reward" else v[-1:]  # the return stays the episode's
                    cols[name] = torch.cat([v, pad]).numpy().astype(dtype)
            cols.update(timestamp=(np.arange(L) / fps).astype(np.float32)[:, None], frame_index=np.arange(L)[:, None],
                        episode_index=np.full((L, 1), i), index=np.arange(frames, frames + L)[:, None],
                        task_index=np.zeros((L, 1), np.int64))
            row = {"episode_index": i, "tasks": [task], "length": L, "dataset_from_index": frames,
                   "dataset_to_index": frames + L, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            ep_stats = {k: _stats(v) for k, v in cols.items()}
            for cam, v in videos.items():
                images, key = ds.images(i, cam).numpy(), CAMERA_KEY.format(cam)   # [L,3,H,W]
                row.update(zip((f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp",
                                                              "to_timestamp")), v.add(images)))
                ep_stats[key] = _stats(images, image=True)
            if sum(t.nbytes for t in tables) >= data_files_size_in_mb * 2 ** 20:
                _write_data(pq, pa, tmp, data_file, tables)
                data_file, tables = (data_file[0], data_file[1] + 1) if data_file[1] + 1 < chunks_size \
                    else (data_file[0] + 1, 0), []
            tables.append(pa.table({k: _vector(pa, v) for k, v in cols.items()}))
            row.update({"data/chunk_index": data_file[0], "data/file_index": data_file[1]})
            row.update({f"stats/{k}/{s}": v for k, st in ep_stats.items() for s, v in st.items()})
            rows.append(row)
            stats.append(ep_stats)
            frames += L
        _write_data(pq, pa, tmp, data_file, tables)
        for v in videos.values():
            v.close()
        _write_meta(pa, pq, tmp, ds, tables[0], rows, stats, fps, task, robot_type, chunks_size,
                    data_files_size_in_mb, video_files_size_in_mb, frames)
        if out.exists():
            out.rmdir()
        os.rename(tmp, out)
    except BaseException:
        for v in videos.values():
            with contextlib.suppress(Exception):
                v.close()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _write_data(pq, pa, root: Path, data_file: tuple[int, int], tables: list) -> None:
    path = root / DATA_PATH.format(chunk_index=data_file[0], file_index=data_file[1])
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.concat_tables(tables), path, compression="snappy")


def _write_meta(pa, pq, root, ds, table, rows, stats, fps, task, robot_type, chunks_size, data_mb, video_mb,
                frames) -> None:
    features = {}
    for name in table.column_names:
        typ = table.schema.field(name).type
        fixed = isinstance(typ, pa.FixedSizeListType)
        features[name] = {"dtype": _ARROW_DTYPES[str(typ.value_type if fixed else typ)],
                          "shape": [typ.list_size if fixed else 1], "names": None}
    for cam in ds.cameras:                                          # probed from the file, as LeRobot does
        key = CAMERA_KEY.format(cam)
        v = probe(root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0))
        features[key] = {"dtype": "video", "shape": [v["video.height"], v["video.width"], 3],
                         "names": ["height", "width", "channels"],
                         "info": {**v, "video.is_depth_map": False, "video.fps": fps, "video.channels": 3,
                                  "has_audio": False}}
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type or ds.meta.get("robot"),
            "total_episodes": len(rows), "total_frames": frames, "total_tasks": 1, "chunks_size": chunks_size,
            "data_files_size_in_mb": data_mb, "video_files_size_in_mb": video_mb, "fps": fps,
            "splits": {"train": f"0:{len(rows)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if ds.cameras else None, "features": features}
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), root / EPISODES_PATH)
    pq.write_table(_tasks_table(pa, [task]), root / "meta" / "tasks.parquet")
    atomic_write_text(json.dumps({k: _merge_stats([s[k] for s in stats]) for k in stats[0]}, indent=1),
                      root / "meta" / "stats.json")
    atomic_write_text(json.dumps(info, indent=4), root / "meta" / "info.json")


# ----------------------------------------------------------------------------- import
_EPISODE_COLUMNS = ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index")
_VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")


def read_info(src, *, keys=("observation.state", "action")) -> dict:
    """``meta/info.json`` of a LeRobot v3 dataset, checked: another version or missing features is one UserError.

    Example:
        >>> read_info("/data/lerobot/berkeley_mvp")["fps"]  # doctest: +SKIP
        5
    """
    path = Path(src) / "meta" / "info.json"
    if not path.is_file():
        raise UserError(f"{src} is not a LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(path.read_text())
    except ValueError as e:
        raise UserError(f"{path} is not JSON ({e})") from None
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise UserError(f"{path} has codebase_version {info.get('codebase_version')!r}; this reader handles LeRobot "
                        f"{CODEBASE_VERSION} (convert a v2.1 dataset with lerobot's convert_dataset_v21_to_v30)")
    features = info.get("features") or {}
    missing = [k for k in (*INDEX_FEATURES, *keys) if k not in features]
    videos = any(f.get("dtype") == "video" for f in features.values())
    if missing or not isinstance(info.get("fps"), (int, float)) or not _template(info.get("data_path")) or \
            (videos and not _template(info.get("video_path"))):
        raise UserError(f"{path} is not the v3.0 schema: features lack {missing}, fps {info.get('fps')!r}, "
                        f"data_path {info.get('data_path')!r}, video_path {info.get('video_path')!r} (expected "
                        f"templates of chunk_index, file_index and video_key like {DATA_PATH!r}, {VIDEO_PATH!r})")
    for name in ("meta/tasks.parquet", "meta/episodes"):
        if not (Path(src) / name).exists():
            raise UserError(f"{src} lacks {name}, which LeRobot v3 always writes")
    return info


def _template(template) -> bool:
    """``template`` formats with chunk_index, file_index and video_key, as lerobot formats data_path / video_path."""
    try:
        return isinstance(template, str) and bool(template.format(video_key="k", chunk_index=0, file_index=0))
    except (KeyError, IndexError, ValueError):
        return False


def _read(pa, pq, path: Path, columns=None, *, schema: bool = False):
    """A parquet table of the source (or only its schema); an unreadable file is one UserError naming it."""
    try:
        return pq.read_schema(path) if schema else pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as e:
        raise UserError(f"{path} is not a readable parquet file ({type(e).__name__}: {e})") from None


def _numeric(pa, dtype):
    """The arrow type of a numeric info.json dtype (``"float32"``, ``"int64"``, ``"bool"``); None for the others
    (``video``, ``image``, ``string``, lerobot 0.6's ``language``), whose columns are only required to exist."""
    try:
        kind = np.dtype(dtype).kind if isinstance(dtype, str) else None
    except TypeError:
        return None
    return pa.from_numpy_dtype(np.dtype(dtype)) if kind is not None and kind in "biuf" else None


def _task_names(pa, pq, path: Path) -> set[str]:
    """The task texts of meta/tasks.parquet: its pandas index, ``task`` or ``__index_level_0__`` as pandas stored it."""
    table = _read(pa, pq, path)
    pandas = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    found = [c for c in [*pandas.get("index_columns", []), "task"] if isinstance(c, str) and c in table.column_names]
    name = found[0] if found else None
    if name is None:
        raise UserError(f"{path} has no task column (columns {table.column_names})")
    return set(table.column(name).to_pylist())


def _episode_rows(pa, pq, src: Path, text: str, cameras: dict) -> list[dict]:
    """meta/episodes' rows of the task ``text`` by episode (the columns read); a file lacking one is a UserError."""
    need = [*_EPISODE_COLUMNS, *(f"videos/{key}/{c}" for key in cameras for c in _VIDEO_COLUMNS)]
    rows = []
    for path in sorted((src / "meta/episodes").glob("*/*.parquet")):
        table = _read(pa, pq, path)
        absent = [c for c in need if c not in table.column_names or table.column(c).null_count]
        if absent:
            raise UserError(f"{path} lacks the columns {absent} (or holds nulls in them), which LeRobot v3 writes")
        rows += [r for r in table.select(need).to_pylist() if text in (r["tasks"] or [])]
    if not rows:
        raise UserError(f"{src / 'meta/episodes'} lists no episode of the task {text!r}")
    return sorted(rows, key=lambda r: r["episode_index"])


def _files(src: Path, info: dict, row: dict, cameras: dict) -> tuple[Path, dict[str, Path]]:
    """The data file and the video file per video key that meta/episodes lists for the episode ``row``."""
    data = src / info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    return data, {key: src / info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                       file_index=row[f"videos/{key}/file_index"]) for key in cameras}


def _layout(pa, typ) -> tuple:
    """A parquet column type as (value type, values per frame); None per frame for a variable-length list."""
    per_frame = 1
    while True:
        if isinstance(typ, pa.ExtensionType):                  # datasets' Array2D .. Array5D
            typ = typ.storage_type
        elif pa.types.is_fixed_size_list(typ):
            per_frame, typ = None if per_frame is None else per_frame * typ.list_size, typ.value_type
        elif pa.types.is_list(typ) or pa.types.is_large_list(typ):
            per_frame, typ = None, typ.value_type
        else:
            return typ, per_frame


def _check_columns(pa, pq, pc, path: Path, features: dict, keys: tuple[str, str]) -> None:
    """The columns of the data file ``path`` are the features of info.json: names, dtypes and values per frame
    (a variable-length list of the state or action is read to count them); a mismatch is one UserError."""
    schema, variable = _read(pa, pq, path, schema=True), {}
    for name, spec in features.items():
        if spec.get("dtype") == "video":
            continue
        if name not in schema.names:
            raise UserError(f"{path} has no column {name!r}, which meta/info.json lists as a feature")
        want = _numeric(pa, spec.get("dtype"))
        if want is None:
            continue
        typ, per_frame = _layout(pa, schema.field(name).type)
        size = int(np.prod(spec.get("shape") or [1]))
        if typ != want:
            raise UserError(f"{path}: {name} holds {typ} values, meta/info.json says {spec['dtype']}")
        if per_frame is None and name in keys:
            variable[name] = size
        elif per_frame is not None and per_frame != size:
            raise UserError(f"{path}: {name} has {per_frame} values per frame, meta/info.json says {size} "
                            f"(shape {spec.get('shape')})")
    table = _read(pa, pq, path, columns=list(variable)) if variable else None
    for name, size in variable.items():
        low, high = (v.as_py() for v in pc.min_max(pc.list_value_length(table.column(name))).values())
        if (low, high) != (size, size):
            raise UserError(f"{path}: {name} has {low}..{high} values per frame, meta/info.json says {size}")


def _check_source(pa, pq, pc, src: Path, info: dict, rows: list[dict], cameras: dict, keys: tuple[str, str]) -> None:
    """Before anything is written: every file meta/episodes lists for ``rows`` is there and not empty, and every
    data file holds the features of info.json (:func:`_check_columns`)."""
    listed: dict[Path, list[str]] = {}
    data = set()
    for row in rows:
        path, videos = _files(src, info, row, cameras)
        data.add(path)
        for p in (path, *videos.values()):
            listed.setdefault(p, []).append(f"episode {row['episode_index']}")
    require_files({p: f"meta/episodes lists it for {listing(eps)}" for p, eps in listed.items()})
    for path in sorted(data):
        _check_columns(pa, pq, pc, path, info["features"], keys)


def _column(pa, table, key: str, width: int) -> np.ndarray:
    """Column ``key`` of an episode's rows as [L, width] (a list column flattened); another width rejects it."""
    c = table.column(key).combine_chunks()
    listed = pa.types.is_list(c.type) or pa.types.is_fixed_size_list(c.type) or pa.types.is_large_list(c.type)
    x = np.asarray((c.flatten() if listed else c).to_numpy(zero_copy_only=False))
    if x.size != table.num_rows * width:
        raise EpisodeRejected(f"{key} has {x.size / max(table.num_rows, 1):g} values per frame, info.json says {width}")
    return x.reshape(table.num_rows, width)


def _episode(av, pa, ep, row: dict, info: dict, videos: dict[str, Path], keys: tuple[str, str], cameras: dict,
             image_size, crop, tolerance: float):
    """One LeRobot episode (its data rows ``ep``, its video file per key) as a TED rollout of L-1 transitions;
    EpisodeRejected if broken."""
    L, fps = ep.num_rows, float(info["fps"])
    col = lambda k, width=1: _column(pa, ep, k, width)  # noqa: E731
    stamps, index = col("timestamp")[:, 0].astype(np.float64), col("frame_index")[:, 0]
    if L != row["length"] or L < 2 or not np.array_equal(index, np.arange(L)) or \
            np.abs(stamps - index / fps).max() > tolerance:
        raise EpisodeRejected(f"{L} frames (episodes table: {row['length']}) whose frame_index / timestamp are not "
                              f"0, 1, 2 ... / 0, 1/fps, 2/fps ... (fps {fps:g})")
    state, action = (torch.from_numpy(col(k, int(np.prod(info["features"][k]["shape"]))).astype(np.float32))
                     for k in keys)
    frames = {}
    for key, path in videos.items():
        begin, end = float(row[f"videos/{key}/from_timestamp"]), float(row[f"videos/{key}/to_timestamp"])
        if (end - begin) * fps < L - 0.5:
            raise EpisodeRejected(f"{path} holds {(end - begin) * fps:.1f} frames [{begin:.3f}, {end:.3f}) s for this "
                                  f"episode of {L}: the video is shorter than its episode")
        try:
            images = read_frames(path, begin, stamps, tolerance)
        except av.FFmpegError as err:
            why = getattr(err, "strerror", None) or err         # PyAV's message repeats the path
            raise EpisodeRejected(f"{path} cannot be decoded ({type(err).__name__}: {why})") from None
        except IndexError:                                      # read_frames' container.streams.video[0]
            raise EpisodeRejected(f"{path} holds no video stream (a file cut inside its header)") from None
        frames[cameras[key]] = torch.from_numpy(np.stack([crop_frame(im, image_size, crop) for im in images]))
    extra = {}
    if "next.reward" in ep.column_names:
        r = col("next.reward")[:, 0].astype(np.float32)  # the last frame's (sparse success) reward: the last transition's
        extra["reward"] = torch.from_numpy(np.append(r[:-2], r[-2] + r[-1]))
    if "next.success" in ep.column_names:                       # the last frame's flag belongs to the last transition
        s = col("next.success")[:, 0].astype(bool)
        extra["success"] = torch.from_numpy(np.append(s[:-2], s[-2] | s[-1]))
    return ted_episode(frames, state, action[:-1], **extra, source=int(row["episode_index"]))


def import_lerobot(src, out, *, cameras: dict | None = None, state_key: str = "observation.state",
                   action_key: str = "action", image_size: int | None = None, crop: str = "center",
                   task: str | None = None, episodes: int | None = None, tolerance_s: float = 1e-4,
                   fsync: bool = False, progress: bool = True) -> ImportSummary:
    """Import (one task of) a LeRobot v3 dataset into the episode dataset ``out``; resumable like ``import_rlds``.

    Before anything is written, every file meta/episodes lists for the task's episodes (its data
    parquet files and the chosen cameras' mp4s) must exist and not be empty, and every data file's
    columns must be info.json's features (names, dtypes, values per frame). An episode that is
    broken beyond that (a video that is truncated or shorter than its episode, frame indices out of
    order) is rejected and counted per reason; an import that rejects every episode is a UserError.

    Args:
        src: the LeRobot dataset folder. out: our dataset folder.
        cameras: LeRobot video key -> our camera; default each ``observation.images.<c>`` with c in ``K.CAMERAS``,
            else the only video key as ``"wrist"``.
        state_key, action_key: the features that become ``("observation","state")`` and ``"action"``.
        image_size: side of the stored frames after ``crop`` (``"center"``, ``"mvp"``, ``"none"``); None keeps them.
        task: the task of a multi-task dataset (its text or :func:`task_name`).
        episodes: stop once ``out`` holds this many episodes; None = all.
        tolerance_s: largest gap between a frame's timestamp and the video frame used (LeRobot's default).
        fsync, progress: as for :class:`EpisodeWriter`; a tqdm bar.

    Raises:
        UserError: another schema (v2.1, missing features), a file missing, empty or of other columns than
            info.json says, no such camera or task: before anything is written. Every episode rejected: with
            the count per reason, ``out`` not left behind.

    Example:
        >>> import_lerobot("/data/lerobot/berkeley_mvp", "/data/ours/berkeley_mvp", image_size=224)  # doctest: +SKIP
    """
    av, pa, pq, pc = require("av"), require("pyarrow"), require("pyarrow.parquet"), require("pyarrow.compute")
    info, src, out, started = read_info(src, keys=(state_key, action_key)), Path(src), Path(out), time.perf_counter()
    videos = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    if cameras is None:
        cameras = {k: k.rsplit(".", 1)[-1] for k in videos if k.rsplit(".", 1)[-1] in K.CAMERAS}
        cameras = cameras or ({videos[0]: K.DEFAULT_CAMERA} if len(videos) == 1 else {})
    if not cameras or any(k not in videos for k in cameras) or crop not in CROPS:
        raise UserError(f"cameras={cameras} / crop={crop!r}: pass cameras={{<video key>: wrist}} with a key of "
                        f"{videos} and a crop of {CROPS}")
    names = _task_names(pa, pq, src / "meta/tasks.parquet")
    chosen = {t for t in names if task is None or task in (t, task_name(t))}
    if len(chosen) != 1:
        raise UserError(f"{src} holds the tasks {sorted(names)}; pick one with task=" if task is None else
                        f"task={task!r} names {len(chosen)} of the tasks of {src}: {sorted(names)}")
    (text,) = chosen
    rows = _episode_rows(pa, pq, src, text, cameras)
    _check_source(pa, pq, pc, src, info, rows, cameras, (state_key, action_key))
    settings = {"source": f"lerobot:{src.resolve().name}", "lerobot_task": text, "crop": crop,
                **({"image_size": image_size} if image_size is not None else {})}
    done, fresh = dataset_sources(out, settings), not out.exists()
    summary, writer, table, table_path = ImportSummary(out), None, None, None
    try:
        for row in tqdm(rows, disable=not progress, unit="ep", desc="lerobot"):
            e = int(row["episode_index"])
            if episodes is not None and len(done) + summary.imported >= episodes:
                break
            if e in done:
                summary.already += 1
                continue
            path, files = _files(src, info, row, cameras)
            try:
                if path != table_path:                          # its columns were checked; its pages may be broken
                    try:
                        table = _read(pa, pq, path)
                    except UserError as err:
                        table = str(err)                        # rejects each of its episodes
                    table_path = path
                if isinstance(table, str):
                    raise EpisodeRejected(table)
                td = _episode(av, pa, table.filter(pc.equal(table.column("episode_index"), e)), row, info, files,
                              (state_key, action_key), cameras, image_size, crop, tolerance_s)
                if writer is None:
                    writer = open_writer(out, {"task": task_name(text), "robot": info.get("robot_type"),
                                               "fps": int(round(info["fps"])), "cameras": sorted(cameras.values()),
                                               **settings}, fsync)
                writer.add(td)
            except EpisodeRejected as err:
                summary.reject(f"episode {e}", err.reason)
                continue
            summary.imported += 1
    finally:
        if writer is not None:
            writer.close()
    summary.seconds = time.perf_counter() - started
    finish_import(summary, log, src, held=len(done), created=[out] if fresh else [],
                  nothing=f"no episode of the task {text!r} to import")
    if (out / "meta.json").is_file():
        summary.datasets[task_name(text)] = out
    return summary
