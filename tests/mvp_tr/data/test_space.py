"""A full disk is one error, never a signal: space is checked and reserved before every write (episodes,
feature cache, checkpoints), ENOSPC is ``no space left on <path> (about N MB needed)``, nothing partial
stays behind, and collecting refuses up front when the demos will not fit."""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap
from collections import namedtuple

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from mvp_tr.core.checkpoint import atomic_save, safe_load
from mvp_tr.core.errors import NoSpace, UserError
from mvp_tr.data import EpisodeDataset, EpisodeWriter, cached_features, collect_demos
from mvp_tr.data.writer import episode_bytes
from mvp_tr.testing import FakeEncoder, FakeReachEnv, fake_expert
from tests import ROOT as REPO

MESSAGE = r"no space left on {} \(about \d+ MB needed\)"


@pytest.fixture
def tiny_fs(tmp_path):
    """A real 2 MB tmpfs: writes past it fail with ENOSPC (and memory-mapped writes with SIGBUS)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    out = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True,
                         text=True) if shutil.which("mount") else None
    if out is None or out.returncode:
        why = "no mount command" if out is None else (out.stderr.strip() or f"exit {out.returncode}")
        pytest.skip(f"mounting a 2 MB tmpfs needs root with CAP_SYS_ADMIN ({why}): run as root to un-skip")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=True)


@contextlib.contextmanager
def full_disk(what: str):
    """Fake a full disk: the reservation fails with ENOSPC, or the free space reads as 1 kB."""
    def no_room(fd, offset, length):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    usage = namedtuple("usage", "total used free")
    with pytest.MonkeyPatch.context() as mp:
        if what == "reserve":
            mp.setattr(os, "posix_fallocate", no_room)
        else:
            mp.setattr(shutil, "disk_usage", lambda path: usage(1 << 30, (1 << 30) - 1000, 1000))
        yield


def leftovers(folder):
    return sorted(p.name for p in folder.rglob("*") if p.name.startswith((".partial-", ".tmp-")) or p.suffix == ".tmp")


def episode(env):
    return env.rollout(10, fake_expert(env), break_when_any_done=True)


def test_no_space_is_a_user_error_with_one_line():
    e = NoSpace("/data/demos", 15_000_001)
    assert isinstance(e, UserError) and isinstance(e, OSError) and e.errno == errno.ENOSPC
    assert str(e) == "no space left on /data/demos (about 16 MB needed)"


@pytest.mark.parametrize("what", ["reserve", "free"])
def test_writer_on_a_full_disk_raises_no_space_and_keeps_earlier_episodes(tmp_path, what):
    env, root = FakeReachEnv(image_size=32), tmp_path / "demos"
    first = episode(env)
    with EpisodeWriter(root) as w:
        w.add(first)
        with full_disk(what), pytest.raises(NoSpace, match=MESSAGE.format(re.escape(str(root)))):
            w.add(episode(env))
        assert leftovers(root) == [] and len(w) == 1
    ds = EpisodeDataset(root)
    assert len(ds) == 1 and torch.equal(ds.episode(0)["action"], first["action"])


def test_writer_on_a_full_tmpfs_is_no_space_not_sigbus(tiny_fs):
    # in a child, so that a bus error fails this test instead of killing pytest; the writer's
    # free-space check is switched off there to show the reservation alone turns ENOSPC into NoSpace
    script = textwrap.dedent("""
        import json, sys
        import mvp_tr.data.writer as writer
        from mvp_tr.core.errors import NoSpace
        from mvp_tr.testing import FakeReachEnv, fake_expert
        writer.require_space = lambda *args: None
        env = FakeReachEnv(image_size=64)
        with writer.EpisodeWriter(sys.argv[1]) as w:
            try:
                for _ in range(100):
                    w.add(env.rollout(10, fake_expert(env), break_when_any_done=True))
            except NoSpace as e:
                print(json.dumps({"error": str(e), "episodes": len(w)}))
    """)
    root = tiny_fs / "demos"
    out = subprocess.run([sys.executable, "-c", script, str(root)], cwd=REPO, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, f"exit {out.returncode} (-7: SIGBUS): {out.stderr[-2000:]}"
    result = json.loads(out.stdout.strip().splitlines()[-1])
    # the disk fills in an episode's files or in the meta.json rewrite after one (its episode is published:
    # readers count the episodes on disk)
    assert re.fullmatch(MESSAGE.format(re.escape(str(root)) + "(/meta\\.json)?"), result["error"]), result
    assert result["episodes"] >= 5 and leftovers(root) == []
    assert len(EpisodeDataset(root)) == result["episodes"]


@pytest.mark.parametrize("what", ["reserve", "free"])
def test_atomic_save_on_a_full_disk_keeps_the_old_file_and_no_temp_file(tmp_path, what):
    path = tmp_path / "ckpt.pt"
    atomic_save({"w": torch.zeros(4)}, path)
    with full_disk(what), pytest.raises(NoSpace, match=MESSAGE.format(re.escape(str(path)))):
        atomic_save({"w": torch.ones(1000)}, path)
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]
    assert safe_load(path)["w"].tolist() == [0.0] * 4


@pytest.mark.parametrize("check", ["free space", "reservation"])
def test_atomic_save_on_a_full_tmpfs(tiny_fs, monkeypatch, check):
    if check == "reservation":                                         # what catches a disk filled meanwhile
        monkeypatch.setattr("mvp_tr.core.checkpoint.require_space", lambda path, nbytes: None)
    path = tiny_fs / "run" / "bc.pt"
    path.parent.mkdir()
    with pytest.raises(NoSpace) as info:
        atomic_save({"w": torch.zeros(1 << 20)}, path)                 # 4.2 MB on a 2 MB disk
    assert str(info.value) == f"no space left on {path} (about 5 MB needed)"
    assert list(path.parent.iterdir()) == []
    atomic_save({"w": torch.zeros(1000)}, path)                        # what fits is written as before
    assert safe_load(path)["w"].shape == (1000,)


def test_feature_cache_on_a_full_disk_leaves_no_temp_file(tmp_path):
    env = FakeReachEnv(image_size=8)
    ds = collect_demos(env, fake_expert(env), tmp_path / "demos", 2, progress=False)
    with full_disk("reserve"), pytest.raises(NoSpace, match=MESSAGE.format(".*")):
        cached_features(ds, FakeEncoder(embed_dim=4), cache_root=tmp_path / "cache", progress=False)
    assert leftovers(tmp_path / "cache") == [] and not list((tmp_path / "cache").rglob("ep-*"))


def test_collect_refuses_before_any_episode_when_the_demos_will_not_fit(tmp_path):
    env, root = FakeReachEnv(image_size=64), tmp_path / "demos"
    need = 20 * episode_bytes(env, 10)
    assert need > 20 * 11 * 3 * 64 * 64                                  # every frame counted
    with full_disk("free"), pytest.raises(NoSpace) as info:
        collect_demos(env, fake_expert(env), root, 20, progress=False)
    assert str(info.value) == f"no space left on {root} (about {math.ceil(need / 1e6)} MB needed)"
    assert not root.exists()


def test_collect_command_on_a_full_disk_is_one_error_line(tiny_fs, tmp_path):
    cmd = [sys.executable, "-m", "recipes.collect", "task=reach_block", "demos=2", f"data_root={tiny_fs}",
           f"hydra.run.dir={tmp_path / 'run'}", "progress=false"]
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MVP_TR_HOME": str(tmp_path / "home")})
    assert out.returncode == 2, out.stderr[-3000:]
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    root = tiny_fs / "demos" / "reach_block-wrist-224px-seed0"
    assert len(errors) == 1 and re.fullmatch("error: " + MESSAGE.format(re.escape(str(root))), errors[0]), out.stderr
    assert "Traceback" not in out.stderr and not list(tiny_fs.rglob("episode_*"))
