"""mvp_tr.data.lerobot: LeRobot v3 out and in (pyarrow + PyAV), round trip, an independent v3 writer, bad schemas."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from mvp_tr.core import keys as K
from mvp_tr.core.errors import UserError
from mvp_tr.data import EpisodeDataset, EpisodeWriter
from mvp_tr.data.formats import ted_episode
from mvp_tr.data.lerobot import export_lerobot, import_lerobot

av = pytest.importorskip("av", reason="PyAV is the [data] extra: pip install -e '.[data]' -c constraints.txt")
pa = pytest.importorskip("pyarrow", reason="pyarrow is the [data] extra: pip install -e '.[data]' -c constraints.txt")
pq = pytest.importorskip("pyarrow.parquet", reason="pyarrow is the [data] extra: pip install -e '.[data]' -c constraints.txt")


def picture(t: int, size: int = 64, phase: float = 0.0) -> np.ndarray:
    """uint8 [3,size,size]: smooth shading plus a soft blob that moves with t (camera-like, codec-friendly)."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float64)
    blob = 90 * np.exp(-((x - 8 - 4 * t) ** 2 + (y - size / 2) ** 2) / 40)
    img = np.stack([120 + 60 * np.sin(x / 9 + t / 3 + phase) + blob, 110 + 50 * np.cos(y / 11 - t / 4),
                    100 + 40 * np.sin((x + y) / 15 + phase) - blob / 2])
    return np.clip(img, 0, 255).astype(np.uint8)


def ours(root: Path, lengths=(5, 7, 4), cameras=("wrist", "table"), size: int = 64) -> EpisodeDataset:
    rng = np.random.default_rng(0)
    with EpisodeWriter(root, meta={"task": "reach_block", "robot": "xarm7"}) as w:
        for e, T in enumerate(lengths):
            frames = {c: torch.from_numpy(np.stack([picture(t, size, phase=i + e).transpose(1, 2, 0)  # [H,W,3]
                                                    for t in range(T + 1)]))
                      for i, c in enumerate(cameras)}
            success = torch.zeros(T, dtype=torch.bool)
            success[-1] = e != 1
            w.add(ted_episode(frames, torch.from_numpy(rng.normal(size=(T + 1, 8)).astype(np.float32)),
                              torch.from_numpy(rng.normal(size=(T, 8)).astype(np.float32)),
                              reward=success.float(), success=success, source=e))
    return EpisodeDataset(root)


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(10 * torch.log10(255.0 ** 2 / ((a.float() - b.float()) ** 2).mean()))


def test_round_trip_ours_lerobot_ours(tmp_path):
    src = ours(tmp_path / "ours")
    lr = export_lerobot(src.root, tmp_path / "lerobot", progress=False)
    summary = import_lerobot(lr, tmp_path / "back", progress=False)
    back = EpisodeDataset(tmp_path / "back")
    assert summary.imported == 3 and not summary.rejected
    assert len(back) == 3 and back.lengths == src.lengths and back.cameras == ["table", "wrist"]
    assert back.meta["task"] == "reach_block" and back.meta["fps"] == 5 and back.meta["robot"] == "xarm7"
    worst = []
    for i in range(3):
        a, b = src.episode(i), back.episode(i)
        for key in (K.STATE, K.next_key(K.STATE), K.ACTION, K.NEXT_DONE, K.NEXT_SUCCESS, ("next", "reward")):
            assert torch.equal(a[key], b[key]), key                 # exactly, bit for bit
        for cam in ("wrist", "table"):
            x, y = src.images(i, cam), back.images(i, cam)          # [T+1,3,64,64] each, every frame
            worst.append(((x.float() - y.float()).abs().mean(), psnr(x, y)))
    # yuv420p itself costs ~1.8/255 mean abs on these colours (RGB -> YUV -> RGB, no codec); crf 18 adds ~0.2
    assert max(m for m, _ in worst) < 2.5 and min(p for _, p in worst) > 37


