"""mvp_tr.data.rlds: the Real-MVP Open-X release (synthetic shards in its exact TFDS schema) into our datasets."""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from mvp_tr.core import keys as K
from mvp_tr.core.errors import UserError
from mvp_tr.data import EpisodeDataset
from mvp_tr.data.formats import SOURCE_EPISODE
from mvp_tr.data.rlds import DATASET, SOURCE, gripper_steps, import_rlds

tfrecord = pytest.importorskip("tfrecord", reason="tfrecord is the [data] extra: pip install -e '.[data]' -c constraints.txt")
Image = pytest.importorskip("PIL.Image")


# ----------------------------------------------------------------------------- the TFDS release, synthetic
def _tensor(dtype, *dims, cls="tensor_feature.Tensor"):
    return {"pythonClassName": f"tensorflow_datasets.core.features.{cls}",
            "tensor": {"shape": {"dimensions": [str(d) for d in dims]} if dims else {}, "dtype": dtype,
                       "encoding": "none"}}


def _dict(features):
    return {"pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
            "featuresDict": {"features": features}}


def features_json(**override) -> dict:
    """features.json as TFDS writes it for berkeley_mvp_converted_externally_to_rlds 0.1.0."""
    text = {"pythonClassName": "tensorflow_datasets.core.features.text_feature.Text", "text": {}}
    scalar = lambda dtype: _tensor(dtype, cls="scalar.Scalar")  # noqa: E731
    observation = {
        "gripper": scalar("bool"),
        "hand_image": {"pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
                       "image": {"shape": {"dimensions": ["480", "640", "3"]}, "dtype": "uint8",
                                 "encodingFormat": "jpeg"}},
        "joint_pos": _tensor("float32", 7), "pose": _tensor("float32", 7)}
    steps = {"action": _tensor("float32", 8), "discount": scalar("float32"), "is_first": scalar("bool"),
             "is_last": scalar("bool"), "is_terminal": scalar("bool"), "language_embedding": _tensor("float32", 512),
             "language_instruction": text, "observation": _dict(observation), "reward": scalar("float32")}
    for key, value in override.items():
        (observation if key in observation else steps)[key] = value
    return _dict({"episode_metadata": _dict({"file_path": text}),
                  "steps": {"pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
                            "sequence": {"feature": _dict(steps), "length": "-1"}}})


def frame(t: int) -> np.ndarray:
    """A 480x640 frame: blue outside MVP's crop (rows 32.., columns 96..543), red inside, a step-dependent bar."""
    img = np.zeros((480, 640, 3), np.uint8)
    img[..., 2] = 255
    img[32:, 96:544] = (230, 20, 20)
    img[200:260, 150 + 10 * t:210 + 10 * t] = (20, 230, 20)
    return img


def jpeg(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=92)
    return buf.getvalue()


def episode(n: int = 6, *, close_at: int = 2, instruction: str = "Pick up the yellow cube.", seed: int = 0) -> dict:
    """One episode's steps: joints walk, the gripper command closes at close_at and the state follows a step later."""
    rng = np.random.default_rng(seed)
    q = np.cumsum(rng.normal(0, 0.02, (n, 7)), 0).astype(np.float32)            # [n,7]
    cmd = (np.arange(n) >= close_at).astype(np.float32)                          # [n]
    action = np.zeros((n, 8), np.float32)
    action[:-1, :7] = q[1:] - q[:-1]
    action[:, 7] = cmd
    reward = np.zeros(n, np.float32)
    reward[-1] = 1.0
    return {"jpegs": [jpeg(frame(t)) for t in range(n)], "joint_pos": q,
            "gripper": (np.arange(n) > close_at).astype(int), "action": action, "reward": reward,
            "instruction": instruction}


