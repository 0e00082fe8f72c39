"""recipes.convert: RLDS -> ours -> LeRobot v3 -> ours from the command line; bad input is one line, nothing written."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir

from mvp_tr.core import keys as K
from mvp_tr.data import EpisodeDataset
from tests import ROOT as REPO
from tests.mvp_tr.data.test_rlds import DATASET, episode, write_rlds

CONF = str(REPO / "recipes" / "conf")
pytest.importorskip("av")


def cfg(*overrides):
    with initialize_config_dir(version_base=None, config_dir=CONF):
        return compose("convert", overrides=["progress=false", *overrides])


def test_rlds_to_ours_to_lerobot_and_back(tmp_path):
    src = write_rlds(tmp_path / DATASET / "0.1.0", [[episode(6, seed=0), episode(5, seed=1)],
                                                   [episode(4, seed=2, instruction="Close the fridge")]])
    out = tmp_path / "mvp"
    cmd = [sys.executable, "-m", "recipes.convert", "from=rlds", f"src={src}", f"out={out}", "image_size=32",
           "progress=false", f"hydra.run.dir={tmp_path / 'run'}"]
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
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
