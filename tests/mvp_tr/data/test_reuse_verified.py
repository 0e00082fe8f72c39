"""Reusing a demo folder verifies it first: an episode edited in place (same size, other bytes) is
quarantined with its reason and collected again, never trained on."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from mvp_tr.core import keys as K
from mvp_tr.data import EpisodeDataset
from mvp_tr.testing import FakeReachEnv, fake_expert

BAD = 50.0   # radians: no expert ever commands this


def edit_action_in_place(episode: Path) -> Path:
    """Set the first float of the episode's ``action`` file to ``BAD``; size and manifest untouched."""
    manifest = json.loads((episode / "manifest.json").read_text())
    (rel,) = [f for f, entry in manifest["files"].items() if entry["key"] == K.ACTION]
    path = episode / rel
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.write(np.float32(BAD).tobytes())
    assert path.stat().st_size == size
    return path


def actions(ds: EpisodeDataset) -> torch.Tensor:
    return torch.cat([ds.episode(i)[K.ACTION] for i in range(len(ds))])


def assert_quarantined(root: Path, caplog, name: str = "episode_000000") -> None:
    (q,) = (root / "quarantine").iterdir()
    assert q.name.startswith(f"{name}-")
    reason = (q / "REASON.txt").read_text()
    assert "sha256" in reason and "action" in reason, reason
    msgs = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(m.startswith("quarantining") and name in m and "does not match its sha256" in m for m in msgs), msgs


def test_task_demos_edited_in_place_are_quarantined_and_recollected(tmp_path, caplog):
    """collect_task_demos verifies (sha256) a folder before reusing it; with a size-only check
    (verify=False, as the reuse paths once did) the 50-rad action reached training unnoticed."""
    from mvp_tr.data.demos import collect_task_demos

    first = collect_task_demos("reach_block", 2, image_size=32, data_root=tmp_path, progress=False)
    root, before = first.root, first.episode_fingerprints
    attempts = first.meta["attempts"]
    edit_action_in_place(root / "episode_000000")
    assert EpisodeDataset(root, verify=False).episode(0)[K.ACTION].abs().max() == BAD   # sizes still match

    with caplog.at_level(logging.WARNING, logger="mvp_tr.data.episodes"):
        ds = collect_task_demos("reach_block", 2, image_size=32, data_root=tmp_path, progress=False)
    assert_quarantined(root, caplog)
    assert len(ds) == 2 and ds.root == root
    a = actions(ds)
    assert a.isfinite().all() and a.abs().max() < 10
    assert ds.episode_fingerprints[1] == before[1]          # the intact episode is kept
    assert ds.episode_fingerprints[0] != before[0]          # the bad one was collected again
    assert ds.meta["attempts"] > attempts                   # ... from a new attempt
    assert EpisodeDataset(root).episode_fingerprints == ds.episode_fingerprints   # and it verifies


class _FakeRayCollector:
    """Stands in for torchrl's RayCollector (Ray is optional): worker w replays the same episodes of
    ``FakeReachEnv(seed=w)`` on every run, one whole episode per worker per batch (sync=True order)."""

    def __init__(self, workers: int, image_size: int):
        self.envs = [FakeReachEnv(image_size=image_size, seed=w) for w in range(workers)]

    def __iter__(self):
        while True:
            yield [env.rollout(env.max_steps, fake_expert(env), break_when_any_done=True) for env in self.envs]

    def shutdown(self):
        pass


@pytest.fixture
def fake_ray(monkeypatch):
    import mvp_tr.study.parallel as dist

    monkeypatch.setattr(dist, "require_ray", lambda *a, **k: None)
    monkeypatch.setattr(dist, "_collector", lambda makers, policy, frames: _FakeRayCollector(len(makers), 32))


def test_ray_demos_edited_in_place_are_quarantined_and_recollected(tmp_path, caplog, fake_ray):
    """pipeline.prepare_demos with ``ray={"workers": N}`` opened an existing folder with
    ``EpisodeDataset(root, verify=False)``: the edited episode was returned as is."""
    from mvp_tr.study.compare import prepare_demos

    kw = dict(camera="wrist", image_size=32, seed=0, data_root=str(tmp_path), progress=False, ray={"workers": 2})
    first = prepare_demos("reach_block", 2, **kw)
    root = first.root
    assert root.name.endswith("-ray2") and len(first) == 2
    edit_action_in_place(root / "episode_000000")

    with caplog.at_level(logging.WARNING, logger="mvp_tr.data.episodes"):
        ds = prepare_demos("reach_block", 2, **kw)
    assert_quarantined(root, caplog)
    assert len(ds) == 2
    a = actions(ds)
    assert a.isfinite().all() and a.abs().max() < 10


def test_ray_recollection_after_a_quarantine_restores_the_lost_episode(tmp_path, fake_ray):
    """After quarantining episode 0, the re-collected Ray folder equals a fresh collection (the replay's
    first success back at index 0). Before: the first len(writer) replayed successes were skipped, so
    index 0 got the replay of episode 1 and the folder held it twice."""
    from mvp_tr.study.compare import prepare_demos

    kw = dict(camera="wrist", image_size=32, seed=0, progress=False, ray={"workers": 2})
    fresh = prepare_demos("reach_block", 2, data_root=str(tmp_path / "fresh"), **kw)
    want = [fresh.episode(i)[K.ACTION] for i in range(2)]
    first = prepare_demos("reach_block", 2, data_root=str(tmp_path / "edited"), **kw)
    edit_action_in_place(first.root / "episode_000000")
    ds = prepare_demos("reach_block", 2, data_root=str(tmp_path / "edited"), **kw)
    got = [ds.episode(i)[K.ACTION] for i in range(2)]
    assert not torch.equal(got[0], got[1]), "episode 1 is stored twice"
    assert all(torch.equal(g, w) for g, w in zip(got, want))