def record(ep: dict) -> dict:
    n = len(ep["jpegs"])
    flag = lambda i: [int(t == i) for t in range(n)]  # noqa: E731
    return {"steps/observation/hand_image": (ep["jpegs"], "byte"),
            "steps/observation/joint_pos": (ep["joint_pos"].reshape(-1).tolist(), "float"),
            "steps/observation/gripper": (list(map(int, ep["gripper"])), "int"),
            "steps/observation/pose": ([0.0] * 7 * n, "float"),
            "steps/action": (ep["action"].reshape(-1).tolist(), "float"),
            "steps/is_first": (flag(0), "int"), "steps/is_last": (flag(n - 1), "int"),
            "steps/is_terminal": (flag(n - 1), "int"), "steps/reward": (ep["reward"].tolist(), "float"),
            "steps/discount": ([1.0] * n, "float"), "steps/language_embedding": ([0.0] * 512 * n, "float"),
            "steps/language_instruction": ([ep["instruction"].encode()] * n, "byte"),
            "episode_metadata/file_path": (b"/data/demo.pkl", "byte")}


def write_rlds(root: Path, shards: list[list], *, name: str = DATASET, features: dict | None = None) -> Path:
    """A TFDS release folder: dataset_info.json, features.json and one shard per list of episodes
    (an episode is a dict from :func:`episode`, or a ready record dict)."""
    root.mkdir(parents=True)
    for i, eps in enumerate(shards):
        w = tfrecord.TFRecordWriter(str(root / f"{name}-train.tfrecord-{i:05d}-of-{len(shards):05d}"))
        for ep in eps:
            w.write(ep if "steps/action" in ep else record(ep))
        w.close()
    info = {"name": name, "version": "0.1.0", "fileFormat": "tfrecord", "moduleName": "rtx",
            "splits": [{"name": "train", "numBytes": "0", "shardLengths": [str(len(s)) for s in shards],
                        "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"}]}
    (root / "dataset_info.json").write_text(json.dumps(info))
    (root / "features.json").write_text(json.dumps(features or features_json()))
    return root


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rlds") / DATASET / "0.1.0"
    return write_rlds(root, [[episode(8, seed=0), episode(5, close_at=1, instruction="close the fridge", seed=1)],
                             [episode(9, close_at=3, seed=2)]])


# ----------------------------------------------------------------------------- tests
def test_import_maps_every_key_and_the_gripper_convention(release, tmp_path):
    summary = import_rlds(release, tmp_path / "out", image_size=64, progress=False)
    assert summary.imported == 3 and not summary.rejected and summary.already == 0
    assert set(summary.datasets) == {"pick_up_the_yellow_cube", "close_the_fridge"}
    ds = EpisodeDataset(summary.datasets["pick_up_the_yellow_cube"])
    assert len(ds) == 2 and ds.meta["task"] == "pick_up_the_yellow_cube" and ds.meta["fps"] == 5
    assert ds.meta["robot"] == "xarm7" and ds.meta["cameras"] == ["wrist"] and ds.meta["source"] == SOURCE
    assert ds.meta["instruction"] == "Pick up the yellow cube." and ds.meta["image_size"] == 64
    for pos, src in ((0, episode(8, seed=0)), (1, episode(9, close_at=3, seed=2))):
        ep, n = ds.episode(pos), len(src["jpegs"])
        assert ep.batch_size == (n - 1,)                     # the final RLDS step is the last next observation
        q, g = torch.from_numpy(src["joint_pos"]), torch.tensor(src["gripper"], dtype=torch.float32)
        assert torch.equal(ep[K.STATE], torch.cat([q[:-1], g[:-1, None]], 1))   # gripper: 1 closed, as stored
        assert torch.equal(ep["next", "observation", "state"], torch.cat([q[1:], g[1:, None]], 1))
        assert torch.equal(ep[K.ACTION][:, :7], torch.from_numpy(src["action"][:-1, :7]))
        close_at = int(np.argmax(src["action"][:, 7]))
        steps = ep[K.ACTION][:, 7].tolist()                 # the envs' capped target changes towards the command
        assert steps == [0.0] * close_at + [0.25] * 4 + [0.0] * (n - 5 - close_at)
        assert ep[K.NEXT_DONE].squeeze(-1).tolist() == [False] * (n - 2) + [True]
        assert ep[K.NEXT_SUCCESS].squeeze(-1).tolist() == [False] * (n - 2) + [True]
        assert ep["next", "terminated"][-1].item() and not ep["next", "truncated"].any()
        assert float(ep["next", "reward"].sum()) == 1.0 and (ep[SOURCE_EPISODE] == 2 * pos).all()
        assert ep[K.image_key("wrist")].shape[1:] == (64, 64, 3)
        img = ep[K.image_key("wrist")].permute(0, 3, 1, 2).float()   # [T,3,64,64]: only MVP's crop region (red) is kept
        assert img[:, 0, :4].mean() > 200 and img[:, 2, :4].mean() < 40 and img[:, 2, :, :4].mean() < 40


