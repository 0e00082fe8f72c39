"""Feature cache: computed once, reused without running the encoder, keyed by fingerprints, atomic."""

from __future__ import annotations

import os
import textwrap

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from mvp_tr.core import keys as K
from mvp_tr.data import EpisodeWriter, cached_features, collect_demos
from mvp_tr.testing import FakeEncoder, FakeReachEnv, fake_expert
from tests import sigkill_when

FK = K.feature_key("wrist")


@pytest.fixture
def dataset(tmp_path):
    env = FakeReachEnv(cameras=("wrist", "table"), image_size=8)
    return collect_demos(env, fake_expert(env), tmp_path / "demos", 3, progress=False, seed=0)


def reference(ds, enc, camera="wrist"):
    """Features encoded one episode at a time, straight from the episodes: ([N,D], [N,D])."""
    root, nxt = [], []
    with torch.no_grad():
        for i in range(len(ds)):
            ep = ds.episode(i)
            root.append(enc(ep[K.image_key(camera)].clone()))
            nxt.append(enc(ep[K.next_key(K.image_key(camera))].clone()))
    return torch.cat(root), torch.cat(nxt)


def test_computed_once_then_reused_without_the_encoder(dataset, tmp_path):
    enc = FakeEncoder(embed_dim=5)
    td = cached_features(dataset, enc, cache_root=tmp_path / "cache", batch_size=4, progress=False)
    frames = dataset.num_frames + len(dataset)
    assert enc.frames == frames                                # every stored frame encoded exactly once
    assert enc.calls == -(-frames // 4)                        # batches run across episode boundaries
    ref_root, ref_next = reference(dataset, FakeEncoder(embed_dim=5))
    assert td.batch_size == (dataset.num_frames,)
    assert torch.allclose(td[FK], ref_root, atol=1e-6) and torch.allclose(td[K.next_key(FK)], ref_next, atol=1e-6)
    f = dataset.frames()
    for key in (K.STATE, K.ACTION, K.EPISODE, K.STEP, K.NEXT_DONE, K.NEXT_SUCCESS, K.VARIATION):
        assert torch.equal(td[key], f[key]), key
    again = FakeEncoder(embed_dim=5)                            # same fingerprint, fresh counter
    td2 = cached_features(dataset, again, cache_root=tmp_path / "cache", progress=False)
    assert again.calls == 0 and torch.equal(td2[FK], td[FK])
    assert len([p for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".")]) == 1


def test_key_changes_with_encoder_camera_and_dataset(dataset, tmp_path):
    cache = tmp_path / "cache"
    base = cached_features(dataset, FakeEncoder(embed_dim=5), cache_root=cache, progress=False)
    other = FakeEncoder(embed_dim=5, seed=1)                    # other weights -> other fingerprint
    td = cached_features(dataset, other, cache_root=cache, progress=False)
    assert other.calls > 0 and not torch.allclose(td[FK], base[FK])
    table = FakeEncoder(embed_dim=5)
    cached_features(dataset, table, camera="table", cache_root=cache, progress=False)
    assert table.calls > 0
    env = FakeReachEnv(cameras=("wrist", "table"), image_size=8, seed=3)
    with EpisodeWriter(dataset.root) as w:
        w.add(env.rollout(env.max_steps, fake_expert(env), break_when_any_done=True))
    from mvp_tr.data import EpisodeDataset
    grown = EpisodeDataset(dataset.root)
    enc = FakeEncoder(embed_dim=5)
    td = cached_features(grown, enc, cache_root=cache, progress=False)
    assert enc.calls > 0 and td.batch_size == (grown.num_frames,)
    assert torch.equal(td[FK][: dataset.num_frames], base[FK])


def test_bad_inputs_are_clear_errors(dataset, tmp_path):
    scratch = FakeEncoder()
    scratch.trainable = True
    with pytest.raises(ValueError, match="trainable"):
        cached_features(dataset, scratch, cache_root=tmp_path, progress=False)
    with pytest.raises(KeyError, match="camera 'front' is not in"):
        cached_features(dataset, FakeEncoder(), camera="front", cache_root=tmp_path, progress=False)
    nameless = FakeEncoder()
    nameless.fingerprint = None
    with pytest.raises(ValueError, match="no 'fingerprint'"):
        cached_features(dataset, nameless, cache_root=tmp_path, progress=False)


def test_failed_computation_leaves_nothing(dataset, tmp_path):
    class Broken(FakeEncoder):
        def forward(self, images):
            if self.calls == 2:
                raise RuntimeError("out of memory")
            return super().forward(images)

    with pytest.raises(RuntimeError, match="out of memory"):
        cached_features(dataset, Broken(), cache_root=tmp_path / "cache", batch_size=2, progress=False)
    assert not [p for p in (tmp_path / "cache").iterdir() if p.is_dir()]


KILLED = textwrap.dedent("""
    import sys
    from mvp_tr.data import EpisodeDataset, cached_features
    from mvp_tr.testing import FakeEncoder
    enc = FakeEncoder(embed_dim=5, delay=0.5, marker=sys.argv[3])
    cached_features(EpisodeDataset(sys.argv[1]), enc, cache_root=sys.argv[2], batch_size=2, progress=False)
""")


def test_killed_cache_write_is_never_reused(dataset, tmp_path):
    cache, marker = tmp_path / "cache", tmp_path / "calls"
    sigkill_when(KILLED, dataset.root, cache, marker, what="encoding",
                 ready=lambda: marker.exists() and marker.read_text().strip() not in ("", "1"))
    leftovers = [p for p in cache.iterdir() if p.is_dir()]
    assert len(leftovers) == 1 and leftovers[0].name.startswith(".tmp-")   # only the unpublished one
    enc = FakeEncoder(embed_dim=5)
    td = cached_features(dataset, enc, cache_root=cache, progress=False)
    assert enc.calls > 0                                        # recomputed, not the half cache
    assert torch.allclose(td[FK], reference(dataset, FakeEncoder(embed_dim=5))[0], atol=1e-6)
    assert [p.name.startswith(".tmp-") for p in cache.iterdir() if p.is_dir()] == [False]
