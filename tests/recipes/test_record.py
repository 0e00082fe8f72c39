"""recipes.record: a dry-run session end to end (fake xArm, fake camera, a scripted operator on the
device's own protocol), review sheets, replay, deletion, one-line errors, and a recorder SIGKILLed
mid-episode."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch
from hydra import compose, initialize_config_dir

from mvp_tr.core import keys as K
from mvp_tr.data import EpisodeDataset
from mvp_tr.deploy.record import TIMESTAMP, sheet_path
from tests import ROOT as REPO, sigkill_when

CONF = str(REPO / "recipes" / "conf")
DRY = ["robot=xarm7", "task=reach_block", "dry_run=true", "image_size=32", "progress=false", "+env.camera_warmup_s=0"]


def cfg(*overrides):
    with initialize_config_dir(version_base=None, config_dir=CONF):
        return compose("record", overrides=list(overrides))


def test_dry_run_records_reviews_replays_and_deletes(tmp_path, capsys):
    from PIL import Image

    from recipes.record import main

    out = tmp_path / "demos"
    # force_fps: this shared 2-core machine may miss 5 Hz; the rate check has its own test (tests/mvp_tr/deploy/test_record.py)
    main.__wrapped__(cfg(*DRY, "device=vive", "episodes=2", "dry_run_steps=5", f"out={out}", "force_fps=true"))
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1] == str(out) and lines[-2].startswith("2 episodes, 10 frames")
    ds = EpisodeDataset(out)
    assert len(ds) == 2 and ds.lengths == [5, 5] and ds.meta["task"] == "reach_block" and ds.meta["robot"] == "xarm7"
    assert ds.meta["fps"] == 5 and set(ds.meta["episode_fps"]) == {"0", "1"} and ds.meta["fps_measured"] > 0
    for i in range(2):
        ep = ds.episode(i)
        assert ep[K.image_key("wrist")].shape[1:] == (32, 32, 3) and ep[K.ACTION].shape[-1] == 8
        assert (ep[K.ACTION].abs() <= torch.tensor([0.1] * 7 + [0.25]) + 1e-6).all()
        assert ep[K.ACTION][1:, :7].abs().max() > 0.005                # the operator's 1 cm per step moved the arm
        assert (torch.diff(ep[TIMESTAMP]) > 0).all()
        with Image.open(sheet_path(out, i)) as img:
            img.verify()
        with Image.open(sheet_path(out, i)) as img:
            assert img.format == "PNG" and img.width > 500
    main.__wrapped__(cfg(*DRY, "device=vive", "mode=replay", "episode=1", f"out={out}"))
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-2].startswith("replayed episode 1: 5 steps") and lines[-1] == str(out)
    found = re.search(r"start ([\d.]+) rad off, largest joint error ([\d.]+) rad", lines[-2])
    start, largest = map(float, found.groups())
    assert start < 0.01 and largest < 0.05                             # the fake arm retraces the demo
    main.__wrapped__(cfg(*DRY, "device=vive", "mode=delete", "episode=0", f"out={out}"))
    assert EpisodeDataset(out).episode_ids == [1] and (out / "deleted").is_dir()


@pytest.mark.parametrize("overrides, message", [
    (["robot=ur5"], "robot='ur5' is unknown"),
    (["device=glove"], "unknown device 'glove'"),
    (["device=hand"], "device=hand cannot drive robot=xarm7"),
    (["robot=allegro", "device=keyboard"], "device=keyboard cannot drive robot=allegro"),
    (["mode=review"], "mode='review' is unknown"),
    (["mode=replay"], "mode=replay needs episode=<index>"),
    (["episodes=0"], "episodes must be a positive number"),
])
def test_bad_input_is_one_error_line(tmp_path, capsys, overrides, message):
    from recipes.record import main

    with pytest.raises(SystemExit) as exit_info:
        main.__wrapped__(cfg(*DRY, "device=keyboard", f"out={tmp_path / 'x'}", *overrides))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err, err
    assert not (tmp_path / "x" / "meta.json").exists()


@pytest.mark.slow  # a fresh interpreter: ~10 s idle, ~35 s on a loaded 2-core machine
def test_command_line_refuses_the_hand_on_the_xarm(tmp_path):
    cmd = [sys.executable, "-m", "recipes.record", "robot=xarm7", "device=hand", "dry_run=true", f"out={tmp_path}",
           f"hydra.run.dir={tmp_path / 'run'}"]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr[-2000:]
    assert res.stderr.strip().splitlines()[-1] == ("error: device=hand cannot drive robot=xarm7; it takes "
                                                   "['vive', 'keyboard', 'spacemouse', 'kinesthetic']")


RECORDER = """
import runpy, sys
sys.argv = ["recipes.record", *sys.argv[1:]]
runpy.run_module("recipes.record", run_name="__main__")
"""


def test_sigkill_mid_episode_leaves_only_complete_episodes(tmp_path):
    out = tmp_path / "demos"
    args = [*DRY, "device=keyboard", "episodes=3", "dry_run_steps=8", f"out={out}", "force_fps=true",
            f"hydra.run.dir={tmp_path / 'run'}"]
    seen = {}

    def third_episode_underway() -> bool:                             # episode 1's sheet is the last thing written
        if not sheet_path(out, 1).exists():
            return False
        seen.setdefault("at", time.monotonic())
        return time.monotonic() - seen["at"] > 1.6                     # past the >= 1 s ramp home, < 4 of 8 steps

    sigkill_when(RECORDER, *args, ready=third_episode_underway, what="the third episode", timeout=120)
    ds = EpisodeDataset(out)
    assert ds.episode_ids == [0, 1] and ds.lengths == [8, 8]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["num_episodes"] == 2 and meta["num_frames"] == 16 and set(meta["episode_fps"]) == {"0", "1"}
    from recipes.record import run                                    # resume: numbering goes on at 2
    run(cfg(*DRY, "device=keyboard", "episodes=1", "dry_run_steps=2", f"out={out}", "force_fps=true"))
    assert EpisodeDataset(out).episode_ids == [0, 1, 2]
    assert not any(p.name.startswith(".partial-") for p in out.iterdir())
