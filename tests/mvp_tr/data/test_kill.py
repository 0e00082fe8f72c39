"""A recorder SIGKILLed mid-episode leaves k readable episodes and a resumable folder."""

from __future__ import annotations

import json
import os
import signal
import textwrap
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from mvp_tr.data import EpisodeDataset, EpisodeWriter
from mvp_tr.testing import FakeReachEnv, fake_expert
from tests import sigkill_when

K_DONE = 2

# The recorder writes K_DONE episodes, then starts episode K_DONE and stalls in it: either in the
# rollout (the env sleeps in its first step) or while writing it (after its files, before the manifest).
RECORDER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from mvp_tr.data import episodes, writer
    from mvp_tr.testing import FakeReachEnv, fake_expert
    root, marker, k, phase = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    env = FakeReachEnv(image_size=8, marker=marker if phase == "rollout" else None)
    if phase == "write":
        real, calls = writer.write_manifest, [0]
        def stalled(folder, manifest):
            if calls[0] == k:
                marker.write_text(f"writing {folder}")
                time.sleep(120)
            calls[0] += 1
            real(folder, manifest)
        writer.write_manifest = stalled
    w = episodes.EpisodeWriter(root, meta={"task": "fake"})
    for i in range(k + 1):
        if phase == "rollout" and i == k:
            env.step_delay = 60.0                 # episode k stalls in its first step
        w.add(env.rollout(env.max_steps, fake_expert(env), break_when_any_done=True))
""")


def _mid_episode(marker: Path, phase: str) -> bool:
    if not marker.exists():
        return False
    text = marker.read_text()
    if phase == "write":
        return text.startswith("writing")
    resets = int(text.split()[0]) if text.strip() else 0
    return resets == K_DONE + 1                                    # episode K_DONE has started


@pytest.mark.parametrize("phase", ["rollout", "write"])
def test_sigkill_mid_episode_leaves_k_readable_episodes(tmp_path, phase):
    root, marker = tmp_path / "demos", tmp_path / "marker"
    rc = sigkill_when(RECORDER, root, marker, K_DONE, phase, ready=lambda: _mid_episode(marker, phase),
                      what="the episode to kill")
    assert rc == -signal.SIGKILL

    partial = list(root.glob(".partial-*"))
    assert len(partial) == (1 if phase == "write" else 0)          # the half-written episode is on disk
    ds = EpisodeDataset(root)                                      # a reader ignores it
    assert len(ds) == K_DONE and ds.episode_ids == list(range(K_DONE))
    assert json.loads((root / "meta.json").read_text())["num_episodes"] == K_DONE
    assert all(ds.episode(i)["action"].isfinite().all() for i in range(K_DONE))

    fresh = FakeReachEnv(image_size=8)
    with EpisodeWriter(root) as w:                                 # the lock died with the recorder
        assert not list(root.glob(".partial-*")) and len(w) == K_DONE
        assert w.add(fresh.rollout(fresh.max_steps, fake_expert(fresh), break_when_any_done=True)) == K_DONE
    ds = EpisodeDataset(root)
    assert ds.episode_ids == list(range(K_DONE + 1))
    assert json.loads((root / "meta.json").read_text())["num_episodes"] == K_DONE + 1
    assert torch.equal(ds.frames()["episode"].unique(), torch.arange(K_DONE + 1))
