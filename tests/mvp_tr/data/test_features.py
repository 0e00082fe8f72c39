"""Feature cache: per episode, computed once, shared by every dataset holding the episode, keyed by
fingerprints, atomic; K augmented copies keyed by the augmentation."""

from __future__ import annotations

import os
import textwrap

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from mvp_tr.core import keys as K
from mvp_tr.data import EpisodeDataset, EpisodeWriter, cached_features, collect_demos
from mvp_tr.config import AugmentConfig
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
            root.append(enc(ep[K.image_key(camera)].movedim(-1, -3).clone()))   # the key's [T,H,W,3] -> [T,3,H,W]
            nxt.append(enc(ep[K.next_key(K.image_key(camera))].movedim(-1, -3).clone()))
    return torch.cat(root), torch.cat(nxt)


def test_computed_once_then_reused_without_the_encoder(dataset, tmp_path):
    enc = FakeEncoder(embed_dim=5)
    td = cached_features(dataset, enc, cache_root=tmp_path / "cache", batch_size=4, progress=False)
    frames = dataset.num_frames + len(dataset)
    assert enc.frames == frames                                # every stored frame encoded exactly once
    assert enc.calls == sum(-(-(t + 1) // 4) for t in dataset.lengths)   # batches restart at each episode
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


def test_features_and_keys_unchanged_by_the_hwc_image_key(tmp_path):
    """The image key went from [T,3,H,W] to torchrl's [T,H,W,3]; the dataset still stores [T+1,3,H,W], so the
    episode bytes, their fingerprints, the cache key and the features are the values the channels-first
    layout gave (pinned here from a run before the change), and equal the encoder on channels-first frames."""
    import hashlib

    from mvp_tr.data.features import feature_cache_key

    env = FakeReachEnv(cameras=("wrist",), image_size=8)
    ds = collect_demos(env, fake_expert(env), tmp_path / "demos", 2, progress=False, seed=0)
    enc = FakeEncoder(embed_dim=4)
    td = cached_features(ds, enc, cache_root=tmp_path / "cache", progress=False)
    assert feature_cache_key(enc, "wrist") == "e92fa3bef8fce0e25fd79b3152d6f5ae1d5541a1e75936287c00c05c2e886bc8"
    assert [p.name for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".")] == [
        "fake_pool-wrist-e92fa3bef8fce0e2"]
    assert list(ds.episode_fingerprints) == ["0f44fe182c4d9c88e5441ebd3486194614c975a17b44393a082355dab593b0c4",
                                             "ca982f6770615aa798e7342de0b11ec405e958cf9875d0c5af183fb5edd51d32"]
    assert ds.meta["schema"]["observation/image/wrist"] == {"dtype": "uint8", "shape": [3, 8, 8]}
    stored = ds.images(0, "wrist")
    assert stored.shape[1:] == (3, 8, 8)
    assert hashlib.sha256(stored.contiguous().numpy().tobytes()).hexdigest() == \
        "ad923b7f3fbd2e46c5cf7f85d0a67be1451d145cd990fe5b06ee98cca1f77ae9"
    assert hashlib.sha256(td[FK].numpy().tobytes()).hexdigest() == \
        "c1f8736b5b57a997c2ec0dbd80146c39c425ac3ba6f80b19aa8d03f84c4faba7"
    hwc = ds.episode(0)[K.image_key("wrist")]                # the key's layout: a view of the stored frames
    assert hwc.shape[1:] == (8, 8, 3) and torch.equal(hwc, stored[:-1].permute(0, 2, 3, 1))
    with torch.no_grad():                                    # old way (stored CHW) == new way (HWC key, permuted)
        old = torch.cat([FakeEncoder(embed_dim=4)(ds.images(i, "wrist")[:-1].clone()) for i in range(len(ds))])
        new = torch.cat([FakeEncoder(embed_dim=4)(ds.episode(i)[K.image_key("wrist")].movedim(-1, -3).contiguous())
                         for i in range(len(ds))])
    assert torch.equal(old, new) and torch.equal(td[FK], old)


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
    grown = EpisodeDataset(dataset.root)
    enc = FakeEncoder(embed_dim=5)
    td = cached_features(grown, enc, cache_root=cache, progress=False)
    assert enc.frames == grown.lengths[-1] + 1                 # only the new episode is encoded
    assert td.batch_size == (grown.num_frames,)
    assert torch.equal(td[FK][: dataset.num_frames], base[FK])


def test_nested_subsets_share_the_entries_bit_for_bit(dataset, tmp_path):
    """The first N episodes of a set (a sample-complexity cell) read the larger set's features, and
    an episode's features do not depend on which episodes were encoded with it."""
    cache = tmp_path / "cache"
    full = cached_features(dataset, FakeEncoder(embed_dim=5), cache_root=cache, batch_size=4, progress=False)
    first = EpisodeDataset(dataset.root, num_episodes=1)
    enc = FakeEncoder(embed_dim=5)
    sub = cached_features(first, enc, cache_root=cache, batch_size=4, progress=False)
    assert enc.calls == 0 and torch.equal(sub[FK], full[FK][: first.num_frames])
    alone = cached_features(first, FakeEncoder(embed_dim=5), cache_root=tmp_path / "fresh", batch_size=4, progress=False)
    assert torch.equal(alone[FK], sub[FK])                     # computed alone: the same bits


def test_augmented_copies(dataset, tmp_path):
    cache = tmp_path / "cache"
    aug = AugmentConfig(copies=3, shift=2, color_jitter=0.3, seed=0)
    enc = FakeEncoder(embed_dim=5)
    td = cached_features(dataset, enc, cache_root=cache, augment=aug, progress=False)
    assert td[FK].shape == (dataset.num_frames, 3, 5) and td[K.next_key(FK)].shape == (dataset.num_frames, 3, 5)
    assert enc.frames == 3 * (dataset.num_frames + len(dataset))
    assert not torch.allclose(td[FK][:, 0], td[FK][:, 1])     # the copies differ
    plain = cached_features(dataset, FakeEncoder(embed_dim=5), cache_root=cache, progress=False)
    assert not torch.allclose(td[FK][:, 0], plain[FK])        # and differ from the plain frames
    again = cached_features(dataset, FakeEncoder(embed_dim=5), cache_root=tmp_path / "fresh", augment=aug, progress=False)
    assert torch.equal(again[FK], td[FK])                     # a function of (augmentation, episode, copy) only
    other = FakeEncoder(embed_dim=5)
    cached_features(dataset, other, cache_root=cache, augment=AugmentConfig(copies=3, shift=2, seed=1), progress=False)
    assert other.calls > 0                                    # another augmentation: another entry
    noise_only = FakeEncoder(embed_dim=5)
    td2 = cached_features(dataset, noise_only, cache_root=cache, augment=AugmentConfig(joint_noise=0.01), progress=False)
    assert noise_only.calls == 0 and torch.equal(td2[FK], plain[FK])   # no pixel augmentation: the plain entry


def test_unusable_episode_file_is_recomputed(dataset, tmp_path, caplog):
    cache = tmp_path / "cache"
    base = cached_features(dataset, FakeEncoder(embed_dim=5), cache_root=cache, progress=False)
    victim = sorted(cache.glob("*/ep-*.safetensors"))[0]
    victim.write_bytes(victim.read_bytes()[:40])              # truncated
    enc = FakeEncoder(embed_dim=5)
    td = cached_features(dataset, enc, cache_root=cache, progress=False)
    assert 0 < enc.frames < dataset.num_frames + len(dataset)  # that episode only
    assert torch.equal(td[FK], base[FK]) and "unusable" in caplog.text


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


def test_failed_computation_leaves_only_complete_episodes(dataset, tmp_path):
    class Broken(FakeEncoder):
        def forward(self, images):
            if self.calls == 2:
                raise RuntimeError("out of memory")
            return super().forward(images)

    cache = tmp_path / "cache"
    with pytest.raises(RuntimeError, match="out of memory"):
        cached_features(dataset, Broken(embed_dim=5), cache_root=cache, batch_size=2, progress=False)
    assert not list(cache.glob("*/.tmp-*"))
    enc = FakeEncoder(embed_dim=5)
    td = cached_features(dataset, enc, cache_root=cache, progress=False)
    assert 0 < enc.frames                                       # the rest is computed now
    assert torch.allclose(td[FK], reference(dataset, FakeEncoder(embed_dim=5))[0], atol=1e-6)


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
    assert len(list(cache.glob("*/ep-*.safetensors"))) < len(dataset)   # killed before the last episode
    enc = FakeEncoder(embed_dim=5)
    td = cached_features(dataset, enc, cache_root=cache, progress=False)
    assert enc.calls > 0                                        # the unfinished episodes are computed
    assert torch.allclose(td[FK], reference(dataset, FakeEncoder(embed_dim=5))[0], atol=1e-6)
    assert not list(cache.glob("*/.tmp-*"))