def test_export_writes_the_v3_layout(tmp_path):
    src = ours(tmp_path / "ours", cameras=("wrist",))
    lr = export_lerobot(src.root, tmp_path / "lerobot", progress=False)
    info = json.loads((lr / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 5 and info["robot_type"] == "xarm7"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 6 + 8 + 5, 1)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    video = info["features"]["observation.images.wrist"]
    assert video["dtype"] == "video" and video["shape"] == [64, 64, 3]
    assert video["info"]["video.codec"] == "h264" and video["info"]["video.pix_fmt"] == "yuv420p"
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [8], "names": None}
    assert info["features"]["next.done"]["dtype"] == "bool" and info["features"]["index"]["dtype"] == "int64"
    data = pq.read_table(lr / "data/chunk-000/file-000.parquet")
    assert data.num_rows == 19 and data.column("index").to_pylist() == list(range(19))
    assert data.column("frame_index").to_pylist()[:7] == [0, 1, 2, 3, 4, 5, 0]
    assert pa.types.is_fixed_size_list(data.schema.field("observation.state").type)
    episodes = pq.read_table(lr / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [(0, 6), (6, 14), (14, 19)]
    stamps = [(e["videos/observation.images.wrist/from_timestamp"], e["videos/observation.images.wrist/to_timestamp"])
              for e in episodes]
    assert stamps == [(0.0, 1.2), (1.2, 2.8), (2.8, 3.8)] and episodes[0]["tasks"] == ["reach_block"]
    assert len(episodes[0]["stats/observation.images.wrist/mean"]) == 3   # (3,1,1) per channel
    tasks = pq.read_table(lr / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]   # pandas reads it as the index
    stats = json.loads((lr / "meta/stats.json").read_text())
    assert stats["action"]["count"] == [19] and len(stats["observation.state"]["q99"]) == 8
    with av.open(str(lr / "videos/observation.images.wrist/chunk-000/file-000.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == 19              # three episodes back to back in one file


# ----------------------------------------------------------------------------- a v3 dataset written independently
def _encode(path: Path, frames: np.ndarray, fps: int) -> None:
    """One episode's mp4 as lerobot's encode_video_frames writes it ([L,H,W,3])."""
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", fps, options={"g": "2", "crf": "23"})
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        for img in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def _concat(parts: list[Path], dest: Path) -> None:
    """lerobot's concatenate_video_files: the ffconcat demuxer, packets remuxed without re-encoding."""
    listing = dest.with_suffix(".ffconcat")
    listing.write_text("ffconcat version 1.0\n" + "".join(f"file '{p.resolve()}'\n" for p in parts))
    with av.open(str(listing), format="concat", options={"safe": "0"}) as src, \
            av.open(str(dest), "w", options={"movflags": "faststart"}) as out:
        stream = out.add_stream_from_template(template=src.streams.video[0], opaque=True)
        stream.time_base = src.streams.video[0].time_base
        for packet in src.demux(src.streams.video[0]):
            if packet.dts is not None:
                packet.stream = stream
                out.mux(packet)


def _duration(path: Path) -> float:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return float(s.duration * s.time_base)


def write_v3(root: Path, lengths=(6, 9, 5), fps: int = 30, cut: tuple[int, int] | None = None, stated: bool = False,
             tasks=("push the cube", "push the cube", "open the drawer"), reward: bool = False) -> dict:
    """A LeRobot v3 dataset laid out as lerobot writes it (30 fps, per-episode mp4s concatenated, pandas tasks).

    ``cut=(e, k)`` drops the last k frames of episode e's video; its to_timestamp then says so, or with
    ``stated=True`` claims the full length (a video shorter than its episodes table says)."""
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    (root / "data/chunk-000").mkdir(parents=True)
    vdir = root / "videos/observation.images.front/chunk-000"
    vdir.mkdir(parents=True)
    names = sorted(set(tasks))
    rng, rows, data, parts, t0, n = np.random.default_rng(1), [], [], [], 0.0, 0
    truth = {}
    for e, L in enumerate(lengths):
        frames = np.stack([picture(t, 48, phase=e).transpose(1, 2, 0) for t in range(L)])
        part = vdir / f"ep{e}.mp4"
        _encode(part, frames[:L - cut[1]] if cut and e == cut[0] else frames, fps)
        parts.append(part)
        state, action = rng.normal(size=(L, 6)).astype(np.float32), rng.normal(size=(L, 6)).astype(np.float32)
        truth[e] = (frames, state, action)
        data.append(pa.table({"observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), 6),
                              "action": pa.FixedSizeListArray.from_arrays(pa.array(action.ravel()), 6),
                              "timestamp": pa.array(np.arange(L, dtype=np.float32) / fps),
                              "frame_index": pa.array(np.arange(L)), "episode_index": pa.array([e] * L),
                              "index": pa.array(np.arange(n, n + L)),
                              "task_index": pa.array([names.index(tasks[e])] * L),
                              **({"next.reward": pa.array(np.eye(L, dtype=np.float32)[-1])} if reward else {})}))
        d = L / fps if stated else _duration(part)
        rows.append({"episode_index": e, "tasks": [tasks[e]], "length": L, "data/chunk_index": 0, "data/file_index": 0,
                     "dataset_from_index": n, "dataset_to_index": n + L,
                     "videos/observation.images.front/chunk_index": 0,
                     "videos/observation.images.front/file_index": 0,
                     "videos/observation.images.front/from_timestamp": t0,
                     "videos/observation.images.front/to_timestamp": t0 + d,
                     "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        t0, n = t0 + d, n + L
    _concat(parts, vdir / "file-000.mp4")
    for p in parts:
        p.unlink()
    pq.write_table(pa.concat_tables(data), root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    pandas = {"index_columns": ["__index_level_0__"], "columns": [], "column_indexes": []}   # lerobot 0.4.4's
    tasks_table = pa.table({"task_index": list(range(len(names))),                            # unnamed pandas index
                            "__index_level_0__": pa.array(names, pa.large_string())})
    pq.write_table(tasks_table.replace_schema_metadata({b"pandas": json.dumps(pandas).encode()}),
                   root / "meta/tasks.parquet")
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    features = {"observation.state": {"dtype": "float32", "shape": [6], "names": [f"m{i}" for i in range(6)]},
                "action": {"dtype": "float32", "shape": [6], "names": None},
                "observation.images.front": {"dtype": "video", "shape": [48, 48, 3],
                                             "names": ["height", "width", "channels"], "info": {"video.fps": fps}},
                "timestamp": scalar("float32"), "frame_index": scalar("int64"), "episode_index": scalar("int64"),
                "index": scalar("int64"), "task_index": scalar("int64"),
                **({"next.reward": scalar("float32")} if reward else {})}
    info = {"codebase_version": "v3.0", "robot_type": "so100", "total_episodes": len(lengths), "total_frames": n,
            "total_tasks": len(names), "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(lengths)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "features": features}
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return truth


def test_a_v3_dataset_written_as_lerobot_does_imports(tmp_path):
    truth = write_v3(tmp_path / "v3")
    with pytest.raises(UserError, match=r"holds the tasks \[.open the drawer., .push the cube.\]; pick one with task="):
        import_lerobot(tmp_path / "v3", tmp_path / "ours", progress=False)
    summary = import_lerobot(tmp_path / "v3", tmp_path / "ours", task="push_the_cube", progress=False)
    ds = EpisodeDataset(tmp_path / "ours")
    assert summary.imported == 2 and ds.lengths == [5, 8] and ds.cameras == ["wrist"] and ds.meta["fps"] == 30
    assert ds.meta["task"] == "push_the_cube" and ds.meta["robot"] == "so100"
    for pos, e in enumerate((0, 1)):
        frames, state, action = truth[e]
        ep = ds.episode(pos)
        assert torch.equal(ep[K.STATE], torch.from_numpy(state[:-1]))
        assert torch.equal(ep["next", "observation", "state"], torch.from_numpy(state[1:]))
        assert torch.equal(ep[K.ACTION], torch.from_numpy(action[:-1]))  # the last frame's action has no next
        want = torch.from_numpy(frames).permute(0, 3, 1, 2)
        assert psnr(ds.images(pos, "wrist"), want) > 30
    again = import_lerobot(tmp_path / "v3", tmp_path / "ours", task="push the cube", progress=False)
    assert (again.imported, again.already) == (0, 2)


@pytest.mark.parametrize("episode, stated", [(1, False), (2, True)])
def test_a_video_shorter_than_its_episode_rejects_that_episode(tmp_path, caplog, episode, stated):
    write_v3(tmp_path / "v3", cut=(episode, 3), stated=stated, tasks=("push",) * 3)
    with caplog.at_level(logging.WARNING, logger="mvp_tr.data.lerobot"):
        summary = import_lerobot(tmp_path / "v3", tmp_path / "ours", progress=False)
    assert summary.imported == 2 and [w for w, _ in summary.rejected] == [f"episode {episode}"]
    assert "shorter than its episode" in summary.rejected[0][1]
    assert any("file-000.mp4" in r.message and f"episode {episode}" in r.message for r in caplog.records)


def test_a_truncated_video_rejects_its_episodes_only(tmp_path, caplog):
    src = ours(tmp_path / "ours", cameras=("wrist",))
    lr = export_lerobot(src.root, tmp_path / "lerobot", video_files_size_in_mb=1e-6, progress=False)
    files = sorted((lr / "videos/observation.images.wrist/chunk-000").glob("*.mp4"))
    assert len(files) == 3                                      # one file per episode past the tiny size limit
    files[1].write_bytes(files[1].read_bytes()[: files[1].stat().st_size // 2])   # the moov atom is lost
    with caplog.at_level(logging.WARNING, logger="mvp_tr.data.lerobot"):
        summary = import_lerobot(lr, tmp_path / "back", progress=False)
    assert summary.imported == 2 and summary.rejected[0][0] == "episode 1" and "file-001.mp4" in summary.rejected[0][1]
    (warning,) = [r.message for r in caplog.records]            # the reason once, counted, at the end
    assert "rejected 1 of 3 episodes: 1 × " in warning and "file-001.mp4 cannot be decoded" in warning
    assert warning.endswith("(episode 1)") and warning.count("file-001.mp4") == 1


@pytest.mark.parametrize("edit, message", [
    (lambda i: i.update(codebase_version="v2.1", total_chunks=1,
                        data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"),
     "codebase_version 'v2.1'; this reader handles LeRobot v3.0"),
    (lambda i: i["features"].pop("action"), r"features lack \['action'\]"),
    (lambda i: i["features"].pop("frame_index"), r"features lack \['frame_index'\]"),
])
def test_another_schema_is_one_error_naming_what_differs(tmp_path, edit, message):
    write_v3(tmp_path / "v3", lengths=(3,), tasks=("push",))
    edit_info(tmp_path / "v3", edit)
    with pytest.raises(UserError, match=message):
        import_lerobot(tmp_path / "v3", tmp_path / "ours", progress=False)
    assert not (tmp_path / "ours").exists()


# ----------------------------------------------------------------------------- a source unlike its metadata
DATA, VIDEO = "data/chunk-000/file-000.parquet", "videos/observation.images.front/chunk-000/file-000.mp4"


def edit_info(root: Path, edit) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    edit(info)
    (root / "meta/info.json").write_text(json.dumps(info))


def edit_state(root: Path, edit) -> None:
    """Rewrite the observation.state column of the data file: ``edit`` maps its rows (lists) to a pyarrow array."""
    table = pq.read_table(root / DATA)
    rows = table.column("observation.state").to_pylist()
    pq.write_table(table.set_column(table.schema.get_field_index("observation.state"), "observation.state",
                                    edit(rows)), root / DATA)


def damage(root: Path, kind: str) -> None:
    """Break a dataset from :func:`write_v3` (3 episodes of one task, state of 6, one data file, one mp4) as named."""
    if kind == "state_shape":                                  # the data holds 6 values a frame
        edit_info(root, lambda i: i["features"]["observation.state"].update(shape=[7]))
    elif kind == "state_dtype":
        edit_info(root, lambda i: i["features"]["observation.state"].update(dtype="float64"))
    elif kind == "extra_feature":
        edit_info(root, lambda i: i["features"].update({"observation.velocity": i["features"]["action"]}))
    elif kind in ("no_video", "no_data"):
        (root / (VIDEO if kind == "no_video" else DATA)).unlink()
    elif kind == "empty_video":
        (root / VIDEO).write_bytes(b"")
    elif kind in ("cut_video", "cut_data"):
        path = root / (VIDEO if kind == "cut_video" else DATA)
        path.write_bytes(path.read_bytes()[:200])                # past the file header; no frame survives
    elif kind == "ragged_state":                               # a variable-length list, one frame short of a value
        edit_state(root, lambda rows: pa.array([rows[0][:-1], *rows[1:]], pa.list_(pa.float32())))
    elif kind == "nan_state":                                   # readable; our writer refuses every episode
        edit_state(root, lambda rows: pa.array([[float("nan")] * 6] * len(rows), pa.list_(pa.float32(), 6)))
    else:
        raise AssertionError(kind)


@pytest.mark.parametrize("kind, message", [
    ("state_shape", "file-000.parquet: observation.state has 6 values per frame, meta/info.json says 7 (shape [7])"),
    ("state_dtype", "file-000.parquet: observation.state holds float values, meta/info.json says float64"),
    ("extra_feature", "file-000.parquet has no column 'observation.velocity', which meta/info.json lists"),
    ("no_video", "file-000.mp4 is missing (meta/episodes lists it for episode 0, episode 1, episode 2)"),
    ("empty_video", "file-000.mp4 is empty (meta/episodes lists it"),
    ("no_data", "file-000.parquet is missing (meta/episodes lists it for episode 0, episode 1, episode 2)"),
    ("cut_data", "file-000.parquet is not a readable parquet file"),
    ("ragged_state", "file-000.parquet: observation.state has 5..6 values per frame, meta/info.json says 6"),
])
def test_a_source_unlike_its_metadata_is_one_error_before_anything_is_written(tmp_path, kind, message):
    write_v3(tmp_path / "v3", tasks=("push",) * 3)
    damage(tmp_path / "v3", kind)
    with pytest.raises(UserError) as info:
        import_lerobot(tmp_path / "v3", tmp_path / "ours", progress=False)
    assert message in str(info.value) and str(tmp_path / "v3") in str(info.value)
    assert not (tmp_path / "ours").exists()


def test_a_variable_length_state_of_the_stated_width_imports(tmp_path):
    truth = write_v3(tmp_path / "v3", tasks=("push",) * 3)
    edit_state(tmp_path / "v3", lambda rows: pa.array(rows, pa.list_(pa.float32())))
    assert import_lerobot(tmp_path / "v3", tmp_path / "ours", progress=False).imported == 3
    assert torch.equal(EpisodeDataset(tmp_path / "ours").episode(2)[K.STATE], torch.from_numpy(truth[2][1][:-1]))


@pytest.mark.parametrize("kind, reason", [
    ("cut_video", "file-000.mp4 holds no video stream (a file cut inside its header)"),
    ("nan_state", "NaN/inf in 'observation/state' at step"),   # refused by our writer: the folder it made goes too
])
def test_an_import_that_rejects_every_episode_is_one_error_counting_them_and_leaves_no_folder(tmp_path, kind, reason):
    write_v3(tmp_path / "v3", tasks=("push",) * 3)
    damage(tmp_path / "v3", kind)
    with pytest.raises(UserError) as info:
        import_lerobot(tmp_path / "v3", tmp_path / "ours", progress=False)
    message = str(info.value)
    assert message.startswith(f"imported nothing from {tmp_path / 'v3'}: rejected 3 of 3 episodes: 3 × ")
    assert reason in message and message.count(reason) == 1 and message.endswith("(episode 0, episode 1, episode 2)")
    assert not (tmp_path / "ours").exists()


def test_export_refuses_a_folder_in_use_and_writes_nothing_on_failure(tmp_path, monkeypatch):
    src = ours(tmp_path / "ours", lengths=(3, 3), cameras=("wrist",))
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("")
    with pytest.raises(UserError, match="exists and is not empty"):
        export_lerobot(src.root, tmp_path / "busy", progress=False)
    import mvp_tr.data.lerobot as lerobot

    monkeypatch.setattr(lerobot, "_write_meta", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("disk full")))
    with pytest.raises(RuntimeError, match="disk full"):
        export_lerobot(src.root, tmp_path / "lr", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy", "ours"]   # no partial dataset left behind


def test_a_sparse_reward_on_the_last_frame_stays_with_the_last_transition(tmp_path):
    write_v3(tmp_path / "v3", lengths=(6, 9), tasks=("push the cube", "push the cube"), reward=True)
    import_lerobot(tmp_path / "v3", tmp_path / "ours", progress=False)
    ds = EpisodeDataset(tmp_path / "ours")
    for pos in range(len(ds)):
        r = ds.episode(pos)["next", "reward"].reshape(-1)
        assert float(r.sum()) == 1.0 and float(r[-1]) == 1.0  # the episode's return is kept