def test_absolute_gripper_keeps_the_command(release, tmp_path):
    summary = import_rlds(release, tmp_path / "out", image_size=32, gripper_action="absolute",
                          tasks=["close_the_fridge"], progress=False)
    ep = EpisodeDataset(summary.datasets["close_the_fridge"]).episode(0)
    assert list(summary.datasets) == ["close_the_fridge"] and summary.imported == 1
    assert ep[K.ACTION][:, 7].tolist() == episode(5, close_at=1)["action"][:-1, 7].tolist()


def test_delta_gripper_replayed_through_the_safety_layer_reaches_the_command():
    from tasks.safety import SafetyLayer

    layer = SafetyLayer()                                   # the envs' caps: 0.1 rad, gripper 0.25 per step
    command = np.array([0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0], np.float32)
    target = np.zeros(8)
    for t, a in enumerate(gripper_steps(command, 0.0, layer.gripper_max_delta)):
        target, _ = layer.apply(np.append(np.zeros(7), a), target)
        if t in (5, 7, 12):
            assert target[7] == pytest.approx(command[t])


def _corrupt(ep: dict, kind: str) -> dict:
    rec = record(ep)
    if kind == "jpeg":
        rec["steps/observation/hand_image"][0][2] = rec["steps/observation/hand_image"][0][2][:2000]
    elif kind == "length":
        rec["steps/action"] = (rec["steps/action"][0][:-8], "float")
    elif kind == "nan":
        rec["steps/observation/joint_pos"][0][9] = float("nan")
    elif kind == "gripper":
        rec["steps/action"][0][7] = -1.0                    # a -1/+1 convention would land here
    elif kind == "missing":
        del rec["steps/observation/joint_pos"]              # a valid record of another schema
    return rec


def test_bad_episodes_are_rejected_with_file_and_reason_and_the_rest_imports(tmp_path, caplog):
    bad = ["jpeg", "length", "nan", "gripper", "missing"]
    root = write_rlds(tmp_path / "src", [[episode(4, seed=0)] + [_corrupt(episode(4, seed=i), k) for i, k in
                                                                  enumerate(bad)] + [episode(4, seed=9)]])
    shard = next(root.glob("*tfrecord-00000-of-00001"))
    data = bytearray(shard.read_bytes())
    data[-40] ^= 0xFF                                       # a bit flip inside the last record's payload
    shard.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="mvp_tr.data.rlds"):
        summary = import_rlds(root, tmp_path / "out", image_size=32, progress=False)
    assert summary.imported == 1 and len(summary.rejected) == 6
    reasons = dict(summary.rejected)
    assert "not a decodable image" in reasons[f"{shard.name} record 1 (episode 1)"]
    assert "length mismatch: steps/action" in reasons[f"{shard.name} record 2 (episode 2)"]
    assert "NaN/inf in 'observation/state'" in reasons[f"{shard.name} record 3 (episode 3)"]
    assert "outside [0, 1]" in reasons[f"{shard.name} record 4 (episode 4)"]
    assert "unreadable record (KeyError" in reasons[f"{shard.name} record 5 (episode 5)"]
    assert reasons[f"{shard.name} record 6 (episode 6)"] == "data CRC mismatch"
    (warning,) = [r.message for r in caplog.records]            # one line at the end: each reason once, counted
    assert warning.startswith(f"{root}: rejected 6 of 7 episodes: 1 × ")
    assert all(warning.count(why) == 1 for why in reasons.values()) and warning.count(shard.name) == 6


