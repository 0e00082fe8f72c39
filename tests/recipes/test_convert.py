"""recipes.convert: RLDS -> ours -> LeRobot v3 -> ours from the command line; bad input is one line, nothing written;
a broken source fails loudly (one error line, exit 2, no folder) or is counted per reason."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir

from mvp_tr.core import keys as K
from mvp_tr.data import EpisodeDataset
from tests import ROOT as REPO
from tests.mvp_tr.data.test_lerobot import damage, write_v3
from mvp_tr.data.rlds import DATASET
from tests.mvp_tr.data.test_rlds import episode, record_offsets, write_rlds

CONF = str(REPO / "recipes" / "conf")
pytest.importorskip("av", reason="PyAV is the [data] extra: pip install -e '.[data]' -c constraints.txt")


def cfg(*overrides):
    with initialize_config_dir(version_base=None, config_dir=CONF):
        return compose("convert", overrides=["progress=false", *overrides])


def convert(tmp_path, *overrides) -> subprocess.CompletedProcess:
    """``python -m recipes.convert <overrides>``, its Hydra run dir under tmp_path/run."""
    cmd = [sys.executable, "-m", "recipes.convert", *overrides, "progress=false", f"hydra.run.dir={tmp_path / 'run'}"]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)


def one_error_line(done: subprocess.CompletedProcess) -> str:
    """The one ``error:`` line of a run that failed as a user's mistake: exit 2, no traceback."""
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert done.returncode == 2 and len(errors) == 1, (done.returncode, done.stdout[-2000:], done.stderr[-2000:])
    assert "Traceback" not in done.stdout + done.stderr
    return errors[0]


def test_rlds_to_ours_to_lerobot_and_back(tmp_path):
    src = write_rlds(tmp_path / DATASET / "0.1.0", [[episode(6, seed=0), episode(5, seed=1)],
                                                   [episode(4, seed=2, instruction="Close the fridge")]])
    out = tmp_path / "mvp"
    done = convert(tmp_path, "from=rlds", f"src={src}", f"out={out}", "image_size=32")
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    assert lines[-1] == str(out) and any("3 episodes imported" in line for line in lines)
    pick = EpisodeDataset(out / "pick_up_the_yellow_cube")
    assert len(pick) == 2 and len(EpisodeDataset(out / "close_the_fridge")) == 1 and pick.meta["image_size"] == 32

    from recipes.convert import run

    assert "0 episodes imported, 3 already there" in run(cfg("from=rlds", f"src={src}", f"out={out}",
                                                             "image_size=32"))[0]
    _, lerobot = run(cfg("to=lerobot", f"src={pick.root}", f"out={tmp_path / 'lr'}"))
    assert (lerobot / "meta/info.json").is_file() and (lerobot / "meta/episodes/chunk-000/file-000.parquet").is_file()
    report, back = run(cfg("from=lerobot", f"src={lerobot}", f"out={tmp_path / 'back'}"))
    again = EpisodeDataset(back)
    assert "2 episodes imported" in report and again.lengths == pick.lengths and again.meta["fps"] == 5
    for i in range(2):
        assert torch.equal(again.episode(i)[K.STATE], pick.episode(i)[K.STATE])
        assert torch.equal(again.episode(i)[K.ACTION], pick.episode(i)[K.ACTION])


@pytest.mark.parametrize("overrides, message", [
    ((), "pass exactly one of from=<rlds|lerobot>"),
    (("from=rlds", "to=lerobot"), "pass exactly one of"),
    (("from=hdf5",), "from='hdf5' is unknown"),
    (("to=rlds",), "to='rlds' is unknown"),
    (("from=rlds",), "pass src=<folder to read> and out=<folder to write>"),
    (("from=rlds", "src={tmp}/nowhere", "out={tmp}/out"), "is not a folder"),
    (("from=rlds", "src={tmp}/src", "out={tmp}/out"), "is not a TFDS/RLDS folder"),
    (("from=lerobot", "src={tmp}/src", "out={tmp}/out"), "is not a LeRobot dataset"),
    (("to=lerobot", "src={tmp}/src", "out={tmp}/out"), "holds no episode dataset"),
    (("from=rlds", "src={tmp}/src", "out={tmp}/out", "gripper_action=open"), "gripper_action='open' is unknown"),
])
def test_bad_input_is_one_error_line_and_exit_2_with_nothing_written(tmp_path, capsys, overrides, message):
    from recipes.convert import main

    (tmp_path / "src").mkdir()
    with pytest.raises(SystemExit) as exit_info:
        main.__wrapped__(cfg(*(o.format(tmp=tmp_path) for o in overrides)))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"] and not any((tmp_path / "src").iterdir())


@pytest.mark.parametrize("kind, message", [
    ("state_shape", "{src}/data/chunk-000/file-000.parquet: observation.state has 6 values per frame, "
                    "meta/info.json says 7"),
    ("no_video", "{src}/videos/observation.images.front/chunk-000/file-000.mp4 is missing (meta/episodes lists it"),
    ("cut_video", "imported nothing from {src}: rejected 3 of 3 episodes: 3 × {src}/videos/observation.images.front/"
                  "chunk-000/file-000.mp4 holds no video stream"),
    ("no_data", "{src}/data/chunk-000/file-000.parquet is missing (meta/episodes lists it"),
])
def test_a_broken_lerobot_source_is_one_error_line_exit_2_and_no_folder(tmp_path, kind, message):
    src, out = tmp_path / "v3", tmp_path / "ours"
    write_v3(src, tasks=("push",) * 3)
    damage(src, kind)
    error = one_error_line(convert(tmp_path, "from=lerobot", f"src={src}", f"out={out}"))
    assert error.startswith("error: " + message.format(src=src)) and error.count("file-000") == 1
    assert not out.exists() and not (tmp_path / "run").exists()


@pytest.mark.parametrize("broken", [1, 0])
def test_a_bad_length_crc_mid_shard_counts_every_record_it_drops(tmp_path, broken):
    src, out = write_rlds(tmp_path / DATASET / "0.1.0", [[episode(4, seed=i) for i in range(4)]]), tmp_path / "mvp"
    shard = next(src.glob("*.tfrecord-*"))
    data, at = bytearray(shard.read_bytes()), record_offsets(shard)[broken]
    data[at + 8] ^= 0xFF                                    # the length CRC of record `broken`
    shard.write_bytes(bytes(data))
    done = convert(tmp_path, "from=rlds", f"src={src}", f"out={out}", "image_size=32")
    lost = f"the rest of {shard.name} is unreadable (length CRC mismatch at byte {at}, {len(data) - at} bytes unread)"
    counted = f"rejected {4 - broken} of 4 episodes: {4 - broken} × {lost} ({shard.name} record {broken} (episode"
    if broken == 0:                                         # nothing read: exit 2 with the count, no folder
        error = one_error_line(done)
        assert error.startswith(f"error: imported nothing from {src}: {counted}") and error.count(lost) == 1
        assert not out.exists() and not (tmp_path / "run").exists()
        return
    assert done.returncode == 0 and "Traceback" not in done.stdout + done.stderr, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    (hit,) = [line for line in lines if shard.name in line]    # the reason once, with its count
    assert counted in hit and hit.count(lost) == 1 and "1 episodes imported, 0 already there, 3 rejected" in done.stdout
    assert lines[-1] == str(out) and out.is_dir()