def test_a_truncated_shard_keeps_its_complete_records(tmp_path, caplog):
    root = write_rlds(tmp_path / "src", [[episode(4, seed=0), episode(4, seed=1)], [episode(4, seed=2)]])
    shard = next(root.glob("*00000-of-00002"))
    shard.write_bytes(shard.read_bytes()[:-300])
    with caplog.at_level(logging.WARNING, logger="mvp_tr.data.rlds"):
        summary = import_rlds(root, tmp_path / "out", image_size=32, progress=False)
    assert summary.imported == 2 and [w for w, _ in summary.rejected] == [f"{shard.name} record 1 (episode 1)"]
    assert "truncated" in summary.rejected[0][1] and any("truncated" in r.message for r in caplog.records)


def record_offsets(shard: Path) -> list[int]:
    """Where each record of a shard starts (its 8-byte length, 4-byte length CRC, payload, 4-byte payload CRC)."""
    data, out, at = shard.read_bytes(), [], 0
    while at < len(data):
        out.append(at)
        at += 16 + int.from_bytes(data[at:at + 8], "little")
    return out


@pytest.mark.parametrize("flip", [8, 5])    # a byte of the length CRC; the length's high byte (it would claim ~1 PB)
def test_broken_framing_mid_shard_counts_every_record_it_drops(tmp_path, caplog, flip):
    root = write_rlds(tmp_path / "src", [[episode(4, seed=i) for i in range(5)], [episode(4, seed=5)]])
    shard = next(root.glob("*00000-of-00002"))
    data, at = bytearray(shard.read_bytes()), record_offsets(shard)[2]
    data[at + flip] ^= 0xFF
    shard.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="mvp_tr.data.rlds"):
        summary = import_rlds(root, tmp_path / "out", image_size=32, progress=False)
    why = f"the rest of {shard.name} is unreadable (length CRC mismatch at byte {at}, {len(data) - at} bytes unread)"
    assert summary.imported == 3 and summary.rejected == [(f"{shard.name} record {i} (episode {i})", why)
                                                          for i in (2, 3, 4)]
    (warning,) = [r.message for r in caplog.records]
    assert f"rejected 3 of 6 episodes: 3 × {why} ({shard.name} record 2" in warning and warning.count(why) == 1


@pytest.mark.parametrize("stated, cut, imported, why", [
    (3, False, 2, "{shard} ends after 2 records; dataset_info.json lists 3"),
    (1, False, 1, "a record past the 1 that dataset_info.json lists for {shard}"),
    (1, True, 1, "the rest of {shard} is unreadable (truncated: the record claims"),
])
def test_a_shard_that_disagrees_with_its_metadata_counts_the_difference(tmp_path, stated, cut, imported, why):
    root = write_rlds(tmp_path / "src", [[episode(4, seed=0), episode(4, seed=1)]])
    shard = next(root.glob("*.tfrecord-*"))
    info = json.loads((root / "dataset_info.json").read_text())
    info["splits"][0]["shardLengths"] = [str(stated)]
    (root / "dataset_info.json").write_text(json.dumps(info))
    if cut:                                                # past the metadata's count: how many were lost is unknown
        shard.write_bytes(shard.read_bytes()[:-300])
    summary = import_rlds(root, tmp_path / "out", image_size=32, progress=False)
    assert summary.imported == imported and [w for w, _ in summary.rejected] == [
        f"{shard.name} record {imported} (episode {imported})"]                  # the one record lost or extra
    assert summary.rejected[0][1].startswith(why.format(shard=shard.name))
    assert cut == summary.rejected[0][1].endswith("how many records it held is unknown")


@pytest.mark.parametrize("tasks, message", [
    (None, r"imported nothing from .*: rejected 2 of 2 episodes: 2 × NaN/inf in 'observation/state' at step"),
    (["open_the_door"], r"none of its episodes has the tasks \['open_the_door'\] \(it holds \['pick_up_the_yellow"),
])
def test_an_import_that_leaves_its_output_empty_is_an_error_and_no_folder(tmp_path, tasks, message):
    eps = [_corrupt(episode(4, seed=i), "nan") for i in range(2)] if tasks is None else [episode(4)]
    root = write_rlds(tmp_path / "src", [eps])             # NaN: readable records that our writer refuses
    with pytest.raises(UserError, match=message):
        import_rlds(root, tmp_path / "out", image_size=32, tasks=tasks, progress=False)
    assert not (tmp_path / "out").exists()                 # the writer's task folder is removed with it


def test_an_interrupted_import_continues_where_it_stopped(release, tmp_path, monkeypatch):
    from mvp_tr.data.writer import EpisodeWriter

    out, add = tmp_path / "out", EpisodeWriter.add
    assert import_rlds(release, out, image_size=32, episodes=1, progress=False).imported == 1

    def killed(self, td):
        raise KeyboardInterrupt                             # the process dies while writing the next episode

    monkeypatch.setattr(EpisodeWriter, "add", killed)
    with pytest.raises(KeyboardInterrupt):
        import_rlds(release, out, image_size=32, progress=False)
    monkeypatch.setattr(EpisodeWriter, "add", add)
    again = import_rlds(release, out, image_size=32, progress=False)
    assert (again.imported, again.already) == (2, 1)
    sources = sorted(int(EpisodeDataset(p).episode(i)[SOURCE_EPISODE][0]) for p in again.datasets.values()
                     for i in range(len(EpisodeDataset(p))))
    assert sources == [0, 1, 2] and not list(out.rglob(".partial-*"))
    assert import_rlds(release, out, image_size=32, progress=False).imported == 0
    assert import_rlds(release, out, image_size=32, episodes=2, progress=False).imported == 0
    with pytest.raises(UserError, match="image_size=32, not 48"):   # another setting is refused, not mixed in
        import_rlds(release, out, image_size=48, progress=False)


@pytest.mark.parametrize("change, message", [
    ("no_features", "features.json is missing"),
    ("other_name", "holds the TFDS dataset 'berkeley_rpt_converted_externally_to_rlds'"),
    ("other_features", "steps/observation/hand_image: expected"),
    ("no_shards", r"-train.tfrecord-00000-of-00001 is missing \(dataset_info.json lists it as train shard 1 of 1,"),
    ("empty_shard", r"-train.tfrecord-00001-of-00002 is empty \(dataset_info.json lists it as train shard 2 of 2,"),
])
def test_a_folder_that_is_not_this_dataset_is_one_error_before_writing(tmp_path, change, message):
    src = tmp_path / "src"
    if change == "other_name":
        write_rlds(src, [[episode(3)]], name="berkeley_rpt_converted_externally_to_rlds")
    elif change == "empty_shard":
        write_rlds(src, [[episode(3)], [episode(3)]])
        next(src.glob("*.tfrecord-00001-*")).write_bytes(b"")
    else:
        wrong = {"hand_image": {"image": {"shape": {"dimensions": ["256", "256", "3"]}, "dtype": "uint8"}}}
        write_rlds(src, [[episode(3)]], features=features_json(**wrong) if change == "other_features" else None)
    if change == "no_features":
        (src / "features.json").unlink()
    if change == "no_shards":
        next(src.glob("*.tfrecord-*")).unlink()
    with pytest.raises(UserError, match=message):
        import_rlds(src, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
